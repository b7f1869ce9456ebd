"""`perloc build`: an area to a served model."""

from __future__ import annotations

import argparse
from pathlib import Path

from perloc.cli.common import (
    UsageError,
    add_area_options,
    add_client_options,
    area_of,
    client_config_of,
    parse_floats,
    parse_size,
    parse_yaws,
)


def add_build(sub) -> None:
    p = sub.add_parser(
        "build", help="an area, or a folder of your own images, to a served model: collect "
                      "(or positions), features, encode, train, confidence map, self-check "
                      "(resumable; reruns do what is missing)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  perloc sim build --seed 3 --blocks 1x1 -o city   # a synthetic city ...\n"
               "  perloc sim serve city --port 8765 &              # ... on loopback\n"
               "  perloc build --circle 50.08726,14.42132,80 --base http://127.0.0.1:8765 "
               "--zoom 1 --yaws 6 --pitches 8 --size 320x240 --encoding fv128 "
               "--negative-radius 25 -o mycity/\n"
               "  perloc collect --check && perloc build --box 50.086,14.418,50.089,14.424 "
               "-o prague/\n"
               "  perloc build --images walk/day --sequence -o walk/   # frames of a route\n"
               "  perloc build --images photos/ -o mine/              # EXIF GPS or @UTM@ "
               "names\n"
               "  perloc build --images pitts30k/test -o pitts/       # database/ + queries/")
    add_area_options(p)
    own = p.add_argument_group("your own images (instead of an area)")
    own.add_argument("--images", metavar="DIR",
                     help="a folder of images: frames, photos with EXIF GPS, @UTM@ names, or a "
                          "VPR folder with database/ and queries/ (its queries then check)")
    own.add_argument("--positions", metavar="CSV",
                     help="the images' positions: file and lat,lng or utm_east,utm_north or "
                          "x,y (metres or frames)")
    own.add_argument("--sequence", action="store_true",
                     help="positions are the frame numbers in the names (a route's frames)")
    own.add_argument("--step", type=float,
                     help="--sequence: frame-number step (default: the smallest gap)")
    own.add_argument("--right", type=float, metavar="R",
                     help="an answer this close is right, in the positions' units (default: "
                          "20 m in a geographic world, else 2 spacings of the positions)")
    own.add_argument("--queries", metavar="CSV",
                     help="labelled query photos (file and position) for the self-check")
    p.add_argument("--seed", action="append", metavar="LAT,LNG|PANO_ID",
                   help="where the crawl starts (default: the area's centre; repeatable)")
    p.add_argument("--no-history", action="store_true",
                   help="leave out other capture dates of each place (default: follow them)")
    p.add_argument("--max-panoramas", type=int)
    p.add_argument("--zoom", type=int, help="zoom level to download (default 2: the views "
                                             "the settings were chosen on)")
    p.add_argument("--yaws", type=parse_yaws, metavar="N|LIST",
                   help="views per panorama: number of yaws or a list (default 12)")
    p.add_argument("--pitches", type=parse_floats, metavar="LIST", help="default 8")
    p.add_argument("--size", type=parse_size, metavar="WxH", help="default 640x480")
    p.add_argument("--encoding", help="the shortlist's encoding (default: the settings' "
                                      "localization encoding)")
    p.add_argument("--settings", metavar="FILE",
                   help="frozen training settings (a perloc benchmark settings.json; default: "
                        "the benchmark's, chosen on its tuning city)")
    p.add_argument("--negative-radius", type=float, metavar="M",
                   help="hard negatives are images farther than this (default: the settings'; "
                        "with --images outside geography, 10 spacings of the positions)")
    p.add_argument("--sample-images", type=int,
                   help="images whose descriptors train the encoding (default 600)")
    p.add_argument("--photos", type=int,
                   help="tuning photos for the confidence map, cut from the panoramas or made "
                        "from the images (default 300)")
    p.add_argument("--check-photos", type=int, help="other such photos for the self-check "
                                                     "(default 100)")
    p.add_argument("--workers", type=int, help="local workers (default: cores)")
    add_client_options(p)
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.set_defaults(func=_cmd_build)


def _given(**options) -> dict:
    """The options given on the command line (the rest: the config's own defaults)."""
    return {k: v for k, v in options.items() if v is not None}


def _cmd_build(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from perloc.pipeline.build import BuildConfig, run_build
    from perloc.pipeline.steps import DEFAULT_SETTINGS, summary_text

    area = area_of(args)
    if args.images is not None:
        return _cmd_build_images(args, area)
    for flag, value in (("--positions", args.positions), ("--sequence", args.sequence or None),
                        ("--right", args.right), ("--queries", args.queries)):
        if value is not None:
            raise UsageError(f"{flag} is for a build from images: give --images DIR")
    if area is None:
        raise UsageError("give the area to build (--circle, --box or --polygon), or your own "
                         "images (--images DIR)")
    config = BuildConfig(
        area=area, seeds=tuple(args.seed or ()), client=client_config_of(args),
        history=not args.no_history, max_panoramas=args.max_panoramas,
        views=replace(BuildConfig.views, **_given(
            yaws=args.yaws, size=args.size,
            pitches=tuple(args.pitches) if args.pitches else None)),
        encoding=args.encoding, settings=args.settings or DEFAULT_SETTINGS,
        negative_radius=args.negative_radius, workers=args.workers,
        **_given(zoom=args.zoom, sample_images=args.sample_images, tuning_photos=args.photos,
                 check_photos=args.check_photos))
    record = run_build(config, args.output)
    print(summary_text(record, Path(args.output)))
    return 0


def _cmd_build_images(args: argparse.Namespace, area) -> int:
    from perloc.pipeline.build_images import ImageBuildConfig, run_image_build
    from perloc.pipeline.steps import DEFAULT_SETTINGS, summary_text

    images = Path(args.images)
    if area is not None:
        raise UsageError("give an area or --images, not both")
    if not images.is_dir():
        raise UsageError(f"--images {images}: not a folder")
    if args.sequence and args.positions:
        raise UsageError("give --positions CSV or --sequence, not both")
    for name in ("positions", "queries"):
        path = getattr(args, name)
        if path is not None and not Path(path).is_file():
            raise UsageError(f"--{name} {path}: no such file")
    if args.right is not None and not args.right > 0:
        raise UsageError(f"--right {args.right}: must be a positive distance")
    source = "sequence" if args.sequence else "csv" if args.positions else None
    config = ImageBuildConfig(
        images=images, positions=Path(args.positions) if args.positions else None,
        source=source, step=args.step, queries=Path(args.queries) if args.queries else None,
        settings=args.settings or DEFAULT_SETTINGS, right=args.right,
        negative_radius=args.negative_radius, workers=args.workers,
        **_given(encoding=args.encoding, tuning_photos=args.photos,
                 check_photos=args.check_photos))
    record = run_image_build(config, args.output)
    print(summary_text(record, Path(args.output)))
    return 0
