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
