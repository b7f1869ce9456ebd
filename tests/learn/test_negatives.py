"""Hard negatives: blockwise mining equals a brute-force reference, dense and sparse alike."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from perloc.learn.negatives import NegativeConfig, mine_negatives


def _brute(x: np.ndarray, pos: np.ndarray, radius: float, count: int) -> list[list[int]]:
    out = []
    for j in range(len(x)):
        far = np.flatnonzero(np.linalg.norm(pos - pos[j], axis=1) > radius)
        sim = x[far] @ x[j]
        order = np.lexsort((far, -sim))[:count]
        out.append(far[order].tolist())
    return out


def test_blockwise_mining_equals_brute_force():
    rng = np.random.default_rng(0)
    n = 300
    x = sp.random(n, 500, density=0.05, random_state=0, format="csr", dtype=np.float32)
    pos = rng.uniform(0, 1000, (n, 2)) + [458000.0, 5548000.0]  # UTM-sized numbers
    dense = x.toarray()
    expect = _brute(dense, pos, 200.0, 25)
    for block in (7, 64, 1000):
        for matrix in (x, dense):
            got = mine_negatives(matrix, pos, NegativeConfig(200.0, 25, block))
            assert [row[row >= 0].tolist() for row in got] == expect


def test_too_few_far_images_are_padded():
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [500.0, 0.0]])
    x = np.eye(3, dtype=np.float32)
    got = mine_negatives(x, pos, NegativeConfig(200.0, 2, 2))
    assert got[0].tolist() == [2, -1] and got[2].tolist() == [0, 1]
