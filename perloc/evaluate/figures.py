"""Figures of the evaluation (PNG, matplotlib without a display)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from perloc.evaluate.recall import MethodResult  # noqa: E402
from perloc.io import atomic_write_bytes  # noqa: E402


def save_figure(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def recall_curves(results: list[MethodResult], path: Path) -> Path:
    """Recall@K of every method against K (thesis figs. 5.4, 5.12)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for r in results:
        ks = sorted(r.recall)
        style = "-" if ("w-norm" in r.method or "p-value" in r.method) else "--"
        ax.plot(ks, [100 * r.recall[k] for k in ks], style, marker="o", ms=3, label=r.method)
    ax.set_xlabel("K (length of the shortlist)")
    ax.set_ylabel("recall@K (%)")
    ax.set_xscale("log")
    ax.set_xticks(sorted(results[0].recall))
    ax.set_xticklabels([str(k) for k in sorted(results[0].recall)])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return save_figure(fig, path)


def memory_vs_recall(results: list[MethodResult], path: Path) -> Path:
    """Recall@1 against bytes per database image (thesis fig. 5.13)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for r in results:
        ax.scatter(r.bytes_per_image, 100 * r.recall[min(r.recall)], s=25)
        ax.annotate(r.method, (r.bytes_per_image, 100 * r.recall[min(r.recall)]), fontsize=7,
                    xytext=(4, 2), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("memory per database image (bytes)")
    ax.set_ylabel(f"recall@{min(results[0].recall)} (%)")
    ax.grid(True, alpha=0.3)
    return save_figure(fig, path)


def rank_changes(base: MethodResult, ours: MethodResult, path: Path) -> Path:
    """Rank of the first correct image per query under two methods (thesis figs. 5.14, 5.15);
    queries without a correct image in the list are drawn beyond the last rank."""
    import numpy as np

    depth = int(max(base.ranked.shape[1], ours.ranked.shape[1])) + 1
    a = np.where(base.first_rank > 0, base.first_rank, depth)
    b = np.where(ours.first_rank > 0, ours.first_rank, depth)
    fig, ax = plt.subplots(figsize=(5, 5))
    better, worse = b < a, b > a
    ax.scatter(a[better], b[better], c="tab:green", s=14, label=f"better ({better.sum()})")
    ax.scatter(a[worse], b[worse], c="tab:red", s=14, label=f"worse ({worse.sum()})")
    same = ~(better | worse)
    ax.scatter(a[same], b[same], c="0.6", s=10, label=f"same ({same.sum()})")
    ax.plot([1, depth], [1, depth], "k:", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"rank with {base.method}")
    ax.set_ylabel(f"rank with {ours.method}")
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def calibration_functions(table, counts, raw, j: int, query_scores, path: Path,
                          title: str = "") -> Path:
    """The p-value calibration of database image j (its stored negative scores and their
    CDF values) with the raw scores of a few queries marked (thesis figs. 4.1, 5.5)."""
    import numpy as np

    t = np.sort(np.asarray(table[j], np.float64))
    k, m = len(t), float(counts[j])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(t, (m - k + np.arange(1, k + 1)) / m, "-", color="tab:blue",
            label=f"empirical CDF of negative scores (top {k} of {int(m)})")
    from perloc.learn.calibration import PValueCalibration

    cal = PValueCalibration(k)
    cal.table_, cal.counts_ = t[None], np.array([m])
    for name, s in query_scores:
        v = cal.transform(np.array([[s]]))[0][0, 0]
        ax.plot([s], [v], "o", color="tab:red", ms=7)
        ax.annotate(name, (s, v), xytext=(5, -12), textcoords="offset points", fontsize=8)
    ax.set_xlabel("raw SVM score")
    ax.set_ylabel("calibrated score (CDF)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return save_figure(fig, path)


def score_map(db_positions, scores, query_position, top, correct, path: Path,
              title: str = "") -> Path:
    """Calibrated scores of every database place over the map, the query's true position
    (star) and its top matches framed green (correct) or red (thesis fig. 1.2). Positions are
    metric; no map tiles are needed."""
    import numpy as np

    p = np.asarray(db_positions) - np.asarray(query_position)[None]
    fig, ax = plt.subplots(figsize=(6.0, 5.0))
    order = np.argsort(scores)
    sc = ax.scatter(p[order, 0], p[order, 1], c=np.asarray(scores)[order], s=9, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="calibrated score")
    for rank, (j, ok) in enumerate(zip(top, correct, strict=True)):
        ax.scatter(p[j, 0], p[j, 1], s=140, facecolors="none", linewidths=2,
                   edgecolors="tab:green" if ok else "tab:red")
        ax.annotate(str(rank + 1), (p[j, 0], p[j, 1]), xytext=(6, 6), textcoords="offset points",
                    fontsize=8)
    ax.scatter([0], [0], marker="*", s=220, c="gold", edgecolors="k", zorder=5,
               label="true position")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, from the query)")
    ax.set_ylabel("north (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, path)
