"""``perloc scale``: the whole pipeline at the thesis' scale, every stage timed and weighed.

One synthetic city per size (``--blocks 8x8`` is about 2,200 panoramas with their
history, 26,000 views) goes through every step a user runs: the city and its query
photos, the crawl with history (the server rendering in a pool of processes), rootSIFT
features on Dask, BOW100k (vocabulary from a sample) and FV128, per-location
classifiers with the thesis' settings (500 hard negatives farther than 200 m, verified
extra positives for BOW, p-value tables), the evaluation with intervals, and ``perloc
localize`` of every query with the fusion of FV128 and DenseVLAD. Each
stage's wall time and the peak memory (RSS summed over perloc's processes: the Dask
workers, the render pool) go into ``OUT/<size>/stages.json``; ``OUT/scale.md`` compares
the sizes. Reruns skip finished stages and resume the unfinished one (each step resumes
on its own); the time of an interrupted stage is the sum of its runs.

The last stage checks that the work spread on Dask does not depend on the number of
workers: the FV128 classifiers and p-value tables are trained again on a LocalCluster of
one worker and compared with those of the main run (two workers), and the features of a
sample of images are extracted again on one worker.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from perloc.collect.dataset import SETTINGS_VIEWS, SETTINGS_ZOOM, ViewConfig
from perloc.errors import PerlocError
from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
from perloc.evaluate.recall import load_results, results_with_conditions
from perloc.evaluate.stats import conditions_markdown, intervals_markdown
from perloc.evaluate.tune import FrozenSettings
from perloc.features.dense import DenseConfig
from perloc.features.encode import encoding_step
from perloc.features.encoding_folder import Encoding
from perloc.features.extract import extract_features
from perloc.features.images import list_images
from perloc.features.methods import parse_method
from perloc.features.store import FeatureStore
from perloc.io import atomic_write_json, atomic_write_text
from perloc.layout import FEATURES, MANIFEST, MODELS, TRAIN_TIMINGS
from perloc.learn import TrainConfig, build_problems, fit_calibrations, fit_classifiers
from perloc.learn.database import load_database
from perloc.learn.model import load_model
from perloc.learn.negatives import NegativeConfig, fitting_radius, mine_negatives
from perloc.learn.train import train
from perloc.localize import Localizer
from perloc.localize.batch import fit_self_confidence
from perloc.localize.self_tuning import SelfTuningConfig
from perloc.locks import writing
from perloc.parallel import Runner
from perloc.pipeline.steps import DEFAULT_SETTINGS, StageMonitor
from perloc.sim.build import build_city, write_queries
from perloc.sim.city import City, CityConfig
from perloc.sim.config import DEFAULT_CAPTURES, UNKNOWN_SEED_OFFSET
from perloc.sim.crawl import crawl_city

STAGES_FILE = "stages.json"
KS = (1, 5, 10, 20)


class ScaleError(PerlocError):
    """A scale run that cannot go on as configured."""


@dataclass(frozen=True)
class ScaleConfig:
    blocks: tuple[int, int] = (8, 8)
    captures: int = 0  # the city's first N captures of DEFAULT_CAPTURES (0: all of them)
    seed: int = 200  # neither the benchmark's tuning city (100) nor its test cities
    queries: int = 2000
    zoom: int = SETTINGS_ZOOM
    views: ViewConfig = SETTINGS_VIEWS
    encodings: tuple[str, ...] = ("bow100k", "fv128", "densevlad4096", "fv128+densevlad4096")
    # the model whose shortlist ``perloc localize`` verifies for every query (None: no
    # localization stage), with its confidence map fitted on photos cut from the city's own
    # panoramas (no labelled photo), then photos of another city's places, as perloc build
    # does; by default the encoding perloc build localizes with (the frozen settings')
    localize_encoding: str | None = field(default_factory=lambda: frozen_localize_encoding())
    tuning_photos: int = SelfTuningConfig.photos  # the map's photos (perloc build's)
    unknown_photos: int = 200  # photos of places the city does not have
    # the encoders' samples: 2M descriptors for the 100k words (bench_vocabulary's size)
    # the dense encoders' vocabulary / GMM: 500 images' descriptors, 1,000 of each
    samples: dict = field(default_factory=lambda: {"bow": (2000, 1000), "fv": (2000, 100),
                                                   "densevlad": (500, 1000),
                                                   "densefv": (500, 1000)})
    negative_radius: float = NegativeConfig.radius  # the thesis' settings
    negative_count: int = 500
    dense_step: int = 2  # the dense grid's step in pixels (DenseVLAD's, vl_phow's default)
    threshold: float = 20.0
    workers: int = 2  # Dask workers (LocalCluster) of the main run
    scheduler: str | None = None  # an existing Dask cluster instead
    check_images: int = 200  # images whose features are extracted again on one worker
    render_workers: int = 0  # 0: one per core

    def validate(self) -> ScaleConfig:
        if min(self.blocks) < 1:
            raise ScaleError(f"--blocks {self.blocks[0]}x{self.blocks[1]}: at least 1x1")
        if self.queries < 1:
            raise ScaleError(f"--queries {self.queries}: at least 1")
        if self.workers < 1:
            raise ScaleError(f"--workers {self.workers}: at least 1")
        if self.localize_encoding not in (None, *self.encodings):
            raise ScaleError(f"localize encoding {self.localize_encoding}: not one of "
                             f"{', '.join(self.encodings)}")
        return self

    @property
    def label(self) -> str:
        return f"{self.blocks[0]}x{self.blocks[1]}"


# settings only a late stage reads: a run may continue with other values of them while that
# stage is not done (a default changed between two sessions of an 8x8 run); the stage's
# own step sees that its photos are not those (perloc.localize.self_tuning's recipe)
LATE_SETTINGS = {"tuning_photos": "confidence map (self-tuning photos)",
                 "unknown_photos": "unknown-place photos",
                 "check_images": "1 worker = 2 workers"}


class StageLog:
    """``stages.json``: per stage its status, seconds (summed over runs), peak RSS, notes."""

    def __init__(self, path: Path, config: ScaleConfig) -> None:
        self.path = path
        self.data = {"config": _config_json(config), "stages": {}}
        if path.is_file():
            stored = json.loads(path.read_text())
            old, new = stored.get("config") or {}, self.data["config"]
            changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
            late = [k for k in changed if k in LATE_SETTINGS and
                    stored["stages"].get(LATE_SETTINGS[k], {}).get("status") != "done"]
            if changed != late:
                raise ScaleError(f"{path}: a run with other settings "
                                 f"({', '.join(k for k in changed if k not in late)}); use "
                                 "another output folder")
            if late:  # the record says which value each stage ran with
                stored.setdefault("changed", []).extend(
                    {"setting": k, "from": old.get(k), "to": new[k]} for k in late)
                stored["config"] = new
            self.data = stored
        self._lock = threading.Lock()

    def done(self, name: str) -> bool:
        return self.data["stages"].get(name, {}).get("status") == "done"

    def update(self, name: str, **fields) -> None:
        with self._lock:
            stage = self.data["stages"].setdefault(name, {"seconds_before": 0.0, "runs": 0})
            stage.update(fields)
            atomic_write_json(self.path, self.data)

    def run(self, name: str, work: Callable[[], dict | None], progress: bool = True) -> None:
        if self.done(name):
            if progress:
                print(f"scale: {name}: done before ({self.data['stages'][name]['seconds']:.0f} s)")
            return
        stage = self.data["stages"].get(name, {})
        before = stage.get("seconds_before", 0.0) + stage.get("seconds_running", 0.0)
        peak_before = stage.get("peak_rss", 0)
        self.update(name, status="running", seconds_before=before, seconds_running=0.0,
                    runs=stage.get("runs", 0) + 1)
        if progress:
            print(f"scale: {name} ...", flush=True)

        def tick(elapsed: float, peak: int) -> None:
            self.update(name, seconds_running=elapsed, peak_rss=max(peak, peak_before))

        with StageMonitor(on_tick=tick) as monitor:
            notes = work() or {}
        seconds = before + monitor.elapsed
        self.update(name, status="done", seconds=seconds, seconds_before=before,
                    seconds_running=monitor.elapsed,
                    peak_rss=max(monitor.peak_rss, peak_before), notes=notes)
        if progress:
            print(f"scale: {name}: {seconds:.0f} s, peak RSS "
                  f"{max(monitor.peak_rss, peak_before) / 2**30:.2f} GiB", flush=True)


def _config_json(config: ScaleConfig) -> dict:
    d = asdict(config)
    d["samples"] = {k: list(v) for k, v in config.samples.items()}
    d.pop("scheduler")  # where the work runs does not change the results
    d.pop("render_workers")
    for name, default in (("dense_step", DenseConfig.step), ("captures", 0)):
        if d[name] == default:
            d.pop(name)  # the settings of the runs before they could be set: theirs resume
    return json.loads(json.dumps(d))


def frozen_localize_encoding() -> str | None:
    """The encoding perloc build localizes with: the one the benchmark's rule chose."""
    return FrozenSettings.load(DEFAULT_SETTINGS).localize_encoding


def run_scale(config: ScaleConfig, out: str | Path, progress: bool = True) -> dict:
    """Every stage of one size into ``out``; the stage log."""
    config = config.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with writing(out, "perloc scale"):
        log = StageLog(out / STAGES_FILE, config)
        captures = DEFAULT_CAPTURES[:config.captures] if config.captures else DEFAULT_CAPTURES
        city_config = CityConfig(seed=config.seed, blocks=config.blocks, captures=captures)
        city_dir, dataset = out / "city", out / "dataset"
        workers = config.render_workers or os.cpu_count() or 1
        queries_csv = city_dir / "queries.csv"

        def city() -> dict:
            c = build_city(city_config, city_dir, n_queries=config.queries,
                           query_pano_width=2048, progress=progress, workers=workers)
            return {"panoramas": len(c.nodes), "queries": config.queries}

        def crawl() -> dict:
            crawl_city(out, city_config, config.zoom, 0, config.views, workers, "perloc scale")
            _, names = list_images(dataset)
            return {"views": len(names)}

        def features() -> dict:
            root, names = list_images(dataset)
            s = extract_features(root, names, dataset / FEATURES, scheduler=config.scheduler,
                                 n_workers=config.workers, progress=progress)
            return {"images": len(names), "failed": len(s.failed),
                    "bytes": (dataset / FEATURES).stat().st_size}

        def encode(name: str) -> Callable[[], dict]:
            def work() -> dict:
                n_images, per_image = config.samples.get(parse_method(name).kind, (2000, 1000))
                enc = encoding_step(dataset, name, city_dir / "queries", sample_images=n_images,
                                    per_image=per_image, progress=progress,
                                    dense=DenseConfig(step=config.dense_step))
                return {"dimension": int(enc.matrix().shape[1])}
            return work

        def train_config() -> TrainConfig:  # once the encodings (and positions) exist
            radius = negative_radius(dataset / "encodings" / config.encodings[0], config)
            return TrainConfig(negatives=NegativeConfig(radius=radius,
                                                        count=config.negative_count))

        def train_one(name: str) -> Callable[[], dict]:
            def work() -> dict:
                cfg = train_config()
                model = train(dataset / "encodings" / name, dataset / MODELS / name, cfg,
                              scheduler=config.scheduler, n_workers=config.workers,
                              progress=progress)
                manifest = json.loads((model / MANIFEST).read_text())
                timings = json.loads((model / TRAIN_TIMINGS).read_text())["timings_s"]
                return {"timings": timings,
                        "negative_radius": cfg.negatives.radius,
                        "negatives": manifest.get("negatives")}
            return work

        def evaluate() -> dict:
            eval_dir = out / "evaluation"
            if not (eval_dir / "results.csv").is_file():
                evaluate_models([dataset / MODELS / n for n in config.encodings], queries_csv,
                                eval_dir, EvaluateOptions(ks=KS, threshold=config.threshold,
                                                          confusers=False))
            return {"methods": [r.method for r in load_results(eval_dir)]}

        def confidence() -> dict:
            localizer = Localizer(dataset / MODELS / config.localize_encoding, confidence=False)
            fitted = fit_self_confidence(localizer, SelfTuningConfig(photos=config.tuning_photos),
                                         n_workers=config.workers, progress=progress)
            return {"tuning_answers": fitted.fitted_on["count"],
                    "right": fitted.fitted_on["right"],
                    "threshold": fitted.threshold(localizer.config.precision)}

        def unknown() -> dict:
            # another city's places: never in this one's database
            other = City(replace(city_config, seed=config.seed + UNKNOWN_SEED_OFFSET,
                                 blocks=(2, 2)))
            write_queries(other, city_dir, config.unknown_photos, folder="unknown",
                          query_pano_width=2048, progress=progress, workers=workers)
            return {"photos": config.unknown_photos}

        def localize() -> dict:
            from perloc.evaluate.localization import evaluate_localization

            summary = evaluate_localization(
                Localizer(dataset / MODELS / config.localize_encoding), queries_csv,
                out / "evaluation", unknown_csv=city_dir / "unknown.csv", ks=KS,
                n_workers=config.workers, progress=progress)
            # string keys, as stages.json gives them back on a rerun
            return {"method": summary["method"],
                    **{key: {str(k): v for k, v in summary[key].items()}
                       for key in ("recall_before", "recall_after")},
                    "pose": summary["pose"], "answered": summary["answered"],
                    "ece": summary.get("ece"), "unknown_places": summary.get("unknown_places")}

        def check_workers() -> dict:
            return workers_check(dataset, config, train_config(), progress)

        log.run("city and query photos", city, progress)
        log.run("crawl with history and cut-outs", crawl, progress)
        log.run("features (rootSIFT, Dask)", features, progress)
        for name in config.encodings:
            log.run(f"encode {name}", encode(name), progress)
        for name in config.encodings:
            log.run(f"train {name}", train_one(name), progress)
        log.run("evaluate", evaluate, progress)
        if config.localize_encoding:
            log.run("confidence map (self-tuning photos)", confidence, progress)
            log.run("unknown-place photos", unknown, progress)
            log.run(f"localize ({config.localize_encoding})", localize, progress)
        log.run("1 worker = 2 workers", check_workers, progress)
        return log.data


def negative_radius(encoding: Path, config: ScaleConfig) -> float:
    """``config.negative_radius`` (the thesis' 200 m), or in a city too small for it the
    widest multiple of 10 m that still leaves every image ``negative_count`` images
    farther away to mine from (3x4 blocks: 160 m). Needs the encoding's positions."""
    return fitting_radius(load_database(encoding).positions, config.negative_radius,
                          config.negative_count)


def workers_check(dataset: Path, config: ScaleConfig, train_config, progress: bool) -> dict:
    """Train FV128's classifiers and p-value tables again on one worker and extract the
    features of a sample of images again on one worker; compare with the main run's."""
    notes: dict = {}
    dense = [n for n in config.encodings if n.startswith("fv")]
    if dense:
        name = dense[0]
        stored = load_model(dataset / MODELS / name)
        db = load_database(Encoding.of(dataset, name))
        db.matrix = np.ascontiguousarray(db.matrix, dtype=np.float32)
        with Runner(None, 1) as runner:
            negatives = mine_negatives(db.matrix, db.positions, train_config.negatives)
            problems = build_problems(len(db), negatives)
            classifiers = fit_classifiers(db, problems, train_config, runner, progress)
            calibrations = fit_calibrations(classifiers, db, train_config, runner, progress)
        ours = stored.classifiers
        notes[name] = {
            "classifiers": len(db),
            "weights_identical": bool(np.array_equal(ours.weights, classifiers.weights)),
            "biases_identical": bool(np.array_equal(ours.biases, classifiers.biases)),
            "pvalue_tables_identical": bool(np.array_equal(
                stored.calibrations["pvalue"].table_, calibrations["pvalue"].table_)),
        }
    root, names = list_images(dataset)
    rng = np.random.default_rng(0)
    sample = sorted(rng.choice(names, size=min(config.check_images, len(names)),
                               replace=False).tolist())
    again = dataset.parent / "check" / "features-1-worker.h5"
    again.unlink(missing_ok=True)
    extract_features(root, sample, again, n_workers=1, progress=progress)
    same = 0
    with FeatureStore(dataset / FEATURES) as a, FeatureStore(again) as b:
        for n in sample:
            (ka, da), (kb, db_) = a.get(n), b.get(n)
            same += bool(np.array_equal(ka, kb) and np.array_equal(da, db_))
    notes["features"] = {"images": len(sample), "identical": same}
    identical = same == len(sample) and all(
        v for d in notes.values() if isinstance(d, dict) for k, v in d.items()
        if k.endswith("identical"))
    notes["all_identical"] = bool(identical)
    if not identical:
        raise ScaleError(f"one worker and {config.workers} workers differ: {notes}")
    return notes


def scale_table(runs: dict[str, dict]) -> str:
    """The stages' time and peak memory per size, and how they grow from the first size to
    the last (Markdown)."""
    labels = list(runs)
    # stages.json keeps its keys sorted; the table lists them in the order they run
    stages = sorted({s for run in runs.values() for s in run["stages"]}, key=_pipeline_order)
    views = [runs[s]["stages"].get("crawl with history and cut-outs", {}).get("notes", {})
             .get("views", "?") for s in labels]
    head = ["stage"] + [f"{lab} ({v} views): time, peak RSS" for lab, v in zip(labels, views,
                                                                               strict=True)]
    if len(labels) > 1:
        head += [f"growth {labels[0]} -> {labels[-1]}: time, RSS"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    total = [0.0] * len(labels)
    for stage in stages:
        cells, secs, rss = [stage], [], []
        for i, lab in enumerate(labels):
            st = runs[lab]["stages"].get(stage, {})
            if st.get("status") == "done":
                secs.append(st["seconds"])
                rss.append(st["peak_rss"])
                total[i] += st["seconds"]
                cells.append(f"{_duration(st['seconds'])}, {st['peak_rss'] / 2**30:.2f} GiB")
            else:
                secs.append(None)
                rss.append(None)
                ran = st.get("seconds_before", 0) + st.get("seconds_running", 0)
                cells.append(f"unfinished ({_duration(ran)} so far)" if st else "not run")
        if len(labels) > 1:
            if secs[0] and secs[-1]:
                cells.append(f"x{secs[-1] / secs[0]:.1f}, x{rss[-1] / rss[0]:.1f}")
            else:
                cells.append("")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("| **total** | " + " | ".join(_duration(t) for t in total)
                 + (" | |" if len(labels) > 1 else " |"))
    return "\n".join(lines) + "\n"


PIPELINE = ("city", "crawl", "features", "encode", "train", "evaluate", "confidence",
            "unknown", "localize", "1 worker")


def _pipeline_order(stage: str) -> tuple[int, str]:
    first = next((i for i, p in enumerate(PIPELINE) if stage.startswith(p)), len(PIPELINE))
    return first, stage


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"


def run_sizes(config: ScaleConfig, sizes: list[tuple[int, int]], out: str | Path,
              progress: bool = True) -> str:
    """:func:`run_scale` for every size (smallest first), then ``OUT/scale.md``."""
    out = Path(out)
    with writing(out, "perloc scale"):
        runs, parts = {}, []
        for blocks in sorted(sizes, key=lambda b: b[0] * b[1]):
            cfg = replace(config, blocks=blocks)
            runs[cfg.label] = run_scale(cfg, out / cfg.label, progress)
            results, conditions = results_with_conditions(
                out / cfg.label / "evaluation", out / cfg.label / "city" / "queries.csv")
            trained = runs[cfg.label]["stages"].get(f"train {cfg.encodings[0]}", {})
            radius = trained.get("notes", {}).get("negative_radius", cfg.negative_radius)
            localized = runs[cfg.label]["stages"].get(f"localize ({cfg.localize_encoding})",
                                                      {}).get("notes")
            if localized:
                before, after = localized["recall_before"], localized["recall_after"]
                parts.append(f"## {cfg.label} blocks: perloc localize ({localized['method']})"
                             "\n\n| | " + " | ".join(f"r@{k}" for k in KS) + " |\n|"
                             + "---|" * (len(KS) + 1) + "\n| shortlist | "
                             + " | ".join(f"{100 * before[str(k)]:.1f}" for k in KS)
                             + " |\n| + verification | "
                             + " | ".join(f"{100 * after[str(k)]:.1f}" for k in KS) + " |\n")
            parts.append(f"## {cfg.label} blocks: recall@K with 95% intervals\n\n"
                         f"Negatives farther than {radius:g} m.\n\n"
                         f"{intervals_markdown(results, KS)}\n"
                         f"### {cfg.label} blocks: recall@1 by query condition\n\n"
                         f"{conditions_markdown(results, conditions)}")
        text = (f"# perloc scale\n\nCity seed {config.seed}, {config.queries} query photos per "
                f"size, {config.workers} Dask workers; training with {config.negative_count} "
                f"negatives farther than {config.negative_radius:g} m (or, in a city too small "
                f"for it, the widest 10 m step that leaves every image as many).\n\n"
                f"{scale_table(runs)}\n" + "\n".join(parts))
        atomic_write_text(out / "scale.md", text)
        return text


def tiny(config: ScaleConfig = ScaleConfig()) -> ScaleConfig:
    """A 1x1 city of two captures with small views and vocabularies: every stage in a couple
    of minutes."""
    return replace(config, blocks=(1, 1), captures=2, queries=12, zoom=1,
                   views=ViewConfig(yaws=4, pitches=(8.0,), size=(320, 240)),
                   encodings=("bow1k", "fv128", "densevlad64", "fv128+densevlad64"),
                   localize_encoding="fv128+densevlad64",
                   samples={"bow": (100, 100), "fv": (100, 100), "densevlad": (40, 300)},
                   negative_radius=25.0, negative_count=20, dense_step=4, check_images=10,
                   tuning_photos=12, unknown_photos=4)
