"""How good the answers of ``perloc localize`` are, on queries of known position.

For a model with a fitted confidence map and a set of held-out queries (not the
tuning queries the map was fitted on), optionally with photos of places that are
not in the database:

- recall@K of the shortlist before and after verification (the "+ verification" row);
- the position and heading error of the answers, overall and by query condition;
- answer-or-abstain: precision-recall of "the answer is within ``correct_radius``"
  against the perloc probability and against the confidence baselines (raw top-1
  score, ratio of the top-1 to the top-2 score, inlier count alone, spatial spread of
  the shortlist as in SUE, Zaffar et al. CVPR 2024), AUC-PR, recall at the target
  precision, ECE and a reliability diagram of the probability;
- the share of unknown-place photos answered "unknown" at the target precision.

Everything is written to ``OUT/localization/``: ``answers.csv`` (one row per photo),
``summary.json``, ``localization.md`` and the figures.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from perloc.evaluate import answers as am
from perloc.evaluate.recall import first_correct_rank, recall_from_ranks
from perloc.geo.positions import row_position
from perloc.io import atomic_write_json, atomic_write_text
from perloc.localize.answer import KNOWN, Localization, angle_difference
from perloc.localize.batch import localize_photos, position_errors, read_photo, read_query_table
from perloc.localize.localizer import Localizer

FOLDER = "localization"
VERIFIED_SUFFIX = " + verification"  # the results-table row of a method after verification
BASELINES = {  # label -> how the baseline scores an answer (higher = surer)
    "raw top-1 score": lambda a: a.evidence.top_score if a.evidence else np.nan,
    "top-1 / top-2 score": lambda a: (_ratio(a.evidence.top_score, a.evidence.second_score)
                                      if a.evidence else np.nan),
    "inliers alone": lambda a: a.evidence.pose_inliers if a.evidence else 0.0,
    "shortlist spread (SUE)": lambda a: -a.evidence.shortlist_spread if a.evidence else np.nan,
}


def _ratio(a: float | None, b: float | None) -> float:
    if a is None or b is None:
        return np.nan
    return float(a / b) if b > 0 else float(a - b)  # scores may be signed: a margin then


def first_ranks(answers: list[Localization], rows: list[dict], localizer: Localizer,
                radius: float, verified: bool) -> np.ndarray:
    """1-based rank of the first database view within ``radius`` of each query, in the
    shortlist (``verified`` False) or after verification; 0 when none."""
    depth = max([len(a.shortlist) for a in answers] + [1])
    ranked = np.full((len(answers), depth), -1, np.int64)
    for i, a in enumerate(answers):
        order = a.ranking if verified else a.shortlist
        ranked[i, :len(order)] = order
    truth = np.array([row_position(r) for r in rows], np.float64).reshape(-1, 2)
    return first_correct_rank(ranked, localizer.positions, truth, radius)


def evaluate_localization(localizer: Localizer, queries_csv: str | Path, out: str | Path,
                          unknown_csv: str | Path | None = None, ks=(1, 5, 10, 20),
                          n_workers: int | None = 0, progress: bool = True,
                          examples: int = 3) -> dict:
    """Localize the queries (and unknown-place photos), write the tables and figures to
    ``out/localization``; the summary as a dict."""
    out = Path(out) / FOLDER
    cfg = localizer.config
    rows = read_query_table(queries_csv)
    answers = localize_photos(localizer, [r["path"] for r in rows], n_workers=n_workers,
                              progress=progress)
    errors = position_errors(answers, rows)
    right = errors <= cfg.correct_radius
    heading = np.array([angle_difference(a.heading, float(r["yaw"]))
                        if a.heading is not None and r.get("yaw") not in (None, "") else np.nan
                        for a, r in zip(answers, rows, strict=True)])
    known = np.array([a.verdict == KNOWN for a in answers])
    prob = np.array([np.nan if a.probability is None else a.probability for a in answers])
    pose = np.array([a.position_source == "pose" for a in answers])

    summary: dict = {"queries": str(queries_csv), "count": len(rows), "folder": str(out),
                     "correct_radius": cfg.correct_radius, "precision_target": cfg.precision,
                     "shortlist": cfg.shortlist,
                     "confidence_fitted_on": (localizer.confidence.fitted_on
                                              if localizer.confidence is not None else None)}
    before = first_ranks(answers, rows, localizer, cfg.correct_radius, verified=False)
    after = first_ranks(answers, rows, localizer, cfg.correct_radius, verified=True)
    summary["recall_before"] = recall_from_ranks(before, ks)
    summary["recall_after"] = recall_from_ranks(after, ks)
    summary["first_rank_after"] = after.tolist()
    summary["method"] = (f"{localizer.model.database.name.upper()} "
                         f"{localizer.model.calibration(cfg.calibration).label}{VERIFIED_SUFFIX}")
    good_pose = right & pose
    summary["pose"] = {**am.error_summary(errors[good_pose], heading[good_pose]),
                       "share_of_queries": float(good_pose.mean()) if len(rows) else 0.0}
    summary["all_answers"] = am.error_summary(errors, heading)
    conditions = sorted({r.get("condition", "") for r in rows} - {""})
    summary["by_condition"] = {}
    groups = {c: np.array([r.get("condition") == c for r in rows]) for c in conditions}
    occluded = np.array([r.get("occluded") in ("1", 1) for r in rows])
    if occluded.any():
        groups["occluded"] = occluded
    for c, m in groups.items():
        e = am.error_summary(errors[m & good_pose], heading[m & good_pose])
        summary["by_condition"][c] = {
            "count": int(m.sum()), "recall_at_1_before": float(np.mean(before[m] == 1)),
            "recall_at_1_after": float(np.mean(after[m] == 1)),
            "share_right_with_pose": float(np.mean(good_pose[m])),
            "median_pose_error_m": e["median_answered_m"],
            "median_heading_error_deg": e["median_heading_deg"]}

    scores = {"perloc probability": prob}
    scores.update({label: np.array([fn(a) for a in answers], np.float64)
                   for label, fn in BASELINES.items()})
    table = []
    for label, s in scores.items():
        ok = np.isfinite(s).any()
        rec, thr = am.recall_at_precision(s, right, cfg.precision) if ok else (0.0, np.inf)
        lo, hi = (am.bootstrap_interval(lambda s_, y_: am.auc_pr(s_, y_), s, right, n=300)
                  if ok else (np.nan, np.nan))
        table.append({"confidence": label, "auc_pr": am.auc_pr(s, right) if ok else np.nan,
                      "auc_pr_low": lo, "auc_pr_high": hi,
                      f"recall_at_{int(cfg.precision * 100)}_precision": rec})
    summary["abstain"] = table
    answered = known & np.isfinite(prob)
    summary["answered"] = {"share": float(answered.mean()) if len(rows) else 0.0,
                           "precision": float(right[answered].mean()) if answered.any()
                           else None}
    if np.isfinite(prob).any():
        summary["ece"] = am.expected_calibration_error(prob[np.isfinite(prob)],
                                                       right[np.isfinite(prob)])
        summary["reliability"] = am.reliability_bins(prob[np.isfinite(prob)],
                                                     right[np.isfinite(prob)])
    unknown_answers: list[Localization] = []
    if unknown_csv is not None:
        urows = read_query_table(unknown_csv, positions=False)
        unknown_answers = localize_photos(localizer, [r["path"] for r in urows],
                                          n_workers=n_workers, progress=progress)
        rejected = np.array([a.verdict != KNOWN for a in unknown_answers])
        summary["unknown_places"] = {"count": len(urows),
                                     "answered_unknown": float(rejected.mean())
                                     if len(urows) else None}

    _write_answers(out / "answers.csv", answers, rows, errors, heading, right)
    _figures(out, answers, rows, errors, right, scores, prob, localizer, cfg, examples)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "localization.md", summary_markdown(summary))
    return summary


def _write_answers(path: Path, answers, rows, errors, heading, right) -> None:
    buf = io.StringIO()
    fields = ["file", "condition", "verdict", "probability", "error_m", "heading_error_deg",
              "right", "position_source", "best_view", "pose_inliers", "reason"]
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for a, r, e, h, ok in zip(answers, rows, errors, heading, right, strict=True):
        w.writerow({"file": r["file"], "condition": r.get("condition", ""),
                    "verdict": a.verdict,
                    "probability": "" if a.probability is None else f"{a.probability:.4f}",
                    "error_m": "" if not np.isfinite(e) else f"{e:.3f}",
                    "heading_error_deg": "" if not np.isfinite(h) else f"{h:.2f}",
                    "right": int(ok), "position_source": a.position_source,
                    "best_view": a.best_view or "",
                    "pose_inliers": int(a.evidence.pose_inliers if a.evidence else 0),
                    "reason": a.reason})
    atomic_write_text(path, buf.getvalue())


def _figures(out: Path, answers, rows, errors, right, scores, prob, localizer, cfg,
             examples: int) -> None:
    am.plot_error_cdf(out / "error_cdf.png", {"perloc localize": errors})
    am.plot_precision_recall(out / "precision_recall.png",
                             {k: (v, right) for k, v in scores.items()
                              if np.isfinite(v).any()}, target=cfg.precision)
    if np.isfinite(prob).any():
        f = np.isfinite(prob)
        am.plot_reliability(out / "reliability.png", prob[f], right[f])
    picks = {"confident and right": [], "confident and wrong": [], "rejected": []}
    for i, a in enumerate(answers):
        if a.verdict == KNOWN and right[i]:
            picks["confident and right"].append(i)
        elif a.verdict == KNOWN:
            picks["confident and wrong"].append(i)
        else:
            picks["rejected"].append(i)
    rows_out = []
    for label, idx in picks.items():
        for i in idx[:examples]:
            a = answers[i]
            db = None
            if a.best_view:
                try:
                    db = read_photo(localizer.dataset / a.best_view)
                except Exception:  # noqa: BLE001 - a missing image only loses the picture
                    db = None
            e = "-" if not np.isfinite(errors[i]) else f"{errors[i]:.1f} m"
            p = "-" if a.probability is None else f"{a.probability:.2f}"
            rows_out.append({"title": f"{label}: {Path(rows[i]['file']).name}, p={p}, "
                                      f"error {e}",
                             "query": read_photo(rows[i]["path"]), "database": db,
                             "query_xy": np.asarray(a.inlier_query_xy, np.float64).reshape(-1, 2),
                             "database_xy": np.asarray(a.inlier_database_xy,
                                                       np.float64).reshape(-1, 2)})
    if rows_out:
        am.plot_examples(out / "examples.png", rows_out)


def summary_markdown(s: dict) -> str:
    """The localization summary as markdown tables."""
    lines = [f"### Localization ({s['count']} queries, shortlist {s['shortlist']}, right = "
             f"within {s['correct_radius']:g} m)", ""]
    ks = list(s["recall_before"])
    lines.append(am.answers_markdown([
        {"method": "shortlist", **{f"recall@{k}": s["recall_before"][k] for k in ks}},
        {"method": "+ verification", **{f"recall@{k}": s["recall_after"][k] for k in ks}}]))
    p = s["pose"]
    nan = float("nan")
    lines += ["", f"Answers with a pose and right: {100 * p['share_of_queries']:.1f}% of the "
                  f"queries; median position error {p.get('median_answered_m', nan):.2f} m, "
                  f"median heading error {p.get('median_heading_deg', nan):.2f} deg.", ""]
    lines.append(am.answers_markdown(s["abstain"]))
    if "ece" in s:
        lines += ["", f"Expected calibration error of the probability (10 bins): "
                      f"{s['ece']:.3f}. Answered: {100 * s['answered']['share']:.1f}% of the "
                      f"queries, {100 * (s['answered']['precision'] or 0):.1f}% of them right."]
    if "unknown_places" in s:
        u = s["unknown_places"]
        lines += ["", f"Unknown places: {u['count']} photos, "
                      f"{100 * (u['answered_unknown'] or 0):.1f}% answered 'unknown'."]
    if s["by_condition"]:
        lines += ["", am.answers_markdown([{"condition": c, **v}
                                           for c, v in s["by_condition"].items()])]
    return "\n".join(lines) + "\n"


def load_summary(folder: str | Path) -> dict:
    return json.loads((Path(folder) / FOLDER / "summary.json").read_text())
