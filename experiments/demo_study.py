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

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import itertools
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> None:
    from perloc.evaluate.baselines import raw_similarities
    from perloc.evaluate.recall import recall_at_k
    from perloc.features.encoding_folder import Encoding
    from perloc.learn.calibration import PValueCalibration, rank
    from perloc.learn.database import load_database
    from perloc.learn.model import Model
    from perloc.learn.negatives import NegativeConfig, mine_negatives
    from perloc.learn.positives import positives_from_graph
    from perloc.learn.train import TrainConfig, build_problems, fit_classifiers, mine_positives
    from perloc.parallel import Runner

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
    args = ap.parse_args()

    demo = Path(args.demo)
    encoding = Encoding.of(demo / "dataset", args.encoding)
    db = load_database(encoding)
    queries = encoding.load_queries(demo / "city" / "queries.csv")
    threshold = 20.0
    halves = {"tune": np.arange(0, len(queries), 2), "test": np.arange(1, len(queries), 2)}
    if not db.sparse:
        db.matrix = np.ascontiguousarray(db.matrix, dtype=np.float32)
    base = TrainConfig(negatives=NegativeConfig(radius=args.negative_radius,
                                                count=args.negatives),
                       pvalue_k=args.pvalue_k)
    graph = demo / "dataset" / "models" / args.encoding / "positives.npz"

    def recalls(calibrated, raw, group) -> dict[str, tuple[float, float]]:
        ranked = rank(calibrated, raw, group, 5)
        res = {}
        for half, idx in halves.items():
            r = recall_at_k(ranked[idx], db.positions, queries.positions[idx], (1, 5),
                            threshold)
            res[half] = (100 * r[1], 100 * r[5])
        return res

    rows = []
    raw = raw_similarities(db.matrix, queries.matrix)
    rows.append(("raw", "-", "-", "-", recalls(raw, raw, None)))
    negatives = mine_negatives(db.matrix, db.positions, base.negatives, progress=True)
    with Runner(None, args.workers) as runner:
        extra = None
        grid = itertools.product([float(c) for c in args.C1.split(",")],
                                 [float(c) for c in args.C2.split(",")])
        settings = [(p, c1, c2) for (c1, c2) in grid for p in args.positives.split(",")]
        for positives, c1, c2 in settings:
            extra_now = None
            if positives == "yes":
                if extra is None:  # the demo's verified graph, else verify now
                    if graph.is_file():
                        with np.load(graph) as z:
                            pairs, matches = z["pairs"], z["matches"]
                    else:
                        pairs, matches = mine_positives(db, base.positives, runner, True)
                    extra = positives_from_graph(len(db), pairs, matches, base.positives)
                extra_now = extra
            problems = build_problems(len(db), negatives, extra_now)
            cfg = replace(base, C1=c1, C2=c2)
            classifiers = fit_classifiers(db, problems, cfg, runner, progress=True)
            for name, all_images in (("p-value", False), ("p-value all", True)):
                pv = PValueCalibration().fit(classifiers, db,
                                             replace(cfg, pvalue_all=all_images), runner)
                model = Model.from_parts(db, classifiers, {"pvalue": pv})
                rows.append((name, positives, c1, c2,
                             recalls(*model.scores(queries.matrix, "pvalue"))))
            model = Model.from_parts(db, classifiers)
            for name, calibration in (("SVM no calib", "none"), ("w-norm", "wnorm")):
                rows.append((name, positives, c1, c2,
                             recalls(*model.scores(queries.matrix, calibration))))
            print(_table(rows[-4:], header=False), file=sys.stderr, flush=True)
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
