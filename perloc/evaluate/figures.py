"""Figures of the evaluation (PNG, matplotlib without a display)."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import cv2
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from perloc.evaluate.recall import MethodResult  # noqa: E402
from perloc.io import atomic_write_bytes  # noqa: E402
from perloc.learn.calibration import PValueCalibration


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

    t = np.sort(np.asarray(table[j], np.float64))
    k, m = len(t), float(counts[j])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(t, (m - k + np.arange(1, k + 1)) / m, "-", color="tab:blue",
            label=f"empirical CDF of negative scores (top {k} of {int(m)})")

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
              title: str = "", streets=None, label: str = "calibrated score") -> Path:
    """Calibrated scores of every database place over the map, the query's true position
    (star) and its top matches framed green (correct) or red (thesis fig. 1.2). Positions are
    metric; no map tiles are needed. ``streets``: polylines in the positions' frame, drawn
    underneath."""

    origin = np.asarray(query_position, np.float64)
    p = np.asarray(db_positions) - origin[None]
    fig, ax = plt.subplots(figsize=(6.0, 5.0))
    if streets:
        pad = 15.0  # metres of street shown beyond the outermost image
        lo, hi = p.min(axis=0) - pad, p.max(axis=0) + pad
        for line in streets:
            xy = np.asarray(line) - origin[None]
            ax.plot(xy[:, 0], xy[:, 1], "-", color="0.82", lw=5, solid_capstyle="round",
                    zorder=0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    order = np.argsort(scores)
    sc = ax.scatter(p[order, 0], p[order, 1], c=np.asarray(scores)[order], s=9, cmap="viridis")
    fig.colorbar(sc, ax=ax, label=label)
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


@dataclass
class ExampleRow:
    """One query of the examples figure and each method's top matches: (image, correct)."""

    query: np.ndarray  # BGR, as OpenCV reads it
    caption: str
    matches: dict[str, list[tuple[np.ndarray, bool]]]


def example_queries(rows: list[ExampleRow], path: Path, width: int = 200) -> Path:
    """Queries (left) and the top matches of each method, framed green (correct, within the
    threshold) or red (thesis figs. 5.9-5.11)."""
    methods = list(rows[0].matches)
    per = max(len(m) for r in rows for m in r.matches.values())
    cols = 1 + per * len(methods)
    fig, axes = plt.subplots(len(rows), cols, figsize=(1.45 * cols, 1.35 * len(rows) + 0.4),
                             squeeze=False)

    def show(ax, image, colour=None):
        h, w = image.shape[:2]
        small = cv2.resize(image, (width, max(1, round(h * width / w))),
                           interpolation=cv2.INTER_AREA)
        ax.imshow(small[..., ::-1] if small.ndim == 3 else small, cmap="gray")
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(colour is not None)
            if colour is not None:
                spine.set_edgecolor(colour)
                spine.set_linewidth(3.5)

    for r, row in enumerate(rows):
        show(axes[r, 0], row.query)
        axes[r, 0].set_ylabel(row.caption, fontsize=6.5)
        for m, method in enumerate(methods):
            for k in range(per):
                ax = axes[r, 1 + m * per + k]
                if k < len(row.matches[method]):
                    image, ok = row.matches[method][k]
                    show(ax, image, "tab:green" if ok else "tab:red")
                else:
                    ax.axis("off")
                if r == 0:
                    ax.set_title(f"{method} #{k + 1}", fontsize=6.5)
    axes[0, 0].set_title("query", fontsize=6.5)
    fig.tight_layout(pad=0.3)
    return save_figure(fig, path)
