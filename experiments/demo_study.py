"""How the thesis' effects depend on C1, C2 and the training sets, on the demo city.

Trains the per-location classifiers of one encoding of a ``make demo`` dataset for
every (C1, C2) of a grid, with and without verified extra positives, and scores
every calibration (none, w-norm, p-value on far images, p-value on all other
images as in the paper) against the raw descriptor. The city's query photos are
split in two halves (even and odd query numbers): C1, C2 are chosen on the first
("tune") and reported on the second ("test"), so that the choice is not fitted
to the numbers it is judged by (thesis 5.1.3). Prints a Markdown table.

    python experiments/demo_study.py [--demo demo_output] [--encoding bow10k]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp


def main() -> None:
    from perloc.evaluate.baselines import raw_similarities
    from perloc.learn import train as tr
    from perloc.learn.calibration import rank
    from perloc.learn.database import load_database
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.tune import recall_at_k

    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", default="demo_output", help="output folder of 'make demo'")
    ap.add_argument("--encoding", default="bow10k")
    ap.add_argument("--C1", default="0.1,1,10")
    ap.add_argument("--C2", default="0.01,0.1,1")
    ap.add_argument("--positives", default="yes,no", help="yes, no or both")
    ap.add_argument("--negative-radius", type=float, default=40.0)
    ap.add_argument("--negatives", type=int, default=300)
    ap.add_argument("--pvalue-k", type=int, default=300)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=None, help="scratch folder (default DEMO/study)")
    args = ap.parse_args()

    demo = Path(args.demo)
    encoding = demo / "dataset" / "encodings" / args.encoding
    db = load_database(encoding)
    queries = tr.load_tune_queries(encoding, demo / "city" / "queries.csv")
    halves = {"tune": np.arange(0, len(queries.positions), 2),
              "test": np.arange(1, len(queries.positions), 2)}
    if not db.sparse:
        db.matrix = np.ascontiguousarray(db.matrix, dtype=np.float32)
    out = Path(args.out) if args.out else demo / "study" / args.encoding
    out.mkdir(parents=True, exist_ok=True)
    models = demo / "dataset" / "models" / args.encoding
    for name in ("positives.npz", "positives.json"):  # reuse the demo's verified graph
        if (models / name).is_file() and not (out / name).is_file():
            (out / name).write_bytes((models / name).read_bytes())

    def recalls(calibrated, raw, group) -> dict[str, tuple[float, float]]:
        ranked = rank(calibrated, raw, group, 5)
        res = {}
        for half, idx in halves.items():
            r = recall_at_k(ranked[idx], db.positions, queries.positions[idx], (1, 5),
                            queries.threshold)
            res[half] = (100 * r[1], 100 * r[5])
        return res

    rows = []
    raw = raw_similarities(db.matrix, queries.matrix)
    rows.append(("raw", "-", "-", "-", recalls(raw, raw, None)))
    base = tr.TrainConfig(negatives=NegativeConfig(radius=args.negative_radius,
                                                   count=args.negatives),
                          pvalue_k=args.pvalue_k)
    runner = tr._Runner(None, args.workers)
    try:
        negatives = tr._step_negatives(db, out, base.negatives, True)
        matrix_ref = runner.scatter(db.matrix)
        xt = sp.csr_matrix(db.matrix.T) if db.sparse else None
        xt_ref = runner.scatter(xt) if xt is not None else None
        grid = itertools.product([float(c) for c in args.C1.split(",")],
                                 [float(c) for c in args.C2.split(",")])
        settings = [(p, c1, c2) for (c1, c2) in grid for p in args.positives.split(",")]
        for positives, c1, c2 in settings:
            extra = None
            if positives == "yes":
                extra, _ = tr._step_positives(db, out, base.positives, runner, True)
            problems = tr._problems(db, negatives, extra)
            cfg = replace(base, C1=c1, C2=c2)
            svm = tr._step_svm(db, problems, cfg, out / "svm", runner, matrix_ref, True,
                               keep_parts=False)
            weights, norms = tr._classifiers(db, problems, svm)
            biases = svm["bias"].astype(np.float32)
            for name, all_images in (("p-value", False), ("p-value all", True)):
                pv = tr._pvalue_tables(db, weights, norms, biases,
                                       replace(cfg, pvalue_all=all_images), runner,
                                       matrix_ref, xt_ref, False)
                cal, raw_s, group = tr._score(db, weights, norms, biases, queries.matrix,
                                              "pvalue", pv)
                rows.append((name, positives, c1, c2, recalls(cal, raw_s, group)))
            for name, calibration in (("SVM no calib", "none"), ("w-norm", "wnorm")):
                cal, raw_s, group = tr._score(db, weights, norms, biases, queries.matrix,
                                              calibration, None)
                rows.append((name, positives, c1, c2, recalls(cal, raw_s, group)))
            print(_table(rows[-4:], header=False), file=sys.stderr, flush=True)
    finally:
        runner.close()
    print(_table(rows))
    best = {}
    for r in rows:  # the setting a user would choose: best recall@1 on the tune half
        if r[0] not in best or r[4]["tune"][0] > best[r[0]][4]["tune"][0]:
            best[r[0]] = r
    print("\nChosen on the tune half, reported on the test half:\n")
    print(_table(list(best.values())))


def _table(rows, header: bool = True) -> str:
    lines = ["| method | extra positives | C1 | C2 | tune r@1 | tune r@5 | test r@1 | test r@5 |",
             "|---|---|---|---|---|---|---|---|"] if header else []
    for name, pos, c1, c2, res in rows:
        lines.append(f"| {name} | {pos} | {c1} | {c2} | {res['tune'][0]:.1f} | "
                     f"{res['tune'][1]:.1f} | {res['test'][0]:.1f} | {res['test'][1]:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    from perloc.errors import PerlocError

    try:
        main()
    except PerlocError as exc:  # a missing or unfinished demo folder: one line, no traceback
        raise SystemExit(f"demo_study: {exc}") from None
