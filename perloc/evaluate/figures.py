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
