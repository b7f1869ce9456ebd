"""`perloc collect` and `perloc cutout`: panoramas into a dataset, and one panorama into views."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    UsageError,
    add_area_options,
    add_client_options,
    area_of,
    client_config_of,
    parse_floats,
    parse_size,
    parse_yaws,
    views_of,
)


def add_collect(sub) -> None:
    p = sub.add_parser("collect", help="crawl a street-view area into a dataset")
    p.add_argument("--seed", action="append", metavar="LAT,LNG|PANO_ID",
                   help="where to start (repeatable)")
    add_area_options(p)
    p.add_argument("--history", action="store_true", help="follow temporal links too")
    p.add_argument("--date-from", metavar="YYYY[-MM]")
    p.add_argument("--date-to", metavar="YYYY[-MM]")
    p.add_argument("--max-panoramas", type=int)
    p.add_argument("--zoom", type=int, help="zoom level to download (default 3)")
    p.add_argument("--official-only", action="store_true", help="skip third-party panoramas")
    p.add_argument("--search-radius", type=float, default=50.0,
                   help="metres a position seed's panorama may be away")
    p.add_argument("--panoramas-in-flight", type=int, default=8)
    add_client_options(p)
    p.add_argument("--yaws", type=parse_yaws, metavar="N|LIST",
                   help="number of evenly spaced yaws, or a list of compass yaws (default 12)")
    p.add_argument("--pitches", type=parse_floats, metavar="LIST", help="default 4,28")
    p.add_argument("--fov", type=float, help="degrees (default 90)")
    p.add_argument("--size", type=parse_size, metavar="WxH", help="default 1024x768")
    p.add_argument("--depth", action="store_true", help="also write pixel-aligned view depth")
    p.add_argument("--depth-dtype", choices=("float16", "float32"), default="float16")
    p.add_argument("--no-views", action="store_true", help="panoramas only, no cut-outs")
    p.add_argument("--resume", metavar="DIR", help="continue the crawl in DIR")
    p.add_argument("--check", action="store_true",
                   help="one search, metadata and tile request to the service (or --base): "
                        "is the protocol still the one perloc speaks? Run it first")
    p.add_argument("--from-folder", metavar="DIR", help="build from your own panoramas")
    p.add_argument("--positions", metavar="CSV", help="with --from-folder: positions file")
    p.add_argument("-o", "--output", help="output folder")
    p.set_defaults(func=_cmd_collect)


def _cmd_collect(args: argparse.Namespace) -> int:
    from perloc.collect.crawler import CrawlConfig, crawl, resume

    if args.check:
        from perloc.collect.check import DEFAULT_SEED, check_service

        lat, lng = DEFAULT_SEED
        if args.seed:
            try:
                lat, lng = (float(v) for v in args.seed[0].split(","))
            except ValueError:
                raise UsageError(f"--seed {args.seed[0]}: --check needs LAT,LNG") from None
        report = check_service(client_config_of(args), lat, lng, args.search_radius)
        print(report.text())
        return report.exit_code
    if args.resume:
        summary = resume(args.resume, client_config_of(args))
        print(summary)
        return 0
    if args.from_folder:
        from perloc.collect.local import collect_folder

        if not args.output:
            raise UsageError("--from-folder needs -o OUT")
        print(collect_folder(args.from_folder, args.output, positions=args.positions,
                             views=views_of(args)))
        return 0
    if not args.output:
        raise UsageError("give -o OUT for a new crawl (or --resume DIR)")
    if not args.seed:
        raise UsageError("give at least one --seed LAT,LNG or --seed PANO_ID")
    config = CrawlConfig(
        seeds=args.seed, area=area_of(args), history=args.history, date_from=args.date_from,
        date_to=args.date_to, max_panoramas=args.max_panoramas,
        official_only=args.official_only, panoramas_in_flight=args.panoramas_in_flight,
        search_radius=args.search_radius, views=views_of(args), client=client_config_of(args),
        **({"zoom": args.zoom} if args.zoom is not None else {}),  # else CrawlConfig's
    )
    print(crawl(config, args.output))
    return 0


def add_cutout(sub) -> None:
    p = sub.add_parser("cutout", help="cut perspective views (and depth) out of a panorama")
    p.add_argument("panorama", help="equirectangular panorama image (width = 2 x height)")
    p.add_argument("--heading", type=float, required=True,
                   help="compass heading of the panorama's centre column, degrees")
    p.add_argument("--depth", metavar="PAYLOAD_FILE",
                   help="Street View depth payload (as served) to cut pixel-aligned depth")
    p.add_argument("--yaw", type=parse_floats, metavar="LIST",
                   help="absolute compass yaws, e.g. 0,90,180 (default: 12 evenly spaced)")
    p.add_argument("--pitch", type=parse_floats, metavar="LIST", help="pitches (default: 4,28)")
    p.add_argument("--fov", type=float, help="horizontal field of view, degrees (default 90)")
    p.add_argument("--size", type=parse_size, metavar="WxH",
                   help="output size (default 1024x768)")
    p.add_argument("-o", "--output", required=True,
                   help="output folder (or file name when one yaw and one pitch are given)")
    p.set_defaults(func=_cmd_cutout)


def _cmd_cutout(args: argparse.Namespace) -> int:
    from perloc.collect.cutouts import write_cutouts

    paths = write_cutouts(
        args.panorama, heading=args.heading, out=args.output, depth_payload=args.depth,
        yaws=args.yaw, pitches=args.pitch,
        **{k: v for k, v in (("fov", args.fov), ("size", args.size)) if v is not None},
    )
    for p in paths:
        print(p)
    return 0
