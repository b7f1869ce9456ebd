"""p-value calibration (thesis Algorithms 2 and 3) against a direct computation, and ranking."""

from __future__ import annotations

import numpy as np

from perloc.learn.calibration import PValueCalibration, rank


def test_interpolated_cdf_matches_the_direct_empirical_cdf():
    rng = np.random.default_rng(0)
    n_cls, m, k = 20, 3000, 200
    negatives = rng.normal(size=(n_cls, m)) * rng.uniform(0.5, 2, (n_cls, 1))
    top = np.sort(negatives, axis=1)[:, -k:]
    cal = PValueCalibration.from_tables(top[:, ::-1].copy(), np.full(n_cls, m), k)  # any order in
    queries = rng.normal(size=(7, n_cls)) * 2.5
    values, group = cal.transform(queries)
    for j in range(n_cls):
        full = np.sort(negatives[j])
        for q in range(7):
            s = queries[q, j]
            if s > full[-1]:
                assert values[q, j] == 1.0 and group[q, j] == 2
            elif s < top[j, 0]:
                assert group[q, j] == 0
                assert np.isclose(values[q, j], (m - k) / m)
                # the true empirical CDF is below what is reported
                assert (full <= s).mean() <= values[q, j]
            else:
                # direct: the staircase CDF (fraction <= s) at the stored points, joined linearly
                direct = np.interp(s, full, np.arange(1, m + 1) / m)
                assert group[q, j] == 1
                np.testing.assert_allclose(values[q, j], direct, rtol=1e-6)


def test_ties_above_and_below_the_range_are_broken_by_raw_score():
    cal = PValueCalibration.from_tables(np.array([[0.0, 1.0, 2.0]] * 4, np.float32), [10] * 4, 3)
    raw = np.array([[5.0, 3.0, 1.5, -4.0]])  # two above, one inside, one below
    values, group = cal.transform(raw)
    assert list(group[0]) == [2, 2, 1, 0]
    assert values[0, 0] == values[0, 1] == 1.0
    np.testing.assert_allclose(values[0, 2], (10 - 3 + 2 + 0.5) / 10)
    assert list(rank(values, raw, group, 4)[0]) == [0, 1, 2, 3]
    # below the range: ranked after everything in range, among themselves by raw score
    raw2 = np.array([[-1.0, -2.0, 0.5, -0.5]])
    v2, g2 = cal.transform(raw2)
    assert list(rank(v2, raw2, g2, 4)[0]) == [2, 3, 0, 1]
    assert list(rank(v2, raw2, g2, 2)[0]) == [2, 3]


def test_rank_without_groups_is_a_sort_by_score_then_raw():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 5, (3, 50)).astype(float)
    raw = rng.normal(size=(3, 50))
    got = rank(scores, raw, None, 10)
    for q in range(3):
        expect = np.lexsort((-raw[q], -scores[q]))[:10]
        assert list(got[q]) == list(expect)
