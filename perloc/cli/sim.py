"""`perloc sim build` and `perloc sim serve`: the synthetic world."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    Parser,
    UsageError,
    parse_blocks,
)


def add_sim(sub) -> None:
    p = sub.add_parser("sim", help="the built-in synthetic city and its street-view server")
    simsub = p.add_subparsers(dest="sim_command", required=True, parser_class=Parser)
    b = simsub.add_parser("build", help="write a city's definition, ground truth and queries")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--blocks", type=parse_blocks, default=(3, 3), metavar="WxH")
    b.add_argument("--queries", type=int, default=0, help="number of query photos to render")
    b.add_argument("-o", "--output", required=True, help="output folder")
    b.set_defaults(func=_cmd_sim_build)
    s = simsub.add_parser("serve", help="serve a city over the Street View protocol on loopback")
    s.add_argument("city", metavar="DIR_OR_SEED", help="a folder from 'sim build', or a seed")
    s.add_argument("--port", type=int, default=8765)
    s.add_argument("--render-workers", type=int, default=0, metavar="N",
                   help="render panoramas in N processes (default 0: in the server's own)")
    s.add_argument("--latency", type=float, default=0.0, help="seconds added to each reply")
    s.add_argument("--jitter", type=float, default=0.0, help="random extra latency, seconds")
    s.add_argument("--error-rate", type=float, default=0.0, help="share of 5xx replies")
    s.add_argument("--drop-rate", type=float, default=0.0, help="share of dropped connections")
    s.add_argument("--truncate-rate", type=float, default=0.0, help="share of truncated bodies")
    s.add_argument("--rate-429", type=float, default=0.0, help="share of HTTP 429 replies")
    s.add_argument("--pushback-rps", type=float, default=0.0,
                   help="captcha page above this many requests per second (0: off)")
    s.add_argument("--protocol", choices=("current", "old"), default="current",
                   help="answer today's request formats (default) or only the old ones")
    s.set_defaults(func=_cmd_sim_serve)


def _cmd_sim_build(args: argparse.Namespace) -> int:
    from perloc.sim.build import build_city
    from perloc.sim.city import CityConfig

    city = build_city(CityConfig(seed=args.seed, blocks=args.blocks), args.output,
                      n_queries=args.queries)
    print(f"city: {len(city.nodes)} panoramas in {len(city.config.captures)} captures, "
          f"{args.blocks[0]}x{args.blocks[1]} blocks, written to {args.output}")
    return 0


def _cmd_sim_serve(args: argparse.Namespace) -> int:
    from perloc.sim.build import load_city
    from perloc.sim.server import FaultConfig, StreetViewServer

    city, folder = load_city(args.city)
    faults = FaultConfig(latency=args.latency, latency_jitter=args.jitter,
                         error_rate=args.error_rate, drop_rate=args.drop_rate,
                         truncate_rate=args.truncate_rate, rate_429=args.rate_429,
                         pushback_rps=args.pushback_rps)
    try:
        server = StreetViewServer(city, port=args.port, faults=faults,
                                  cache_dir=(folder / "cache") if folder else None,
                                  render_workers=args.render_workers, protocol=args.protocol)
    except OSError as exc:
        raise UsageError(f"--port {args.port}: cannot listen ({exc.strerror})") from None
    print(f"serving {len(city.nodes)} panoramas at {server.url} (Ctrl-C to stop)", flush=True)
    try:
        server.serve_forever()
    finally:
        server.httpd.server_close()
    return 0
