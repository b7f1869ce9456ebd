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
        "build", help="an area to a served model: collect, features, encode, train, "
                      "confidence map, self-check (resumable; reruns do what is missing)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  perloc sim build --seed 3 --blocks 1x1 -o city   # a synthetic city ...\n"
               "  perloc sim serve city --port 8765 &              # ... on loopback\n"
               "  perloc build --circle 50.08726,14.42132,80 --base http://127.0.0.1:8765 "
               "--zoom 1 --yaws 6 --pitches 8 --size 320x240 --encoding fv128 "
               "--negative-radius 25 -o mycity/\n"
               "  perloc collect --check && perloc build --box 50.086,14.418,50.089,14.424 "
               "-o prague/")
    add_area_options(p)
    p.add_argument("--seed", action="append", metavar="LAT,LNG|PANO_ID",
                   help="where the crawl starts (default: the area's centre; repeatable)")
    p.add_argument("--no-history", action="store_true",
                   help="leave out other capture dates of each place (default: follow them)")
    p.add_argument("--max-panoramas", type=int)
    p.add_argument("--zoom", type=int, default=3, help="zoom level to download (default 3)")
    p.add_argument("--yaws", type=parse_yaws, metavar="N|LIST", default=12,
                   help="views per panorama: number of yaws or a list (default 12)")
    p.add_argument("--pitches", type=parse_floats, metavar="LIST", default=[4.0, 28.0],
                   help="default 4,28")
    p.add_argument("--size", type=parse_size, default=(1024, 768), metavar="WxH")
    p.add_argument("--encoding", help="the shortlist's encoding (default: the settings' "
                                      "localization encoding)")
    p.add_argument("--settings", metavar="FILE",
                   help="frozen training settings (a perloc benchmark settings.json; default: "
                        "the benchmark's, chosen on its tuning city)")
    p.add_argument("--negative-radius", type=float, metavar="M",
                   help="hard negatives are images farther than this (default: the settings')")
    p.add_argument("--sample-images", type=int, default=5000,
                   help="images whose descriptors train the encoding")
    p.add_argument("--photos", type=int, default=600,
                   help="tuning photos cut from the panoramas for the confidence map")
    p.add_argument("--check-photos", type=int, default=100,
                   help="other such photos for the self-check")
    p.add_argument("--workers", type=int, help="local workers (default: cores)")
    add_client_options(p)
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.set_defaults(func=_cmd_build)


def _cmd_build(args: argparse.Namespace) -> int:
    from perloc.collect.dataset import ViewConfig
    from perloc.pipeline.build import DEFAULT_SETTINGS, BuildConfig, run_build, summary_text

    area = area_of(args)
    if area is None:
        raise UsageError("give the area to build: --circle, --box or --polygon")
    config = BuildConfig(
        area=area, seeds=tuple(args.seed or ()), client=client_config_of(args),
        history=not args.no_history, zoom=args.zoom, max_panoramas=args.max_panoramas,
        views=ViewConfig(yaws=args.yaws, pitches=tuple(args.pitches), size=args.size,
                         depth=True),
        encoding=args.encoding, settings=args.settings or DEFAULT_SETTINGS,
        negative_radius=args.negative_radius, sample_images=args.sample_images,
        tuning_photos=args.photos, check_photos=args.check_photos, workers=args.workers)
    record = run_build(config, args.output)
    print(summary_text(record, Path(args.output)))
    return 0
