"""``perloc build``: an area to a served model in one command.

A short sequence of steps, each of which skips what its output already holds (hloc's
idiom), so that a rerun after a kill or Ctrl-C does only what is missing and a rerun with
one changed setting redoes that step and the ones after it:

1. **collect**: crawl the area (with history) into ``OUT/dataset`` (resumed if started);
2. **features**: rootSIFT of every view (images already in ``features.h5`` are skipped);
3. **encode**: the encoding and, for a fusion, its parts (kept when present);
4. **train**: per-location classifiers with the frozen benchmark settings of that encoding
   (kept when the model was trained on the same encoding, by checksum, and settings);
5. **confidence**: the confidence map fitted on tuning photos cut from the dataset's own
   panoramas (kept when fitted on the same model, photos and settings);
6. **check**: other photos cut the same way (another seed), localized with the map: the
   share right, precision and share answered at the threshold, ECE.

``OUT/build.json`` records each step's time and the check; ``OUT/build.html`` shows it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from perloc.collect.area import Area
from perloc.collect.client import ClientConfig
from perloc.collect.dataset import ViewConfig
from perloc.errors import PerlocError
from perloc.io import atomic_write_json, atomic_write_text
from perloc.layout import (
    BUILD_PAGE,
    BUILD_RECORD,
    CHECK_FOLDER,
    CHECK_RECORD,
    DATASET,
    FEATURES,
    MODELS,
    VIEWS_TABLE,
)
from perloc.locks import writing
from perloc.parallel import shared_cluster

DEFAULT_SETTINGS = Path(__file__).with_name("tuning100.json")  # the benchmark's frozen ones
STEPS = ("collect", "features", "encode", "train", "confidence", "check")


class BuildError(PerlocError):
    """A build that cannot go on as asked."""


@dataclass(frozen=True)
class BuildConfig:
    area: Area
    seeds: tuple[str, ...] = ()  # where the crawl starts (default: the area's centre)
    client: ClientConfig = field(default_factory=ClientConfig)
    history: bool = True
    zoom: int = 3
    max_panoramas: int | None = None
    views: ViewConfig = field(default_factory=lambda: ViewConfig(depth=True))
    encoding: str | None = None  # default: the settings' localization encoding
    settings: str | Path = DEFAULT_SETTINGS  # frozen settings (perloc benchmark's file)
    negative_radius: float | None = None  # metres; default: the settings' (40 m)
    sample_images: int = 5000
    tuning_photos: int = 600
    check_photos: int = 100
    seed: int = 0
    workers: int | None = None


def _training(config: BuildConfig):
    from perloc.pipeline.benchmark import FrozenSettings, train_config

    try:
        frozen = FrozenSettings.load(Path(config.settings))
    except PerlocError as exc:
        raise BuildError(str(exc)) from None
    name = config.encoding or frozen.localize_encoding or "fv128"
    if name not in frozen.per_encoding:
        raise BuildError(f"{config.settings}: no frozen settings for encoding {name!r} (it has "
                         f"{', '.join(sorted(frozen.per_encoding))})")
    training = train_config(frozen.per_encoding[name])
    if config.negative_radius is not None:
        training = replace(training, negatives=replace(training.negatives,
                                                       radius=config.negative_radius))
    return name, training.validate()


def collect_step(config: BuildConfig, dataset: Path):
    """Crawl the area into ``dataset``, or resume the crawl started there (failed panoramas
    tried again; the service may answer at another address now)."""
    from perloc.collect.crawler import CrawlConfig, crawl, resume
    from perloc.collect.state import STATE_FILE

    if (dataset / STATE_FILE).is_file():
        return resume(dataset, config.client, moved=True, retry_failed=True)
    lat, lng = config.area.centre()
    crawl_config = CrawlConfig(seeds=list(config.seeds) or [f"{lat},{lng}"], area=config.area,
                               history=config.history, zoom=config.zoom,
                               max_panoramas=config.max_panoramas, views=config.views,
                               client=config.client)
    return crawl(crawl_config, dataset)


def check_step(localizer, dataset: Path, out: Path, config: BuildConfig,
               progress: bool = False) -> dict:
    """Photos cut from the dataset's own panoramas with another seed than the tuning ones,
    each localized without its panorama's views, with the fitted map; the result is kept in
    ``out/check.json`` with its inputs' checksums and reused while they are the same."""
    from perloc.evaluate.answers import expected_calibration_error
    from perloc.io import file_digest
    from perloc.localize.batch import (
        localize_photos,
        panorama_exclusions,
        position_errors,
        read_query_table,
    )
    from perloc.localize.localizer import KNOWN
    from perloc.localize.self_tuning import SelfTuningConfig, make_tuning_photos

    table = make_tuning_photos(dataset, out, SelfTuningConfig(photos=config.check_photos,
                                                              seed=config.seed + 1), progress)
    inputs = {"photos": file_digest(table), "model": localizer.model_checksum,
              "confidence": localizer.confidence.to_json()}
    done = checked(out, inputs)
    if done is not None:
        return done
    rows = read_query_table(table)
    answers = localize_photos(localizer, [r["path"] for r in rows], n_workers=config.workers,
                              progress=progress, exclusions=panorama_exclusions(localizer, rows))
    right = position_errors(answers, rows) <= localizer.config.correct_radius
    known = np.array([a.verdict == KNOWN for a in answers])
    prob = np.array([a.probability if a.probability is not None else np.nan for a in answers])
    result = {"photos": len(rows), "right": float(right.mean()),
              "answered": float(known.mean()),
              "precision": float(right[known].mean()) if known.any() else None,
              "precision_target": localizer.config.precision,
              "ece": float(expected_calibration_error(prob, right))}
    atomic_write_json(out / CHECK_RECORD, {"inputs": inputs, "result": result})
    return result


def checked(out: Path, inputs: dict) -> dict | None:
    """The check's result kept in ``out`` when it was made from these inputs, else None."""
    try:
        done = json.loads((out / CHECK_RECORD).read_text())
        if done["inputs"] == json.loads(json.dumps(inputs)):
            return done["result"]
    except (OSError, ValueError, KeyError, TypeError):
        pass  # not checked yet, or with other inputs
    return None


def folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def run_build(config: BuildConfig, out: str | Path, progress: bool = True) -> dict:
    """Every step into ``out``; the record (what was built, where, each step's time and size,
    the check). Steps that are done are skipped."""
    from perloc.features.encode import encoding_step
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.learn.train import training_step
    from perloc.localize import Localizer
    from perloc.localize.self_tuning import SelfTuningConfig, fit_self_confidence

    out = Path(out)
    name, training = _training(config)  # a wrong settings file is said before any crawl
    dataset = out / DATASET
    record: dict = {"format": "perloc-build", "version": 1, "encoding": name,
                    "dataset": DATASET, "steps": []}

    step = StepRunner(record, STEPS, progress)
    # one writer per folder; the steps' Dask workers started once
    with writing(out, "perloc build"), shared_cluster(config.workers):
        summary = step("collect", lambda: collect_step(config, dataset))
        record["steps"][0]["summary"] = str(summary)
        if not (dataset / VIEWS_TABLE).is_file():
            raise BuildError(f"{out}: the crawl found no panoramas in the area ({summary})")

        def features():
            root, names = list_images(dataset)
            return extract_features(root, names, dataset / FEATURES, n_workers=config.workers,
                                    progress=progress)

        step("features", features)
        enc = step("encode", lambda: encoding_step(dataset, name,
                                                   sample_images=config.sample_images,
                                                   progress=progress))
        model = step("train", lambda: training_step(enc, dataset / MODELS / enc.name, training,
                                                    progress=progress, n_workers=config.workers))
        tuning = SelfTuningConfig(photos=config.tuning_photos, seed=config.seed)
        localizer = Localizer(model, confidence=False)
        fitted = step("confidence", lambda: fit_self_confidence(
            localizer, tuning, n_workers=config.workers, progress=progress))
        localizer = localizer.with_confidence(fitted)
        check = step("check", lambda: check_step(localizer, dataset, out / CHECK_FOLDER,
                                                 config, progress))
        check["what"] = (f"{check['photos']} photos cut from the crawl's own panoramas "
                         "(another seed than the tuning photos), each localized without its "
                         "panorama's views")
        check["right_radius"], check["units"] = localizer.config.correct_radius, "m"
        record["check"] = check
        return finish_record(record, out, config, model, enc, fitted.threshold(
            localizer.config.precision))


@dataclass
class StepRunner:
    """Runs a build's steps in order, saying which, and records each one's time."""

    record: dict
    steps: tuple[str, ...]
    progress: bool = True

    def __call__(self, label: str, what):
        t0 = time.perf_counter()
        if self.progress:
            print(f"[{self.steps.index(label) + 1}/{len(self.steps)}] {label}", flush=True)
        result = what()
        self.record["steps"].append({"step": label,
                                     "seconds": round(time.perf_counter() - t0, 1)})
        return result


def finish_record(record: dict, out: Path, config, model: Path, enc, threshold: float
                  ) -> dict:
    """The build's record completed (the model, the sizes, the threshold, the config) and
    written with its page."""
    dataset = out / DATASET
    record["model"] = str(model.relative_to(out))
    record["sizes"] = {"dataset": folder_size(dataset), "model": folder_size(model),
                       "features": folder_size(dataset / FEATURES),
                       "encoding": folder_size(enc.folder)}
    record["threshold"] = threshold
    record["config"] = json.loads(json.dumps(asdict(config), default=str))
    atomic_write_json(out / BUILD_RECORD, record)
    atomic_write_text(out / BUILD_PAGE, build_html(record))
    return record


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _check_line(c: dict) -> str:
    precision = "-" if c["precision"] is None else f"{100 * c['precision']:.1f}%"
    return (f"{c['what']}: {100 * c['right']:.1f}% right within {c['right_radius']:g} "
            f"{c['units']}; at the {100 * c['precision_target']:.0f}% threshold "
            f"{100 * c['answered']:.1f}% answered, {precision} of them right; "
            f"ECE {c['ece']:.3f}")


def summary_text(record: dict, out: Path) -> str:
    """The lines ``perloc build`` prints at the end."""
    c = record["check"]
    times = ", ".join(f"{s['step']} {s['seconds']:.0f} s" for s in record["steps"])
    sizes = record["sizes"]
    lines = [
        f"built:   {out / record['model']}  ({record['encoding']}; dataset "
        f"{_mb(sizes['dataset'])}, model {_mb(sizes['model'])})",
        f"steps:   {times}",
        f"check:   {_check_line(c)}",
    ]
    if "queries" in c:
        lines.append(f"queries: {_check_line(c['queries'])}")
    if "scale" in record:
        s = record["scale"]
        lines.append(f"world:   {s['units']}; right within {s['right']:g} "
                     f"({s['sources']['right']}), negatives farther than "
                     f"{s['negative_radius']:g} ({s['sources']['negative_radius']})")
    return "\n".join([*lines, f"page:    {out / BUILD_PAGE}",
                      f"serve:   perloc serve {out / record['model']}"])


def _check_table(c: dict) -> str:
    precision = "-" if c["precision"] is None else f"{100 * c['precision']:.1f}%"
    return (f"<p>{c['what']}.</p><table><tr><th>right within {c['right_radius']:g} "
            f"{c['units']}</th><th>answered at the threshold</th>"
            "<th>precision of answers</th><th>ECE</th></tr>"
            f"<tr><td>{100 * c['right']:.1f}%</td><td>{100 * c['answered']:.1f}%</td>"
            f"<td>{precision}</td><td>{c['ece']:.3f}</td></tr></table>")


def build_html(record: dict) -> str:
    """The build's page, in the report's style."""
    from html import escape

    from perloc.evaluate.report import page_html

    c = record["check"]
    rows = "".join(f"<tr><td>{escape(s['step'])}</td><td>{s['seconds']:.1f}</td></tr>"
                   for s in record["steps"])
    sizes = "".join(f"<tr><td>{escape(k)}</td><td>{_mb(v)}</td></tr>"
                    for k, v in record["sizes"].items())
    body = [
        "<h1>perloc build</h1>",
        f"<p>Model <code>{escape(record['model'])}</code> ({escape(record['encoding'])}); "
        f"serve it with <code>perloc serve {escape(record['model'])}</code>.</p>",
        "<h2>Self-check</h2>", _check_table(c),
    ]
    if "queries" in c:
        body += ["<h2>Labelled queries</h2>", _check_table(c["queries"])]
    if "scale" in record:
        s = record["scale"]
        body.append(f"<h2>World</h2><p>Units: {escape(s['units'])}; right within "
                    f"{s['right']:g} ({escape(s['sources']['right'])}); hard negatives "
                    f"farther than {s['negative_radius']:g} "
                    f"({escape(s['sources']['negative_radius'])}).</p>")
    body += [
        "<h2>Steps</h2><table><tr><th>step</th><th>seconds</th></tr>" + rows + "</table>",
        "<h2>Sizes</h2><table><tr><th>what</th><th>size</th></tr>" + sizes + "</table>",
    ]
    return page_html("perloc build", body)
