"""The confidence map fitted on tuning photos cut from the dataset itself against the one
fitted on real tuning photos of known position, on held-out queries and unknown places,
without a position prior and with one.

The queries and unknown-place photos are localized once without a map (the evidence does
not depend on it), and once more with a GPS prior (``--prior-radius`` metres around a fix
drawn ``--prior-sigma`` metres from the truth; an unknown place's fix around a random
database view: a person in the city photographing a place the model does not know). Each
map then gives every answer its probability, and an answer is given ("known") when a view
verified it and its probability reaches the map's threshold for the target precision, as
``perloc localize`` decides. Reported per map and run: AUC-PR of the probability (with a
bootstrap interval), ECE, the precision and share of answered queries at the threshold
(Wilson interval of the precision), unknown places rejected, the error radius check; and
the prior's effect on the right share (paired, McNemar).

    python experiments/self_confidence.py MODEL QUERIES.csv (--tuning TUNING.csv | --map
        CONFIDENCE.json) [--unknown UNKNOWN.csv] [--photos 600 1000] [--priors 0.5]
        [--prior-radius 50] [--workers 2] -o OUT
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import math
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from perloc.evaluate import answers as am
from perloc.evaluate.stats import compare
from perloc.geo.prior import Prior
from perloc.io import atomic_write_bytes, atomic_write_json, atomic_write_text, file_digest
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.answer import KNOWN
from perloc.localize.batch import (
    fit_confidence,
    localize_photos,
    position_errors,
    read_query_table,
)
from perloc.localize.confidence import evidence_vector
from perloc.localize.localizer import GAUSSIAN_90
from perloc.localize.self_tuning import GPS_ERROR, RECIPE_FILE, SelfTuningConfig, make_tuning_photos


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

    sigma = np.array([a.evidence.position_sigma if a.evidence else np.nan
                      for a in answers], float)
    scale = np.array([(m.radius_scale.get(a.position_source) or GAUSSIAN_90)
                      if a.position_source else np.nan for a in answers], float)
    radius = sigma * scale
    ok = np.isfinite(radius) & np.isfinite(errors)
    good = ok & right
    rho = spearmanr(radius[ok], errors[ok]).statistic if ok.sum() > 2 else float("nan")
    return {"within_radius": float(np.mean(errors[good] <= radius[good])) if good.any()
            else None, "right_with_radius": int(good.sum()), "radius_error_spearman": float(rho),
            "median_radius_right": float(np.median(radius[good])) if good.any() else None}


def scored(m, answers, right, precision: float, unknown=()) -> dict:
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
            "right_answered": k / len(answers),
            **({"unknown_rejected": rejected(m, unknown, t)} if unknown else {})}


def rejected(m, answers, threshold: float) -> float:
    p = m.predict_proba(np.array([evidence_vector(a.evidence) for a in answers]))
    given = np.array([a.verdict == KNOWN for a in answers]) & (p >= threshold)
    return float(1 - given.mean())


def _share(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _row(label: str, run: str, r: dict) -> str:
    prec = "-" if r["precision"] is None else (
        f"{100 * r['precision']:.1f} [{100 * r['precision_interval'][0]:.1f}, "
        f"{100 * r['precision_interval'][1]:.1f}]")
    rej = f"{100 * r['unknown_rejected']:.1f}%" if "unknown_rejected" in r else "-"
    return (f"| {label} | {run} | {r['tuning_photos']} ({r['tuning_right']}) | "
            f"{r['auc_pr']:.3f} [{r['auc_pr_interval'][0]:.3f}, "
            f"{r['auc_pr_interval'][1]:.3f}] | {r['ece']:.3f} | "
            f"{100 * r['answered']:.1f}% | {prec} | {rej} | "
            f"{_share(r['radius']['within_radius'])} ({r['radius']['right_with_radius']}) | "
            f"{r['radius']['radius_error_spearman']:.2f} | {r['fit_seconds'] / 60:.1f} min |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("queries")
    ap.add_argument("--tuning", help="real tuning photos (CSV)")
    ap.add_argument("--map", help="a map fitted on real tuning photos already (e.g. perloc "
                                  "benchmark's confidence.json, fitted on its tuning city)")
    ap.add_argument("--unknown", help="photos of places not in the database (CSV)")
    ap.add_argument("--photos", type=int, nargs="+", default=[600])
    ap.add_argument("--priors", type=float, default=GPS_ERROR.share,
                    help="share of self-tuning photos localized again with a drawn GPS prior")
    ap.add_argument("--prior-radius", type=float, default=50.0)
    ap.add_argument("--prior-sigma", type=float, default=15.0)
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
    rng = np.random.default_rng(args.seed)
    rows = read_query_table(args.queries)
    paths = [r["path"] for r in rows]
    urows = read_query_table(args.unknown, positions=False) if args.unknown else []
    upaths = [r["path"] for r in urows]
    views = loc.latlng[np.isfinite(loc.latlng).all(axis=1)]
    prior = f"{args.prior_radius:g} m prior"
    near = {"no prior": (None, None),
            prior: ([Prior.around(float(r["lat"]), float(r["lng"]), args.prior_sigma,
                                  args.prior_radius, rng) for r in rows],
                    [Prior.around(*map(float, views[rng.integers(len(views))]),
                                  args.prior_sigma, args.prior_radius, rng) for _ in urows])}
    t = time.perf_counter()
    # the answers do not depend on any map: kept (an experiment's own cache, never shipped)
    # for a rerun with the same model, photos and priors that compares other maps
    key = json.dumps([loc.model_checksum, file_digest(args.queries),
                      file_digest(args.unknown) if args.unknown else None, args.prior_radius,
                      args.prior_sigma, args.seed])
    cache = out / "answers.pickle"
    stored = pickle.loads(cache.read_bytes()) if cache.is_file() else {}
    if stored.get("key") == key:
        runs = stored["runs"]
    else:
        runs = {}
        for run, (qp, up) in near.items():
            answers = localize_photos(loc, paths, n_workers=args.workers, progress=True,
                                      near=qp)
            errors = position_errors(answers, rows)
            unknown = (localize_photos(loc, upaths, n_workers=args.workers, progress=True,
                                       near=up) if urows else [])
            runs[run] = (answers, errors, errors <= loc.config.correct_radius, unknown)
        atomic_write_bytes(cache, pickle.dumps({"key": key, "runs": runs}))
    result = {"model": args.model, "queries": args.queries, "count": len(rows),
              "prior": {"radius": args.prior_radius, "sigma": args.prior_sigma},
              "right_after_verification": {k: float(v[2].mean()) for k, v in runs.items()},
              "localize_seconds": time.perf_counter() - t, "maps": {}}
    cmp = compare(runs[prior][2], runs["no prior"][2])
    result["prior_difference"] = {"points": cmp.difference, "low": cmp.low, "high": cmp.high,
                                  "p": cmp.test.p_value}
    maps = {}
    t = time.perf_counter()
    if args.map:
        from perloc.localize.confidence import ConfidenceMap

        maps["real tuning photos (given map)"] = (ConfidenceMap.load(args.map), 0.0)
    else:
        maps["real tuning photos"] = (fit_confidence(loc, args.tuning, n_workers=args.workers,
                                                     progress=True, save=False),
                                      time.perf_counter() - t)
    priors = replace(GPS_ERROR, share=args.priors) if args.priors > 0 else None
    for n in args.photos:
        t = time.perf_counter()
        folder = out / f"self_tuning_{n}"
        table = make_tuning_photos(loc.dataset, folder,
                                   SelfTuningConfig(photos=n, seed=args.seed), progress=True,
                                   n_workers=args.workers)
        recipe = json.loads((folder / RECIPE_FILE).read_text())
        maps[f"self: {n} photos cut from the dataset"] = (
            fit_confidence(loc, table, n_workers=args.workers, progress=True, save=False,
                           recipe=recipe, priors=priors), time.perf_counter() - t)
    lines = [f"{result['count']} queries of {args.queries}; right within "
             f"{loc.config.correct_radius:g} m after verification: "
             + ", ".join(f"{100 * v:.1f}% ({k})"
                         for k, v in result["right_after_verification"].items())
             + f"; {prior} - none: {100 * cmp.difference:+.1f} [{100 * cmp.low:+.1f}, "
             f"{100 * cmp.high:+.1f}] points, McNemar p = {cmp.test.p_value:.2g}; prior: fix "
             f"drawn with sigma {args.prior_sigma:g} m; target precision {args.precision:g}",
             "", "| map fitted on | run | tuning answers (right) | AUC-PR [95% CI] | ECE | "
             "answered | precision [95% CI] | unknown rejected | right within radius | "
             "radius-error rank corr. | fit time |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, (m, seconds) in maps.items():
        result["maps"][label] = {}
        for run, (answers, errors, right, unknown) in runs.items():
            r = scored(m, answers, right, args.precision, unknown)
            r["fit_seconds"] = seconds
            r["radius"] = radius_check(m, answers, errors, right)
            r["tuning_photos"] = m.fitted_on["count"]
            r["tuning_right"] = m.fitted_on["right"]
            r["fitted_with_priors"] = m.fitted_on.get("priors")
            result["maps"][label][run] = r
            lines.append(_row(label, run, r))
    atomic_write_json(out / "self_confidence.json", result)
    atomic_write_text(out / "self_confidence.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
