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

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from perloc.collect.area import Area
from perloc.collect.client import ClientConfig
from perloc.collect.crawler import CrawlConfig, crawl, resume
from perloc.collect.dataset import SETTINGS_VIEWS, SETTINGS_ZOOM, ViewConfig
from perloc.collect.state import STATE_FILE
from perloc.errors import PerlocError
from perloc.evaluate.tune import FrozenSettings, train_config
from perloc.features.encode import SAMPLE_IMAGES, encoding_step
from perloc.features.images import list_images
from perloc.io import atomic_write_json, file_digest
from perloc.layout import (
    CHECK_FOLDER,
    CHECK_RECORD,
    DATASET,
    MODELS,
    VIEWS_TABLE,
)
from perloc.learn.train import training_step
from perloc.localize import Localizer
from perloc.localize.answer import KNOWN
from perloc.localize.batch import (
    fit_self_confidence,
    localize_photos,
    panorama_exclusions,
    position_errors,
    read_query_table,
)
from perloc.localize.self_tuning import SelfTuningConfig, make_tuning_photos
from perloc.locks import writing
from perloc.parallel import shared_cluster
from perloc.pipeline.steps import (
    DEFAULT_SETTINGS,
    BuildError,
    StepRunner,
    checked,
    features_step,
    finish_record,
)

STEPS = ("collect", "features", "encode", "train", "confidence", "check")


@dataclass(frozen=True)
class BuildConfig:
    area: Area
    seeds: tuple[str, ...] = ()  # where the crawl starts (default: the area's centre)
    client: ClientConfig = field(default_factory=ClientConfig)
    history: bool = True
    # the views and zoom the settings were chosen on (perloc.collect.dataset), with depth
    zoom: int = SETTINGS_ZOOM
    max_panoramas: int | None = None
    views: ViewConfig = replace(SETTINGS_VIEWS, depth=True)
    encoding: str | None = None  # default: the settings' localization encoding
    settings: str | Path = DEFAULT_SETTINGS  # frozen settings (perloc benchmark's file)
    negative_radius: float | None = None  # metres; default: the settings' (40 m)
    sample_images: int = SAMPLE_IMAGES  # the encoders' sample (perloc.features.encode)
    tuning_photos: int = SelfTuningConfig.photos  # the confidence map's photos
    check_photos: int = 100
    seed: int = 0
    workers: int | None = None


def _training(config: BuildConfig):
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

    table = make_tuning_photos(dataset, out, SelfTuningConfig(photos=config.check_photos,
                                                              seed=config.seed + 1), progress,
                               n_workers=config.workers)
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


def run_build(config: BuildConfig, out: str | Path, progress: bool = True) -> dict:
    """Every step into ``out``; the record (what was built, where, each step's time and size,
    the check). Steps that are done are skipped."""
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

        step("features", lambda: features_step(dataset, *list_images(dataset),
                                               config.workers, progress))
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


