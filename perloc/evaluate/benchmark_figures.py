"""Figures of ``perloc benchmark`` (PNG, matplotlib without a display).

- :func:`recall_curves_with_bands`: recall@K against K per method, one panel per test
  city (and the pooled queries), each curve with its 95% bootstrap interval over the
  queries as a shaded band.
- :func:`condition_bars`: recall@1 per query condition and method, with 95% bootstrap
  intervals as error bars.

Methods of one encoding (``"FV128 raw"``, ``"FV128 w-norm"``, ...: the name's first word)
share a colour family; the rest of the name (the variant) keeps its shade, line style,
marker and hatch across encodings, so ten methods stay apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from perloc.evaluate.figures import save_figure  # noqa: E402
from perloc.evaluate.recall import MethodResult, recall_from_ranks  # noqa: E402
from perloc.evaluate.stats import recall_intervals  # noqa: E402

CURVE_KS = (1, 2, 3, 5, 10, 15, 20, 25)
_FAMILIES = ("Blues", "Oranges", "Greens", "Purples", "Reds", "Greys", "YlOrBr", "PuRd")
_LINES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)), (0, (8, 2)))
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
_HATCHES = ("", "//", "..", "xx", "\\\\", "++", "--", "oo")


@dataclass(frozen=True)
class _Style:
    colour: tuple
    line: object
    marker: str
    hatch: str


def _split(method: str) -> tuple[str, str]:
    """(encoding, variant): ``"FV128 w-norm + verification"`` -> ``("FV128", "w-norm +
    verification")``."""
    encoding, _, variant = method.partition(" ")
    return encoding, variant


def _styles(methods: list[str]) -> dict[str, _Style]:
    """A colour family per encoding, a shade, line style, marker and hatch per variant."""
    encodings = list(dict.fromkeys(_split(m)[0] for m in methods))
    variants = list(dict.fromkeys(_split(m)[1] for m in methods))
    shades = np.linspace(0.95, 0.45, len(variants)) if len(variants) > 1 else [0.8]
    out = {}
    for m in methods:
        e, v = _split(m)
        ei, vi = encodings.index(e), variants.index(v)
        cmap = plt.get_cmap(_FAMILIES[ei % len(_FAMILIES)])
        out[m] = _Style(cmap(shades[vi]), _LINES[vi % len(_LINES)],
                        _MARKERS[vi % len(_MARKERS)], _HATCHES[vi % len(_HATCHES)])
    return out


def _check_ks(ks) -> tuple[int, ...]:
    out = tuple(sorted({int(k) for k in ks}))
    if not out or out[0] < 1:
        raise ValueError(f"recall@K: K must be positive integers, got {tuple(ks)}")
    return out


def _depth(r: MethodResult) -> int:
    """How deep the method's ranked lists went: recall@K beyond it is unknown (``first_rank``
    0 means "not in the list", not "never")."""
    if r.ranked is not None and np.ndim(r.ranked) == 2:
        return int(np.shape(r.ranked)[1])
    return max(r.recall) if r.recall else int(np.max(r.first_rank, initial=0))


def _curve_with_band(first_rank: np.ndarray, ks) -> tuple[np.ndarray, ...]:
    """(K, recall, low, high) in percent: recall@K from the per-query first correct rank
    and its 95% percentile-bootstrap interval over the queries."""
    ks = _check_ks(ks)
    first = np.asarray(first_rank)
    recall = recall_from_ranks(first, ks)
    ci = recall_intervals(first, ks)
    return (np.array(ks), 100 * np.array([recall[k] for k in ks]),
            100 * np.array([ci[k][0] for k in ks]), 100 * np.array([ci[k][1] for k in ks]))


def _check_results(results: list[MethodResult], where: str) -> None:
    if not results:
        raise ValueError(f"{where}: no methods to draw")
    for r in results:
        if np.size(r.first_rank) == 0:
            raise ValueError(f"{where}: method {r.method!r} has no queries")
        if np.ndim(r.first_rank) != 1:
            raise ValueError(f"{where}: method {r.method!r}: first_rank must be one value "
                             f"per query, got shape {np.shape(r.first_rank)}")


def _legend_below(fig, handles, labels) -> None:
    """The legend under the figure, a column per encoding (columns fill first)."""
    encodings = len(dict.fromkeys(_split(m)[0] for m in labels))
    ncol = encodings if 1 < encodings <= 5 else min(len(labels), 4)
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=ncol,
               fontsize=7, frameon=False)


def _curves_figure(groups: dict[str, list[MethodResult]], ks, title: str):
    """The figure of :func:`recall_curves_with_bands`, not yet saved."""
    ks = _check_ks(ks)
    if not groups:
        raise ValueError("recall curves: no groups (cities) to draw")
    for name, results in groups.items():
        _check_results(results, f"group {name!r}")
    methods = list(dict.fromkeys(r.method for rs in groups.values() for r in rs))
    styles = _styles(methods)
    depths = sorted({_depth(r) for rs in groups.values() for r in rs})
    shown = tuple(k for k in ks if k <= depths[-1])
    if not shown:
        raise ValueError(f"recall curves: every K {ks} is beyond the ranked lists "
                         f"({depths[-1]} deep)")
    cols = len(groups) if len(groups) <= 3 else math.ceil(math.sqrt(len(groups)))
    rows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), sharey=True,
                             squeeze=False)
    legend: dict[str, object] = {}
    for ax, (name, results) in zip(axes.flat, groups.items(), strict=False):
        n = np.size(results[0].first_rank)
        for r in results:
            known = tuple(k for k in shown if k <= _depth(r))
            if not known:
                continue
            k, rec, lo, hi = _curve_with_band(r.first_rank, known)
            s = styles[r.method]
            ax.fill_between(k, lo, hi, color=s.colour, alpha=0.15, lw=0)
            (line,) = ax.plot(k, rec, linestyle=s.line, marker=s.marker, ms=3.5, lw=1.4,
                              color=s.colour, label=r.method)
            legend.setdefault(r.method, line)
        ax.set_title(f"{name} ({n} queries)", fontsize=9)
        ax.set_xscale("log")
        ax.set_xticks(shown)
        ax.set_xticklabels([str(k) for k in shown])
        ax.minorticks_off()
        ax.set_xlabel("K (N top candidates)")
        ax.grid(True, alpha=0.3)
    for ax in axes.flat[len(groups):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("recall@K (%)")
    lo, hi = axes[0, 0].get_ylim()
    axes[0, 0].set_ylim(max(lo, 0.0), min(hi, 100.0))
    heading = title or "recall@K with 95% bootstrap intervals over queries (bands)"
    if len(shown) < len(ks):
        heading += (f"\nK > {depths[-1]} not drawn: beyond the ranked lists "
                    f"({depths[-1]} deep)")
    if len(depths) > 1 and depths[0] < shown[-1]:
        heading += "\n(a curve ends at the depth of its ranked lists)"
    fig.suptitle(heading, fontsize=10)
    fig.tight_layout()
    labels = [m for m in methods if m in legend]
    _legend_below(fig, [legend[m] for m in labels], labels)
    return fig


def recall_curves_with_bands(groups: dict[str, list[MethodResult]], out: Path,
                             ks=CURVE_KS, title: str = "") -> Path:
    """Recall@K against K per method with its 95% bootstrap band, one panel per group.

    ``groups`` maps a panel's name (a test city, ``"pooled"``) to the methods' results on
    its queries; up to three panels go in a row, more in a near-square grid (four: 2 x 2),
    all sharing the recall axis. Recall is computed from each result's ``first_rank``
    (1-based rank of the first right database image, 0 when none is in the list), so any K
    can be drawn; a curve stops at the depth of its ranked lists (``ranked``'s width, else
    the largest K in ``recall``), past which recall is unknown, and the title says so. The
    legend is below the panels. Written atomically to ``out``; returns it.

    Raises ValueError on no groups, an empty group, a method without queries, or K that
    are not positive or all beyond the ranked lists."""
    return save_figure(_curves_figure(groups, ks, title), Path(out))


def _condition_table(results: list[MethodResult], conditions: list[str]
                     ) -> tuple[list[str], list[int], dict[str, np.ndarray]]:
    """(condition names, queries per condition, method -> (3, C) recall@1/low/high in %)."""
    _check_results(results, "condition bars")
    cond = np.asarray(conditions, dtype=object)
    if cond.ndim != 1:
        raise ValueError("condition bars: conditions must be one string per query")
    for r in results:
        if len(r.first_rank) != len(cond):
            raise ValueError(f"condition bars: {len(cond)} conditions but method {r.method!r} "
                             f"has first_rank for {len(r.first_rank)} queries; they must be "
                             "aligned, one condition per query")
    names = sorted({str(c) for c in cond} - {""})
    if not names:
        raise ValueError("condition bars: no query has a condition (all are '')")
    counts = [int((cond == c).sum()) for c in names]
    table = {}
    for r in results:
        first = np.asarray(r.first_rank)
        cells = []
        for c in names:
            sub = first[cond == c]
            lo, hi = recall_intervals(sub, (1,))[1]
            cells.append((100 * np.mean(sub == 1), 100 * lo, 100 * hi))
        table[r.method] = np.array(cells).T
    return names, counts, table


def condition_bars(results: list[MethodResult], conditions: list[str], out: Path,
                   title: str = "") -> Path:
    """Grouped bars of recall@1 per query condition (a group of bars per condition, a bar
    per method) with 95% bootstrap intervals over that condition's queries as error bars.

    ``conditions`` holds one string per query, aligned with every result's ``first_rank``;
    queries with ``""`` (no condition) are left out. The x labels give each condition's
    number of queries; the legend is below. Written atomically to ``out``; returns it.
    Raises ValueError when the lengths differ, no query has a condition or a method has
    no queries."""
    names, counts, table = _condition_table(results, conditions)
    styles = _styles([r.method for r in results])
    m = len(results)
    width = 0.8 / m
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6.4, 1.0 + 0.22 * m * len(names)), 4.2))
    for i, r in enumerate(results):
        rec, lo, hi = table[r.method]
        s = styles[r.method]
        ax.bar(x - 0.4 + (i + 0.5) * width, rec, width, color=s.colour, hatch=s.hatch,
               edgecolor="0.25", lw=0.4, label=r.method,
               yerr=np.vstack([rec - lo, hi - rec]), capsize=1.5,
               error_kw={"lw": 0.8, "ecolor": "0.15"})
    ax.set_xticks(x)
    ax.set_xticklabels([f"{c}\n(n={n})" for c, n in zip(names, counts, strict=True)],
                       fontsize=8)
    ax.set_xlim(-0.5, len(names) - 0.5)
    ax.set_ylim(0, 100)
    ax.set_ylabel("recall@1 (%)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.set_title(title or "recall@1 by query condition, 95% bootstrap intervals over queries",
                 fontsize=9)
    fig.tight_layout()
    handles, labels = ax.get_legend_handles_labels()
    _legend_below(fig, handles, labels)
    return save_figure(fig, Path(out))
