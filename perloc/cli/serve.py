"""`perloc serve`: a page and a JSON API for a model."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from perloc.cli.common import (
    UsageError,
)


def add_serve(sub) -> None:
    p = sub.add_parser("serve", help="a web page and JSON API that localize photos with a "
                                     "model, loaded once")
    p.add_argument("model", help="a trained model folder")
    p.add_argument("--dataset", help="the dataset of its images (default: recorded)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int,
                   help="processes answering, each one photo at a time (default: one per core)")
    p.add_argument("--threads", type=int, default=1,
                   help="compute threads per worker (default 1: the workers use the cores)")
    p.add_argument("--token", help="require 'Authorization: Bearer TOKEN' on the API")
    p.add_argument("--max-upload-mb", type=float, default=20.0)
    p.add_argument("--max-pixels", type=int, default=50_000_000)
    p.add_argument("--top", type=int, default=10, help="database views in each answer")
    p.add_argument("--streets", metavar="GEOJSON",
                   help="street lines for the map (default: the synthetic city's)")
    p.set_defaults(func=_cmd_serve)


def _cmd_serve(args: argparse.Namespace) -> int:
    from perloc.app.server import ServeConfig, serve

    if not (Path(args.model) / "manifest.json").is_file():
        raise UsageError(f"{args.model}: not a trained model folder (no manifest.json)")
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise UsageError(f"--workers {args.workers}: at least 1")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads}: at least 1")
    config = ServeConfig(model=str(Path(args.model).resolve()), dataset=args.dataset,
                         max_upload_mb=args.max_upload_mb, max_pixels=args.max_pixels,
                         token=args.token, top=args.top, streets=args.streets,
                         threads=args.threads)
    print(f"perloc serve: {args.model} at http://{args.host}:{args.port}/ "
          f"({workers} worker{'s' if workers > 1 else ''}; Ctrl-C to stop)", flush=True)
    serve(config, args.host, args.port, workers)
    return 0
