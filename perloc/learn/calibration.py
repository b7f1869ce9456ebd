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

from dataclasses import dataclass

import numpy as np

CALIBRATIONS = ("pvalue", "wnorm", "none")


@dataclass
class PValueCalibration:
    """``fit(table, counts)`` stores the top-K negative scores; ``transform`` calibrates."""

    K: int = 1000

    def fit(self, table: np.ndarray, counts: np.ndarray) -> PValueCalibration:
        table = np.asarray(table, np.float32)
        if table.ndim != 2 or len(counts) != len(table):
            raise ValueError("p-value table: (classifiers, K) scores and one count per row")
        self.table_ = np.sort(table, axis=1)
        self.counts_ = np.maximum(np.asarray(counts, np.float64), table.shape[1])
        return self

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
