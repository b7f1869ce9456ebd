"""The confidence map fitted on tuning photos cut from the dataset itself against the one
fitted on real tuning photos of known position, on held-out queries and unknown places.

The queries and unknown-place photos are localized once without a map (the evidence does
not depend on it); each map then gives every answer its probability, and an answer is given
("known") when a view verified it and its probability reaches the map's threshold for the
target precision, as ``perloc localize`` decides. Reported per map: AUC-PR of the
probability (with a bootstrap interval), ECE, the precision and share of answered queries
at the threshold (Wilson interval of the precision), unknown places rejected.

    python experiments/self_confidence.py MODEL QUERIES.csv (--tuning TUNING.csv | --map
        CONFIDENCE.json) [--unknown UNKNOWN.csv] [--photos 600 1000] [--workers 2] -o OUT
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from perloc.evaluate import answers as am
from perloc.io import atomic_write_json, atomic_write_text
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.batch import (
    fit_confidence,
    localize_photos,
    position_errors,
    read_query_table,
)
from perloc.localize.confidence import evidence_vector
from perloc.localize.localizer import KNOWN
from perloc.localize.self_tuning import RECIPE_FILE, SelfTuningConfig, make_tuning_photos


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def radius_check(m, answers, errors: np.ndarray, right: np.ndarray) -> dict:
    """Each answer's error radius under map ``m`` (its sigma times the map's scale for its
    kind of answer): the share of right answers whose truth lies within it, and Spearman's
    rank correlation of radius and error over all verified answers."""
    from scipy.stats import spearmanr

    from perloc.localize.localizer import GAUSSIAN_90

    sigma = np.array([a.evidence.get("position_sigma", np.nan) for a in answers], float)
    scale = np.array([(m.radius_scale.get(a.position_source) or GAUSSIAN_90)
                      if a.position_source else np.nan for a in answers], float)
    radius = sigma * scale
    ok = np.isfinite(radius) & np.isfinite(errors)
    good = ok & right
    rho = spearmanr(radius[ok], errors[ok]).statistic if ok.sum() > 2 else float("nan")
    return {"within_radius": float(np.mean(errors[good] <= radius[good])) if good.any()
            else None, "right_with_radius": int(good.sum()), "radius_error_spearman": float(rho),
            "median_radius_right": float(np.median(radius[good])) if good.any() else None}


def scored(m, answers, right, precision: float) -> dict:
    X = np.array([evidence_vector(a.evidence) for a in answers])  # noqa: N806
    p = m.predict_proba(X)
    verified = np.array([a.verdict == KNOWN for a in answers])
    t = m.threshold(precision)
    given = verified & (p >= t)
    lo, hi = am.bootstrap_interval(lambda s, y: am.auc_pr(s, y), p, right, n=500)
    k, n = int(right[given].sum()), int(given.sum())
    return {"threshold": t, "auc_pr": am.auc_pr(p, right), "auc_pr_interval": [lo, hi],
            "ece": am.expected_calibration_error(p, right), "answered": n / len(answers),
            "precision": k / n if n else None, "precision_interval": list(wilson(k, n)),
            "right_answered": k / len(answers)}


def _share(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("queries")
    ap.add_argument("--tuning", help="real tuning photos (CSV)")
    ap.add_argument("--map", help="a map fitted on real tuning photos already (e.g. perloc "
                                  "benchmark's confidence.json, fitted on its tuning city)")
    ap.add_argument("--unknown", help="photos of places not in the database (CSV)")
    ap.add_argument("--photos", type=int, nargs="+", default=[600])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--precision", type=float, default=0.95)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    if not (args.tuning or args.map):
        ap.error("give --tuning CSV or --map FILE (the map fitted on real tuning photos)")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    loc = Localizer(args.model, LocalizeConfig(precision=args.precision), confidence=False)
    rows = read_query_table(args.queries)
    t = time.perf_counter()
    answers = localize_photos(loc, [r["path"] for r in rows], n_workers=args.workers,
                              progress=True)
    errors = position_errors(answers, rows)
    right = errors <= loc.config.correct_radius
    unknown = []
    if args.unknown:
        urows = read_query_table(args.unknown, positions=False)
        unknown = localize_photos(loc, [r["path"] for r in urows], n_workers=args.workers,
                                  progress=True)
    result = {"model": args.model, "queries": args.queries, "count": len(rows),
              "right_after_verification": float(right.mean()),
              "localize_seconds": time.perf_counter() - t, "maps": {}}
    maps = {}
    t = time.perf_counter()
    if args.map:
        from perloc.localize.confidence import ConfidenceMap

        maps["real tuning photos (given map)"] = (ConfidenceMap.load(args.map), 0.0)
    else:
        maps["real tuning photos"] = (fit_confidence(loc, args.tuning, n_workers=args.workers,
                                                     progress=True, save=False),
                                      time.perf_counter() - t)
    for n in args.photos:
        t = time.perf_counter()
        folder = out / f"self_tuning_{n}"
        table = make_tuning_photos(loc.dataset, folder,
                                   SelfTuningConfig(photos=n, seed=args.seed), progress=True)
        recipe = json.loads((folder / RECIPE_FILE).read_text())
        maps[f"self: {n} photos cut from the dataset"] = (
            fit_confidence(loc, table, n_workers=args.workers, progress=True, save=False,
                           recipe=recipe), time.perf_counter() - t)
    for label, (m, seconds) in maps.items():
        r = scored(m, answers, right, args.precision)
        r["fit_seconds"] = seconds
        r["radius"] = radius_check(m, answers, errors, right)
        r["tuning_photos"] = m.fitted_on["count"]
        r["tuning_right"] = m.fitted_on["right"]
        if unknown:
            p = m.predict_proba(np.array([evidence_vector(a.evidence) for a in unknown]))
            given = np.array([a.verdict == KNOWN for a in unknown]) & (p >= r["threshold"])
            r["unknown_rejected"] = float(1 - given.mean())
        result["maps"][label] = r
    atomic_write_json(out / "self_confidence.json", result)
    lines = [f"{result['count']} queries of {args.queries}, {100 * right.mean():.1f}% right "
             f"within {loc.config.correct_radius:g} m after verification; target precision "
             f"{args.precision:g}", "",
             "| map fitted on | tuning photos (right) | AUC-PR [95% CI] | ECE | answered | "
             "precision [95% CI] | unknown rejected | right within radius | radius-error "
             "rank corr. | fit time |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in result["maps"].items():
        prec = "-" if r["precision"] is None else (
            f"{100 * r['precision']:.1f} [{100 * r['precision_interval'][0]:.1f}, "
            f"{100 * r['precision_interval'][1]:.1f}]")
        rej = f"{100 * r['unknown_rejected']:.1f}%" if "unknown_rejected" in r else "-"
        lines.append(f"| {label} | {r['tuning_photos']} ({r['tuning_right']}) | "
                     f"{r['auc_pr']:.3f} [{r['auc_pr_interval'][0]:.3f}, "
                     f"{r['auc_pr_interval'][1]:.3f}] | {r['ece']:.3f} | "
                     f"{100 * r['answered']:.1f}% | {prec} | {rej} | "
                     f"{_share(r['radius']['within_radius'])} "
                     f"({r['radius']['right_with_radius']}) | "
                     f"{r['radius']['radius_error_spearman']:.2f} | "
                     f"{r['fit_seconds'] / 60:.1f} min |")
    atomic_write_text(out / "self_confidence.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
