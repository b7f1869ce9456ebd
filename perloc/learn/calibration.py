"""Calibration of per-location classifier scores (thesis sections 4.2 and 4.3).

- ``none``: raw SVM scores w_j.q + b_j (the baseline the thesis shows to fail).
- ``wnorm``: w_j / ||w_j|| becomes the descriptor of image j and the score is its
  dot product with the L2-normalised query (eq. 4.9); the bias is dropped.
- ``pvalue``: the empirical CDF of classifier j's scores on its negatives
  (Algorithms 2 and 3). Of the M_j negative scores only the top K are kept,
  sorted ascending: t_1 <= ... <= t_K, at which the CDF is (M_j - K + k) / M_j.
  Between stored points the CDF is interpolated linearly. Above t_K it is 1;
  below t_1 it is not known beyond being at most (M_j - K) / M_j, which is the
  value reported. Ranking is by (range, CDF, raw score): scores above their
  stored range first, then those inside it, then those below it; ties, which
  are common above and below the range, are broken by the raw score.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from perloc.io import write_npz
from perloc.layout import PVALUE_TABLES
from perloc.learn.negatives import far_mask

if TYPE_CHECKING:
    from perloc.learn.database import Database
    from perloc.learn.svm import Classifiers
    from perloc.parallel import Runner


class Calibration(ABC):
    """How a classifier's score becomes comparable across classifiers.

    A calibration carries its name (the CLI's ``--calibration`` choice), its labels in
    tables and figures, the files it stores in a model folder, how it is trained
    (:meth:`fit`; stateless calibrations need nothing) and how it turns scores into
    calibrated ones (:meth:`calibrate`). Adding one: a subclass here and an entry in
    :data:`CALIBRATIONS`.
    """

    name: ClassVar[str]
    label: ClassVar[str]  # in result tables, after the encoding: "FV128 w-norm"
    score_label: ClassVar[str]  # on figure axes
    files: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def wanted(cls, config: Any) -> bool:
        """Whether training with ``config`` (a :class:`TrainConfig`) should fit this one."""
        return True

    def fit(self, classifiers: Classifiers, database: Database, config: Any,
            runner: Runner, progress: bool = False) -> Calibration:
        """Learn from the trained classifiers on their database (nothing, by default)."""
        return self

    def save(self, folder: Path) -> list[str]:
        """Write the learned state into a model folder; the names of the files written."""
        return []

    @classmethod
    def load(cls, folder: Path, n_classifiers: int) -> Calibration | None:
        """The calibration stored in ``folder`` for ``n_classifiers`` classifiers, or None
        when its files are not there; files that do not fit raise ValueError."""
        return cls()

    @abstractmethod
    def calibrate(self, sim: np.ndarray, raw: np.ndarray, queries
                  ) -> tuple[np.ndarray, np.ndarray | None]:
        """(calibrated scores, range group or None) from the similarities q.w/||w|| and the
        raw scores q.w + b, both (Q, N)."""

    def ranking_scores(self, sim: np.ndarray, queries) -> np.ndarray | None:
        """Scores to rank by computed from ``sim`` alone (in place), for calibrations that
        need no raw scores; None otherwise."""
        return None


class NoCalibration(Calibration):
    """The raw SVM scores w.q + b, the baseline the thesis shows to fail."""

    name, label, score_label = "none", "SVM no calib", "raw SVM score"

    def calibrate(self, sim, raw, queries):
        return raw, None


class WNormCalibration(Calibration):
    """w/||w|| . q/||q|| (eq. 4.9); the bias is dropped."""

    name, label, score_label = "wnorm", "w-norm", "w-norm score"

    def calibrate(self, sim, raw, queries):
        return sim / np.maximum(row_norms(queries), 1e-12)[:, None], None

    def ranking_scores(self, sim, queries):
        sim /= np.maximum(row_norms(queries), 1e-12).astype(np.float32)[:, None]
        return sim


def row_norms(queries) -> np.ndarray:
    """L2 norms of the rows of a dense or sparse matrix (float64)."""
    if sp.issparse(queries):
        return np.sqrt(np.asarray(queries.multiply(queries).sum(axis=1)).ravel())
    return np.linalg.norm(np.atleast_2d(np.asarray(queries, np.float64)), axis=1)


@dataclass
class PValueCalibration(Calibration):
    """``fit`` computes the top-K negative scores of every classifier (on the runner's
    workers) and keeps them (as :meth:`from_tables` does for a given table); ``transform``
    calibrates."""

    name: ClassVar[str] = "pvalue"
    label: ClassVar[str] = "p-value"
    score_label: ClassVar[str] = "p-value calibrated score"
    files: ClassVar[tuple[str, ...]] = (PVALUE_TABLES,)

    K: int = 1000

    @classmethod
    def wanted(cls, config: Any) -> bool:
        return bool(config.pvalue)

    def fit(self, classifiers, database, config, runner, progress=False):
        table, counts = pvalue_tables(classifiers, database, runner, k=config.pvalue_k,
                                      radius=None if config.pvalue_all
                                      else config.negatives.radius,
                                      chunk=config.chunk, progress=progress)
        return PValueCalibration.from_tables(table, counts, config.pvalue_k)

    def save(self, folder: Path) -> list[str]:
        write_npz(folder / PVALUE_TABLES, table=self.table_, counts=self.counts_)
        return [PVALUE_TABLES]

    @classmethod
    def load(cls, folder: Path, n_classifiers: int) -> PValueCalibration | None:
        if not (folder / PVALUE_TABLES).is_file():
            return None
        with np.load(folder / PVALUE_TABLES, allow_pickle=False) as z:
            table, counts = z["table"], z["counts"]
        if table.ndim != 2 or table.shape[0] != n_classifiers or table.shape[1] < 1:
            raise ValueError(f"table of shape {table.shape} for {n_classifiers} classifiers")
        if counts.shape != (n_classifiers,):
            raise ValueError(f"counts of shape {counts.shape} for {n_classifiers} classifiers")
        if not (np.isfinite(table).all() and np.isfinite(counts).all()):
            raise ValueError("scores that are not finite numbers")
        cal = cls(int(table.shape[1]))
        cal.table_, cal.counts_ = table, counts.astype(np.float64)
        return cal

    def calibrate(self, sim, raw, queries):
        return self.transform(raw)

    @classmethod
    def from_tables(cls, table: np.ndarray, counts, K: int | None = None  # noqa: N803
                    ) -> PValueCalibration:
        """The calibration of given top-K negative scores (classifiers x K, in any order)
        and of how many negatives each classifier's were the top of."""
        table = np.asarray(table, np.float32)
        if table.ndim != 2 or len(counts) != len(table):
            raise ValueError("p-value table: (classifiers, K) scores and one count per row")
        cal = cls(K if K is not None else int(table.shape[1]))
        cal.table_ = np.sort(table, axis=1)
        cal.counts_ = np.maximum(np.asarray(counts, np.float64), table.shape[1])
        return cal

    def transform(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(calibrated CDF values, range group: 2 above, 1 inside, 0 below), both (Q, N)."""
        raw = np.atleast_2d(raw)
        t, m = self.table_, self.counts_
        k = t.shape[1]
        lo, hi = t[:, 0], t[:, -1]
        floor = (m - k) / m
        above = raw > hi
        out = np.where(above, 1.0, floor)
        group = above.view(np.int8) * np.int8(2)
        qi, ji = np.nonzero(~above & (raw >= lo))  # the few scores that need interpolation
        if len(ji):
            s = raw[qi, ji]
            n = _count_at_most(t, ji, s)  # t_n <= s < t_{n+1}, 1 <= n <= K
            lo_v = t[ji, n - 1]
            hi_v = t[ji, np.minimum(n, k - 1)]
            span = hi_v - lo_v
            frac = np.where(span > 0, (s - lo_v) / np.where(span > 0, span, 1), 0.0)
            frac = np.where(n >= k, 0.0, frac)
            mj = m[ji]
            out[qi, ji] = (mj - k + n + frac) / mj
            group[qi, ji] = 1
        return out, group


CALIBRATIONS: dict[str, type[Calibration]] = {
    cls.name: cls for cls in (NoCalibration, WNormCalibration, PValueCalibration)}


def default_calibration(sparse: bool, available=CALIBRATIONS) -> str:
    """The thesis' choice: p-value for BOW (sparse) when it is there, w-norm otherwise."""
    return PValueCalibration.name if sparse and PValueCalibration.name in available \
        else WNormCalibration.name


def pvalue_chunk(matrix, xt, block, norms: np.ndarray, biases: np.ndarray,
                 positions: np.ndarray, rows: slice, k: int, radius: float | None) -> dict:
    """Top-k scores of classifiers ``rows`` on their negatives; ``block`` is W_B or A_B.

    Runs on a worker, with one BLAS thread (so the result does not depend on the workers).
    """
    with threadpool_limits(1):
        if sp.issparse(matrix):
            sim = matrix @ (xt @ block)  # X (X^T A_B) = (N, B)
            sim = sim.toarray() if sp.issparse(sim) else np.asarray(sim)
        else:
            sim = np.asarray(matrix, np.float32) @ np.asarray(block, np.float32).T
        raw = (sim * norms[rows] + biases[rows]).astype(np.float32).T  # (B, N)
        if radius is None:
            valid = np.ones(raw.shape, bool)
            valid[np.arange(raw.shape[0]), np.arange(rows.start, rows.stop)] = False
        else:
            valid = far_mask(positions, rows, radius)
        counts = valid.sum(axis=1)
        raw[~valid] = -np.inf
        kk = min(k, raw.shape[1])
        top = -np.partition(-raw, kk - 1, axis=1)[:, :kk]
        top = np.sort(top, axis=1)
        # too few negatives: repeat the lowest real score so that every row has k entries
        low = np.where(np.isfinite(top), top, np.inf).min(axis=1, keepdims=True)
        top = np.where(np.isfinite(top), top, np.where(np.isfinite(low), low, 0.0))
    return {"table": top.astype(np.float32), "counts": counts}


def pvalue_tables(classifiers: Classifiers, database: Database, runner: Runner,
                  k: int = 1000, radius: float | None = 200.0, chunk: int = 256,
                  progress: bool = False, matrix_ref=None, xt_ref=None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N x k top scores of every classifier on its negatives, the number of negatives):
    the images farther than ``radius`` (None: all other images, as in the paper)."""
    n = len(database)
    weights = classifiers.weights
    if matrix_ref is None:
        matrix_ref = runner.scatter(database.matrix if database.sparse else
                                    np.ascontiguousarray(database.matrix, dtype=np.float32))
    if xt_ref is None and database.sparse:
        xt_ref = runner.scatter(sp.csr_matrix(database.matrix.T))
    blocks = [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]
    args = [(matrix_ref, xt_ref, weights[:, b] if sp.issparse(weights) else weights[b],
             classifiers.norms, classifiers.biases, database.positions, b, k, radius)
            for b in blocks]
    results = runner.map(pvalue_chunk, args, "p-value tables", progress)
    return (np.concatenate([r["table"] for r in results]),
            np.concatenate([r["counts"] for r in results]))


def _count_at_most(table: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per selected row of an ascending table, how many entries are <= the value.

    A binary search run on all rows at once: log2(K) gathers instead of reading K
    entries per row.
    """
    lo = np.zeros(len(rows), np.int64)
    hi = np.full(len(rows), table.shape[1], np.int64)
    while True:
        todo = lo < hi
        if not todo.any():
            return lo
        mid = (lo + hi) // 2
        go = todo & (table[rows, np.minimum(mid, table.shape[1] - 1)] <= values)
        lo = np.where(go, mid + 1, lo)
        hi = np.where(todo & ~go, mid, hi)


def _at_least_kth(values: np.ndarray, k: int) -> np.ndarray:
    """Indices of the values >= the k-th largest: the top k and everything tied with it."""
    if k >= len(values):
        return np.arange(len(values))
    kth = np.partition(values, len(values) - k)[len(values) - k]
    return np.flatnonzero(values >= kth)


def rank(calibrated: np.ndarray, raw: np.ndarray, group: np.ndarray | None,
         top: int) -> np.ndarray:
    """Indices of the ``top`` best database images per query (Q, top), best first.

    Sorted by (group, calibrated, raw) descending; only the candidates that can
    reach the top are sorted.
    """
    calibrated, raw = np.atleast_2d(calibrated), np.atleast_2d(raw)
    q, n = calibrated.shape
    top = min(top, n)
    out = np.empty((q, top), np.int64)
    for i in range(q):
        if group is None:
            key = calibrated[i]
            cand = _at_least_kth(key, top)
            order = np.lexsort((-raw[i, cand], -key[cand]))
        else:
            g = group[i]
            # above or inside the range (usually few) come first whatever their raw score
            key = np.where(g > 0, np.inf, raw[i])
            cand = _at_least_kth(key, top)
            order = np.lexsort((-raw[i, cand], -calibrated[i, cand], -g[cand]))
        out[i] = cand[order[:top]]
    return out
