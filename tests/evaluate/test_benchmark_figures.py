"""The benchmark's figures from synthetic per-query ranks: recall curves with interval
bands per city, recall@1 bars per query condition."""

from __future__ import annotations

import cv2
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from perloc.evaluate.benchmark_figures import (
    _condition_table,
    _curve_with_band,
    _curves_figure,
    condition_bars,
    recall_curves_with_bands,
)
from perloc.evaluate.recall import MethodResult, recall_from_ranks

KS = (1, 2, 3, 5, 10, 15, 20, 25)
METHODS = ("BOW10k raw", "BOW10k SVM no calib", "BOW10k w-norm", "BOW10k p-value",
           "FV128 raw", "FV128 w-norm", "FV128 p-value")


def _result(method: str, first: np.ndarray, depth: int = 25) -> MethodResult:
    return MethodResult(method, recall_from_ranks(first, (1, 5, 10, 20)), first, 0,
                        ranked=np.zeros((len(first), depth), np.int64))


def _results(seed: int, n: int = 60, depth: int = 25) -> list[MethodResult]:
    """First correct ranks in 1..depth, or 0 (none in the list), better for later methods."""
    rng = np.random.default_rng(seed)
    out = []
    for i, m in enumerate(METHODS):
        first = rng.geometric(0.25 + 0.07 * i, n)
        first[first > depth] = 0
        out.append(_result(m, first, depth))
    return out


def _decoded(path):
    assert path.is_file()
    image = cv2.imread(str(path))
    assert image is not None, f"{path} does not decode"
    return image


def test_band_brackets_the_curve():
    first = np.random.default_rng(0).geometric(0.3, 80)
    first[first > 20] = 0
    k, recall, low, high = _curve_with_band(first, KS)
    np.testing.assert_array_equal(k, KS)
    assert np.all(np.diff(recall) >= 0)  # recall@K never drops with K
    assert np.all(low <= recall + 1e-9) and np.all(recall <= high + 1e-9)
    assert np.all(high[:4] - low[:4] > 5)  # 80 queries: intervals of several points
    assert 0 <= low.min() and high.max() <= 100


def test_recall_curves_draw_a_band_per_curve_and_a_panel_per_group(tmp_path):
    groups = {"city 1": _results(1), "city 2": _results(2), "pooled": _results(3, 120)}
    # the same methods in every panel: one colour and one legend entry each
    fig = _curves_figure(groups, KS, "")
    try:
        panels = [ax for ax in fig.axes if ax.axison]
        assert len(panels) == 3
        for ax in panels:
            bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
            assert len(bands) == len(METHODS)
            assert len(ax.get_lines()) == len(METHODS)
        assert [t.get_text() for t in fig.legends[0].get_texts()] == list(METHODS)
    finally:
        plt.close(fig)
    path = recall_curves_with_bands(groups, tmp_path / "figs" / "recall.png",
                                    title="synthetic")
    assert path == tmp_path / "figs" / "recall.png"
    h, w = _decoded(path).shape[:2]
    assert w > 1000 and 300 < h < w  # three panels in a row, the legend below
    assert [p.name for p in path.parent.iterdir()] == ["recall.png"]  # no temporary left


def test_curves_stop_at_the_depth_of_the_ranked_lists():
    # lists 20 deep (the benchmark's): recall@25 is unknown, not recall@20 again
    fig = _curves_figure({"pooled": _results(4, depth=20)}, KS, "")
    try:
        ax = fig.axes[0]
        assert all(max(line.get_xdata()) == 20 for line in ax.get_lines())
        assert list(ax.get_xticks()) == [1, 2, 3, 5, 10, 15, 20]
        assert "K > 20 not drawn" in fig._suptitle.get_text()
    finally:
        plt.close(fig)
    # without ranked lists (pooled results), the largest K of ``recall`` is the depth
    shallow = _results(5, depth=10)[0]
    shallow.ranked = None
    shallow.recall = recall_from_ranks(shallow.first_rank, (1, 5, 10))
    fig = _curves_figure({"pooled": [shallow, *_results(6)]}, KS, "")
    try:
        ends = [max(line.get_xdata()) for line in fig.axes[0].get_lines()]
        assert ends == [10] + [25] * len(METHODS)
        assert "a curve ends" in fig._suptitle.get_text()
    finally:
        plt.close(fig)
    with pytest.raises(ValueError, match="beyond the ranked lists"):
        _curves_figure({"pooled": _results(4, depth=20)}, (25, 50), "")


def test_recall_curves_refuse_bad_input(tmp_path):
    with pytest.raises(ValueError, match="no groups"):
        recall_curves_with_bands({}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="'city 9'.*no methods"):
        recall_curves_with_bands({"city 9": []}, tmp_path / "a.png")
    empty = _result("FV128 raw", np.zeros(0, np.int64))
    with pytest.raises(ValueError, match="'FV128 raw' has no queries"):
        recall_curves_with_bands({"pooled": [empty]}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="positive"):
        recall_curves_with_bands({"pooled": _results(1)}, tmp_path / "a.png", ks=(0, 1))
    assert not list(tmp_path.iterdir())


def test_condition_bars(tmp_path):
    results = _results(5, n=90)
    rng = np.random.default_rng(6)
    conditions = list(rng.choice(["night", "rain", "occluded", ""], 90))
    names, counts, table = _condition_table(results, conditions)
    assert names == ["night", "occluded", "rain"]  # "" is no condition: skipped
    assert sum(counts) == sum(c != "" for c in conditions)
    cond = np.array(conditions)
    for r in results:
        rec, low, high = table[r.method]
        expected = [100 * np.mean(r.first_rank[cond == c] == 1) for c in names]
        np.testing.assert_allclose(rec, expected)
        assert np.all(low <= rec + 1e-9) and np.all(rec <= high + 1e-9)
    path = condition_bars(results, conditions, tmp_path / "conditions.png", title="synthetic")
    h, w = _decoded(path).shape[:2]
    assert w > 600 and h > 300


def test_condition_bars_refuse_bad_input(tmp_path):
    results = _results(7, n=30)
    with pytest.raises(ValueError, match="29 conditions but method 'BOW10k raw'.*30 queries"):
        condition_bars(results, ["night"] * 29, tmp_path / "c.png")
    with pytest.raises(ValueError, match="no query has a condition"):
        condition_bars(results, [""] * 30, tmp_path / "c.png")
    with pytest.raises(ValueError, match="no methods"):
        condition_bars([], [], tmp_path / "c.png")
    assert not list(tmp_path.iterdir())
