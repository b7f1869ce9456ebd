"""Tentative matches between two sets of rootSIFT descriptors.

Nearest neighbours come from faiss (exact L2 search on BLAS). A match is kept
when it passes Lowe's ratio test and, optionally, when the two descriptors are
each other's nearest neighbour (mutual check): the usual filters of
structure-based localization (hloc's ``NN-ratio`` / ``NN-mutual`` matchers).
"""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np


@dataclass(frozen=True)
class MatchConfig:
    ratio: float = 0.85  # Lowe's ratio on distances (not squared); 1 disables it
    mutual: bool = True


def match_descriptors(query: np.ndarray, database: np.ndarray,
                      config: MatchConfig = MatchConfig()) -> np.ndarray:
    """(M, 2) int indices (query row, database row) of the matches that pass the filters."""
    q = np.ascontiguousarray(query, np.float32)
    d = np.ascontiguousarray(database, np.float32)
    if len(q) == 0 or len(d) < 2:
        return np.zeros((0, 2), np.int64)
    dist, idx = faiss.knn(q, d, 2)  # squared L2
    keep = dist[:, 0] < (config.ratio ** 2) * dist[:, 1]
    rows = np.flatnonzero(keep)
    cols = idx[rows, 0]
    if config.mutual and len(rows):
        # the nearest query descriptor of each matched database descriptor
        _, back = faiss.knn(d[cols], q, 1)
        ok = back[:, 0] == rows
        rows, cols = rows[ok], cols[ok]
    return np.stack([rows, cols], axis=1).astype(np.int64)
