"""`perloc features` and `perloc encode`."""

from __future__ import annotations

import argparse
from pathlib import Path

from perloc.cli.common import (
    UsageError,
    encoder_names,
)


def add_features(sub) -> None:
    p = sub.add_parser("features", help="extract rootSIFT features of a dataset's images")
    p.add_argument("dataset", help="a perloc dataset, or a folder of images")
    p.add_argument("--csv", help="list of images (column 'file') instead of all in the folder")
    p.add_argument("-o", "--output", help="HDF5 file (default DATASET/features.h5)")
    p.add_argument("--dense", action="store_true", help="dense SIFT on a grid")
    # rootSIFT's settings; their defaults are perloc.features.sift.SiftConfig's, read there
    for flag, what in (("--max-side", "longer side images are resized to (1024)"),
                       ("--max-keypoints", "strongest keypoints kept (3000)"),
                       ("--dense-step", "the --dense grid's step (4)"),
                       ("--upscale-small", "upscale images whose longer side is below this "
                                           "(0: never)")):
        p.add_argument(flag, type=int, help=what)
    p.add_argument("--grids", action="store_true",
                   help="instead of the features: the dense grids perloc localize verifies "
                        "with (DATASET/dense.h5), made once rather than for each photo")
    p.add_argument("--raw", action="store_true", help="plain SIFT instead of rootSIFT")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, help="local Dask workers (default: cores)")
    p.set_defaults(func=_cmd_features)


def _cmd_features(args: argparse.Namespace) -> int:
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.sift import SiftConfig
    from perloc.layout import DENSE_GRIDS, FEATURES
    from perloc.localize import LocalizeConfig

    root, names = list_images(args.dataset, args.csv)
    if args.grids:
        config = LocalizeConfig().dense
    else:
        given = {"max_side": args.max_side, "max_keypoints": args.max_keypoints,
                 "dense_step": args.dense_step, "upscale_small": args.upscale_small}
        config = SiftConfig(root=not args.raw, dense=args.dense,
                            **{k: v for k, v in given.items() if v is not None})
    default = DENSE_GRIDS if args.grids else FEATURES
    out = Path(args.output) if args.output else Path(args.dataset) / default
    print(extract_features(root, names, out, config, scheduler=args.scheduler,
                           n_workers=args.workers))
    return 0


def add_encode(sub) -> None:
    p = sub.add_parser("encode", help="fit BOW, Fisher vectors or DenseVLAD and encode images")
    p.add_argument("dataset")
    p.add_argument("--method", default="bow",
                   help=f"one of {', '.join(k for k in encoder_names() if k != 'import')}, or a "
                        "preset: bow100k, fv128, ...")
    p.add_argument("--words", type=int, help="vocabulary size for bow")
    p.add_argument("--dim", type=int, help="final dimension for fv, densevlad, densefv")
    p.add_argument("--sample-images", type=int,
                   help="database images whose descriptors train the models (default 600)")
    p.add_argument("--queries", metavar="FOLDER",
                   help="encode query images with the model (with --import: the query "
                        "images FILE describes)")
    p.add_argument("--import", dest="import_file", metavar="FILE",
                   help="global descriptors from elsewhere (.npy with --names, or .h5)")
    p.add_argument("--names", metavar="FILE", help="image names of an imported .npy")
    p.add_argument("--name", help="name of the imported encoding")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler (densevlad, densefv: they read pixels)")
    p.add_argument("--workers", type=int,
                   help="local Dask workers of densevlad, densefv (default: cores; 0: none)")
    p.set_defaults(func=_cmd_encode)


def _cmd_encode(args: argparse.Namespace) -> int:
    from perloc.features.encode import (
        encode_dataset,
        encode_queries,
        import_descriptors,
        import_query_descriptors,
    )
    from perloc.features.encoding_folder import Encoding
    from perloc.features.methods import parse_method

    if args.import_file and args.queries:
        encoding = Encoding.of(args.dataset, args.name or "imported")
        out = import_query_descriptors(encoding, args.queries, args.import_file, args.names)
        print(f"imported query descriptors -> {out}")
        return 0
    if args.import_file:
        out = import_descriptors(args.dataset, args.import_file, args.names,
                                 name=args.name or "imported")
        print(f"imported descriptors -> {out}")
        return 0
    method = parse_method(args.method, args.words, args.dim)
    encoding = Encoding.of(args.dataset, method.name)
    if args.queries:
        if not encoding.exists:
            raise UsageError(f"{encoding.folder}: no fitted {method.name}; encode the dataset "
                             "first")
        print(f"queries -> {encode_queries(encoding, args.queries)}")
        return 0
    given = {"sample_images": args.sample_images} if args.sample_images else {}
    out = encode_dataset(args.dataset, method, scheduler=args.scheduler,
                         n_workers=args.workers, **given)
    print(f"{method.name} -> {out}")
    return 0
