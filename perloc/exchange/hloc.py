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
index in the second image of each keypoint of the first, -1 for none), which
:class:`HlocMatches` reads for ``perloc localize --matches``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from perloc.exchange.vme import ExportError, link
from perloc.features.images import list_images
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.io import TMP_SUFFIX, atomic_write_text
from perloc.layout import FEATURES, HLOC_FEATURES, HLOC_IMAGES, HLOC_PAIRS
from perloc.learn.query import query_images
from perloc.localize.batch import read_query_table
from perloc.localize.config import LocalizeError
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
            ranked = query_images(model, [r["path"] for r in rows], top=top)
            lines = [f"{r['file']} {m.image}\n" for r, matches in zip(rows, ranked, strict=True)
                     for m in matches]
            atomic_write_text(out / HLOC_PAIRS, "".join(lines))
            pairs = len(lines)
    return {"database": len(names), "queries": len(rows), "pairs": pairs}


class MatchesError(LocalizeError):
    """hloc files that cannot give a photo's matches."""


def _pair_keys(name0: str, name1: str) -> list[tuple[str, bool]]:
    """Where hloc may have stored the pair: ``name0/name1`` with each name's ``/`` made
    ``-`` (hloc's ``names_to_pair``), the other order (then its matches run from the
    second to the first), and older hloc's ``_`` separator; each with "reversed"."""
    a, b = name0.replace("/", "-"), name1.replace("/", "-")
    return [(f"{a}/{b}", False), (f"{b}/{a}", True), (f"{a}_{b}", False), (f"{b}_{a}", True)]


@dataclass(frozen=True)
class HlocMatches:
    """The correspondences an hloc matcher wrote, for ``perloc localize --matches``
    (:class:`perloc.localize.localizer.Correspondences`).

    ``matches``: hloc's ``matches.h5`` (per pair of image names a group with
    ``matches0``: for each keypoint of the first image the index of its match in the
    second, -1 for none). ``features``: the ``features.h5`` whose keypoints those indices
    count (``perloc export --format hloc``'s, or hloc's own extractor's: SuperPoint, DISK,
    ... with a learned matcher). A photo's name in them is the longest tail of its path
    that names an image of ``features``: ``photos/q1.jpg`` is ``q1.jpg`` when that is how
    hloc's image folder listed it. Holds paths only: it is pickled to Dask workers, and
    each call opens the files (a few milliseconds per pair)."""

    matches: Path
    features: Path

    def __post_init__(self) -> None:
        for what, path in (("--matches", self.matches), ("--match-features", self.features)):
            if not Path(path).is_file():
                raise MatchesError(f"{path}: no such file ({what})")
            if not h5py.is_hdf5(path):
                raise MatchesError(f"{path}: not an HDF5 file ({what}: hloc writes HDF5)")

    def to_json(self) -> dict:
        return {"format": "hloc", "matches": str(Path(self.matches).resolve()),
                "features": str(Path(self.features).resolve())}

    def name_of(self, photo: str | Path) -> str | None:
        """The photo's image name in ``features`` (None: it has no keypoints there)."""
        parts = Path(photo).parts
        with h5py.File(self.features, "r") as f:
            for i in range(len(parts)):
                name = "/".join(parts[i:])
                if name in f and "keypoints" in f[name]:
                    return name
        return None

    def pairs_of(self, photo: str | Path) -> int:
        """How many pairs ``matches`` holds for the photo (0 also when it has no name)."""
        name = self.name_of(photo)
        if name is None:
            return 0
        key = name.replace("/", "-")
        count = 0
        with h5py.File(self.matches, "r") as m:
            for first, group in m.items():
                if not isinstance(group, h5py.Group):
                    continue
                if first == key:
                    count += len(group)
                elif key in group:
                    count += 1
                elif first.startswith(key + "_") or first.endswith("_" + key):
                    count += 1  # older hloc: one flat group per pair
        return count

    def _keypoints(self, f: h5py.File, name: str) -> np.ndarray:
        if name not in f or "keypoints" not in f[name]:
            raise MatchesError(f"{self.features}: no keypoints of {name!r}")
        kp = np.asarray(f[name]["keypoints"], np.float32)
        if kp.ndim != 2 or kp.shape[1] < 2:
            raise MatchesError(f"{self.features}: {name}/keypoints has shape {kp.shape}, "
                               "not N x 2")
        return kp[:, :2]

    def between(self, photo: str, view: str) -> tuple[np.ndarray, np.ndarray]:
        """The photo's and the view's matched pixels, in the order of the photo's keypoints
        whichever way the pair is stored (empty: no such pair, or no match)."""
        none = np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        query = self.name_of(photo)
        if query is None:
            raise MatchesError(f"{self.features}: no keypoints of photo {photo}")
        with h5py.File(self.matches, "r") as m:
            found = next(((k, rev) for k, rev in _pair_keys(query, view)
                          if k in m and "matches0" in m[k]), None)
            if found is None:
                return none
            key, reverse = found
            matches0 = np.asarray(m[key]["matches0"]).astype(np.int64).ravel()
        with h5py.File(self.features, "r") as f:
            first, second = ((self._keypoints(f, view), self._keypoints(f, query)) if reverse
                             else (self._keypoints(f, query), self._keypoints(f, view)))
        if len(matches0) != len(first):
            raise MatchesError(f"{self.matches}: pair {key} has {len(matches0)} matches0 for "
                               f"the {len(first)} keypoints of its first image in "
                               f"{self.features} (matched with other features?)")
        i = np.flatnonzero(matches0 >= 0)
        j = matches0[i]
        if len(j) and j.max() >= len(second):
            raise MatchesError(f"{self.matches}: pair {key} matches keypoint {j.max()} of its "
                               f"second image, which has {len(second)} in {self.features}")
        if reverse:  # in the photo's keypoint order, as stored the other way: RANSAC
            order = np.argsort(j, kind="stable")  # samples by position, so order counts
            return second[j[order]], first[i[order]]
        return first[i], second[j]
