"""Many photos at once (on Dask, one Localizer per worker process) and the confidence map
fitted on tuning queries of known position (``perloc fit-confidence``)."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from perloc.collect.naming import to_utm
from perloc.io import file_digest
from perloc.localize.confidence import CONFIDENCE_FILE, ConfidenceMap, evidence_vector
from perloc.localize.localizer import (
    UNKNOWN,
    Localization,
    LocalizeConfig,
    LocalizeError,
    Localizer,
)
from perloc.locks import writing
from perloc.parallel import Runner, local_runner

_WORKER_LOCALIZERS: dict[tuple, Localizer] = {}


def read_photo(path: str | Path) -> np.ndarray:
    """A photo as a BGR array; LocalizeError naming it when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise LocalizeError(f"{path}: no such file")
    image = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise LocalizeError(f"{path}: not a readable image")
    return image


def _localize_chunk(model: str, dataset: str | None, confidence_json: str | None,
                    config_json: str, paths: list[str]) -> list[Localization]:
    key = (model, dataset, confidence_json, config_json)
    loc = _WORKER_LOCALIZERS.get(key)
    if loc is None:  # one per worker process, reused by its later chunks
        confidence = (ConfidenceMap.from_json(json.loads(confidence_json))
                      if confidence_json else None)
        loc = Localizer(model, _config_from_json(config_json), dataset, confidence)
        _WORKER_LOCALIZERS.clear()
        _WORKER_LOCALIZERS[key] = loc
    out = []
    for p in paths:
        try:
            out.append(loc.localize(read_photo(p), str(p)))
        except LocalizeError as exc:
            out.append(Localization(str(p), UNKNOWN, str(exc).split(": ", 1)[-1]))
    return out


def _config_to_json(config: LocalizeConfig) -> str:
    return json.dumps(asdict(config), sort_keys=True)


def _config_from_json(text: str) -> LocalizeConfig:
    from perloc.features.matching import MatchConfig
    from perloc.localize.pose import PoseConfig

    d = json.loads(text)
    return LocalizeConfig(**{**d, "match": MatchConfig(**d["match"]),
                             "pose": PoseConfig(**d["pose"])})


def localize_photos(localizer: Localizer, paths: list[str | Path], runner: Runner | None = None,
                    scheduler: str | None = None, n_workers: int | None = 0,
                    chunk: int = 8, progress: bool = False,
                    confidence: str | Path | None = "") -> list[Localization]:
    """The answers for photo files, in order; on a Dask cluster unless ``n_workers=0``.

    An unreadable photo gets an "unknown" answer with the reason, not an exception.
    ``confidence``: "" = the localizer's own map (the model's, or one given to it, e.g.
    fitted on another city), None = none, a path = that map.
    """
    paths = [str(p) for p in paths]
    runner, own = local_runner(runner, scheduler, n_workers)
    try:
        if runner.inline:
            chunks = [paths[i:i + chunk] for i in range(0, len(paths), chunk)]
            results = []
            for part in runner.map(lambda ps: [_one(localizer, p) for p in ps],
                                   [(c,) for c in chunks], desc="localize",
                                   progress=progress):
                results.extend(part)
            return results
        chosen = (localizer.confidence if confidence == "" else
                  localizer._confidence(confidence) if confidence else None)
        # the map itself travels to the workers: it may be in no file they can read
        conf = json.dumps(chosen.to_json()) if chosen is not None else None
        args = [(str(localizer.model.folder),
                 str(localizer.dataset), conf, _config_to_json(localizer.config),
                 paths[i:i + chunk]) for i in range(0, len(paths), chunk)]
        results = []
        for part in runner.map(_localize_chunk, args, desc="localize", progress=progress):
            results.extend(part)
        return results
    finally:
        if own:
            runner.close()


def _one(localizer: Localizer, path: str) -> Localization:
    try:
        return localizer.localize(read_photo(path), path)
    except LocalizeError as exc:
        return Localization(path, UNKNOWN, str(exc).split(": ", 1)[-1])


def read_query_table(queries_csv: str | Path, positions: bool = True) -> list[dict]:
    """Rows of a queries CSV (``file`` relative to it, ``lat``, ``lng`` unless not
    ``positions``; optionally ``yaw``, ``pitch``, ``condition``), with absolute photo paths."""
    path = Path(queries_csv)
    if not path.is_file():
        raise LocalizeError(f"{path}: no such queries file")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    needed = {"file", "lat", "lng"} if positions else {"file"}
    if not rows or not needed <= set(rows[0]):
        raise LocalizeError(f"{path}: needs rows with {', '.join(sorted(needed))} columns")
    for r in rows:
        r["path"] = str(path.parent / r["file"])
    return rows


def position_errors(answers: list[Localization], rows: list[dict]) -> np.ndarray:
    """Metres between each answer's position and the row's true position (inf: none)."""
    out = np.full(len(answers), np.inf)
    for i, (a, r) in enumerate(zip(answers, rows, strict=True)):
        if a.east is None:
            continue
        truth = to_utm(float(r["lat"]), float(r["lng"]))
        out[i] = float(np.hypot(a.east - truth.easting, a.north - truth.northing))
    return out


def fit_confidence(localizer: Localizer, queries_csv: str | Path, runner: Runner | None = None,
                   n_workers: int | None = 0, progress: bool = False,
                   save: bool = True) -> ConfidenceMap:
    """Localize the tuning queries, fit the map of evidence to P(right), store it in the
    model folder (``confidence.json``) with what it was fitted on."""
    if save:  # it writes into the model folder: one writer at a time, refused at once
        with writing(localizer.model.folder, "perloc fit-confidence"):
            fitted = fit_confidence(localizer, queries_csv, runner, n_workers, progress, False)
            fitted.save(localizer.model.folder / CONFIDENCE_FILE)
            return fitted
    rows = read_query_table(queries_csv)
    plain = localizer.with_config()
    plain.confidence, plain._threshold = None, None
    answers = localize_photos(plain, [r["path"] for r in rows], runner, n_workers=n_workers,
                              progress=progress, confidence=None)
    errors = position_errors(answers, rows)
    right = errors <= localizer.config.correct_radius
    X = np.array([evidence_vector(a.evidence) for a in answers])  # noqa: N806
    radius = {}
    for source in ("pose", "view"):
        e = errors[right & np.array([a.position_source == source for a in answers])]
        if len(e) >= 5:
            radius[source] = float(np.quantile(e, 0.9))
    fitted_on = {"queries": str(Path(queries_csv).resolve()), "count": len(rows),
                 "right": int(right.sum()), "queries_checksum": file_digest(queries_csv),
                 "model_checksum": localizer.model_checksum,
                 "correct_radius": localizer.config.correct_radius,
                 "config": json.loads(_config_to_json(localizer.config))}
    return ConfidenceMap(fitted_on=fitted_on, radius=radius).fit(X, right)
