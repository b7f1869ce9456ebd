"""`perloc benchmark`."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    parse_floats,
    parse_size,
)


def add_benchmark(sub) -> None:
    p = sub.add_parser("benchmark", help="every method on test cities, settings chosen on a "
                                         "tuning city, with intervals and McNemar tests")
    p.add_argument("-o", "--output", default="benchmark_output", help="output folder")
    p.add_argument("--tuning-seed", type=int, help="the city the settings are chosen on")
    p.add_argument("--seeds", type=parse_floats, help="test cities, e.g. 1,2,3")
    p.add_argument("--blocks", type=parse_size, metavar="XxY", help="city size in blocks, e.g. 2x2")
    p.add_argument("--queries", type=int, help="query photos per test city (default 480)")
    p.add_argument("--nordland", metavar="DIR",
                   help="real data: a folder with Nordland's summer/ and winter/ frames")
    p.add_argument("--gardens-point", metavar="DIR",
                   help="real data: Gardens Point Walking's folder (day_right/, day_left/, "
                        "night_right/): its night and viewpoint worlds, localized")
    p.add_argument("--imported", metavar="DIR", action="append",
                   help="an imported world (world.json, database/, queries/ and their CSVs); "
                        "repeatable")
    p.add_argument("--encodings", metavar="A,B,...",
                   help="the encodings compared (default bow10k,fv128,densevlad4096,"
                        "fv128+densevlad4096)")
    p.add_argument("--localize-encoding", metavar="NAME",
                   help="the shortlist's encoding for localization (default auto: the best "
                        "on the tuning city)")
    p.add_argument("--settings", metavar="FILE",
                   help="settings frozen by an earlier run on the same tuning city (its "
                        "settings.json): used instead of choosing them again")
    p.add_argument("--no-localize", action="store_true",
                   help="leave out the localization step (verification, confidence)")
    p.add_argument("--tiny", action="store_true",
                   help="two 1x1 cities with few queries: the whole path in minutes")
    p.set_defaults(func=_cmd_benchmark)


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from perloc.pipeline.benchmark import BenchmarkConfig, run_benchmark, tiny

    config = tiny() if args.tiny else BenchmarkConfig()
    changes = {k: v for k, v in {
        "tuning_seed": args.tuning_seed,
        "test_seeds": tuple(int(s) for s in args.seeds) if args.seeds else None,
        "blocks": args.blocks, "queries": args.queries, "nordland": args.nordland,
        "gardens_point": args.gardens_point,
        "imported": tuple(args.imported) if args.imported else None,
        "encodings": tuple(args.encodings.split(",")) if args.encodings else None,
        "localize_encoding": False if args.no_localize else args.localize_encoding,
        "settings": args.settings,
    }.items() if v is not None}
    if changes.get("localize_encoding") is False:
        changes["localize_encoding"] = None
    summary = run_benchmark(replace(config, **changes), args.output)
    print(summary["markdown"], end="")
    return 0
