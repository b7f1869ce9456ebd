"""Localization with and without dense grid matches in verification, on the same photos.

    python experiments/dense_verification.py MODEL QUERIES.csv OUT [--candidates 0,10]

For each ``dense_candidates`` setting (0: sparse DoG rootSIFT matches only) the photos are
localized with the model (its confidence map, if fitted, is used as it is) and
``OUT/dense<N>/localization/`` gets the usual tables; the recall@1 before and after
verification by condition is printed, with the paired difference of the verified recall@1
to the first setting (exact McNemar).
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
from pathlib import Path

import numpy as np

from perloc.evaluate.localization import evaluate_localization
from perloc.evaluate.stats import compare
from perloc.localize import Localizer
from perloc.localize.batch import read_query_table


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", type=Path)
    ap.add_argument("queries", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--candidates", default="0,10")
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args()
    base = Localizer(args.model)
    conditions = np.array([r.get("condition", "") for r in read_query_table(args.queries)])
    rights, report = {}, {}
    for n in (int(c) for c in args.candidates.split(",")):
        loc = base.with_config(dense_candidates=n)
        summary = evaluate_localization(loc, args.queries, args.out / f"dense{n}",
                                        n_workers=args.workers, progress=True, examples=0)
        after = np.array(summary["first_rank_after"])
        rights[n] = after == 1
        report[n] = {"recall_before": summary["recall_before"],
                     "recall_after": summary["recall_after"],
                     "timings": summary.get("timings")}
    first = next(iter(rights))
    for n, right in rights.items():
        line = f"dense_candidates={n}: verified recall@1 {100 * right.mean():.1f}"
        for cond in sorted(set(conditions)):
            sel = conditions == cond
            line += f"  {cond} {100 * right[sel].mean():.1f}"
        if n != first:
            c = compare(right, rights[first])
            line += (f"  vs {first}: {100 * c.difference:+.1f} [{100 * c.low:+.1f}, "
                     f"{100 * c.high:+.1f}], p = {c.test.p_value:.3f}")
            report[n]["vs_first"] = [c.difference, c.low, c.high, c.test.p_value]
        print(line)
    (args.out / "dense_verification.json").write_text(json.dumps(report, indent=1,
                                                                 default=str))


if __name__ == "__main__":
    main()
