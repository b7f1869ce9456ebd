"""Recall@K and the choice of C1, C2 by recall@1 on held-out queries (thesis 5.1.3)."""

from __future__ import annotations

import numpy as np

DEFAULT_GRID_C1 = (0.1, 1.0, 10.0)
DEFAULT_GRID_C2 = (0.01, 0.1, 1.0)


def correct_at(ranked: np.ndarray, db_positions: np.ndarray, query_positions: np.ndarray,
               threshold: float) -> np.ndarray:
    """(Q, K) bool: the database image at rank k is within ``threshold`` of the query."""
    d = db_positions[np.maximum(ranked, 0)] - query_positions[:, None, :]
    return ((d ** 2).sum(axis=2) <= threshold ** 2) & (ranked >= 0)  # -1 pads a short list


def first_correct_rank(ranked: np.ndarray, db_positions: np.ndarray,
                       query_positions: np.ndarray, threshold: float) -> np.ndarray:
    """1-based rank of the first correct database image per query; 0 if none in the list."""
    ok = correct_at(ranked, db_positions, query_positions, threshold)
    return np.where(ok.any(axis=1), ok.argmax(axis=1) + 1, 0)


def recall_at_k(ranked: np.ndarray, db_positions: np.ndarray, query_positions: np.ndarray,
                ks=(1, 2, 5, 10, 20), threshold: float = 20.0) -> dict[int, float]:
    """Fraction of all queries with a correct image among their top k, for each k."""
    first = first_correct_rank(ranked, db_positions, query_positions, threshold)
    n = max(len(first), 1)
    return {int(k): float(((first > 0) & (first <= k)).sum() / n) for k in ks}
