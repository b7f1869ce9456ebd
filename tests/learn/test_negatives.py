"""Hard negatives: blockwise mining equals a brute-force reference, dense and sparse alike."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from perloc.learn.negatives import (
    NegativeConfig,
    fitting_radius,
    images_without_far_images,
    mine_negatives,
    radius_limit,
)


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


def test_radius_limit_is_where_the_first_image_runs_out_of_far_images():
    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 300, (200, 2)) + [458000.0, 5548000.0]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    for count in (1, 5, 50):
        expect = np.sort(d, axis=1)[:, -count].min()  # each image's count-th farthest
        limit = radius_limit(pos, count, block=33)
        assert abs(limit - expect) < 1e-3
        # just below it every image keeps count negatives; just above, one image has fewer
        x = np.eye(200, dtype=np.float32)
        below = mine_negatives(x, pos, NegativeConfig(limit - 0.01, count, 64))
        above = mine_negatives(x, pos, NegativeConfig(limit + 0.01, count, 64))
        assert (below >= 0).all() and (above < 0).any()
        if count == 1:
            assert images_without_far_images(pos, limit - 0.01, 64) == 0
            assert images_without_far_images(pos, limit + 0.01, 64) == (above < 0).sum() >= 1


def test_a_radius_too_wide_for_the_world_is_narrowed_in_steps():
    pos = np.stack([np.arange(60.0), np.zeros(60)], axis=1)  # 60 frames in a row
    assert fitting_radius(pos, 5.0, 20) == 5.0  # fits: kept
    narrowed = fitting_radius(pos, 50.0, 20)
    assert narrowed == 10.0 * (narrowed // 10) < radius_limit(pos, 20) <= 50.0
    got = mine_negatives(np.eye(60, dtype=np.float32), pos, NegativeConfig(narrowed, 20, 16))
    assert (got >= 0).all()
    assert 0 < fitting_radius(pos, 50.0, 59, step=10.0) < radius_limit(pos, 59)
