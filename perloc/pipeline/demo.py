"""``make demo``: the main job on the built-in synthetic world.

Builds a small seeded city with query photos, serves it on loopback with the
Street View protocol, crawls it with ``perloc collect`` (with history) into a
geo-referenced dataset of panoramas, depth models and perspective views, then
runs the recognition half: rootSIFT features, BOW and FV128 encodings,
per-location classifiers with both calibrations, the evaluation of every
method on the city's query photos, and the report.
Rerunning reuses what is done: the server's rendered tiles are cached in the
city folder, the crawl resumes, features already extracted are skipped,
encodings and models already written are kept, and so are the evaluation and
the localization while the models, their confidence maps and the queries are
those they were made from (``evaluation/evaluated.json``).
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

from perloc.collect.dataset import SETTINGS_VIEWS, SETTINGS_ZOOM, ViewConfig
from perloc.errors import PerlocError
from perloc.evaluate.evaluate import evaluate_models
from perloc.evaluate.recall import load_results, results_markdown
from perloc.features.encode import encoding_step
from perloc.features.extract import extract_features
from perloc.features.images import list_images
from perloc.io import atomic_write_json, file_digest
from perloc.layout import FEATURES, MANIFEST, MODELS, RESULTS_TABLE
from perloc.learn.negatives import SYNTHETIC_CITY_RADIUS, NegativeConfig
from perloc.learn.train import TrainConfig, training_step
from perloc.localize import Localizer, fit_confidence
from perloc.localize.confidence import CONFIDENCE_FILE
from perloc.parallel import shared_cluster
from perloc.sim.build import load_city, write_queries
from perloc.sim.city import City, CityConfig
from perloc.sim.crawl import crawl_city

DEMO_CITY = CityConfig(seed=0, blocks=(2, 2))
DEMO_VIEWS = replace(SETTINGS_VIEWS, depth=True)  # the benchmark's, with the depth model
DEMO_QUERIES = 120
DEMO_ENCODINGS = ("bow10k", "fv128")
DEMO_TUNING_STREAM = 6  # the tuning photos: another random stream than the queries' (5)
DEMO_UNKNOWN_SEED_OFFSET = 1000  # the city whose photos are the unknown places
EVALUATED = "evaluated.json"  # in the evaluation folder: what its results were made from


def run_demo(out: Path, city_config: CityConfig = DEMO_CITY, zoom: int = SETTINGS_ZOOM,
             n_queries: int = 0, views: ViewConfig = DEMO_VIEWS,
             render_workers: int | None = None) -> Path:
    """Build, serve and crawl the demo city; return the dataset folder
    (:func:`perloc.sim.crawl.crawl_city`)."""
    return crawl_city(out, city_config, zoom, n_queries, views, render_workers, "perloc demo")


def _evaluated_from(models: list[Path], queries_csv: Path) -> dict:
    """What the demo's evaluation depends on: the models' manifests (their files'
    checksums), their confidence maps and the queries."""
    files = [Path(m) / MANIFEST for m in models]
    files += [Path(m) / CONFIDENCE_FILE for m in models if (Path(m) / CONFIDENCE_FILE).is_file()]
    return {"files": {str(f): file_digest(f) for f in files},
            "queries": file_digest(queries_csv)}


def run_recognition(dataset: Path, queries_csv: Path, encodings=DEMO_ENCODINGS,
                    negative_radius: float = SYNTHETIC_CITY_RADIUS) -> Path:
    """Features, encodings, classifiers, evaluation and report; return the report path."""
    from perloc.evaluate.localization import FOLDER as LOCALIZATION
    from perloc.evaluate.localization import load_summary
    from perloc.evaluate.report import write_report

    with shared_cluster():  # the steps' Dask workers started once
        root, names = list_images(dataset)
        summary = extract_features(root, names, dataset / FEATURES)
        print(f"features: {summary}")
        models = []
        # The demo city spans ~150 m: the thesis' 200 m negative radius would leave none.
        # 50 hard negatives are ~2.5% of an image's ~1,900 far-away images, the thesis' share
        # (500 of 25k); with 300 (16%) the classifiers lost to raw BOW. Extra verified
        # positives hurt here (BOW p-value recall@1 23.3 / 20.0 on the two query halves with
        # them, 31.7 / 26.7 without, on an earlier build of the city): half are other views of
        # the same panorama, the rest the same place in the other captures.
        # experiments/demo_study.py measures all of this (docs/demo.md).
        config = TrainConfig(negatives=NegativeConfig(radius=negative_radius, count=50),
                             pvalue_k=300, use_positives=False)
        for name in encodings:
            enc = encoding_step(dataset, name, queries_csv.parent / "queries", progress=True)
            model = training_step(enc, dataset / MODELS / enc.name, config)
            models.append(model)
            print(f"model:   {model}")
        out = dataset.parent / "evaluation"
        try:  # evaluated from these very models and queries already: the stored results
            if json.loads((out / EVALUATED).read_text()) != _evaluated_from(models, queries_csv):
                raise ValueError("other models or queries")
            results, summary = load_results(out), load_summary(out)
            # the tables as the first run printed them (their files)
            print((out / RESULTS_TABLE).read_text(), end="")
            print((out / LOCALIZATION / "localization.md").read_text(), end="")
        except (OSError, ValueError, PerlocError):
            results = evaluate_models(models, queries_csv, out)
            print(results_markdown(results), end="")
            summary = run_localization(dataset, queries_csv, dataset / MODELS / "fv128", out)
            atomic_write_json(out / EVALUATED, _evaluated_from(models, queries_csv))
        report = write_report(results, out, title="perloc demo: the synthetic city",
                              localization=[summary])
        print(f"report:  {report}")
        print(f"serve:   perloc serve {dataset / MODELS / 'fv128'}   "
              "(a page and an API at http://127.0.0.1:8000/ to localize your own photos)")
        return report


def run_localization(dataset: Path, queries_csv: Path, model: Path, out: Path,
                     n_workers: int | None = None) -> dict:
    """``perloc localize`` on the demo's queries: the confidence map is fitted on tuning
    photos of the same city (another random stream, never the reported queries), and
    photos of another city are mixed in as unknown places."""

    from perloc.evaluate.localization import evaluate_localization, summary_markdown

    city_dir = queries_csv.parent
    city, _ = load_city(city_dir)
    n = sum(1 for _ in open(queries_csv)) - 1
    tuning = city_dir / "tuning.csv"
    if not tuning.is_file():
        write_queries(city, city_dir, n, folder="tuning", stream=DEMO_TUNING_STREAM,
                      query_pano_width=2048, workers=os.cpu_count() or 1)
    unknown = city_dir / "unknown.csv"
    if not unknown.is_file():
        other = City(CityConfig(seed=city.config.seed + DEMO_UNKNOWN_SEED_OFFSET,
                                blocks=city.config.blocks))
        write_queries(other, city_dir, max(n // 3, 10), folder="unknown",
                      query_pano_width=2048, workers=os.cpu_count() or 1)
    loc = Localizer(model)
    conf = model / CONFIDENCE_FILE
    fitted = json.loads(conf.read_text()).get("fitted_on", {}) if conf.is_file() else {}
    if (loc.confidence is None or fitted.get("queries") != str(tuning.resolve())):
        fit_confidence(loc, tuning, n_workers=n_workers, progress=True)
        loc = Localizer(model)
    summary = evaluate_localization(loc, queries_csv, out, unknown_csv=unknown,
                                    n_workers=n_workers)
    print(summary_markdown(summary), end="")
    return summary
