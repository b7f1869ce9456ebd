"""Per-location classifiers in memory (:class:`Classifiers`, :class:`Model`) and on disk.

A model folder (``DATASET/models/<encoding>/``) holds:

    manifest.json      parameters, versions, checksums of the encoding and of every file
    biases.npy         b_j (N,) float32
    norms.npy          ||w_j|| (N,) float64
    classifiers.npy    dense encodings: w_j / ||w_j|| (N x d float32, memory-mappable);
                       the w-norm calibration is folded in, raw scores are ||w_j|| (..) + b_j
    coefficients.npz   sparse encodings (BOW): A (N x N, sparse) with the columns scaled by
                       1 / ||w_j||, so that W = X^T A is never formed (thesis 4.4)
    pvalue.npz         the top-K negative scores of every classifier (N x K) and their counts
    negatives.npy      the mined hard negatives (N x count), kept for inspection and reuse
    positives.npz      the verified-match graph (pairs, matches), when positives were mined
    positions.npy      the database images' metric positions; latlng.npy their lat/lng
    encoding/          the encoding's essentials: manifest, names, database matrix, encoder

The model carries what it needs to answer queries (the encoding's matrix, names
and encoder, hard-linked when the file system allows, else copied), so a model
folder that is moved, copied or archived still loads. The manifest also
records the relative path of the encoding in its dataset; where that encoding
is still reachable with the same checksum it is the model's ``source`` (for
the encoded queries of ``perloc evaluate``, the images and local features).
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp

from perloc import __version__
from perloc.errors import PerlocError
from perloc.features.encoding_folder import Encoding
from perloc.geo.positions import image_positions
from perloc.io import file_digest, write_npy
from perloc.layout import (
    BIASES,
    CLASSIFIERS,
    COEFFICIENTS,
    ENCODER_ARRAYS,
    ENCODER_PARAMETERS,
    LATLNG,
    MANIFEST,
    MODEL_ENCODING,
    NORMS,
    POSITIONS,
)
from perloc.learn.calibration import (
    CALIBRATIONS,
    Calibration,
    PValueCalibration,
    rank,
)
from perloc.learn.calibration import default_calibration as default_calibration_of
from perloc.learn.database import Database
from perloc.learn.svm import Classifiers

FORMAT = "perloc-model"
FORMAT_VERSION = 2  # 2: the model carries its encoding (version 1 pointed to it)


class ModelError(PerlocError):
    """A model folder that is missing, incomplete, or does not match its encoding."""


def dual_scores(q: sp.csr_matrix, xt: sp.csr_matrix, a: sp.csc_matrix) -> np.ndarray:
    """(q X^T) A: dot products with the database images, then the dual coefficients.

    The first product is dense in practice (common words touch most images), so
    it is densified and the second one runs as the sparse mat-vec A^T s.
    """
    s = (q @ xt).toarray().astype(np.float32)  # (Q, N)
    return np.ascontiguousarray((a.T @ s.T).T, dtype=np.float32)


@dataclass
class Model:
    """A database, its classifiers and their calibrations: what answers queries.

    Build one in memory with :meth:`from_parts` (research code) or load a trained folder
    with :func:`load_model`.
    """

    database: Database
    classifiers: Classifiers
    calibrations: dict[str, Calibration]
    default_calibration: str
    folder: Path | None = None
    manifest: dict = field(default_factory=dict)
    _xt: sp.csr_matrix | None = field(default=None, repr=False)

    @classmethod
    def from_parts(cls, database: Database, classifiers: Classifiers,
                   calibrations: dict[str, Calibration] | None = None,
                   default_calibration: str | None = None) -> Model:
        """A model from in-memory parts; the stateless calibrations (none, w-norm) are
        always there, the others as given (e.g. ``{"pvalue": fitted}``)."""
        cals: dict[str, Calibration] = {name: c() for name, c in CALIBRATIONS.items()
                                        if not c.files}
        cals.update(calibrations or {})
        default = default_calibration or default_calibration_of(database.sparse, cals)
        return cls(database, classifiers, cals, default)

    @property
    def biases(self) -> np.ndarray:
        return self.classifiers.biases

    @property
    def norms(self) -> np.ndarray:
        return self.classifiers.norms

    @property
    def coefficients(self) -> sp.csc_matrix | None:
        """The dual coefficients A (BOW), None for dense classifiers."""
        return self.classifiers.weights if self.classifiers.dual else None

    @property
    def pvalue(self):
        """The p-value calibration (its table and counts), None when not trained."""
        return self.calibrations.get(PValueCalibration.name)

    def latlng(self, indices: np.ndarray) -> np.ndarray:
        """(n, 2) lat/lng of database images (NaN where unknown)."""
        if self.folder is not None and (self.folder / LATLNG).is_file():
            return np.load(self.folder / LATLNG, mmap_mode="r")[np.asarray(indices)]
        return self.database.latlng(indices)

    def calibration(self, name: str | None = None) -> Calibration:
        name = name or self.default_calibration
        if name not in CALIBRATIONS:
            raise ModelError(f"calibration {name!r}: use one of {', '.join(CALIBRATIONS)}")
        if name not in self.calibrations:
            where = self.folder or "this model"
            raise ModelError(f"{where}: trained without {CALIBRATIONS[name].label} tables "
                             f"(--calibration {name} needs them)")
        return self.calibrations[name]

    def similarities(self, queries) -> np.ndarray:
        """q . w_j / ||w_j|| for every query (rows) and classifier (columns), (Q, N)."""
        if not self.classifiers.dual:
            q = np.asarray(queries.toarray() if sp.issparse(queries) else queries, np.float32)
            return np.atleast_2d(q) @ self.classifiers.weights.T
        # dual form: (q X^T) A, two sparse products
        return dual_scores(sp.csr_matrix(queries, dtype=np.float32), self.database_t,
                           self.classifiers.weights)

    @property
    def database_t(self) -> sp.csr_matrix:
        """X^T as CSR (words x images): q X^T is then a sparse row times CSR, the fast way."""
        if self._xt is None:
            self._xt = sp.csr_matrix(self.database.matrix.T)
        return self._xt

    def scores(self, queries, calibration: str | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(calibrated, raw, p-value range group or None), each (Q, N)."""
        cal = self.calibration(calibration)
        sim = self.similarities(queries)
        raw = sim * self.norms.astype(np.float32) + self.biases
        calibrated, group = cal.calibrate(sim, raw, queries)
        return calibrated, raw, group

    def query(self, queries, top: int = 10, calibration: str | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """(indices (Q, top) best first, their calibrated scores)."""
        cal = self.calibration(calibration)
        sim = self.similarities(queries)
        key = cal.ranking_scores(sim, queries)
        if key is not None:  # no raw scores needed: ties are broken by index
            idx = rank(key, key, None, top)
            return idx, np.take_along_axis(key, idx, axis=1)
        raw = sim * self.norms.astype(np.float32) + self.biases
        calibrated, group = cal.calibrate(sim, raw, queries)
        idx = rank(calibrated, raw, group, top)
        return idx, np.take_along_axis(calibrated, idx, axis=1)


# ---- on disk ----

def checksums(folder: Path, files: list[str]) -> dict[str, str]:
    return {f: file_digest(folder / f) for f in files if (folder / f).is_file()}


def _link_or_copy(src: Path, dst: Path) -> None:
    """A hard link (no extra space; perloc replaces files by rename, never in place, so the
    link keeps the bytes of training time), or a copy across file systems."""
    if dst.exists() and os.path.samefile(src, dst):
        # already this very file; and rename(2) of one hard link onto another of the same
        # file does nothing, which would leave the temporary link behind
        return
    tmp = dst.with_name(f".{dst.name}.perloc-tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def carry_encoding(database: Database, folder: Path) -> list[str]:
    """Put the encoding's essentials and the images' positions into a model folder; the
    names of the files written (relative to ``folder``)."""
    src = database.encoding
    dst = folder / MODEL_ENCODING
    dst.mkdir(parents=True, exist_ok=True)
    files = [f for f in (*src.files(), src.folder / MANIFEST, src.folder / ENCODER_PARAMETERS,
                         src.folder / ENCODER_ARRAYS) if f.is_file()]
    for stale in dst.iterdir():
        if stale.is_file() and stale.name not in {f.name for f in files}:
            stale.unlink()
    for f in files:
        _link_or_copy(f, dst / f.name)
    write_npy(folder / POSITIONS, np.asarray(database.positions, np.float64))
    write_npy(folder / LATLNG, database.latlng())
    return [f"{MODEL_ENCODING}/{f.name}" for f in files] + [POSITIONS, LATLNG]


def load_model(folder: str | Path, positions_csv: str | Path | None = None,
               verify: bool = True) -> Model:
    """A trained model folder; ``verify`` checks every file against its checksum."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ModelError(f"{folder}: not a model folder (no {MANIFEST}); run 'perloc train'")
    manifest = _read_manifest(path)
    if verify:
        for name, digest in manifest["files"].items():
            if not (folder / name).is_file() or file_digest(folder / name) != digest:
                raise ModelError(f"{folder / name}: missing or changed since training")
    carried = Encoding(folder / MODEL_ENCODING)
    info = manifest["encoding"]
    source = Encoding((folder / info["path"]).resolve())
    if not (source.exists and source.checksum() == info["checksum"]):
        source = None  # moved away from its dataset, or the dataset was re-encoded
    names = carried.names()
    positions = (image_positions(folder, names, positions_csv) if positions_csv
                 else np.load(folder / POSITIONS))  # as in training
    database = Database(carried, carried.matrix(), names, positions, info["kind"],
                        info["checksum"], source=source)
    n, dim = len(database), database.matrix.shape[1]
    biases = _array(folder / BIASES, lambda a: a.shape == (n,), f"({n},)")
    norms = _array(folder / NORMS, lambda a: a.shape == (n,), f"({n},)")
    if (folder / CLASSIFIERS).is_file():
        weights = _array(folder / CLASSIFIERS, lambda a: a.shape == (n, dim), f"({n}, {dim})")
    else:
        weights = _array(folder / COEFFICIENTS, lambda a: a.shape == (n, n), f"({n}, {n})")
    cals = {}
    for name, c in CALIBRATIONS.items():
        try:
            cal = c.load(folder, n)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            where = folder / (c.files[0] if c.files else MANIFEST)
            raise ModelError(f"{where}: unreadable ({exc})") from None
        if cal is not None:
            cals[name] = cal
    return Model(database, Classifiers(weights, norms, biases), cals,
                 manifest["parameters"]["calibration"], folder, manifest)


def _read_manifest(path: Path) -> dict:
    """A model's manifest, its structure checked (a damaged one is refused, not used)."""
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError):
        raise ModelError(f"{path}: not valid JSON") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ModelError(f"{path}: not a perloc model manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise ModelError(f"{path.parent}: a model of an older perloc (format version "
                         f"{manifest.get('version')}); retrain it with 'perloc train'")
    files, encoding, params = (manifest.get(k) for k in ("files", "encoding", "parameters"))
    problem = None
    if not (isinstance(files, dict) and all(isinstance(k, str) and isinstance(v, str)
                                            for k, v in files.items())):
        problem = "'files' is not a table of file names and checksums"
    elif not (isinstance(encoding, dict) and all(isinstance(encoding.get(k), str)
                                                 for k in ("path", "checksum", "kind"))):
        problem = "'encoding' lacks its path, checksum or kind"
    elif not (isinstance(params, dict) and params.get("calibration") in CALIBRATIONS):
        problem = "'parameters' lacks a known calibration"
    if problem:
        raise ModelError(f"{path}: damaged manifest ({problem}); retrain with 'perloc train'")
    return manifest


def _array(path: Path, ok, shape: str):
    """A model's array (``.npy`` memory-mapped, or sparse ``.npz``), its shape checked."""
    try:
        array = (np.load(path, mmap_mode="r", allow_pickle=False) if path.suffix == ".npy"
                 else sp.load_npz(path).tocsc())
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ModelError(f"{path}: unreadable ({exc})") from None
    if not ok(array):
        raise ModelError(f"{path}: shape {array.shape}, expected {shape}; the model is damaged")
    return array if path.suffix != ".npy" or path.name == CLASSIFIERS else np.array(array)


def relative_path(target: Path, start: Path) -> str:
    return os.path.relpath(target.resolve(), start.resolve())


def versions() -> dict[str, str]:
    import sklearn

    return {"perloc": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "scikit-learn": sklearn.__version__}
