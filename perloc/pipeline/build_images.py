"""``perloc build --images DIR``: a person's own images to a served model in one command.

A frame sequence (a robot, a dashcam), a Mapillary or KartaView download, phone photos
with EXIF GPS, or a VPR-methods-evaluation folder (``database/`` and ``queries/`` with
``@UTM@`` names). The same short sequence of steps as the Street View build
(:mod:`perloc.pipeline.build`), each skipping what its output already holds:

1. **positions**: the images linked into ``OUT/dataset`` (the data stays where it is) and
   their positions in ``OUT/dataset/positions.csv``, from a CSV, ``@UTM@`` names, EXIF or
   frame numbers (:func:`perloc.evaluate.importers.folder_positions`);
2. **features**, 3. **encode**, 4. **train**: as the Street View build, with the
   negatives' radius from the flag or from the spacing of the positions;
5. **confidence**: the map fitted on tuning photos made from the images themselves, each
   localized with its own neighbourhood left out, some with a whole stretch of the world
   left out as an unknown place (:mod:`perloc.localize.image_tuning`);
6. **check**: other such photos (another seed) with the map, and, where the folder has
   labelled query photos (``queries/``, or ``--queries CSV``), those.

``OUT/build.json`` records each step, the world's scale and where each radius came from.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.evaluate.importers import BenchmarkFormatError, folder_positions, write_position_table
from perloc.evaluate.tune import FrozenSettings, train_config
from perloc.features.encode import PER_IMAGE, encoding_step
from perloc.features.images import ImageSourceError, list_images
from perloc.features.methods import PixelImageEncoder, parse_method
from perloc.geo.naming import parse_file_name
from perloc.geo.scale import NEGATIVE_SPACINGS, WorldScale
from perloc.io import atomic_write_json, file_digest
from perloc.layout import (
    CHECK_FOLDER,
    CHECK_RECORD,
    DATASET,
    MODELS,
    POSITIONS_TABLE,
)
from perloc.learn.negatives import fitting_radius
from perloc.learn.train import training_step
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.answer import KNOWN
from perloc.localize.batch import (
    localize_photos,
    panorama_exclusions,
    position_errors,
    read_query_table,
)
from perloc.localize.image_tuning import (
    ImageTuningConfig,
    fit_image_confidence,
    make_image_tuning_photos,
)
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

STEPS = ("positions", "features", "encode", "train", "confidence", "check")
# the shortlist's encoding of a build from images: chosen on Gardens Point's tuning frames
# (night_right 000-049 and day_left against day_right: DenseVLAD's raw recall@1 51, the
# benchmark's synthetic choice FV128+DenseVLAD 50 on the first half and 18 on the second,
# FV128 17); the synthetic tuning city chose the fusion, the real frames decide
IMAGE_ENCODING = "densevlad4096"
# a pixel encoding's descriptors from each sampled image: the local model's own bound
# (DenseVLAD's 500,000 descriptors) spread over at most this many an image, the sample the
# encoding was chosen with on those frames (200 images x 1,000); a detected-keypoint
# encoding (--encoding fv128) takes perloc.features.encode's bounded default
PIXEL_PER_IMAGE = 1000


def encoder_per_image(name: str) -> int:
    return PIXEL_PER_IMAGE if isinstance(parse_method(name), PixelImageEncoder) else PER_IMAGE


@dataclass(frozen=True)
class ImageBuildConfig:
    images: Path  # the folder of images (or a VPR folder with database/ and queries/)
    positions: Path | None = None  # a CSV of positions (file and lat/lng, utm or x/y)
    source: str | None = None  # "csv", "utm-names", "exif", "sequence" (None: found)
    step: float | None = None  # a sequence's frame-number step (None: the smallest gap)
    queries: Path | None = None  # labelled query photos for the check (a CSV)
    encoding: str = IMAGE_ENCODING
    settings: str | Path = DEFAULT_SETTINGS
    right: float | None = None  # an answer this close is right (None: the world's)
    negative_radius: float | None = None  # None: NEGATIVE_SPACINGS spacings, or the
    #                                       settings' metres in a geographic world
    tuning_photos: int = 300
    check_photos: int = 100
    seed: int = 0
    workers: int | None = None

    @property
    def database(self) -> Path:
        """The database images: ``database/`` of a VPR-methods-evaluation folder."""
        inner = Path(self.images) / "database"
        return inner if inner.is_dir() and (Path(self.images) / "queries").is_dir() \
            else Path(self.images)

    @property
    def query_folder(self) -> Path | None:
        return Path(self.images) / "queries" if self.database != Path(self.images) else None


def positions_step(config: ImageBuildConfig, dataset: Path) -> tuple[list[dict], str]:
    """The images linked into ``dataset`` and their positions table (rewritten every run,
    from its sources: a changed CSV changes what follows it)."""
    try:
        rows, source = folder_positions(config.database, config.source, config.positions,
                                        config.step)
    except (BenchmarkFormatError, ImageSourceError) as exc:
        raise BuildError(str(exc)) from None
    root = config.database.resolve()
    for r in rows:
        link = dataset / r["file"]
        if not link.is_symlink() and not link.exists():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(root / r["file"])
    write_position_table(rows, dataset / POSITIONS_TABLE)
    return rows, source


def world_scale(rows: list[dict], config: ImageBuildConfig) -> tuple[WorldScale, dict]:
    """The world's scale (its right radius from ``config.right`` when given) and where each
    radius came from."""
    geographic = all(r["lat"] not in ("", None) for r in rows) or all(
        _utm_name(r["file"]) for r in rows)
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    scale = WorldScale.of(xy, geographic)
    sources = {"right": "street" if geographic else "spacing"}
    if config.right is not None:
        scale = replace(scale, right=float(config.right))
        sources["right"] = "flag"
    return scale, sources


def _utm_name(name: str) -> bool:
    try:
        parse_file_name(Path(name).name)
        return True
    except (ValueError, KeyError):
        return False


def _training(config: ImageBuildConfig, scale: WorldScale, positions: np.ndarray,
              sources: dict):
    try:
        frozen = FrozenSettings.load(Path(config.settings))
    except PerlocError as exc:
        raise BuildError(str(exc)) from None
    if config.encoding not in frozen.per_encoding:
        raise BuildError(f"{config.settings}: no frozen settings for encoding "
                         f"{config.encoding!r} (it has {', '.join(sorted(frozen.per_encoding))})")
    training = train_config(frozen.per_encoding[config.encoding])
    if config.negative_radius is not None:
        radius, sources["negative_radius"] = float(config.negative_radius), "flag"
    elif scale.geographic:
        radius, sources["negative_radius"] = training.negatives.radius, "settings"
    else:
        radius = NEGATIVE_SPACINGS * (scale.spacing or 1.0)
        sources["negative_radius"] = f"{NEGATIVE_SPACINGS:g} spacings"
    # a world smaller than the radius was meant for: narrowed so that every image keeps
    # enough far images to mine (said in build.json)
    fitted = fitting_radius(positions, radius, training.negatives.count,
                            step=scale.spacing or 10.0)
    if fitted != radius:
        sources["negative_radius"] += f", narrowed from {radius:g} (a small world)"
    training = replace(training, negatives=replace(training.negatives, radius=fitted),
                       # the positives' radius is in metres: a world of frames has none
                       use_positives=training.use_positives if scale.geographic else False)
    return training.validate()


def _measure(localizer, rows: list[dict], exclusions, workers, progress: bool) -> dict:
    from perloc.evaluate.answers import expected_calibration_error

    answers = localize_photos(localizer, [r["path"] for r in rows], n_workers=workers,
                              progress=progress, exclusions=exclusions)
    right = position_errors(answers, rows) <= localizer.config.correct_radius
    known = np.array([a.verdict == KNOWN for a in answers])
    prob = np.array([a.probability if a.probability is not None else np.nan for a in answers])
    return {"photos": len(rows), "right": float(right.mean()),
            "answered": float(known.mean()),
            "precision": float(right[known].mean()) if known.any() else None,
            "precision_target": localizer.config.precision,
            "ece": float(expected_calibration_error(prob, right)),
            "right_radius": localizer.config.correct_radius, "units": localizer.scale.units}


def check_step(localizer, out: Path, config: ImageBuildConfig, queries: Path | None,
               progress: bool = False) -> dict:
    """Tuning photos of another seed (each without its neighbourhood) and the labelled
    queries, if any, localized with the map; kept in ``out/check.json`` with its inputs'
    checksums and reused while they are the same."""
    table = make_image_tuning_photos(
        localizer.dataset, localizer.model.database.names, localizer.positions,
        localizer.scale, out, ImageTuningConfig(photos=config.check_photos,
                                                seed=config.seed + 1), progress)
    inputs = {"photos": file_digest(table), "model": localizer.model_checksum,
              "confidence": localizer.confidence.to_json(),
              "queries": file_digest(queries) if queries is not None else None}
    done = checked(out, inputs)
    if done is not None:
        return done
    rows = read_query_table(table)
    result = _measure(localizer, rows, panorama_exclusions(localizer, rows), config.workers,
                      progress)
    result["what"] = (f"{len(rows)} photos made from the images themselves (another seed "
                      "than the tuning ones), each localized without its neighbourhood")
    if queries is not None:
        labelled = read_query_table(queries)
        result["queries"] = {**_measure(localizer, labelled, None, config.workers, progress),
                             "what": f"{len(labelled)} labelled query photos ({queries})"}
    atomic_write_json(out / CHECK_RECORD, {"inputs": inputs, "result": result})
    return result


def _query_table(config: ImageBuildConfig, out: Path) -> Path | None:
    """The labelled queries' CSV: given, or written for a VPR folder's ``queries/``."""
    if config.queries is not None:
        return Path(config.queries)
    if config.query_folder is None:
        return None

    rows, _ = folder_positions(config.query_folder, "utm-names")
    rows = [{**r, "file": str((config.query_folder / r["file"]).resolve())} for r in rows]
    return write_position_table(rows, out / CHECK_FOLDER / "queries.csv")


def run_image_build(config: ImageBuildConfig, out: str | Path, progress: bool = True) -> dict:
    """Every step into ``out``; the record. Steps that are done are skipped."""
    out = Path(out)
    dataset = out / DATASET
    record: dict = {"format": "perloc-build", "version": 1, "kind": "images",
                    "images": str(Path(config.images).resolve()), "encoding": config.encoding,
                    "dataset": DATASET, "steps": []}

    step = StepRunner(record, STEPS, progress)

    with writing(out, "perloc build"), shared_cluster(config.workers):
        rows, source = step("positions", lambda: positions_step(config, dataset))
        scale, sources = world_scale(rows, config)
        positions = np.array([[float(r["x"]), float(r["y"])] for r in rows])
        training = _training(config, scale, positions, sources)
        queries = _query_table(config, out)
        table = dataset / POSITIONS_TABLE

        step("features", lambda: features_step(dataset, *list_images(dataset, table),
                                               config.workers, progress))
        enc = step("encode", lambda: encoding_step(dataset, config.encoding,
                                                   per_image=encoder_per_image(config.encoding),
                                                   progress=progress))
        model = step("train", lambda: training_step(enc, dataset / MODELS / enc.name, training,
                                                    progress=progress, n_workers=config.workers,
                                                    positions_csv=table))
        localizer = Localizer(model, LocalizeConfig(correct_radius=scale.right),
                              confidence=False)
        tuning = ImageTuningConfig(photos=config.tuning_photos, seed=config.seed)
        fitted = step("confidence", lambda: fit_image_confidence(
            localizer, tuning, n_workers=config.workers, progress=progress))
        localizer = localizer.with_confidence(fitted)
        record["check"] = step("check", lambda: check_step(localizer, out / CHECK_FOLDER,
                                                           config, queries, progress))
        record["positions"] = {"source": source, "images": len(rows)}
        record["scale"] = {**scale.to_json(),
                           "negative_radius": training.negatives.radius,
                           "sources": sources}
        return finish_record(record, out, config, model, enc,
                             fitted.threshold(localizer.config.precision))
