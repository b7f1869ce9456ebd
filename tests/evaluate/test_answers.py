"""Answer-or-abstain metrics against hand-computed cases, and the figures they draw."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from perloc.evaluate.answers import (
    answers_markdown,
    auc_pr,
    bootstrap_interval,
    error_summary,
    expected_calibration_error,
    plot_error_cdf,
    plot_examples,
    plot_precision_recall,
    plot_reliability,
    precision_recall,
    recall_at_precision,
    reliability_bins,
)


def test_precision_recall_by_hand_with_a_tie():
    precision, recall, thresholds = precision_recall(np.array([0.9, 0.8, 0.8, 0.1]),
                                                     np.array([1, 0, 1, 0]))
    # the two 0.8 are answered together: never one without the other
    np.testing.assert_array_equal(thresholds, [0.9, 0.8, 0.1])
    np.testing.assert_allclose(precision, [1.0, 2 / 3, 0.5])
    np.testing.assert_allclose(recall, [0.25, 0.5, 0.5])


def test_precision_recall_counts_unscored_queries_in_recall():
    score = np.array([0.7, np.nan, 0.2, np.nan])
    correct = np.array([True, True, False, False])
    precision, recall, thresholds = precision_recall(score, correct)
    np.testing.assert_array_equal(thresholds, [0.7, 0.2])
    np.testing.assert_allclose(precision, [1.0, 0.5])
    np.testing.assert_allclose(recall, [0.25, 0.25])  # of all 4 queries, NaN never answered


def test_precision_recall_rejects_mismatched_lengths():
    with pytest.raises(ValueError):
        precision_recall(np.array([0.1, 0.2]), np.array([1]))


def test_auc_pr_perfect_reversed_and_capped_by_answerable():
    correct = np.array([1, 1, 1, 0, 0, 0])
    perfect = np.array([0.9, 0.8, 0.7, 0.3, 0.2, 0.1])
    assert auc_pr(perfect[:3], correct[:3]) == pytest.approx(1.0)  # all answerable
    # right ones first, but only half the queries can be right: recall stops at 0.5
    assert auc_pr(perfect, correct) == pytest.approx(0.5)
    reversed_ = auc_pr(perfect[::-1], correct)
    # ranks 4, 5, 6 right: (1/4 + 2/5 + 3/6) / 6
    assert reversed_ == pytest.approx((1 / 4 + 2 / 5 + 3 / 6) / 6)
    assert 0.0 <= reversed_ < auc_pr(perfect, correct)
    assert auc_pr(np.array([np.nan, np.nan]), np.array([1, 0])) == 0.0


def test_recall_at_precision():
    score = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    correct = np.array([1, 1, 0, 1, 0])
    # precisions by threshold: 1, 1, 2/3, 3/4, 3/5
    assert recall_at_precision(score, correct, 0.95) == (pytest.approx(0.4), 0.8)
    assert recall_at_precision(score, correct, 0.75) == (pytest.approx(0.6), 0.6)
    assert recall_at_precision(score, correct, 0.5) == (pytest.approx(0.6), 0.6)


def test_recall_at_precision_unreachable():
    recall, threshold = recall_at_precision(np.array([0.9, 0.5, 0.1]), np.array([0, 1, 1]),
                                            0.95)
    assert recall == 0.0
    assert math.isinf(threshold) and threshold > 0
    assert recall_at_precision(np.array([]), np.array([]), 0.5) == (0.0, math.inf)


def test_ece_calibrated_and_overconfident():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, 200_000)
    y = rng.uniform(0, 1, p.size) < p
    assert expected_calibration_error(p, y) < 0.01
    over = np.full(200_000, 0.9)
    assert expected_calibration_error(over, rng.uniform(0, 1, over.size) < 0.5) == \
        pytest.approx(0.4, abs=0.01)


def test_ece_and_reliability_bins_by_hand():
    p = np.array([0.05, 0.15, 0.15, 0.95, 1.0, np.nan])
    y = np.array([0, 1, 0, 1, 1, 1])
    # |0.05-0| + |0.30-1| + |1.95-2|, over the 5 answers
    assert expected_calibration_error(p, y) == pytest.approx((0.05 + 0.7 + 0.05) / 5)
    bins = reliability_bins(p, y)
    assert len(bins) == 10
    assert [b["count"] for b in bins] == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert bins[1]["lower"] == pytest.approx(0.1) and bins[1]["upper"] == pytest.approx(0.2)
    assert bins[1]["mean_probability"] == pytest.approx(0.15)
    assert bins[1]["frequency"] == pytest.approx(0.5)
    assert bins[9]["mean_probability"] == pytest.approx(0.975)  # 1.0 is in the last bin
    assert math.isnan(bins[5]["frequency"])
    with pytest.raises(ValueError):
        expected_calibration_error(np.array([1.2]), np.array([1]))


def test_bootstrap_interval_contains_estimate_and_narrows():
    rng = np.random.default_rng(2)
    big = rng.normal(3.0, 1.0, 4000)
    small = big[:100]
    lo_s, hi_s = bootstrap_interval(np.mean, small, n=400)
    lo_b, hi_b = bootstrap_interval(np.mean, big, n=400)
    assert lo_s <= np.mean(small) <= hi_s
    assert lo_b <= np.mean(big) <= hi_b
    assert hi_b - lo_b < 0.3 * (hi_s - lo_s)  # ~ sqrt(100 / 4000) = 0.16
    assert bootstrap_interval(np.mean, small, n=400) == (lo_s, hi_s)  # seeded


def test_bootstrap_interval_uses_the_same_indices_for_every_array():
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1, 300)
    lo, hi = bootstrap_interval(lambda x, y: float(np.mean(x - y)), a, a.copy(), n=200)
    assert lo == 0.0 and hi == 0.0
    score, correct = rng.uniform(0, 1, 300), rng.uniform(0, 1, 300) < 0.5
    lo, hi = bootstrap_interval(auc_pr, score, correct, n=200)
    assert lo <= auc_pr(score, correct) <= hi
    with pytest.raises(ValueError):
        bootstrap_interval(np.mean, a, a[:10])


def test_error_summary_by_hand():
    errors = np.array([0.5, 3.0, 10.0, 40.0, np.inf])
    heading = np.array([2.0, -4.0, 30.0, np.nan, np.nan])
    s = error_summary(errors, heading)
    assert s["count"] == 5
    assert s["answered"] == 4
    assert s["median_m"] == 10.0
    assert s["median_answered_m"] == pytest.approx(6.5)
    assert s["share_1m"] == pytest.approx(0.2)
    assert s["share_5m"] == pytest.approx(0.4)
    assert s["share_20m"] == pytest.approx(0.6)
    assert s["median_heading_deg"] == 4.0
    assert math.isinf(error_summary(np.array([1.0, np.inf, np.inf]), np.array([]))["median_m"])
    assert math.isnan(error_summary(np.array([np.inf]), np.array([np.nan]))["median_heading_deg"])


def _png(path):
    assert path.is_file() and path.stat().st_size > 0
    image = cv2.imread(str(path))
    assert image is not None
    assert image.shape[0] > 100 and image.shape[1] > 100
    return image


def test_plot_error_cdf(tmp_path):
    rng = np.random.default_rng(4)
    errors = np.r_[rng.exponential(4.0, 200), np.full(20, np.inf)]
    out = plot_error_cdf(tmp_path / "cdf.png", {"ours": errors, "baseline": errors * 2,
                                                "exact": np.zeros(5)})
    assert out == tmp_path / "cdf.png"
    _png(out)


def test_plot_precision_recall(tmp_path):
    rng = np.random.default_rng(5)
    correct = rng.uniform(0, 1, 300) < 0.6
    curves = {"probability": (correct + rng.normal(0, 0.5, 300), correct),
              "inliers": (rng.uniform(0, 1, 300), correct)}
    _png(plot_precision_recall(tmp_path / "pr.png", curves, target=0.9))


def test_plot_reliability(tmp_path):
    rng = np.random.default_rng(6)
    p = rng.uniform(0, 1, 500)
    _png(plot_reliability(tmp_path / "sub" / "rel.png", p, rng.uniform(0, 1, 500) < p))


def test_plot_examples(tmp_path):
    rng = np.random.default_rng(7)
    query = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    database = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    qxy = rng.uniform(0, 120, (100, 2))
    rows = [{"title": "right: 3.2 m", "query": query, "database": database,
             "query_xy": qxy, "database_xy": 2 * qxy},
            {"title": "no matches", "query": query, "database": database,
             "query_xy": np.zeros((0, 2)), "database_xy": np.zeros((0, 2))},
            {"title": "abstained", "query": query, "database": None,
             "query_xy": np.zeros((0, 2)), "database_xy": np.zeros((0, 2))}]
    image = _png(plot_examples(tmp_path / "examples.png", rows))
    assert image.shape[0] > 300  # three rows
    with pytest.raises(ValueError):
        plot_examples(tmp_path / "bad.png", [{**rows[0], "database_xy": qxy[:5]}])


def test_answers_markdown():
    rows = [{"method": "ours", "recall_95": 0.4234, "share_5m": 0.5, "median_m": 3.456,
             "median_heading_deg": 12.34, "auc_pr": 0.81234, "ece": float("nan"),
             "count": 120, "note": None},
            {"method": "a|b", "recall_95": 0.1, "share_5m": np.float64(0.25),
             "median_m": np.inf, "median_heading_deg": None, "auc_pr": np.float32(0.5),
             "ece": 0.0123, "count": np.int64(7)}]
    text = answers_markdown(rows)
    lines = text.splitlines()
    assert lines[0] == ("| method | recall_95 | share_5m | median_m | median_heading_deg | "
                        "auc_pr | ece | count | note |")
    assert lines[1] == "|---|---|---|---|---|---|---|---|---|"
    assert lines[2] == "| ours | 42.3% | 50.0% | 3.5 | 12.3 | 0.812 | - | 120 | - |"
    assert lines[3] == "| a\\|b | 10.0% | 25.0% | inf | - | 0.500 | 0.012 | 7 | - |"
    assert text.endswith("\n")
    assert answers_markdown([]) == ""
