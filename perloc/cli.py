"""The ``perloc`` command: a thin layer over the library's pipeline steps.

Every user error becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from perloc import __version__
from perloc.errors import PerlocError


class UsageError(PerlocError):
    """Bad command-line arguments."""


class _Parser(argparse.ArgumentParser):
    """argparse, but errors are one line (no usage dump) with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


def _float_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of numbers: {text!r}"
        ) from None


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must be WIDTHxHEIGHT, e.g. 1024x768: {text!r}"
        ) from None
    if w <= 0 or h <= 0 or w > 16384 or h > 16384:
        raise argparse.ArgumentTypeError(f"size {text!r}: sides must be in 1..16384")
    return w, h


def _cmd_cutout(args: argparse.Namespace) -> int:
    from perloc.collect.cutouts import write_cutouts

    paths = write_cutouts(
        args.panorama, heading=args.heading, out=args.output, depth_payload=args.depth,
        yaws=args.yaw, pitches=args.pitch, fov=args.fov, size=args.size,
    )
    for p in paths:
        print(p)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from perloc.demo import run_demo

    run_demo(Path(args.output))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="perloc", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"perloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("cutout", help="cut perspective views (and depth) out of a panorama")
    p.add_argument("panorama", help="equirectangular panorama image (width = 2 x height)")
    p.add_argument("--heading", type=float, required=True,
                   help="compass heading of the panorama's centre column, degrees")
    p.add_argument("--depth", metavar="PAYLOAD_FILE",
                   help="Street View depth payload (as served) to cut pixel-aligned depth")
    p.add_argument("--yaw", type=_float_list, metavar="LIST",
                   help="absolute compass yaws, e.g. 0,90,180 (default: 12 evenly spaced)")
    p.add_argument("--pitch", type=_float_list, metavar="LIST", help="pitches (default: 4,28)")
    p.add_argument("--fov", type=float, default=90.0, help="horizontal field of view, degrees")
    p.add_argument("--size", type=_size, default=(1024, 768), metavar="WxH",
                   help="output size (default 1024x768)")
    p.add_argument("-o", "--output", required=True,
                   help="output folder (or file name when one yaw and one pitch are given)")
    p.set_defaults(func=_cmd_cutout)

    p = sub.add_parser("demo", help="run the main job on the built-in synthetic world")
    p.add_argument("-o", "--output", default="demo_output", help="output folder")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except PerlocError as exc:
        print(f"perloc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("perloc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
