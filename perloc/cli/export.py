"""`perloc export`: a dataset for VPR-methods-evaluation or hloc."""

from __future__ import annotations

import argparse
from pathlib import Path

from perloc.cli.common import (
    UsageError,
)


def add_export(sub) -> None:
    p = sub.add_parser(
        "export", help="a dataset for VPR-methods-evaluation (folders with @UTM@ names) or "
                       "hloc (features.h5, pairs from perloc's shortlist)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  perloc export city/ --format vme vme/ --queries queries.csv\n"
               "  perloc export city/ --format hloc hloc/ --queries queries.csv "
               "--shortlist city/models/fv128 --top 20")
    p.add_argument("dataset")
    p.add_argument("--format", choices=("vme", "hloc"), required=True)
    p.add_argument("output", help="output folder")
    p.add_argument("--queries", metavar="CSV", help="query photos (file, lat, lng)")
    p.add_argument("--shortlist", metavar="MODEL",
                   help="hloc: a pairs file of each query's top K in this model's ranking")
    p.add_argument("--top", type=int, default=20, help="pairs per query (default 20)")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    if args.format == "vme":
        from perloc.exchange.vme import export_vme

        if args.shortlist:
            raise UsageError("--shortlist is for --format hloc (VME ranks by itself)")
        s = export_vme(args.dataset, args.output, args.queries)
        out = Path(args.output)
        print(f"VME folders: {s['database']} database views -> {out / 'database'}"
              + (f", {s['queries']} queries -> {out / 'queries'}" if s["queries"] else ""))
        print(f"then: python main.py --database_folder {out / 'database'} --queries_folder "
              f"{out / 'queries'} --save_descriptors ...   (in VPR-methods-evaluation)")
        return 0
    from perloc.exchange.hloc import export_hloc

    s = export_hloc(args.dataset, args.output, args.queries, args.shortlist, args.top,
                    progress=True)
    print(f"hloc files: {s['database']} database views and {s['queries']} queries in "
          f"{Path(args.output) / 'features.h5'}"
          + (f", {s['pairs']} pairs in {Path(args.output) / 'pairs.txt'}" if s["pairs"] else ""))
    return 0
