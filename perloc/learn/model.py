"""A trained model folder: the per-location classifiers of one encoding, stored compactly.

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

The encoding itself (database matrix, names, fitted encoder) stays in its
folder; the manifest records its path and checksum, and loading refuses a model
whose encoding changed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from perloc import __version__
from perloc.errors import PerlocError
from perloc.learn.calibration import CALIBRATIONS, PValueCalibration, rank
from perloc.learn.database import Database, file_digest, load_database

MANIFEST = "manifest.json"
FORMAT = "perloc-model"


class ModelError(PerlocError):
    """A model folder that is missing, incomplete, or does not match its encoding."""


@dataclass
class Model:
    folder: Path
    database: Database
    manifest: dict
    biases: np.ndarray
    norms: np.ndarray
    classifiers: np.ndarray | None = None  # dense: normalised w_j rows
    coefficients: sp.csc_matrix | None = None  # sparse: normalised A
    pvalue: PValueCalibration | None = None
    _xt: sp.csr_matrix | None = field(default=None, repr=False)

    @property
    def default_calibration(self) -> str:
        return self.manifest["parameters"]["calibration"]

    def similarities(self, queries) -> np.ndarray:
        """q . w_j / ||w_j|| for every query (rows) and classifier (columns), (Q, N)."""
        if self.classifiers is not None:
            q = np.asarray(queries.toarray() if sp.issparse(queries) else queries, np.float32)
            return np.atleast_2d(q) @ self.classifiers.T
        # dual form: (q X^T) A, two sparse products
        return dual_scores(sp.csr_matrix(queries, dtype=np.float32), self.database_t,
                           self.coefficients)

    @property
    def database_t(self) -> sp.csr_matrix:
        """X^T as CSR (words x images): q X^T is then a sparse row times CSR, the fast way."""
        if self._xt is None:
            self._xt = sp.csr_matrix(self.database.matrix.T)
        return self._xt

    def scores(self, queries, calibration: str | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(calibrated, raw, p-value range group or None), each (Q, N)."""
        calibration = calibration or self.default_calibration
        if calibration not in CALIBRATIONS:
            raise ModelError(f"calibration {calibration!r}: use one of {', '.join(CALIBRATIONS)}")
        sim = self.similarities(queries)
        raw = sim * self.norms.astype(np.float32) + self.biases
        if calibration == "none":
            return raw, raw, None
        if calibration == "wnorm":
            qn = _row_norms(queries)
            return sim / np.maximum(qn, 1e-12)[:, None], raw, None
        if self.pvalue is None:
            raise ModelError(f"{self.folder}: trained without p-value tables (--calibration "
                             "pvalue needs them)")
        cal, group = self.pvalue.transform(raw)
        return cal, raw, group

    def query(self, queries, top: int = 10, calibration: str | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """(indices (Q, top) best first, their calibrated scores)."""
        calibration = calibration or self.default_calibration
        if calibration == "wnorm":  # no raw scores needed: ties are broken by index
            sim = self.similarities(queries)
            sim /= np.maximum(_row_norms(queries), 1e-12).astype(np.float32)[:, None]
            idx = rank(sim, sim, None, top)
            return idx, np.take_along_axis(sim, idx, axis=1)
        cal, raw, group = self.scores(queries, calibration)
        idx = rank(cal, raw, group, top)
        return idx, np.take_along_axis(cal, idx, axis=1)


def dual_scores(q: sp.csr_matrix, xt: sp.csr_matrix, a: sp.csc_matrix) -> np.ndarray:
    """(q X^T) A: dot products with the database images, then the dual coefficients.

    The first product is dense in practice (common words touch most images), so
    it is densified and the second one runs as the sparse mat-vec A^T s.
    """
    s = (q @ xt).toarray().astype(np.float32)  # (Q, N)
    return np.ascontiguousarray((a.T @ s.T).T, dtype=np.float32)


def _row_norms(queries) -> np.ndarray:
    if sp.issparse(queries):
        return np.sqrt(np.asarray(queries.multiply(queries).sum(axis=1)).ravel())
    return np.linalg.norm(np.atleast_2d(np.asarray(queries, np.float64)), axis=1)


def checksums(folder: Path, files: list[str]) -> dict[str, str]:
    return {f: file_digest(folder / f) for f in files if (folder / f).is_file()}


def load_model(folder: str | Path, positions_csv: str | Path | None = None,
               verify: bool = True) -> Model:
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ModelError(f"{folder}: not a model folder (no {MANIFEST}); run 'perloc train'")
    try:
        manifest = json.loads(path.read_text())
    except ValueError:
        raise ModelError(f"{path}: not valid JSON") from None
    if manifest.get("format") != FORMAT:
        raise ModelError(f"{path}: not a perloc model manifest")
    encoding = (folder / manifest["encoding"]["path"]).resolve()
    if positions_csv is None and manifest.get("positions"):
        positions_csv = (folder / manifest["positions"]).resolve()  # as in training
    database = load_database(encoding, positions_csv)
    if database.checksum != manifest["encoding"]["checksum"]:
        raise ModelError(f"{folder}: trained on a different encoding than {encoding} holds now "
                         "(checksum mismatch); retrain with 'perloc train'")
    if verify:
        for name, digest in manifest["files"].items():
            if not (folder / name).is_file() or file_digest(folder / name) != digest:
                raise ModelError(f"{folder / name}: missing or changed since training")
    biases = np.load(folder / "biases.npy")
    norms = np.load(folder / "norms.npy")
    if len(biases) != len(database):
        raise ModelError(f"{folder}: {len(biases)} classifiers for {len(database)} images")
    model = Model(folder, database, manifest, biases, norms)
    if (folder / "classifiers.npy").is_file():
        model.classifiers = np.load(folder / "classifiers.npy", mmap_mode="r")
    else:
        model.coefficients = sp.load_npz(folder / "coefficients.npz").tocsc()
    if (folder / "pvalue.npz").is_file():
        with np.load(folder / "pvalue.npz") as z:
            cal = PValueCalibration(int(z["table"].shape[1]))
            cal.table_, cal.counts_ = z["table"], z["counts"].astype(np.float64)
            model.pvalue = cal
    return model


def relative_path(target: Path, start: Path) -> str:
    return os.path.relpath(target.resolve(), start.resolve())


def versions() -> dict[str, str]:
    import scipy
    import sklearn

    return {"perloc": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "scikit-learn": sklearn.__version__}
