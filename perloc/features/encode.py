"""``perloc encode``: fit a global representation on a dataset's features and encode images.

Methods and presets: ``bow`` (``--words N``; presets ``bow1k``, ``bow10k``,
``bow100k``) and ``fv`` (``--dim D``; presets ``fv128``, ``fv512``, ``fv2048``,
``fv4096``). Written under ``DATASET/encodings/<name>/``:

    model.pkl          the fitted estimators with their parameters and the perloc version
    database.npz       BOW: sparse CSR (images x words), tf-idf, L2-normalised
    database.npy       FV and imported descriptors: dense float32 (images x d), memory-mappable
    names.txt          the image names, one per line, in row order
    manifest.json      method, parameters, sizes, perloc version
    queries/...        the same for query images (``--queries FOLDER``)
"""

from __future__ import annotations

import io
import json
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from perloc import __version__
from perloc.errors import PerlocError
from perloc.features.bow import BowEncoder
from perloc.features.fisher import FisherEncoder, FisherProjection
from perloc.features.images import list_images
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.features.vocabulary import Vocabulary
from perloc.io import atomic_write_bytes, atomic_write_json, atomic_write_text

ENCODINGS = "encodings"


class EncodeError(PerlocError):
    """Encodings that cannot be made or loaded."""


@dataclass(frozen=True)
class Method:
    kind: str  # "bow", "fv" or "import"
    words: int = 1000
    dim: int = 128

    @property
    def name(self) -> str:
        if self.kind == "bow":
            return f"bow{self.words // 1000}k" if self.words % 1000 == 0 else f"bow{self.words}"
        return f"fv{self.dim}" if self.kind == "fv" else "imported"


def parse_method(text: str, words: int | None = None, dim: int | None = None) -> Method:
    m = re.fullmatch(r"(bow|fv)(\d+)(k?)", text)
    if m:
        value = int(m.group(2)) * (1000 if m.group(3) else 1)
        return Method("bow", words=value) if m.group(1) == "bow" else Method("fv", dim=value)
    if text == "bow":
        return Method("bow", words=words or 1000)
    if text == "fv":
        return Method("fv", dim=dim or 128)
    raise EncodeError(f"--method {text!r}: use bow, fv or a preset like bow100k, fv128, fv512")


def save_model(path: Path, model: dict) -> None:
    buf = io.BytesIO()
    pickle.dump({"perloc_version": __version__, **model}, buf, protocol=pickle.HIGHEST_PROTOCOL)
    atomic_write_bytes(path, buf.getvalue())


def load_model(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            model = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError) as exc:
        raise EncodeError(f"{path}: not a perloc model ({exc})") from None
    if not isinstance(model, dict) or "perloc_version" not in model:
        raise EncodeError(f"{path}: not a perloc model")
    return model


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


def _write_matrix(folder: Path, matrix, names: list[str]) -> None:
    if sp.issparse(matrix):
        buf = io.BytesIO()
        sp.save_npz(buf, sp.csr_matrix(matrix), compressed=False)
        atomic_write_bytes(folder / "database.npz", buf.getvalue())
    else:
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(matrix, dtype=np.float32), allow_pickle=False)
        atomic_write_bytes(folder / "database.npy", buf.getvalue())
    atomic_write_text(folder / "names.txt", "".join(f"{n}\n" for n in names))


def encode_dataset(dataset: str | Path, method: Method, features: str | Path | None = None,
                   sample_images: int = 5000, per_image: int = 1000, seed: int = 0,
                   progress: bool = True) -> Path:
    """Fit ``method`` on the dataset's features and write the database encoding."""
    from perloc.features.extract import FEATURES_FILE

    dataset = Path(dataset)
    features = Path(features) if features else dataset / FEATURES_FILE
    if not features.is_file():
        raise EncodeError(f"{features}: no features; run 'perloc features {dataset}' first")
    _, names = list_images(dataset)
    out = dataset / ENCODINGS / method.name
    with FeatureStore(features) as store:
        missing = [n for n in names if n not in store]
        names = [n for n in names if n in store]
        if not names:
            raise EncodeError(f"{features}: none of the dataset's images has features")
        sample = _sample_descriptors(store, names, sample_images, per_image, seed)
        lists = (store.descriptors(n) for n in names)
        bar = tqdm(total=len(names), desc=f"encode {method.name}", unit="img",
                   disable=not progress)
        if method.kind == "bow":
            vocab = Vocabulary(method.words, seed=seed).fit(sample)
            words = []
            for d in lists:
                words.append(vocab.assign(d))
                bar.update(1)
            encoder = BowEncoder(vocab).fit(words)
            matrix = encoder.transform(words)
            model = {"method": "bow", "sift": store.config, "encoder": encoder}
        else:
            fisher = FisherEncoder(seed=seed).fit(sample)
            raw = np.zeros((len(names), 2 * fisher.pca_dim * fisher.n_components), np.float32)
            for i, d in enumerate(lists):
                raw[i] = fisher.transform_one(d)
                bar.update(1)
            projection = FisherProjection(method.dim, seed=seed).fit(raw)
            matrix = projection.transform(raw)
            model = {"method": "fv", "sift": store.config, "encoder": fisher,
                     "projection": projection}
        bar.close()
    save_model(out / "model.pkl", model)
    _write_matrix(out, matrix, names)
    atomic_write_json(out / "manifest.json", {
        "method": method.name, "kind": method.kind, "images": len(names),
        "missing_features": len(missing), "dimension": int(matrix.shape[1]),
        "sample_descriptors": int(len(sample)), "perloc_version": __version__})
    return out


def encode_images(model: dict, images: list[np.ndarray]) -> np.ndarray | sp.csr_matrix:
    """Encode images (BGR or gray arrays) with a fitted model."""
    config = SiftConfig.from_json(model["sift"])
    sift = cv2.SIFT_create()
    descs = [extract(im, config, sift)[1] for im in images]
    if model["method"] == "bow":
        return model["encoder"].encode_descriptors(descs)
    raw = np.stack([model["encoder"].transform_one(d) for d in descs])
    return model["projection"].transform(raw)


def encode_queries(encoding: str | Path, folder: str | Path, progress: bool = True) -> Path:
    """Encode a folder of query images with a fitted encoding; write ``queries/``."""
    encoding = Path(encoding)
    model = load_model(encoding / "model.pkl")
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
    matrix = encode_images(model, images)
    out = encoding / "queries"
    _write_matrix(out, matrix, kept)
    atomic_write_json(out / "manifest.json", {"folder": str(folder), "images": len(kept),
                                              "unreadable": failed})
    return out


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
    matrix = _read_descriptors(file, names_file, names)
    out = dataset / ENCODINGS / name
    save_model(out / "model.pkl", {"method": "import", "source": str(file)})
    _write_matrix(out, matrix, names)
    atomic_write_json(out / "manifest.json", {"method": name, "kind": "import",
                                              "images": len(names),
                                              "dimension": int(matrix.shape[1]),
                                              "perloc_version": __version__})
    return out


def import_query_descriptors(encoding: str | Path, folder: str | Path, file: str | Path,
                             names_file: str | Path | None = None) -> Path:
    """The query photos in ``folder`` described elsewhere, beside an imported encoding (the
    way ``encode_queries`` is for perloc's own encodings); writes ``queries/``."""
    encoding, file = Path(encoding), Path(file)
    try:
        info = json.loads((encoding / "manifest.json").read_text())
    except (OSError, ValueError):
        raise EncodeError(f"{encoding}: no imported encoding; import the database first"
                          ) from None
    if info.get("kind") != "import":
        raise EncodeError(f"{encoding}: a {info.get('method')} encoding encodes its queries "
                          "itself ('perloc encode DATASET --queries FOLDER')")
    root, names = list_images(folder)
    matrix = _read_descriptors(file, names_file, names)
    dimension = int(info["dimension"])
    if matrix.shape[1] != dimension:
        raise EncodeError(f"{file}: {matrix.shape[1]}-dimensional descriptors for a "
                          f"{dimension}-dimensional encoding ({encoding})")
    out = encoding / "queries"
    _write_matrix(out, matrix, names)
    atomic_write_json(out / "manifest.json", {"folder": str(root), "images": len(names),
                                              "unreadable": [], "source": str(file)})
    return out
