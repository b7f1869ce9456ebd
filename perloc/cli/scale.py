"""`perloc scale`."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    parse_size,
)


def add_scale(sub) -> None:
    p = sub.add_parser("scale", help="the whole pipeline on a city of the thesis' size, "
                                     "each stage timed with its peak memory")
    p.add_argument("-o", "--output", default="scale_output", help="output folder")
    p.add_argument("--blocks", type=lambda t: [parse_size(x) for x in t.split(",")],
                   metavar="XxY[,XxY]", help="city sizes, e.g. 3x4,8x8 (default 8x8: "
                   "about 26,000 views)")
    p.add_argument("--queries", type=int, help="query photos per city (default 2000)")
    p.add_argument("--seed", type=int, help="the city's seed (default 200)")
    p.add_argument("--workers", type=int, help="Dask workers of a LocalCluster (default 2)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler: features, "
                                       "training and p-value tables run on its workers")
    p.add_argument("--tiny", action="store_true", help="a 1x1 city: the whole path quickly")
    p.set_defaults(func=_cmd_scale)


def _cmd_scale(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from perloc.pipeline.scale import ScaleConfig, run_sizes, tiny

    config = tiny() if args.tiny else ScaleConfig()
    changes = {k: v for k, v in {"queries": args.queries, "workers": args.workers,
                                 "scheduler": args.scheduler, "seed": args.seed}.items()
               if v is not None}
    config = replace(config, **changes)
    sizes = args.blocks or [config.blocks]
    for blocks in sizes:
        replace(config, blocks=blocks).validate()
    print(run_sizes(config, sizes, args.output), end="")
    return 0
