"""Metrics and figures of answer-or-abstain localization.

Each query photo gets an answer (a position, with the probability that it is right) or
abstains. What matters is how many queries are answered right for a given share of wrong
answers among those given: precision-recall over a threshold on the confidence, with
recall over *all* queries (also those no method can answer, so curves of different test
sets are not flattered by dropping the hard ones), the calibration of the probability
(ECE, reliability diagram), bootstrap intervals over queries, the position and heading
errors, and the figures and markdown table of the report.

Pure numpy and matplotlib (Agg backend); figures are written atomically as PNG.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from perloc.evaluate.figures import save_figure  # noqa: E402

WITHIN_M = (1.0, 5.0, 20.0)  # position error thresholds of ``error_summary``
MAX_MATCH_LINES = 60  # matches drawn per example, at most


def _score_and_correct(score: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(score, dtype=np.float64).ravel()
    c = np.asarray(correct).ravel()
    c = c if c.dtype == bool else c != 0
    if s.shape != c.shape:
        raise ValueError(f"score and correct differ in length ({s.size} vs {c.size})")
    return s, c


def precision_recall(score: np.ndarray,
                     correct: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall of answering the queries whose score is >= t, for every distinct
    score t (so no threshold splits equal scores), by decreasing threshold.

    Recall is right answers over all queries (NaN scores and queries that can never be right
    included); precision is right answers over answers given. Queries with a NaN score are
    never answered. Returns ``(precision, recall, thresholds)``, empty without any score.
    """

    s, c = _score_and_correct(score, correct)
    total = s.size
    keep = ~np.isnan(s)
    s, c = s[keep], c[keep]
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    right = np.cumsum(c)
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True]) if s.size else np.zeros(0, np.int64)
    precision = right[last] / (last + 1.0)
    recall = right[last] / float(total) if total else np.zeros(0)
    return precision.astype(np.float64), recall.astype(np.float64), s[last]


def auc_pr(score: np.ndarray, correct: np.ndarray) -> float:
    """Area under the precision-recall curve, average-precision style: the sum over the
    recall increments of the precision reached there. In [0, 1]; 1 only when every query is
    right at some threshold and the right ones are ranked above the wrong ones."""

    precision, recall, _ = precision_recall(score, correct)
    if recall.size == 0:
        return 0.0
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def recall_at_precision(score: np.ndarray, correct: np.ndarray,
                        precision: float = 0.95) -> tuple[float, float]:
    """The largest recall whose answers are right at least ``precision`` of the time, and
    the (highest) threshold giving it: answer when score >= threshold. ``(0.0, inf)`` when
    no threshold reaches the precision."""

    p, r, t = precision_recall(score, correct)
    ok = p >= precision
    if not ok.any():
        return 0.0, float("inf")
    i = int(np.argmax(np.where(ok, r, -1.0)))  # first of equal recalls: highest threshold
    return float(r[i]), float(t[i])


def _binned(probability: np.ndarray, correct: np.ndarray,
            bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counts, sums of the probabilities and of the outcomes in ``bins`` equal-width bins on
    [0, 1] (1.0 falls in the last bin); NaN probabilities (abstentions) are left out."""

    if bins < 1:
        raise ValueError(f"bins must be >= 1, not {bins}")
    p, c = _score_and_correct(probability, correct)
    keep = ~np.isnan(p)
    p, c = p[keep], c[keep]
    if np.any((p < 0.0) | (p > 1.0)):
        raise ValueError("probabilities must lie in [0, 1]")
    idx = np.minimum((p * bins).astype(np.int64), bins - 1)
    counts = np.bincount(idx, minlength=bins)
    return (counts, np.bincount(idx, weights=p, minlength=bins),
            np.bincount(idx, weights=c.astype(np.float64), minlength=bins))


def expected_calibration_error(probability: np.ndarray, correct: np.ndarray,
                               bins: int = 10) -> float:
    """Expected calibration error: the gap between mean probability and observed frequency
    of right answers in equal-width bins on [0, 1], weighted by the bins' counts. NaN
    probabilities are left out; NaN when none is left."""

    counts, sum_p, sum_y = _binned(probability, correct, bins)
    n = counts.sum()
    return float(np.abs(sum_p - sum_y).sum() / n) if n else float("nan")


def reliability_bins(probability: np.ndarray, correct: np.ndarray,
                     bins: int = 10) -> list[dict]:
    """Every bin of the reliability diagram: ``lower``, ``upper``, ``count``,
    ``mean_probability`` and ``frequency`` (of right answers; both NaN in an empty bin)."""

    counts, sum_p, sum_y = _binned(probability, correct, bins)
    rows = []
    for k in range(bins):
        n = int(counts[k])
        rows.append({"lower": k / bins, "upper": (k + 1) / bins, "count": n,
                     "mean_probability": float(sum_p[k] / n) if n else float("nan"),
                     "frequency": float(sum_y[k] / n) if n else float("nan")})
    return rows


def bootstrap_interval(fn: Callable[..., float], *arrays: np.ndarray, n: int = 1000,
                       seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the statistic ``fn(*arrays)`` over queries: the
    queries are resampled with replacement (the same indices in every array, along the first
    axis) ``n`` times. Resamples where the statistic is NaN are left out."""

    if not arrays:
        raise ValueError("bootstrap_interval needs at least one array")
    arrays = tuple(np.asarray(a) for a in arrays)
    size = len(arrays[0])
    if any(len(a) != size for a in arrays):
        raise ValueError("the arrays differ in length")
    if size == 0:
        raise ValueError("cannot bootstrap over zero queries")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), not {level}")
    rng = np.random.default_rng(seed)
    stats = np.empty(n)
    for i in range(n):
        idx = rng.integers(0, size, size)
        stats[i] = fn(*(a[idx] for a in arrays))
    stats = stats[~np.isnan(stats)]
    if stats.size == 0:
        return float("nan"), float("nan")
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(stats, [tail, 100.0 - tail])
    return float(lo), float(hi)


def error_summary(errors_m: np.ndarray, heading_errors_deg: np.ndarray) -> dict:
    """Position and heading errors of a method over its queries.

    ``errors_m``: one position error per query, inf (or NaN) where it abstained.
    ``median_m`` is over all queries (abstentions as infinitely wrong, so it is inf when
    more than half abstain), ``median_answered_m`` over the answers only; the ``share_*``
    are of all queries, abstentions never within. ``median_heading_deg``: median absolute
    heading error, NaN (no heading) left out.
    """

    e = np.asarray(errors_m, dtype=np.float64).ravel()
    e = np.where(np.isnan(e), np.inf, e)
    h = np.abs(np.asarray(heading_errors_deg, dtype=np.float64).ravel())
    h = h[np.isfinite(h)]
    answered = e[np.isfinite(e)]
    nan = float("nan")
    summary: dict[str, Any] = {
        "count": int(e.size),
        "answered": int(answered.size),
        "median_m": float(np.median(e)) if e.size else nan,
        "median_answered_m": float(np.median(answered)) if answered.size else nan,
    }
    for m in WITHIN_M:
        summary[f"share_{m:g}m"] = float(np.mean(e <= m)) if e.size else nan
    summary["median_heading_deg"] = float(np.median(h)) if h.size else nan
    return summary


# --- figures ---------------------------------------------------------------------------


def plot_error_cdf(path: str | Path, curves: Mapping[str, np.ndarray],
                   max_error: float = 30.0) -> Path:
    """Share of all queries whose position error is at most x, per method, on a log axis
    from 0.1 m to ``max_error``; abstentions (inf, NaN) never count, so a curve ends at the
    share answered within ``max_error``."""

    lo = 0.1
    if max_error <= lo:
        raise ValueError(f"max_error must exceed {lo} m")
    grid = np.geomspace(lo, max_error, 300)
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, errors in curves.items():
        e = np.asarray(errors, dtype=np.float64).ravel()
        e = np.where(np.isnan(e), np.inf, e)
        if e.size == 0:
            continue
        ordered = np.sort(e)
        inside = ordered[(ordered > lo) & (ordered < max_error)]
        x = np.unique(np.concatenate([grid, inside]))
        y = 100.0 * np.searchsorted(ordered, x, side="right") / e.size
        ax.plot(x, y, drawstyle="steps-post",
                label=f"{name} (within 5 m: {100 * np.mean(e <= 5.0):.1f}%, n={e.size})")
    for m in WITHIN_M:
        if lo < m < max_error:
            ax.axvline(m, color="0.6", ls=":", lw=0.8)
    ax.set_xscale("log")
    ticks = [t for t in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
             if t <= max_error]
    ax.set_xticks(ticks)
    ax.set_xticklabels([f"{t:g}" for t in ticks])
    ax.set_xlim(lo, max_error)
    ax.set_ylim(0, 100)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("queries within the error (% of all queries)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="upper left")
    return save_figure(fig, Path(path))


def plot_precision_recall(path: str | Path,
                          curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                          target: float = 0.95) -> Path:
    """Precision against recall (of all queries) of several confidence scores on the same
    queries, with a dashed line at the target precision and each score's AUC and recall at
    the target in the legend. When every curve has the same outcomes, a dotted line marks
    the share of queries answered right at all, the highest recall any score can reach."""

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    outcomes = []
    for name, (score, correct) in curves.items():
        p, r, _ = precision_recall(score, correct)
        outcomes.append(_score_and_correct(score, correct)[1])
        if r.size == 0:
            continue
        at, _ = recall_at_precision(score, correct, target)
        ax.plot(np.r_[0.0, r], np.r_[p[0], p], drawstyle="steps-pre",
                label=f"{name} (AUC {auc_pr(score, correct):.3f}, "
                      f"recall {100 * at:.1f}% at {100 * target:g}%)")
    ax.axhline(target, color="k", ls="--", lw=0.9, label=f"target precision {100 * target:g}%")
    if outcomes and outcomes[0].size and all(np.array_equal(outcomes[0], o) for o in outcomes):
        ceiling = float(outcomes[0].mean())
        ax.axvline(ceiling, color="0.5", ls=":", lw=0.9,
                   label=f"right at all: {100 * ceiling:.1f}% of queries")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall (answered right / all queries)")
    ax.set_ylabel("precision (answered right / answered)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return save_figure(fig, Path(path))


def plot_reliability(path: str | Path, probability: np.ndarray, correct: np.ndarray,
                     bins: int = 10) -> Path:
    """Reliability diagram: the observed frequency of right answers per probability bin
    (bars, with their counts), the mean probability in each bin and the diagonal of perfect
    calibration; the ECE in the title."""

    rows = reliability_bins(probability, correct, bins)
    ece = expected_calibration_error(probability, correct, bins)
    filled = [b for b in rows if b["count"]]
    width = 1.0 / bins
    fig, ax = plt.subplots(figsize=(5.2, 5.0))
    ax.bar([b["lower"] for b in filled], [b["frequency"] for b in filled], width=width,
           align="edge", color="tab:blue", alpha=0.7, edgecolor="k", lw=0.6,
           label="observed frequency of right answers")
    ax.plot([b["lower"] + width / 2 for b in filled], [b["mean_probability"] for b in filled],
            "o", color="tab:orange", ms=5, label="mean probability in the bin")
    ax.plot([0, 1], [0, 1], "k--", lw=0.9, label="perfect calibration")
    for b in filled:
        top = max(b["frequency"], b["mean_probability"])  # above the bar and the marker
        ax.annotate(str(b["count"]), (b["lower"] + width / 2, top),
                    xytext=(0, 5), textcoords="offset points", ha="center", fontsize=7)
    n = sum(b["count"] for b in rows)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.08)
    ax.set_xlabel("predicted probability of a right answer")
    ax.set_ylabel("observed frequency of right answers")
    ax.set_title(f"reliability: ECE {ece:.3f} ({n} answers; their number above each bin)",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    return save_figure(fig, Path(path))


def _rgb(image: np.ndarray) -> tuple[np.ndarray, str | None]:
    """An OpenCV image (BGR or grey) as matplotlib shows it, and the colour map it needs."""

    image = np.asarray(image)
    if image.ndim == 2:
        return image, "gray"
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0], "gray"
    return image[..., 2::-1], None


def _subsample(m: int, keep: int = MAX_MATCH_LINES) -> np.ndarray:
    """At most ``keep`` indices of ``m``, evenly spread (reproducible, unlike a draw)."""

    if m <= keep:
        return np.arange(m)
    return np.unique(np.round(np.linspace(0, m - 1, keep)).astype(np.int64))


def _keypoints(xy: np.ndarray | None) -> np.ndarray:
    return np.zeros((0, 2)) if xy is None else np.asarray(xy, np.float64).reshape(-1, 2)


def plot_examples(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """A column of example queries: each row shows the query and its database image side by
    side at the same height, lines between their matched inlier keypoints (at most 60
    drawn) and the row's ``title`` above; a row whose ``database`` is None shows the query
    alone. Keypoints are (x, y) pixels of the full-size images, as OpenCV gives them."""

    if not rows:
        raise ValueError("plot_examples needs at least one row")
    fig, axes = plt.subplots(len(rows), 1, figsize=(7.0, 2.7 * len(rows)), squeeze=False)
    gap = 0.03  # between the two images, as a share of their height
    for ax, row in zip(axes[:, 0], rows, strict=True):
        query, cmap_q = _rgb(row["query"])
        hq, wq = query.shape[:2]
        ax.imshow(query, cmap=cmap_q, extent=(0, wq, hq, 0), interpolation="antialiased")
        right = float(wq)
        database = row.get("database")
        if database is not None:
            db, cmap_d = _rgb(database)
            hd, wd = db.shape[:2]
            scale = hq / hd
            x0 = wq + gap * hq
            right = x0 + wd * scale
            ax.imshow(db, cmap=cmap_d, extent=(x0, right, hq, 0), interpolation="antialiased")
            qxy, dxy = _keypoints(row.get("query_xy")), _keypoints(row.get("database_xy"))
            if len(qxy) != len(dxy):
                raise ValueError(f"{row.get('title', '')!r}: {len(qxy)} query keypoints but "
                                 f"{len(dxy)} database keypoints")
            pick = _subsample(len(qxy))
            colours = plt.get_cmap("hsv")(np.linspace(0, 0.9, max(len(pick), 1)))
            # OpenCV puts pixel centres at integer coordinates, imshow's extent at pixel edges
            for colour, i in zip(colours, pick, strict=False):
                xa, ya = qxy[i] + 0.5
                xb, yb = x0 + (dxy[i, 0] + 0.5) * scale, (dxy[i, 1] + 0.5) * scale
                ax.plot([xa, xb], [ya, yb], "-", color=colour, lw=0.7, alpha=0.85)
                ax.plot([xa, xb], [ya, yb], "o", color=colour, ms=2)
            drawn = f", {len(pick)} drawn" if len(pick) < len(qxy) else ""
            ax.set_xlabel(f"query (left), database image (right): {len(qxy)} matched "
                          f"inliers{drawn}", fontsize=7)
        ax.set_xlim(0, right)
        ax.set_ylim(hq, 0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(str(row.get("title", "")), fontsize=8)
    fig.tight_layout(pad=0.4)
    return save_figure(fig, Path(path))


# --- tables ------------------------------------------------------------------------------


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, Integral):
        return str(int(value))
    if isinstance(value, Real):
        v = float(value)
        if np.isnan(v):
            return "-"
        if key.startswith(("share", "recall")):
            return f"{100.0 * v:.1f}%"
        if key.endswith(("_m", "_deg")):
            return f"{v:.1f}"
        return f"{v:.3f}"
    return str(value).replace("|", "\\|").replace("\n", " ")


def answers_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of flat rows (columns: the keys of the first row, missing cells
    '-'): shares and recalls as percentages, metres and degrees to 0.1, other floats to
    0.001, None and NaN as '-'."""

    if not rows:
        return ""
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(k, row.get(k)) for k in keys) + " |")
    return "\n".join(lines) + "\n"
