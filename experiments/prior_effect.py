"""Localization with a position prior against none, on the same queries and map: a phone's
GPS fix drawn around each photo's true position (2-D Gaussian error of ``--sigma`` metres),
the prior ``--radius`` metres around the fix. Reported: right within 20 m, answered share
and precision at the map's threshold, unknown places rejected (their prior drawn around a
random database view: a person in the city photographing a place the model does not know).

    python experiments/prior_effect.py MODEL QUERIES.csv --confidence MAP.json \\
        [--unknown UNKNOWN.csv] [--sigma 15] [--radius 50] [--workers 2] -o OUT
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from perloc.evaluate.stats import compare
from perloc.geo.naming import from_utm, to_utm
from perloc.io import atomic_write_json, atomic_write_text
from perloc.localize import Localizer
from perloc.localize.batch import localize_photos, position_errors, read_query_table
from perloc.localize.localizer import KNOWN, Prior


def _drawn(lat: float, lng: float, sigma: float, radius: float, rng) -> Prior:
    utm = to_utm(lat, lng)
    de, dn = rng.normal(0.0, sigma, 2)
    flat, flng = from_utm(utm.easting + de, utm.northing + dn, utm.zone, lat < 0)
    return Prior(flat, flng, radius)


def _scores(answers, rows, radius: float) -> dict:
    errors = position_errors(answers, rows)
    right = errors <= radius
    known = np.array([a.verdict == KNOWN for a in answers])
    return {"right": right, "right_share": float(right.mean()),
            "answered": float(known.mean()),
            "precision": float(right[known].mean()) if known.any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("queries")
    ap.add_argument("--confidence", help="the map (default: the model's own)")
    ap.add_argument("--unknown")
    ap.add_argument("--sigma", type=float, default=15.0)
    ap.add_argument("--radius", type=float, default=50.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    loc = Localizer(args.model, confidence=args.confidence)
    rng = np.random.default_rng(args.seed)
    rows = read_query_table(args.queries)
    paths = [r["path"] for r in rows]
    priors = [_drawn(float(r["lat"]), float(r["lng"]), args.sigma, args.radius, rng)
              for r in rows]
    runs = {"no prior": localize_photos(loc, paths, n_workers=args.workers, progress=True),
            f"{args.radius:g} m prior": localize_photos(loc, paths, n_workers=args.workers,
                                                        progress=True, near=priors)}
    result = {"queries": args.queries, "count": len(rows), "sigma": args.sigma,
              "radius": args.radius, "runs": {}}
    scored = {k: _scores(v, rows, loc.config.correct_radius) for k, v in runs.items()}
    if args.unknown:
        urows = read_query_table(args.unknown, positions=False)
        upaths = [r["path"] for r in urows]
        views = loc.latlng[np.isfinite(loc.latlng).all(axis=1)]
        upriors = [_drawn(*map(float, views[rng.integers(len(views))]), args.sigma,
                          args.radius, rng) for _ in urows]
        for label, near in (("no prior", None), (f"{args.radius:g} m prior", upriors)):
            u = localize_photos(loc, upaths, n_workers=args.workers, progress=True, near=near)
            scored[label]["unknown_rejected"] = float(np.mean([a.verdict != KNOWN for a in u]))
    base, with_prior = scored["no prior"], scored[f"{args.radius:g} m prior"]
    cmp = compare(with_prior["right"], base["right"])
    lines = [f"{len(rows)} queries of {args.queries}; prior: GPS error sigma {args.sigma:g} m, "
             f"radius {args.radius:g} m", "",
             "| run | right within 20 m | answered at the threshold | precision | unknown "
             "rejected |", "|---|---|---|---|---|"]
    for label, s in scored.items():
        prec = "-" if s["precision"] is None else f"{100 * s['precision']:.1f}%"
        rej = f"{100 * s['unknown_rejected']:.1f}%" if "unknown_rejected" in s else "-"
        lines.append(f"| {label} | {100 * s['right_share']:.1f}% | {100 * s['answered']:.1f}% "
                     f"| {prec} | {rej} |")
        result["runs"][label] = {k: v for k, v in s.items() if k != "right"}
    lines += ["", f"prior - none: {100 * cmp.difference:+.1f} [{100 * cmp.low:+.1f}, "
              f"{100 * cmp.high:+.1f}] points right, McNemar p = {cmp.test.p_value:.2g}"]
    result["difference"] = {"points": cmp.difference, "low": cmp.low, "high": cmp.high,
                            "p": cmp.test.p_value}
    atomic_write_json(out / "prior_effect.json", result)
    atomic_write_text(out / "prior_effect.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
