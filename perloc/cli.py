"""The ``perloc`` command line: each command's parser and its handler, which turns the
arguments into a library call (the steps in :mod:`perloc.pipeline` and below).

Every user error becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from perloc import __version__
from perloc.errors import ConfigError, PerlocError

DESCRIPTION = """perloc: visual place recognition for your own city. Given a photo, it says
where it was taken, which way it faced, and how sure that is (or "unknown")."""
PATH = """from an area to answers, in three commands:
  perloc collect --check                                        # does the service answer?
  perloc build --circle LAT,LNG,RADIUS -o city/                 # crawl .. confidence map
  perloc localize city/dataset/models/NAME photo.jpg            # position, heading, how sure
  perloc serve city/dataset/models/NAME                         # a page and a JSON API

the steps one by one (what build runs): collect, features, encode, train, fit-confidence.
try it offline first: make demo (a synthetic city served on loopback), then
  perloc serve demo_output/dataset/models/fv128"""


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


def _yaws(text: str) -> int | tuple[float, ...]:
    if "," not in text and text.strip().isdigit():
        if int(text) < 1:
            raise argparse.ArgumentTypeError(f"{text!r}: need at least one yaw")
        return int(text)
    return tuple(_float_list(text))


def _blocks(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"blocks must be WxH, e.g. 3x3: {text!r}") from None
    if not (1 <= w <= 50 and 1 <= h <= 50):
        raise argparse.ArgumentTypeError(f"blocks {text!r}: each side must be in 1..50")
    return w, h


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


def _area(args: argparse.Namespace):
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


def _client_config(args: argparse.Namespace):
    from perloc.collect.client import ClientConfig

    kw = {"max_requests": args.max_requests, "timeout": args.timeout, "retries": args.retries,
          "max_pause": args.max_pause}
    if args.max_rate is not None:
        kw["max_rate"] = args.max_rate or None  # 0: no cap
    if args.user_agent:
        kw["user_agent"] = args.user_agent
    return ClientConfig.for_base(args.base, **kw) if args.base else ClientConfig(**kw)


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
        report = check_service(_client_config(args), lat, lng, args.search_radius)
        print(report.text())
        return report.exit_code
    if args.resume:
        summary = resume(args.resume, _client_config(args))
        print(summary)
        return 0
    if args.from_folder:
        from perloc.collect.local import collect_folder

        if not args.output:
            raise UsageError("--from-folder needs -o OUT")
        print(collect_folder(args.from_folder, args.output, positions=args.positions,
                             views=_views(args)))
        return 0
    if not args.output:
        raise UsageError("give -o OUT for a new crawl (or --resume DIR)")
    if not args.seed:
        raise UsageError("give at least one --seed LAT,LNG or --seed PANO_ID")
    config = CrawlConfig(
        seeds=args.seed, area=_area(args), history=args.history, date_from=args.date_from,
        date_to=args.date_to, max_panoramas=args.max_panoramas, zoom=args.zoom,
        official_only=args.official_only, panoramas_in_flight=args.panoramas_in_flight,
        search_radius=args.search_radius, views=_views(args), client=_client_config(args),
    )
    print(crawl(config, args.output))
    return 0


def _cmd_build(args: argparse.Namespace) -> int:
    from perloc.collect.dataset import ViewConfig
    from perloc.pipeline.build import DEFAULT_SETTINGS, BuildConfig, run_build, summary_text

    area = _area(args)
    if area is None:
        raise UsageError("give the area to build: --circle, --box or --polygon")
    config = BuildConfig(
        area=area, seeds=tuple(args.seed or ()), client=_client_config(args),
        history=not args.no_history, zoom=args.zoom, max_panoramas=args.max_panoramas,
        views=ViewConfig(yaws=args.yaws, pitches=tuple(args.pitches), size=args.size,
                         depth=True),
        encoding=args.encoding, settings=args.settings or DEFAULT_SETTINGS,
        negative_radius=args.negative_radius, sample_images=args.sample_images,
        tuning_photos=args.photos, check_photos=args.check_photos, workers=args.workers)
    record = run_build(config, args.output)
    print(summary_text(record, Path(args.output)))
    return 0


def _views(args: argparse.Namespace):
    from perloc.collect.dataset import ViewConfig

    yaws = args.yaws if args.yaws is not None else 12
    if not 0 < args.fov < 180:
        raise UsageError(f"--fov {args.fov}: must be in (0, 180)")
    return ViewConfig(yaws=yaws, pitches=tuple(args.pitches or (4.0, 28.0)), fov=args.fov,
                      size=args.size, depth=args.depth, depth_dtype=args.depth_dtype,
                      enabled=not args.no_views)


def _cmd_features(args: argparse.Namespace) -> int:
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.sift import SiftConfig
    from perloc.layout import FEATURES

    root, names = list_images(args.dataset, args.csv)
    config = SiftConfig(root=not args.raw, max_side=args.max_side,
                        max_keypoints=args.max_keypoints, dense=args.dense,
                        dense_step=args.dense_step, upscale_small=args.upscale_small)
    out = Path(args.output) if args.output else Path(args.dataset) / FEATURES
    print(extract_features(root, names, out, config, scheduler=args.scheduler,
                           n_workers=args.workers))
    return 0


def _cmd_encode(args: argparse.Namespace) -> int:
    from perloc.features.encode import (
        encode_dataset,
        encode_queries,
        import_descriptors,
        import_query_descriptors,
    )
    from perloc.features.encoders import parse_method
    from perloc.features.encoding import Encoding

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
    out = encode_dataset(args.dataset, method, sample_images=args.sample_images,
                         scheduler=args.scheduler, n_workers=args.workers)
    print(f"{method.name} -> {out}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from perloc.features.encoding import Encoding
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


def _localizer(args: argparse.Namespace, confidence: bool | None = None):
    from perloc.features.matching import MatchConfig
    from perloc.localize.localizer import LocalizeConfig, Localizer
    from perloc.localize.pose import PoseConfig

    config = LocalizeConfig(shortlist=args.shortlist, calibration=args.calibration,
                            precision=getattr(args, "precision", 0.95),
                            match=MatchConfig(ratio=args.ratio),
                            dense_candidates=getattr(args, "dense_candidates", 0),
                            pose=PoseConfig(fov=args.fov)).validate()
    return Localizer(args.model, config, dataset=args.dataset, confidence=confidence)


def _cmd_localize(args: argparse.Namespace) -> int:
    import json

    from perloc.localize.batch import localize_photos, read_photo

    for photo in args.photos:  # every photo readable before the model is loaded
        read_photo(photo)
    from perloc.localize.localizer import Prior

    near = Prior.parse(args.near) if args.near else None
    answers = localize_photos(_localizer(args), args.photos, n_workers=args.workers,
                              progress=len(args.photos) > 1 and not args.json, near=near)
    if args.json:
        print(json.dumps([a.to_json() for a in answers], indent=1))
    else:
        for a in answers:
            print(a.line())
    return 0


def _cmd_fit_confidence(args: argparse.Namespace) -> int:
    from perloc.localize.batch import fit_confidence
    from perloc.localize.confidence import CONFIDENCE_FILE

    loc = _localizer(args, confidence=False)  # the stored map is what this replaces
    if args.queries is None:
        from perloc.localize.self_tuning import SelfTuningConfig, fit_self_confidence

        m = fit_self_confidence(loc, SelfTuningConfig(photos=args.photos, seed=args.seed),
                                n_workers=args.workers, progress=True)
        what = "tuning photos cut from the dataset's own panoramas"
    else:
        m = fit_confidence(loc, args.queries, n_workers=args.workers, progress=True)
        what = "queries"
    t = m.threshold(0.95)
    print(f"confidence map fitted on {m.fitted_on['count']} {what} "
          f"({m.fitted_on['right']} answered within {m.fitted_on['correct_radius']:g} m); "
          f"threshold for precision 0.95: {t:.3f} -> {loc.model.folder / CONFIDENCE_FILE}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
    from perloc.evaluate.recall import results_markdown

    models, queries = list(args.models), args.queries
    if queries is None and len(models) > 1 and models[-1].lower().endswith(".csv"):
        queries = models.pop()  # the form: perloc evaluate MODEL... QUERIES.csv
    if queries is None:
        raise UsageError("evaluate: which queries? give their positions as QUERIES.csv after "
                         "the models, or --queries CSV")
    out = Path(args.output or Path(models[0]) / "evaluation")
    options = EvaluateOptions(ks=tuple(int(k) for k in args.k), threshold=args.threshold,
                              lda=not args.no_lda, confusers=not args.no_confusers,
                              per_panorama=args.best_per_panorama,
                              streets=args.streets, localize=args.localize,
                              unknown=args.unknown).validate()
    results = evaluate_models(models, queries, out, options)
    print(results_markdown(results, options.ks), end="")
    missing = results[0].unanswerable
    print(f"{len(results[0].first_rank)} queries ({missing} without a database image within "
          f"{args.threshold:g} m); results -> {out}; report -> {out / 'report.html'}")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from perloc.pipeline.benchmark import BenchmarkConfig, run_benchmark, tiny

    config = tiny() if args.tiny else BenchmarkConfig()
    changes = {k: v for k, v in {
        "tuning_seed": args.tuning_seed,
        "test_seeds": tuple(int(s) for s in args.seeds) if args.seeds else None,
        "blocks": args.blocks, "queries": args.queries, "nordland": args.nordland,
        "imported": tuple(args.imported) if args.imported else None,
        "encodings": tuple(args.encodings.split(",")) if args.encodings else None,
        "localize_encoding": False if args.no_localize else args.localize_encoding,
        "settings": args.settings,
    }.items() if v is not None}
    if changes.get("localize_encoding") is False:
        changes["localize_encoding"] = None
    summary = run_benchmark(replace(config, **changes), args.output)
    print(summary["markdown"], end="")
    return 0


def _cmd_scale(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from perloc.pipeline.scale import ScaleConfig, run_sizes, tiny

    config = tiny() if args.tiny else ScaleConfig()
    changes = {k: v for k, v in {"queries": args.queries, "workers": args.workers,
                                 "scheduler": args.scheduler, "seed": args.seed}.items()
               if v is not None}
    config = replace(config, **changes)
    sizes = args.blocks or [config.blocks]
    for blocks in sizes:
        replace(config, blocks=blocks).validate()
    print(run_sizes(config, sizes, args.output), end="")
    return 0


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


def _cmd_import_positions(args: argparse.Namespace) -> int:
    from perloc.evaluate import importers

    out = Path(args.output)
    if args.format == "sequence":
        rows = importers.sequence(args.source, step=args.step)
        print(f"{len(rows)} frames -> {importers.write_positions(rows, out / 'positions.csv')}")
        return 0
    reader = importers.standard_layout if args.format == "layout" else importers.dbstruct
    db, queries = reader(args.source)
    importers.write_positions(db, out / "database.csv")
    importers.write_positions(queries, out / "queries.csv")
    print(f"{len(db)} database images -> {out / 'database.csv'}; {len(queries)} queries -> "
          f"{out / 'queries.csv'}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from perloc.evaluate.recall import load_results
    from perloc.evaluate.report import write_report

    results = load_results(Path(args.folder))
    print(f"report -> {write_report(results, Path(args.folder), title=args.title)}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from perloc.pipeline.demo import DEMO_QUERIES, run_demo, run_recognition

    if args.queries is not None and args.queries < 1:
        raise UsageError(f"--queries {args.queries}: give at least one query photo")
    out = Path(args.output)
    dataset = run_demo(out, n_queries=args.queries or DEMO_QUERIES)
    if not args.collect_only:
        run_recognition(dataset, out / "city" / "queries.csv")
    return 0


def _calibrations() -> list[str]:
    from perloc.learn.calibration import CALIBRATIONS

    return list(CALIBRATIONS)


def _losses() -> list[str]:
    from perloc.learn.svm import LOSSES

    return list(LOSSES)


def _encoders() -> list[str]:
    from perloc.features.encoders import ENCODERS

    return list(ENCODERS)


# library fields (ConfigError.field) -> the flags that set them
FLAGS = {"C1": "--C1", "C2": "--C2", "loss": "--loss", "negatives.count": "--negatives",
         "negatives.radius": "--negative-radius", "pvalue_k": "--pvalue-k",
         "calibration": "--calibration", "shortlist": "--shortlist", "precision": "--precision",
         "fov": "--fov", "ratio": "--ratio", "dense_candidates": "--dense-candidates",
         "near": "--near", "photos": "--photos"}


def _parser_cutout(sub) -> None:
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


def _client_options(p) -> None:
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


def _area_options(p) -> None:
    p.add_argument("--circle", type=_float_list, metavar="LAT,LNG,RADIUS_M")
    p.add_argument("--box", type=_float_list, metavar="SOUTH,WEST,NORTH,EAST")
    p.add_argument("--polygon", metavar="GEOJSON", help="area of interest as a GeoJSON file")


def _parser_build(sub) -> None:
    p = sub.add_parser(
        "build", help="an area to a served model: collect, features, encode, train, "
                      "confidence map, self-check (resumable; reruns do what is missing)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  perloc sim build --seed 3 --blocks 1x1 -o city   # a synthetic city ...\n"
               "  perloc sim serve city --port 8765 &              # ... on loopback\n"
               "  perloc build --circle 50.08726,14.42132,80 --base http://127.0.0.1:8765 "
               "-o mycity/\n"
               "  perloc collect --check && perloc build --box 50.086,14.418,50.089,14.424 "
               "-o prague/")
    _area_options(p)
    p.add_argument("--seed", action="append", metavar="LAT,LNG|PANO_ID",
                   help="where the crawl starts (default: the area's centre; repeatable)")
    p.add_argument("--no-history", action="store_true",
                   help="leave out other capture dates of each place (default: follow them)")
    p.add_argument("--max-panoramas", type=int)
    p.add_argument("--zoom", type=int, default=3, help="zoom level to download (default 3)")
    p.add_argument("--yaws", type=_yaws, metavar="N|LIST", default=12,
                   help="views per panorama: number of yaws or a list (default 12)")
    p.add_argument("--pitches", type=_float_list, metavar="LIST", default=[4.0, 28.0],
                   help="default 4,28")
    p.add_argument("--size", type=_size, default=(1024, 768), metavar="WxH")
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
    _client_options(p)
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.set_defaults(func=_cmd_build)


def _parser_collect(sub) -> None:
    p = sub.add_parser("collect", help="crawl a street-view area into a dataset")
    p.add_argument("--seed", action="append", metavar="LAT,LNG|PANO_ID",
                   help="where to start (repeatable)")
    _area_options(p)
    p.add_argument("--history", action="store_true", help="follow temporal links too")
    p.add_argument("--date-from", metavar="YYYY[-MM]")
    p.add_argument("--date-to", metavar="YYYY[-MM]")
    p.add_argument("--max-panoramas", type=int)
    p.add_argument("--zoom", type=int, default=3, help="zoom level to download (default 3)")
    p.add_argument("--official-only", action="store_true", help="skip third-party panoramas")
    p.add_argument("--search-radius", type=float, default=50.0,
                   help="metres a position seed's panorama may be away")
    p.add_argument("--panoramas-in-flight", type=int, default=8)
    _client_options(p)
    p.add_argument("--yaws", type=_yaws, metavar="N|LIST",
                   help="number of evenly spaced yaws, or a list of compass yaws (default 12)")
    p.add_argument("--pitches", type=_float_list, metavar="LIST", help="default 4,28")
    p.add_argument("--fov", type=float, default=90.0)
    p.add_argument("--size", type=_size, default=(1024, 768), metavar="WxH")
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


def _parser_features(sub) -> None:
    p = sub.add_parser("features", help="extract rootSIFT features of a dataset's images")
    p.add_argument("dataset", help="a perloc dataset, or a folder of images")
    p.add_argument("--csv", help="list of images (column 'file') instead of all in the folder")
    p.add_argument("-o", "--output", help="HDF5 file (default DATASET/features.h5)")
    p.add_argument("--max-side", type=int, default=1024)
    p.add_argument("--max-keypoints", type=int, default=3000)
    p.add_argument("--dense", action="store_true", help="dense SIFT on a grid")
    p.add_argument("--dense-step", type=int, default=4)
    p.add_argument("--upscale-small", type=int, default=0,
                   help="upscale images whose longer side is below this")
    p.add_argument("--raw", action="store_true", help="plain SIFT instead of rootSIFT")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, help="local Dask workers (default: cores)")
    p.set_defaults(func=_cmd_features)


def _parser_encode(sub) -> None:
    p = sub.add_parser("encode", help="fit BOW, Fisher vectors or DenseVLAD and encode images")
    p.add_argument("dataset")
    p.add_argument("--method", default="bow",
                   help=f"one of {', '.join(k for k in _encoders() if k != 'import')}, or a "
                        "preset: bow100k, fv128, ...")
    p.add_argument("--words", type=int, help="vocabulary size for bow")
    p.add_argument("--dim", type=int, help="final dimension for fv, densevlad, densefv")
    p.add_argument("--sample-images", type=int, default=5000,
                   help="database images whose descriptors train the models")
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


def _parser_train(sub) -> None:
    p = sub.add_parser("train", help="train per-location classifiers on an encoding")
    p.add_argument("dataset", metavar="DATASET_OR_ENCODING")
    p.add_argument("--encoding", help="encoding name under DATASET/encodings (e.g. fv128)")
    p.add_argument("-o", "--output", help="model folder (default DATASET/models/ENCODING)")
    from perloc.learn.train import TrainConfig

    defaults = TrainConfig()  # one set of defaults, the library's
    p.add_argument("--C1", type=float, default=defaults.C1, help="weight of the positives' loss")
    p.add_argument("--C2", type=float, default=defaults.C2, help="weight of the negatives' loss")
    p.add_argument("--loss", default=defaults.loss, choices=_losses())
    p.add_argument("--negative-radius", type=float, default=200.0, metavar="M")
    p.add_argument("--negatives", type=int, default=500, help="hard negatives per image")
    p.add_argument("--positives", action=argparse.BooleanOptionalAction, default=None,
                   help="verified extra positives (default: for BOW only)")
    p.add_argument("--positive-radius", type=float, default=50.0, metavar="M")
    p.add_argument("--min-matches", type=int, default=40)
    p.add_argument("--no-pvalue", action="store_true", help="skip the p-value tables")
    p.add_argument("--pvalue-k", type=int, default=1000, help="negative scores kept per image")
    p.add_argument("--pvalue-all", action="store_true",
                   help="calibrate on all other images (the paper), not only far ones")
    p.add_argument("--calibration", choices=_calibrations(),
                   help="default at query time (pvalue for BOW, wnorm otherwise)")
    p.add_argument("--positions", metavar="CSV", help="image positions (file, x/y or lat/lng)")
    p.add_argument("--tune", action="store_true", help="choose C1, C2 by recall@1")
    p.add_argument("--tune-queries", metavar="CSV",
                   help="held-out query positions; their encodings from 'encode --queries'")
    p.add_argument("--grid-C1", type=_float_list, default=[0.1, 1.0, 10.0])
    p.add_argument("--grid-C2", type=_float_list, default=[0.01, 0.1, 1.0])
    p.add_argument("--threshold", type=float, default=20.0, help="metres for a correct match")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, help="local Dask workers (default: cores)")
    p.set_defaults(func=_cmd_train)


def _parser_query(sub) -> None:
    p = sub.add_parser("query", help="rank the database places for query photos")
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--top", type=int, default=10)
    p.add_argument("--calibration", choices=_calibrations())
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_query)


def _localize_options(p) -> None:
    p.add_argument("--shortlist", type=int, default=50, metavar="K",
                   help="database views verified (default 50)")
    p.add_argument("--calibration", choices=_calibrations(),
                   help="the shortlist's calibration (default: the model's)")
    p.add_argument("--fov", type=float, metavar="DEG",
                   help="the photos' horizontal field of view (default: estimated)")
    p.add_argument("--ratio", type=float, default=0.85, help="Lowe's ratio test (default 0.85)")
    p.add_argument("--dense-candidates", type=int, default=0, metavar="N",
                   help="also verify the first N shortlisted views with dense grid matches "
                        "(default 0; measured no better on the synthetic city)")
    p.add_argument("--dataset", help="the dataset with the features and depth (default: the "
                                     "model's own)")
    p.add_argument("--workers", type=int, default=0,
                   help="Dask worker processes (default 0: in this process)")


def _parser_localize(sub) -> None:
    p = sub.add_parser("localize", help="where photos were taken, their heading, and how sure")
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("photos", nargs="+", metavar="PHOTO")
    p.add_argument("--precision", type=float, default=0.95,
                   help="answers below the probability threshold of this precision are "
                        "'unknown' (default 0.95)")
    p.add_argument("--json", action="store_true", help="the full evidence as JSON")
    p.add_argument("--near", metavar="LAT,LNG,RADIUS_M",
                   help="a position prior (e.g. the phone's GPS fix and its accuracy): only "
                        "database views within it are shortlisted, and an answer outside it "
                        "is 'unknown'")
    _localize_options(p)
    p.set_defaults(func=_cmd_localize)


def _parser_fit_confidence(sub) -> None:
    p = sub.add_parser("fit-confidence",
                       help="fit the localization probability on tuning photos: cut from the "
                            "dataset's own panoramas, or given as a CSV",
                       epilog="examples:\n  perloc fit-confidence demo_output/dataset/models/"
                              "fv128\n  perloc fit-confidence MODEL tuning.csv --workers 2",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("queries", nargs="?",
                   help="tuning photos of known position: CSV with file, lat, lng (default: "
                        "photos cut from the model's dataset, each localized without its own "
                        "panorama's views)")
    p.add_argument("--photos", type=int, default=600,
                   help="how many tuning photos to cut when no CSV is given (default 600)")
    p.add_argument("--seed", type=int, default=0, help="their random seed (default 0)")
    _localize_options(p)
    p.set_defaults(func=_cmd_fit_confidence)


def _parser_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="recall@K of every method on a set of queries")
    p.add_argument("models", nargs="+", metavar="MODEL",
                   help="model folders from 'train', then optionally the queries' CSV")
    p.add_argument("--queries", metavar="CSV",
                   help="query positions (file, lat/lng or x/y); their encodings come from "
                        "'perloc encode --queries'")
    p.add_argument("--k", type=_float_list, default=[1, 2, 5, 10, 20], help="e.g. 1,5,10")
    p.add_argument("--threshold", type=float, default=20.0, help="metres for a correct match")
    p.add_argument("--no-lda", action="store_true", help="skip the LDA baseline")
    p.add_argument("--no-confusers", action="store_true",
                   help="skip the confuser suppression baseline (BOW)")
    p.add_argument("--best-per-panorama", action="store_true",
                   help="keep only the best view of each panorama (Tokyo 24/7 protocol)")
    p.add_argument("--streets", metavar="GEOJSON",
                   help="street lines to draw under the score maps (default: the synthetic "
                        "city's streets.geojson beside the query CSV)")
    p.add_argument("--localize", action="store_true",
                   help="also localize the queries: a '+ verification' row per model, pose "
                        "errors and answer-or-abstain (fit the confidence first with "
                        "'perloc fit-confidence' on other queries)")
    p.add_argument("--unknown", metavar="CSV",
                   help="with --localize: photos of places not in the database (file column)")
    p.add_argument("-o", "--output", help="folder for the results (default MODEL/evaluation)")
    p.set_defaults(func=_cmd_evaluate)


def _parser_synthesize(sub) -> None:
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
    p.add_argument("--size", type=_size, metavar="WxH", help="default 640x480")
    p.add_argument("--min-valid", type=float, metavar="SHARE",
                   help="keep a view with at least this share of valid pixels (default 0.5)")
    p.add_argument("--overwrite", action="store_true",
                   help="synthesize every view again (other settings in the same folder)")
    p.set_defaults(func=_cmd_synthesize)


def _parser_import_positions(sub) -> None:
    p = sub.add_parser("import-positions",
                       help="positions from a benchmark layout, as the CSV train/evaluate read")
    p.add_argument("format", choices=["layout", "dbstruct", "sequence"])
    p.add_argument("source", help="ROOT with database/ and queries/, a dbStruct .mat, or a "
                                  "folder of frames")
    p.add_argument("--step", type=float, help="sequence: frame-number step (default: smallest)")
    p.add_argument("-o", "--output", required=True, help="folder for the CSV files")
    p.set_defaults(func=_cmd_import_positions)


def _parser_report(sub) -> None:
    p = sub.add_parser("report", help="the HTML report of an evaluation folder")
    p.add_argument("folder", help="a folder written by 'perloc evaluate'")
    p.add_argument("--title", default="perloc report")
    p.set_defaults(func=_cmd_report)


def _parser_sim(sub) -> None:
    p = sub.add_parser("sim", help="the built-in synthetic city and its street-view server")
    simsub = p.add_subparsers(dest="sim_command", required=True, parser_class=_Parser)
    b = simsub.add_parser("build", help="write a city's definition, ground truth and queries")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--blocks", type=_blocks, default=(3, 3), metavar="WxH")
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


def _parser_serve(sub) -> None:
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


def _parser_scale(sub) -> None:
    p = sub.add_parser("scale", help="the whole pipeline on a city of the thesis' size, "
                                     "each stage timed with its peak memory")
    p.add_argument("-o", "--output", default="scale_output", help="output folder")
    p.add_argument("--blocks", type=lambda t: [_size(x) for x in t.split(",")],
                   metavar="XxY[,XxY]", help="city sizes, e.g. 3x4,8x8 (default 8x8: "
                   "about 26,000 views)")
    p.add_argument("--queries", type=int, help="query photos per city (default 2000)")
    p.add_argument("--seed", type=int, help="the city's seed (default 200)")
    p.add_argument("--workers", type=int, help="Dask workers of a LocalCluster (default 2)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler: features, "
                                       "training and p-value tables run on its workers")
    p.add_argument("--tiny", action="store_true", help="a 1x1 city: the whole path quickly")
    p.set_defaults(func=_cmd_scale)


def _parser_benchmark(sub) -> None:
    p = sub.add_parser("benchmark", help="every method on test cities, settings chosen on a "
                                         "tuning city, with intervals and McNemar tests")
    p.add_argument("-o", "--output", default="benchmark_output", help="output folder")
    p.add_argument("--tuning-seed", type=int, help="the city the settings are chosen on")
    p.add_argument("--seeds", type=_float_list, help="test cities, e.g. 1,2,3")
    p.add_argument("--blocks", type=_size, metavar="XxY", help="city size in blocks, e.g. 2x2")
    p.add_argument("--queries", type=int, help="query photos per test city (default 480)")
    p.add_argument("--nordland", metavar="DIR",
                   help="real data: a folder with Nordland's summer/ and winter/ frames")
    p.add_argument("--imported", metavar="DIR", action="append",
                   help="an imported world (world.json, database/, queries/ and their CSVs); "
                        "repeatable")
    p.add_argument("--encodings", metavar="A,B,...",
                   help="the encodings compared (default bow10k,fv128,densevlad4096,"
                        "fv128+densevlad4096)")
    p.add_argument("--localize-encoding", metavar="NAME",
                   help="the shortlist's encoding for localization (default auto: the best "
                        "on the tuning city)")
    p.add_argument("--settings", metavar="FILE",
                   help="settings frozen by an earlier run on the same tuning city (its "
                        "settings.json): used instead of choosing them again")
    p.add_argument("--no-localize", action="store_true",
                   help="leave out the localization step (verification, confidence)")
    p.add_argument("--tiny", action="store_true",
                   help="two 1x1 cities with few queries: the whole path in minutes")
    p.set_defaults(func=_cmd_benchmark)


def _parser_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the built-in synthetic world")
    p.add_argument("-o", "--output", default="demo_output", help="output folder")
    p.add_argument("--collect-only", action="store_true", help="stop after the crawl")
    p.add_argument("--queries", type=int, metavar="N",
                   help="query photos of a new city (default 120; an existing city keeps its)")
    p.set_defaults(func=_cmd_demo)


# each command's reference page (under docs/ in the repository), named at the end of --help
DOCS = {"build": "README.md", "collect": "collect", "cutout": "collect", "features": "features",
        "encode": "features", "train": "train", "query": "train", "localize": "localize",
        "fit-confidence": "localize", "serve": "serve", "sim": "sim", "evaluate": "evaluate",
        "report": "evaluate", "import-positions": "evaluate", "benchmark": "benchmark",
        "scale": "scale", "demo": "demo", "synthesize": "night"}


def _docs_epilogs(sub) -> None:
    for name, p in sub.choices.items():
        page = DOCS[name]
        page = page if page.endswith(".md") else f"docs/{page}.md"
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        p.epilog = ((p.epilog + "\n\n") if p.epilog else "") + f"reference: {page}"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="perloc", description=DESCRIPTION, epilog=PATH,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"perloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _parser_cutout(sub)
    _parser_build(sub)
    _parser_collect(sub)
    _parser_features(sub)
    _parser_encode(sub)
    _parser_train(sub)
    _parser_query(sub)
    _parser_localize(sub)
    _parser_fit_confidence(sub)
    _parser_evaluate(sub)
    _parser_import_positions(sub)
    _parser_synthesize(sub)
    _parser_report(sub)
    _parser_sim(sub)
    _parser_benchmark(sub)
    _parser_scale(sub)
    _parser_serve(sub)
    _parser_demo(sub)
    _docs_epilogs(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except ConfigError as exc:
        flag = FLAGS.get(exc.field, exc.field)
        print(f"perloc: error: {flag} {exc.value}: {exc.reason}", file=sys.stderr)
        return exc.exit_code
    except PerlocError as exc:
        print(f"perloc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("perloc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of the output stopped early (| head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
