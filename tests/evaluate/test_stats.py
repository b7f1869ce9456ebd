"""Intervals and paired tests against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from perloc.evaluate.stats import compare, mcnemar, recall_intervals


def test_mcnemar_exact_two_sided_by_hand():
    # 1 query only A gets right, 6 only B: p = 2 * (C(7,0) + C(7,1)) / 2^7 = 0.125
    a = np.array([1, 0, 0, 0, 0, 0, 0, 1, 1, 0], bool)
    b = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 0], bool)
    t = mcnemar(a, b)
    assert (t.only_a, t.only_b) == (1, 6)
    assert t.p_value == pytest.approx(0.125)
    # 0 against 8: p = 2 / 2^8
    t = mcnemar(np.zeros(8, bool), np.ones(8, bool))
    assert t.p_value == pytest.approx(2 / 256)
    # the same outcomes: nothing to test
    assert mcnemar(a, a).p_value == 1.0
    with pytest.raises(ValueError):
        mcnemar(a, b[:5])


def test_recall_intervals_contain_the_estimate_and_shrink_with_queries():
    rng = np.random.default_rng(3)
    small = np.where(rng.random(100) < 0.3, 1, 0)
    large = np.where(rng.random(4000) < 0.3, 1, 0)
    lo_s, hi_s = recall_intervals(small, ks=(1,))[1]
    lo_l, hi_l = recall_intervals(large, ks=(1,))[1]
    assert lo_s <= small.mean() <= hi_s and lo_l <= large.mean() <= hi_l
    assert hi_l - lo_l < (hi_s - lo_s) / 4
    # the binomial standard error: 1.96 * sqrt(p (1 - p) / n) on each side
    half = 1.96 * np.sqrt(large.mean() * (1 - large.mean()) / large.size)
    assert (hi_l - lo_l) / 2 == pytest.approx(half, rel=0.1)
    # a certain result has no spread; ranks beyond K are misses
    assert recall_intervals(np.ones(50, int), ks=(1,))[1] == (1.0, 1.0)
    assert recall_intervals(np.full(50, 7), ks=(5, 10)) == {5: (0.0, 0.0), 10: (1.0, 1.0)}


def test_compare_says_better_only_when_interval_and_test_agree():
    rng = np.random.default_rng(0)
    base = rng.random(600) < 0.3
    better = base | (rng.random(600) < 0.15)  # right wherever base is, and more
    c = compare(better, base)
    assert c.verdict == "better" and c.low > 0 and c.test.p_value < 0.05
    assert compare(base, better).verdict == "worse"
    noise = base ^ (rng.random(600) < 0.02)  # a few flips both ways
    assert compare(noise, base).verdict == "no difference shown"
