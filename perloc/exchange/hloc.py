"""A perloc dataset in cvg/Hierarchical-Localization's (hloc's) files.

``OUT/images/`` (hard links): the database views under their dataset names
(``views/...``) and the query photos under their CSV names, so that one ``image_dir``
serves hloc for both. ``OUT/features.h5``: per image name (a nested group where the name
has a ``/``, as hloc writes it) ``keypoints`` (N x 2, x and y in pixels of the original
image, 0 at the first pixel's centre: OpenCV's and hloc's convention), ``descriptors``
(128 x N float32: hloc stores D x N), ``scores`` (N: perloc keeps its keypoints strongest
first but not their response, so the score falls linearly with rank from 1) and
``image_size`` (width, height). The queries' rootSIFT is extracted with the dataset's own
settings. ``OUT/pairs.txt`` (``query database`` per line): each query's top K of a
perloc model's shortlist, for hloc's ``match_features.main(conf, pairs, features,
matches=...)``; what comes back is hloc's ``matches.h5`` (per pair ``matches0``, the
index in the second image of each keypoint of the first, -1 for none).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np

from perloc.exchange.vme import ExportError, link
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.io import TMP_SUFFIX, atomic_write_text
from perloc.layout import FEATURES, HLOC_FEATURES, HLOC_IMAGES, HLOC_PAIRS
from perloc.locks import writing


def _write(h5: h5py.File, name: str, keypoints: np.ndarray, descriptors: np.ndarray,
           size: tuple[int, int]) -> None:
    group = h5.require_group(name)
    for k in list(group):
        del group[k]
    n = len(keypoints)
    group.create_dataset("keypoints", data=np.ascontiguousarray(keypoints[:, :2], np.float32))
    group.create_dataset("descriptors", data=np.ascontiguousarray(descriptors.T, np.float32))
    group.create_dataset("scores", data=(1.0 - np.arange(n) / max(n, 1)).astype(np.float32))
    group.create_dataset("image_size", data=np.array(size, np.int64))


def _image_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ExportError(f"{path}: not a readable image")
    return image.shape[1], image.shape[0]


def export_hloc(dataset: str | Path, out: str | Path, queries_csv: str | Path | None = None,
                model: str | Path | None = None, top: int = 20, progress: bool = False
                ) -> dict:
    """Write ``out/images/``, ``out/features.h5`` and, with ``model`` and ``queries_csv``,
    ``out/pairs.txt``; the counts."""
    from tqdm import tqdm

    from perloc.features.images import list_images
    from perloc.localize.batch import read_query_table

    dataset, out = Path(dataset), Path(out)
    if model is not None and queries_csv is None:
        raise ExportError("a shortlist (--shortlist MODEL) needs the query photos (--queries)")
    if top < 1:
        raise ExportError(f"--top {top}: must be at least 1")
    root, names = list_images(dataset)
    store_path = dataset / FEATURES
    if not store_path.is_file():
        raise ExportError(f"{dataset}: no {FEATURES} (run perloc features first)")
    rows = read_query_table(queries_csv) if queries_csv else []
    with writing(out, "perloc export --format hloc"), FeatureStore(store_path) as store:
        missing = [n for n in names if n not in store]
        if missing:
            raise ExportError(f"{store_path}: no features for {len(missing)} of the "
                              f"{len(names)} views (e.g. {missing[0]!r}); run perloc features")
        config = SiftConfig.from_json(store.config) if store.config else SiftConfig()
        tmp = out / (HLOC_FEATURES + TMP_SUFFIX)
        out.mkdir(parents=True, exist_ok=True)
        with h5py.File(tmp, "w") as h5:
            with tqdm(names, desc="database", unit="img", disable=not progress) as bar:
                for name in bar:
                    kp, desc = store.get(name)
                    link(root / name, out / HLOC_IMAGES / name)
                    _write(h5, name, kp, desc, _image_size(root / name))
            with tqdm(rows, desc="queries", unit="img", disable=not progress) as bar:
                for r in bar:
                    path = Path(r["path"])
                    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
                    if image is None:
                        raise ExportError(f"{path}: not a readable image")
                    if r["file"] in store or r["file"] in h5:
                        raise ExportError(f"{queries_csv}: query {r['file']!r} has a database "
                                          "view's name")
                    kp, desc = extract(image, config)
                    link(path, out / HLOC_IMAGES / r["file"])
                    _write(h5, r["file"], kp, desc, (image.shape[1], image.shape[0]))
        tmp.replace(out / HLOC_FEATURES)
        pairs = 0
        if model is not None:
            from perloc.learn.query import query_images

            ranked = query_images(model, [r["path"] for r in rows], top=top)
            lines = [f"{r['file']} {m.image}\n" for r, matches in zip(rows, ranked, strict=True)
                     for m in matches]
            atomic_write_text(out / HLOC_PAIRS, "".join(lines))
            pairs = len(lines)
    return {"database": len(names), "queries": len(rows), "pairs": pairs}
