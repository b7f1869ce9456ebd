"""``perloc encode``: fit a global representation on a dataset's features and encode images.

Methods and presets come from the encoder registry (:mod:`perloc.features.encoders`):
``bow`` (``--words N``; presets ``bow1k``, ``bow10k``, ``bow100k``) and ``fv``
(``--dim D``; presets ``fv128``, ``fv512``, ``fv2048``, ``fv4096``), plus imported
descriptors. What is written, and where, is :class:`perloc.features.encoding.Encoding`'s.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from perloc.features.encoders import EncodeError, ImageEncoder, ImportedDescriptors, Matrix
from perloc.features.encoding import Encoding
from perloc.features.images import list_images
from perloc.features.store import FeatureStore
from perloc.layout import FEATURES
from perloc.locks import writing

__all__ = ["EncodeError", "encode_dataset", "encode_images", "encode_queries",
           "import_descriptors", "import_query_descriptors"]


def _sample_descriptors(store: FeatureStore, names: list[str], n_images: int,
                        per_image: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(names), size=min(n_images, len(names)), replace=False))
    parts = []
    for i in chosen:
        d = store.descriptors(names[i])
        if len(d) > per_image:
            d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
        parts.append(d)
    return np.concatenate(parts) if parts else np.zeros((0, 128), np.float32)


class _DescriptorLists:
    """The descriptors of ``names``, read lazily: in order with a progress bar, or one by
    index."""

    def __init__(self, store: FeatureStore, names: list[str], bar) -> None:
        self.store, self.names, self.bar = store, names, bar

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.store.descriptors(self.names[i])

    def __iter__(self):
        for name in self.names:
            yield self.store.descriptors(name)
            self.bar.update(1)


def encode_dataset(dataset: str | Path, method: ImageEncoder, features: str | Path | None = None,
                   sample_images: int = 5000, per_image: int = 1000, seed: int = 0,
                   progress: bool = True) -> Path:
    """Fit ``method`` (an unfitted encoder, e.g. ``parse_method("fv128")``) on the dataset's
    features and write the database encoding; returns its folder."""
    dataset = Path(dataset)
    features = Path(features) if features else dataset / FEATURES
    if not features.is_file():
        raise EncodeError(f"{features}: no features; run 'perloc features {dataset}' first")
    _, names = list_images(dataset)
    method.seed = seed
    with writing(Encoding.of(dataset, method.name).folder, "perloc encode"):
        with FeatureStore(features) as store:
            missing = [n for n in names if n not in store]
            names = [n for n in names if n in store]
            if not names:
                raise EncodeError(f"{features}: none of the dataset's images has features")
            sample = _sample_descriptors(store, names, sample_images, per_image, seed)
            with tqdm(total=len(names), desc=f"encode {method.name}", unit="img",
                      disable=not progress) as bar:
                matrix = method.fit_encode(sample, _DescriptorLists(store, names, bar),
                                           progress=progress)
            method.sift_ = store.config
        encoding = Encoding.of(dataset, method.name).write(
            method, matrix, names, missing_features=len(missing),
            sample_descriptors=int(len(sample)))
        return encoding.folder


def encode_images(encoder: ImageEncoder, images: list[np.ndarray]) -> Matrix:
    """Encode images (BGR or gray arrays) with a fitted encoder."""
    return encoder.encode_images(images)


def encode_queries(encoding: str | Path | Encoding, folder: str | Path,
                   progress: bool = True) -> Path:
    """Encode a folder of query images with a fitted encoding; write its ``queries/``."""
    encoding = encoding if isinstance(encoding, Encoding) else Encoding(Path(encoding))
    with writing(encoding.folder, "perloc encode --queries"):
        encoder = encoding.encoder()
        root, names = list_images(folder)
        images, kept, failed = [], [], []
        for name in tqdm(names, desc="queries", unit="img", disable=not progress):
            image = cv2.imread(str(Path(root) / name), cv2.IMREAD_COLOR)
            if image is None:
                failed.append(name)
                continue
            images.append(image)
            kept.append(name)
        if not images:
            raise EncodeError(f"{folder}: no readable query image")
        matrix = encoder.encode_images(images)
        return encoding.write_queries(matrix, kept, folder=str(folder), unreadable=failed)


def _read_descriptors(file: Path, names_file: str | Path | None, names: list[str]
                      ) -> np.ndarray:
    """Rows of ``file`` (``.npy`` + names, or HDF5 by image name) in the order of ``names``,
    L2-normalised."""
    if file.suffix in (".h5", ".hdf5"):
        try:
            with h5py.File(file, "r") as h5:
                # "views/x.jpg" is the path of a nested dataset: look names up as paths
                absent = [n for n in names if not isinstance(h5.get(n), h5py.Dataset)]
                if absent:
                    raise EncodeError(f"{file}: no descriptor for {len(absent)} of the "
                                      f"{len(names)} images (e.g. {absent[0]!r})")
                matrix = np.stack([np.asarray(h5[n][()], np.float32).ravel() for n in names])
        except OSError as exc:
            raise EncodeError(f"{file}: not a readable HDF5 file ({exc})") from None
    else:
        try:
            matrix = np.load(file, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError) as exc:
            raise EncodeError(f"{file}: not a readable .npy array ({exc})") from None
        if names_file is None:
            raise EncodeError(f"{file}: a .npy import needs --names FILE (one image per row)")
        given = [line.strip() for line in Path(names_file).read_text().splitlines()
                 if line.strip()]
        if matrix.ndim != 2 or len(given) != matrix.shape[0]:
            raise EncodeError(f"{file}: {matrix.shape[0] if matrix.ndim else 0} rows but "
                              f"{len(given)} names in {names_file}")
        if sorted(given) != sorted(names):
            extra = sorted(set(given) - set(names))[:1]
            absent = sorted(set(names) - set(given))[:1]
            raise EncodeError(f"{names_file}: names do not match the images "
                              f"(unknown {extra}, missing {absent})")
        order = {n: i for i, n in enumerate(given)}
        matrix = matrix[[order[n] for n in names]]
    if not np.isfinite(matrix).all():
        raise EncodeError(f"{file}: descriptors contain NaN or infinity")
    matrix /= np.maximum(np.linalg.norm(matrix, axis=1, keepdims=True), 1e-12)
    return matrix


def import_descriptors(dataset: str | Path, file: str | Path,
                       names_file: str | Path | None = None, name: str = "imported") -> Path:
    """Store global descriptors computed elsewhere (``.npy`` + names, or HDF5 by image name)."""
    dataset, file = Path(dataset), Path(file)
    _, names = list_images(dataset)
    with writing(Encoding.of(dataset, name).folder, "perloc encode --import"):
        matrix = _read_descriptors(file, names_file, names)
        encoding = Encoding.of(dataset, name).write(ImportedDescriptors(name, str(file)), matrix,
                                                    names)
        return encoding.folder


def import_query_descriptors(encoding: str | Path | Encoding, folder: str | Path,
                             file: str | Path, names_file: str | Path | None = None) -> Path:
    """The query photos in ``folder`` described elsewhere, beside an imported encoding (the
    way ``encode_queries`` is for perloc's own encodings); writes ``queries/``."""
    encoding = encoding if isinstance(encoding, Encoding) else Encoding(Path(encoding))
    file = Path(file)
    if not encoding.exists:
        raise EncodeError(f"{encoding.folder}: no imported encoding; import the database first")
    info = encoding.manifest
    if info.get("kind") != "import":
        raise EncodeError(f"{encoding.folder}: a {info.get('method')} encoding encodes its "
                          "queries itself ('perloc encode DATASET --queries FOLDER')")
    with writing(encoding.folder, "perloc encode --import --queries"):
        root, names = list_images(folder)
        matrix = _read_descriptors(file, names_file, names)
        dimension = int(info["dimension"])
        if matrix.shape[1] != dimension:
            raise EncodeError(f"{file}: {matrix.shape[1]}-dimensional descriptors for a "
                              f"{dimension}-dimensional encoding ({encoding.folder})")
        return encoding.write_queries(matrix, names, folder=str(root), unreadable=[],
                                      source=str(file))
