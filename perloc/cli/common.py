"""What the commands share: argument types, option groups, the one-line usage error."""

from __future__ import annotations

import argparse
from dataclasses import replace

from perloc.errors import PerlocError


class UsageError(PerlocError):
    """Bad command-line arguments."""


class Parser(argparse.ArgumentParser):
    """argparse, but errors are one line (no usage dump) with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


def parse_floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of numbers: {text!r}"
        ) from None


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must be WIDTHxHEIGHT, e.g. 1024x768: {text!r}"
        ) from None
    if w <= 0 or h <= 0 or w > 16384 or h > 16384:
        raise argparse.ArgumentTypeError(f"size {text!r}: sides must be in 1..16384")
    return w, h


def parse_yaws(text: str) -> int | tuple[float, ...]:
    if "," not in text and text.strip().isdigit():
        if int(text) < 1:
            raise argparse.ArgumentTypeError(f"{text!r}: need at least one yaw")
        return int(text)
    return tuple(parse_floats(text))


def parse_blocks(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"blocks must be WxH, e.g. 3x3: {text!r}") from None
    if not (1 <= w <= 50 and 1 <= h <= 50):
        raise argparse.ArgumentTypeError(f"blocks {text!r}: each side must be in 1..50")
    return w, h


def area_of(args: argparse.Namespace):
    from perloc.collect.area import Box, Circle, Polygon

    given = [a for a in (args.circle, args.box, args.polygon) if a is not None]
    if len(given) > 1:
        raise UsageError("give one area of interest: --circle, --box or --polygon")
    if args.circle is not None:
        if len(args.circle) != 3:
            raise UsageError(f"--circle {args.circle}: expected LAT,LNG,RADIUS_M")
        return Circle(*args.circle)
    if args.box is not None:
        if len(args.box) != 4:
            raise UsageError(f"--box {args.box}: expected SOUTH,WEST,NORTH,EAST")
        return Box(*args.box)
    if args.polygon is not None:
        return Polygon.from_geojson(args.polygon)
    return None


def add_area_options(p) -> None:
    p.add_argument("--circle", type=parse_floats, metavar="LAT,LNG,RADIUS_M")
    p.add_argument("--box", type=parse_floats, metavar="SOUTH,WEST,NORTH,EAST")
    p.add_argument("--polygon", metavar="GEOJSON", help="area of interest as a GeoJSON file")


def client_config_of(args: argparse.Namespace):
    from perloc.collect.client import ClientConfig

    kw = {"max_requests": args.max_requests, "timeout": args.timeout, "retries": args.retries,
          "max_pause": args.max_pause}
    if args.max_rate is not None:
        kw["max_rate"] = args.max_rate or None  # 0: no cap
    if args.user_agent:
        kw["user_agent"] = args.user_agent
    return ClientConfig.for_base(args.base, **kw) if args.base else ClientConfig(**kw)


def add_client_options(p) -> None:
    """How perloc talks to the service (collect and build)."""
    p.add_argument("--max-requests", type=int, default=16, help="HTTP requests in flight")
    p.add_argument("--max-rate", type=float,
                   help="requests per second at most (default 5 against a remote service, "
                        "no cap on loopback; 0: no cap; raise it at your own risk)")
    p.add_argument("--max-pause", type=float, default=600.0,
                   help="seconds a block (403, captcha, consent page) may last before the "
                        "crawl stops with its queue kept (default 600)")
    p.add_argument("--user-agent", help="the User-Agent header (default: perloc's own, in "
                                        "the 'compatible' form)")
    p.add_argument("--timeout", type=float, default=20.0)
    p.add_argument("--retries", type=int, default=8)
    p.add_argument("--base", metavar="URL",
                   help="one base URL for every endpoint (e.g. perloc sim serve)")


def views_of(args: argparse.Namespace):
    from perloc.collect.dataset import ViewConfig

    if args.fov is not None and not 0 < args.fov < 180:
        raise UsageError(f"--fov {args.fov}: must be in (0, 180)")
    given = {k: v for k, v in (("yaws", args.yaws), ("fov", args.fov), ("size", args.size),
                               ("pitches", tuple(args.pitches) if args.pitches else None))
             if v is not None}  # the rest: ViewConfig's own (the thesis' views)
    return ViewConfig(**given, depth=args.depth, depth_dtype=args.depth_dtype,
                      enabled=not args.no_views)


def localizer_of(args: argparse.Namespace, confidence: bool | None = None):
    from perloc.localize.config import LocalizeConfig
    from perloc.localize.localizer import Localizer

    # the options left unset keep LocalizeConfig's defaults: it is their one owner
    given = {"shortlist": args.shortlist, "calibration": args.calibration,
             "precision": getattr(args, "precision", None),
             "dense_candidates": getattr(args, "dense_candidates", None),
             "dense_refine": getattr(args, "dense_refine", None)}
    default = LocalizeConfig()
    config = replace(default, **{k: v for k, v in given.items() if v is not None},
                     match=(replace(default.match, ratio=args.ratio) if args.ratio is not None
                            else default.match),
                     pose=replace(default.pose, fov=args.fov)).validate()
    return Localizer(args.model, config, dataset=args.dataset, confidence=confidence)


def add_matches_options(p, photos: str = "the photos") -> None:
    p.add_argument("--matches", metavar="MATCHES.h5",
                   help=f"verify {photos} with the matches an hloc matcher wrote (its "
                        "matches.h5, from the pairs of 'perloc export --format hloc "
                        "--shortlist') instead of perloc's own; needs --match-features "
                        "(docs/exchange.md). The probability is the confidence map's: fit it "
                        "with the same matches ('perloc fit-confidence MODEL TUNING.csv "
                        "--matches ...') for its precision to hold")
    p.add_argument("--match-features", metavar="FEATURES.h5",
                   help="the features.h5 those matches index (perloc's export, or hloc's "
                        "own extractor's)")


def correspondences_of(args: argparse.Namespace, photos: list[str]):
    """The hloc matches of ``--matches``/``--match-features`` (None without them), checked
    for every photo before any is localized."""
    if bool(args.matches) != bool(args.match_features):
        raise UsageError("--matches and --match-features go together: hloc's matches.h5 and "
                         "the features.h5 its indices count")
    if not args.matches:
        return None
    from perloc.exchange.hloc import HlocMatches

    source = HlocMatches(args.matches, args.match_features)
    for photo in photos:
        if source.name_of(photo) is None:
            raise UsageError(f"{args.match_features}: no keypoints of photo {photo} (its name "
                             "there is a tail of its path, as hloc's image folder lists it)")
        if not source.pairs_of(photo):
            raise UsageError(f"{args.matches}: no pair of photo {photo} (was it matched from "
                             "the pairs.txt of 'perloc export --shortlist'?)")
    return source


def add_localize_options(p) -> None:
    p.add_argument("--shortlist", type=int, metavar="K",
                   help="database views verified (default 30)")
    p.add_argument("--calibration", choices=calibration_names(),
                   help="the shortlist's calibration (default: the model's)")
    p.add_argument("--fov", type=float, metavar="DEG",
                   help="the photos' horizontal field of view (default: estimated)")
    p.add_argument("--ratio", type=float, help="Lowe's ratio test (default 0.85)")
    p.add_argument("--dense-candidates", type=int, metavar="N",
                   help="verify the first N shortlisted views with dense grid matches, the "
                        "others with rootSIFT (default: all 30, chosen on real night and "
                        "viewpoint-change frames, docs/localize.md; 0: rootSIFT only)")
    from perloc.localize.config import LocalizeConfig

    p.add_argument("--dense-refine", type=int, metavar="N",
                   help="match the dense candidates with a quarter of the photo's grid first, "
                        "then only the N most matched with all of it (default "
                        f"{LocalizeConfig().dense_refine}; 0: every one with all of it)")
    p.add_argument("--dataset", help="the dataset with the features and depth (default: the "
                                     "model's own)")
    p.add_argument("--workers", type=int, default=0,
                   help="Dask worker processes (default 0: in this process)")


def calibration_names() -> list[str]:
    from perloc.learn.calibration import CALIBRATIONS

    return list(CALIBRATIONS)


def loss_names() -> list[str]:
    from perloc.learn.svm import LOSSES

    return list(LOSSES)


def encoder_names() -> list[str]:
    from perloc.features.methods import ENCODERS

    return list(ENCODERS)
