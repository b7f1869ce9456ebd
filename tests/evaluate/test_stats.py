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


def test_recall_by_condition_pairs_each_classifier_with_its_raw_descriptor():
    from perloc.evaluate.recall import MethodResult
    from perloc.evaluate.stats import conditions_markdown

    # 12 queries: 8 by day, 4 at night; ranks of the first right image (0: none in the list)
    raw = np.array([1, 2, 1, 0, 3, 1, 2, 2, 1, 0, 0, 0])
    wnorm = np.array([1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0])
    day_night = ["day"] * 8 + ["night"] * 4
    results = [MethodResult("FV raw", {1: 0.0}, raw, 0),
               MethodResult("FV w-norm", {1: 0.0}, wnorm, 0),
               MethodResult("FV w-norm + verification", {1: 0.0}, wnorm[::-1], 0)]
    table = conditions_markdown(results, day_night).splitlines()
    assert table[0] == ("| method | day (8): r@1 [95% CI], vs raw (p) | "
                        "night (4): r@1 [95% CI], vs raw (p) |")
    cells = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in table[2:]}
    assert list(cells) == ["FV raw", "FV w-norm"]  # the verification row: other query order
    assert cells["FV raw"][0].startswith("37.5 [") and cells["FV raw"][1].startswith("25.0 [")
    # by day w-norm is right on 5 queries raw is not, never the other way: p = 2 / 2^5
    assert cells["FV w-norm"][0].startswith("100.0 [100.0, 100.0], +62.5 (0.062)")
    assert cells["FV w-norm"][1].startswith("0.0 [0.0, 0.0], -25.0 (1.000)")
