"""`perloc train` and `perloc query`."""

from __future__ import annotations

import argparse

from perloc.cli.common import (
    UsageError,
    calibration_names,
    loss_names,
    parse_floats,
)


def add_train(sub) -> None:
    p = sub.add_parser("train", help="train per-location classifiers on an encoding")
    p.add_argument("dataset", metavar="DATASET_OR_ENCODING")
    p.add_argument("--encoding", help="encoding name under DATASET/encodings (e.g. fv128)")
    p.add_argument("-o", "--output", help="model folder (default DATASET/models/ENCODING)")
    from perloc.learn.train import TrainConfig

    defaults = TrainConfig()  # one set of defaults, the library's
    p.add_argument("--C1", type=float, default=defaults.C1, help="weight of the positives' loss")
    p.add_argument("--C2", type=float, default=defaults.C2, help="weight of the negatives' loss")
    p.add_argument("--loss", default=defaults.loss, choices=loss_names())
    p.add_argument("--negative-radius", type=float, default=defaults.negatives.radius, metavar="M")
    p.add_argument("--negatives", type=int, default=defaults.negatives.count,
                   help="hard negatives per image")
    p.add_argument("--positives", action=argparse.BooleanOptionalAction, default=None,
                   help="verified extra positives (default: for BOW only)")
    p.add_argument("--positive-radius", type=float, default=defaults.positives.radius,
                   metavar="M")
    p.add_argument("--min-matches", type=int, default=defaults.positives.min_matches)
    p.add_argument("--no-pvalue", action="store_true", help="skip the p-value tables")
    p.add_argument("--pvalue-k", type=int, default=defaults.pvalue_k,
                   help="negative scores kept per image")
    p.add_argument("--pvalue-all", action="store_true",
                   help="calibrate on all other images (the paper), not only far ones")
    p.add_argument("--calibration", choices=calibration_names(),
                   help="default at query time (pvalue for BOW, wnorm otherwise)")
    p.add_argument("--positions", metavar="CSV", help="image positions (file, x/y or lat/lng)")
    p.add_argument("--tune", action="store_true", help="choose C1, C2 by recall@1")
    p.add_argument("--tune-queries", metavar="CSV",
                   help="held-out query positions; their encodings from 'encode --queries'")
    p.add_argument("--grid-C1", type=parse_floats, default=[0.1, 1.0, 10.0])
    p.add_argument("--grid-C2", type=parse_floats, default=[0.01, 0.1, 1.0])
    p.add_argument("--threshold", type=float, default=20.0, help="metres for a correct match")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, help="local Dask workers (default: cores)")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from perloc.features.encoding_folder import Encoding
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.positives import PositiveConfig
    from perloc.learn.train import TrainConfig, train

    encoding = Encoding.resolve(args.dataset, args.encoding)
    config = TrainConfig(
        C1=args.C1, C2=args.C2, loss=args.loss,
        negatives=NegativeConfig(radius=args.negative_radius, count=args.negatives),
        positives=PositiveConfig(radius=args.positive_radius, min_matches=args.min_matches),
        use_positives=args.positives, pvalue=not args.no_pvalue, pvalue_k=args.pvalue_k,
        pvalue_all=args.pvalue_all, calibration=args.calibration).validate()
    select = None
    if args.tune:
        from perloc.evaluate.tune import grid_search

        if not args.tune_queries:
            raise UsageError("--tune needs --tune-queries CSV (held-out queries with positions)")
        select = grid_search(encoding.load_queries(args.tune_queries), args.threshold,
                             (tuple(args.grid_C1), tuple(args.grid_C2)))
    out = train(encoding, args.output, config, positions_csv=args.positions,
                scheduler=args.scheduler, n_workers=args.workers, select=select)
    import json

    manifest = json.loads((out / "manifest.json").read_text())
    p = manifest["parameters"]
    print(f"model -> {out}  (C1={p['C1']:g}, C2={p['C2']:g}, {p['loss']}, calibration "
          f"{p['calibration']}, {manifest['bytes_per_image']:.0f} bytes per image)")
    return 0


def add_query(sub) -> None:
    p = sub.add_parser("query", help="rank the database places for query photos")
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--top", type=int, default=10)
    p.add_argument("--calibration", choices=calibration_names())
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_query)


def _cmd_query(args: argparse.Namespace) -> int:
    import json

    from perloc.learn.query import format_matches, query_images

    results = query_images(args.model, args.images, top=args.top, calibration=args.calibration)
    if args.json:
        print(json.dumps([{"query": str(path), "matches": [m.to_json() for m in matches]}
                          for path, matches in zip(args.images, results, strict=True)],
                         indent=1))
    else:
        for path, matches in zip(args.images, results, strict=True):
            print(format_matches(path, matches))
    return 0
