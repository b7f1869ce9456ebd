"""`perloc evaluate`, `perloc report` and `perloc import-positions`."""

from __future__ import annotations

import argparse
from pathlib import Path

from perloc.cli.common import (
    UsageError,
    parse_floats,
)


def add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="recall@K of every method on a set of queries")
    p.add_argument("models", nargs="+", metavar="MODEL",
                   help="model folders from 'train', then optionally the queries' CSV")
    p.add_argument("--queries", metavar="CSV",
                   help="query positions (file, lat/lng or x/y); their encodings come from "
                        "'perloc encode --queries'")
    p.add_argument("--k", type=parse_floats, default=[1, 2, 5, 10, 20], help="e.g. 1,5,10")
    p.add_argument("--threshold", type=float, default=20.0, help="metres for a correct match")
    p.add_argument("--no-lda", action="store_true", help="skip the LDA baseline")
    p.add_argument("--no-confusers", action="store_true",
                   help="skip the confuser suppression baseline (BOW)")
    p.add_argument("--best-per-panorama", action="store_true",
                   help="keep only the best view of each panorama (Tokyo 24/7 protocol)")
    p.add_argument("--streets", metavar="GEOJSON",
                   help="street lines to draw under the score maps (default: the synthetic "
                        "city's streets.geojson beside the query CSV)")
    p.add_argument("--localize", action="store_true",
                   help="also localize the queries: a '+ verification' row per model, pose "
                        "errors and answer-or-abstain (fit the confidence first with "
                        "'perloc fit-confidence' on other queries)")
    p.add_argument("--unknown", metavar="CSV",
                   help="with --localize: photos of places not in the database (file column)")
    p.add_argument("--dense-candidates", type=int, metavar="N",
                   help="with --localize: shortlisted views verified with dense grid matches "
                        "(default: perloc localize's; 0: rootSIFT only)")
    p.add_argument("--shortlist", type=int, metavar="K",
                   help="with --localize: shortlisted views verified (default: perloc "
                        "localize's)")
    p.add_argument("-o", "--output", help="folder for the results (default MODEL/evaluation)")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
    from perloc.evaluate.recall import results_markdown

    models, queries = list(args.models), args.queries
    if queries is None and len(models) > 1 and models[-1].lower().endswith(".csv"):
        queries = models.pop()  # the form: perloc evaluate MODEL... QUERIES.csv
    if queries is None:
        raise UsageError("evaluate: which queries? give their positions as QUERIES.csv after "
                         "the models, or --queries CSV")
    out = Path(args.output or Path(models[0]) / "evaluation")
    options = EvaluateOptions(ks=tuple(int(k) for k in args.k), threshold=args.threshold,
                              lda=not args.no_lda, confusers=not args.no_confusers,
                              per_panorama=args.best_per_panorama,
                              streets=args.streets, localize=args.localize,
                              unknown=args.unknown,
                              localize_settings=tuple(
                                  (k, v) for k, v in (("dense_candidates", args.dense_candidates),
                                                      ("shortlist", args.shortlist))
                                  if v is not None)).validate()
    results = evaluate_models(models, queries, out, options)
    print(results_markdown(results, options.ks), end="")
    missing = results[0].unanswerable
    print(f"{len(results[0].first_rank)} queries ({missing} without a database image within "
          f"{args.threshold:g} m); results -> {out}; report -> {out / 'report.html'}")
    return 0


def add_report(sub) -> None:
    p = sub.add_parser("report", help="the HTML report of an evaluation folder")
    p.add_argument("folder", help="a folder written by 'perloc evaluate'")
    p.add_argument("--title", default="perloc report")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args: argparse.Namespace) -> int:
    from perloc.evaluate.recall import load_results
    from perloc.evaluate.report import write_report

    results = load_results(Path(args.folder))
    print(f"report -> {write_report(results, Path(args.folder), title=args.title)}")
    return 0


def add_import_positions(sub) -> None:
    p = sub.add_parser("import-positions",
                       help="positions from a benchmark layout, as the CSV train/evaluate read")
    p.add_argument("format", choices=["layout", "dbstruct", "sequence"])
    p.add_argument("source", help="ROOT with database/ and queries/, a dbStruct .mat, or a "
                                  "folder of frames")
    p.add_argument("--step", type=float, help="sequence: frame-number step (default: smallest)")
    p.add_argument("-o", "--output", required=True, help="folder for the CSV files")
    p.set_defaults(func=_cmd_import_positions)


def _cmd_import_positions(args: argparse.Namespace) -> int:
    from perloc.evaluate import importers

    out = Path(args.output)
    if args.format == "sequence":
        rows = importers.sequence(args.source, step=args.step)
        print(f"{len(rows)} frames -> {importers.write_positions(rows, out / 'positions.csv')}")
        return 0
    reader = importers.standard_layout if args.format == "layout" else importers.dbstruct
    db, queries = reader(args.source)
    importers.write_positions(db, out / "database.csv")
    importers.write_positions(queries, out / "queries.csv")
    print(f"{len(db)} database images -> {out / 'database.csv'}; {len(queries)} queries -> "
          f"{out / 'queries.csv'}")
    return 0
