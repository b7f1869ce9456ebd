"""`perloc demo`."""

from __future__ import annotations

import argparse
from pathlib import Path

from perloc.cli.common import (
    UsageError,
)


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the built-in synthetic world")
    p.add_argument("-o", "--output", default="demo_output", help="output folder")
    p.add_argument("--collect-only", action="store_true", help="stop after the crawl")
    p.add_argument("--queries", type=int, metavar="N",
                   help="query photos of a new city (default 120; an existing city keeps its)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from perloc.pipeline.demo import DEMO_QUERIES, run_demo, run_recognition

    if args.queries is not None and args.queries < 1:
        raise UsageError(f"--queries {args.queries}: give at least one query photo")
    out = Path(args.output)
    dataset = run_demo(out, n_queries=args.queries or DEMO_QUERIES)
    if not args.collect_only:
        run_recognition(dataset, out / "city" / "queries.csv")
    return 0
