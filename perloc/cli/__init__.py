"""The ``perloc`` command line: one module per command (or pair of commands), each with
its parser beside its handler, which turns the arguments into a library call (the steps in
:mod:`perloc.pipeline` and below). Every user error becomes one line on stderr and exit
code 2."""

from __future__ import annotations

from perloc.cpu import pin

pin()  # first, before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse  # noqa: E402  (after the pin)
import os  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from perloc import __version__  # noqa: E402
from perloc.cli import (  # noqa: E402
    benchmark,
    build,
    collect,
    demo,
    evaluate,
    export,
    features,
    localize,
    scale,
    serve,
    sim,
    synthesize,
    train,
)
from perloc.cli.common import Parser, UsageError  # noqa: E402
from perloc.errors import ConfigError, PerlocError  # noqa: E402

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


# library fields (ConfigError.field) -> the flags that set them
FLAGS = {"C1": "--C1", "C2": "--C2", "loss": "--loss", "negatives.count": "--negatives",
         "negatives.radius": "--negative-radius", "pvalue_k": "--pvalue-k",
         "calibration": "--calibration", "shortlist": "--shortlist", "precision": "--precision",
         "fov": "--fov", "ratio": "--ratio", "dense_candidates": "--dense-candidates",
         "dense_refine": "--dense-refine",
         "near": "--near", "photos": "--photos"}


# each command's reference page (under docs/ in the repository), named at the end of --help
DOCS = {"build": "build", "collect": "collect", "cutout": "collect", "features": "features",
        "encode": "features", "train": "train", "query": "train", "localize": "localize",
        "fit-confidence": "localize", "serve": "serve", "sim": "sim", "evaluate": "evaluate",
        "report": "evaluate", "import-positions": "evaluate", "benchmark": "benchmark",
        "scale": "scale", "demo": "demo", "synthesize": "night", "export": "exchange"}


# each command's examples, shown at the end of its --help (before its reference page)
EXAMPLES = {
    "collect": ["perloc collect --check",
                "perloc collect --seed 50.0875,14.4213 --circle 50.0875,14.4213,150 "
                "--history --depth -o city/"],
    "cutout": ["perloc cutout pano.jpg --heading 90 --yaw 0,90 --pitch 8 -o views/"],
    "features": ["perloc features city/"],
    "encode": ["perloc encode city/ --method fv128 --queries queries/",
               "perloc encode city/ --import netvlad.npy --names names.txt --name netvlad"],
    "train": ["perloc train city/ --encoding fv128 -o city/models/fv128"],
    "query": ["perloc query city/models/fv128 photo.jpg --top 5"],
    "localize": ["perloc localize city/models/fv128 photo.jpg",
                 "perloc localize city/models/fv128 *.jpg --near 50.0875,14.4213,50 --json"],
    "evaluate": ["perloc evaluate city/models/fv128 city/models/bow10k --queries queries.csv "
                 "-o eval/"],
    "report": ["perloc report eval/"],
    "import-positions": ["perloc import-positions dbstruct pitts30k_test.mat -o positions.csv"],
    "synthesize": ["perloc synthesize city/ city_virtual/ --grid 5 --radius 20"],
    "sim": ["perloc sim build --seed 3 --blocks 1x1 -o city && perloc sim serve city --port 8765"],
    "serve": ["perloc serve city/models/fv128 --port 8000"],
    "benchmark": ["perloc benchmark --tiny -o bench_tiny/",
                  "perloc benchmark --seeds 1,2,3 --settings perloc/pipeline/tuning100.json "
                  "-o bench/"],
    "scale": ["perloc scale --tiny -o scale_tiny/", "perloc scale --blocks 8x8 -o scale/"],
    "demo": ["perloc demo -o demo_output"],
}


def _docs_epilogs(sub) -> None:
    """Each command's help ends with examples (its own epilog, or EXAMPLES) and the page
    under docs/ that documents it."""
    for name, p in sub.choices.items():
        page = DOCS[name]
        page = page if page.endswith(".md") else f"docs/{page}.md"
        if not p.epilog and EXAMPLES.get(name):
            p.epilog = "examples:\n" + "\n".join(f"  {e}" for e in EXAMPLES[name])
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        p.epilog = ((p.epilog + "\n\n") if p.epilog else "") + f"reference: {page}"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="perloc", description=DESCRIPTION, epilog=PATH,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"perloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    collect.add_cutout(sub)
    build.add_build(sub)
    collect.add_collect(sub)
    export.add_export(sub)
    features.add_features(sub)
    features.add_encode(sub)
    train.add_train(sub)
    train.add_query(sub)
    localize.add_localize(sub)
    localize.add_fit_confidence(sub)
    evaluate.add_evaluate(sub)
    evaluate.add_import_positions(sub)
    synthesize.add_synthesize(sub)
    evaluate.add_report(sub)
    sim.add_sim(sub)
    benchmark.add_benchmark(sub)
    scale.add_scale(sub)
    serve.add_serve(sub)
    demo.add_demo(sub)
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


__all__ = ["UsageError", "build_parser", "main"]
