"""`perloc synthesize`: a dataset with virtual views."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    UsageError,
    parse_size,
)
from perloc.errors import ConfigError


def add_synthesize(sub) -> None:
    p = sub.add_parser("synthesize", help="a new dataset with views synthesized at virtual "
                                          "positions from the panoramas' depth (24/7)")
    p.add_argument("dataset", help="a perloc dataset with depth models (perloc collect)")
    p.add_argument("output", help="the new dataset: the source's views and the synthesized")
    p.add_argument("--grid", type=float, metavar="M", help="metres between virtual "
                                                           "positions (default 5)")
    p.add_argument("--radius", type=float, metavar="M",
                   help="how far from the panoramas they go (default 20)")
    p.add_argument("--yaws", type=int, metavar="N", help="views per position (default 12)")
    p.add_argument("--pitch", type=float, metavar="DEG", help="default 12")
    p.add_argument("--fov", type=float, metavar="DEG", help="default 60")
    p.add_argument("--size", type=parse_size, metavar="WxH", help="default 640x480")
    p.add_argument("--min-valid", type=float, metavar="SHARE",
                   help="keep a view with at least this share of valid pixels (default 0.5)")
    p.add_argument("--overwrite", action="store_true",
                   help="synthesize every view again (other settings in the same folder)")
    p.set_defaults(func=_cmd_synthesize)


def _cmd_synthesize(args: argparse.Namespace) -> int:
    from perloc.collect.synthesis import SynthesisConfig
    from perloc.collect.synthesize import main as synthesize

    flags = {"grid": "--grid", "radius": "--radius", "yaws": "--yaws", "pitch": "--pitch",
             "fov": "--fov", "size": "--size", "min_valid": "--min-valid"}
    given = {k: getattr(args, k) for k in flags if getattr(args, k) is not None}
    try:
        config = SynthesisConfig(**given)
    except ConfigError as exc:
        raise UsageError(f"{flags.get(exc.field, exc.field)} {exc.value}: {exc.reason}") from None
    print(synthesize(config, args.dataset, args.output, overwrite=args.overwrite))
    return 0
