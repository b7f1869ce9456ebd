"""Many photos at once (on Dask, one Localizer per worker process) and the confidence map
fitted on tuning queries of known position (``perloc fit-confidence``)."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from perloc.features.dense import DenseConfig
from perloc.features.matching import MatchConfig
from perloc.geo.positions import POSITION_COLUMNS, row_position
from perloc.geo.prior import Prior
from perloc.geo.views import read_views
from perloc.io import file_digest
from perloc.layout import QUERIES, SELF_TUNING
from perloc.localize.answer import UNKNOWN, Localization
from perloc.localize.confidence import (
    CONFIDENCE_FILE,
    ConfidenceError,
    ConfidenceMap,
    evidence_vector,
)
from perloc.localize.config import Correspondences, LocalizeConfig, LocalizeError
from perloc.localize.localizer import Localizer
from perloc.localize.pose import PoseConfig
from perloc.localize.self_tuning import (
    GPS_ERROR,
    RECIPE_FILE,
    GpsError,
    SelfTuningConfig,
    make_tuning_photos,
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
                    config_json: str, paths: list[str],
                    exclusions: list[list[int]] | None = None,
                    near: list[Prior | None] | None = None,
                    correspondences: Correspondences | None = None) -> list[Localization]:
    key = (model, dataset, confidence_json, config_json, correspondences)
    loc = _WORKER_LOCALIZERS.get(key)
    if loc is None:  # one per worker process, reused by its later chunks
        # the earlier one (another step's map) goes first: its dense-grid cache would
        # otherwise stay beside the new one's while that fills
        _WORKER_LOCALIZERS.clear()
        confidence = (ConfidenceMap.from_json(json.loads(confidence_json))
                      if confidence_json else False)  # False: none, not the folder's
        loc = Localizer(model, _config_from_json(config_json), dataset,
                        confidence).with_correspondences(correspondences)
        _WORKER_LOCALIZERS[key] = loc
    return [_one(loc, p, ex, prior) for p, ex, prior in
            zip(paths, exclusions or [()] * len(paths), near or [None] * len(paths), strict=True)]


def _config_to_json(config: LocalizeConfig) -> str:
    return json.dumps(asdict(config), sort_keys=True)


# the settings a confidence map's evidence depends on: a map fitted with other values of
# these promises nothing at its threshold (the cache's size, the target precision and the
# floor of features change no evidence)
EVIDENCE_SETTINGS = ("shortlist", "calibration", "query_features", "database_features",
                     "match", "verification", "verify_error", "pose", "place_radius",
                     "pooled_views", "places", "dense_candidates", "dense_with_sparse",
                     "dense_sure_inliers", "dense_refine", "dense_coarse_views", "dense",
                     "correct_radius")


def settings_unlike_map(localizer: Localizer) -> list[str]:
    """The localizer's settings that differ from those its confidence map was fitted with
    (none without a map, or for a map that did not record them)."""
    m = localizer.confidence
    fitted = m.fitted_on.get("config") if m is not None else None
    if not fitted:
        return []
    now = json.loads(_config_to_json(localizer.config))
    return [k for k in EVIDENCE_SETTINGS if k in fitted and fitted[k] != now[k]]


def _config_from_json(text: str) -> LocalizeConfig:
    d = json.loads(text)
    return LocalizeConfig(**{**d, "match": MatchConfig(**d["match"]),
                             "pose": PoseConfig(**d["pose"]),
                             "dense": DenseConfig.from_json(d["dense"])})


def localize_photos(localizer: Localizer, paths: list[str | Path], runner: Runner | None = None,
                    scheduler: str | None = None, n_workers: int | None = 0,
                    chunk: int = 8, progress: bool = False,
                    confidence: str | Path | None = "",
                    exclusions: list[list[int]] | None = None,
                    near: Prior | list[Prior | None] | None = None) -> list[Localization]:
    """The answers for photo files, in order; on a Dask cluster unless ``n_workers=0``.

    An unreadable photo gets an "unknown" answer with the reason, not an exception.
    ``confidence``: "" = the localizer's own map (the model's, or one given to it, e.g.
    fitted on another city), None = none, a path = that map. ``exclusions``: per photo,
    database indices left out of its shortlist; ``near``: a position prior for every photo
    (:meth:`Localizer.localize`), or one per photo (None: that photo has none).
    """
    paths = [str(p) for p in paths]
    priors = list(near) if isinstance(near, list | tuple) else [near] * len(paths)
    if len(priors) != len(paths):
        raise ValueError(f"{len(priors)} priors for {len(paths)} photos")
    if exclusions is None:
        exclusions = [[] for _ in paths]
    elif len(exclusions) != len(paths):
        raise ValueError(f"{len(exclusions)} exclusions for {len(paths)} photos")
    runner, own = local_runner(runner, scheduler, n_workers)
    try:
        if runner.inline:
            chunks = [(paths[i:i + chunk], exclusions[i:i + chunk], priors[i:i + chunk])
                      for i in range(0, len(paths), chunk)]
            results = []
            for part in runner.map(lambda ps, ex, pr: [_one(localizer, p, e, n) for p, e, n
                                                       in zip(ps, ex, pr, strict=True)],
                                   chunks, desc="localize", progress=progress):
                results.extend(part)
            return results
        chosen = (localizer.confidence if confidence == "" else
                  localizer.load_confidence(confidence) if confidence else None)
        # the map itself travels to the workers: it may be in no file they can read
        conf = json.dumps(chosen.to_json()) if chosen is not None else None
        args = [(str(localizer.model.folder),
                 str(localizer.dataset), conf, _config_to_json(localizer.config),
                 paths[i:i + chunk], exclusions[i:i + chunk], priors[i:i + chunk],
                 localizer.correspondences)
                for i in range(0, len(paths), chunk)]
        results = []
        for part in runner.map(_localize_chunk, args, desc="localize", progress=progress):
            results.extend(part)
        return results
    finally:
        if own:
            runner.close()


def _one(localizer: Localizer, path: str, exclude=(), near: Prior | None = None
         ) -> Localization:
    try:
        return localizer.localize(read_photo(path), path, exclude, near)
    except LocalizeError as exc:
        return Localization(path, UNKNOWN, str(exc).split(": ", 1)[-1])


def read_query_table(queries_csv: str | Path, positions: bool = True) -> list[dict]:
    """Rows of a queries CSV (``file`` relative to it or to its ``queries/``; its position
    as ``lat``/``lng``, ``utm_east``/``utm_north`` or, in a world without geography,
    ``x``/``y``, unless not
    ``positions``; optionally ``yaw``, ``pitch``, ``condition``), with absolute photo paths."""
    path = Path(queries_csv)
    if not path.is_file():
        raise LocalizeError(f"{path}: no such queries file")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    columns = set(rows[0]) if rows else set()
    if not rows or "file" not in columns or (positions and not any(
            set(c) <= columns for c in POSITION_COLUMNS)):
        raise LocalizeError(f"{path}: needs rows with file and lat, lng (or x, y) columns"
                            if positions else f"{path}: needs rows with a file column")
    for r in rows:
        # relative to the table, or to the queries/ folder beside it (an imported world's
        # layout, perloc.evaluate.worlds: queries.csv names the photos in queries/)
        photo = path.parent / r["file"]
        if not photo.exists() and (path.parent / QUERIES / r["file"]).exists():
            photo = path.parent / QUERIES / r["file"]
        r["path"] = str(photo)
    return rows


def position_errors(answers: list[Localization], rows: list[dict]) -> np.ndarray:
    """The distance (the world's units) from each answer to the row's true position (inf:
    none)."""
    out = np.full(len(answers), np.inf)
    for i, (a, r) in enumerate(zip(answers, rows, strict=True)):
        if a.east is None:
            continue
        x, y = row_position(r)
        out[i] = float(np.hypot(a.east - x, a.north - y))
    return out


def current_confidence_map(path: Path, localizer: Localizer, queries_csv: str | Path,
                           recipe: dict | None, priors: GpsError | None = None
                           ) -> ConfidenceMap | None:
    """The map at ``path`` when it was fitted on exactly these inputs, else None."""
    try:
        m = ConfidenceMap.load(path)
    except (ConfidenceError, KeyError, TypeError):
        return None  # none, or unreadable: fit it again
    done = m.fitted_on
    wanted = {"queries_checksum": file_digest(queries_csv),
              "model_checksum": localizer.model_checksum,
              "config": json.loads(_config_to_json(localizer.config)),
              "self_tuning": recipe, "priors": _priors_json(priors),
              "matches": _matches_json(localizer)}
    return m if all(done.get(k) == v for k, v in wanted.items()) else None


def _matches_json(localizer: Localizer) -> dict | None:
    """Where the localizer's matches come from (None: perloc's own)."""
    source = localizer.correspondences
    return json.loads(json.dumps(source.to_json())) if source is not None else None


def _priors_json(priors: GpsError | None) -> dict | None:
    """The priors' settings as they read back from JSON (lists, not tuples)."""
    return json.loads(json.dumps(asdict(priors))) if priors is not None else None


def panorama_exclusions(localizer: Localizer, rows: list[dict]) -> list[list[int]] | None:
    """Per row with a ``pano_id`` (a photo cut from that panorama), the database indices of
    the panorama's views, and of views synthesized from it, and with a ``left_out`` radius
    (a photo of a place the model must not know) of every view within that many metres of
    the row's position; None when no row names one."""
    if not any(r.get("pano_id") or float(r.get("left_out") or 0.0) > 0 for r in rows):
        return None
    index = {name: i for i, name in enumerate(localizer.model.database.names)}
    of_pano: dict[str, list[int]] = {}
    for v in read_views(localizer.dataset) or []:
        i = index.get(v["file"])
        if i is None:
            continue
        for pano in {v.get("pano_id"), v.get("source_pano")} - {None, ""}:
            of_pano.setdefault(pano, []).append(i)
    out = []
    for r in rows:
        left = set(of_pano.get(r.get("pano_id") or "", []))
        radius = float(r.get("left_out") or 0.0)
        if radius > 0:
            x, y = row_position(r)
            d = np.hypot(localizer.positions[:, 0] - x, localizer.positions[:, 1] - y)
            left.update(np.flatnonzero(d <= radius).tolist())
        out.append(sorted(left))
    return out


def fit_confidence(localizer: Localizer, queries_csv: str | Path, runner: Runner | None = None,
                   n_workers: int | None = 0, progress: bool = False,
                   save: bool = True, recipe: dict | None = None,
                   overwrite: bool = False, priors: GpsError | None = None) -> ConfidenceMap:
    """Localize the tuning queries, fit the map of evidence to P(right), store it in the
    model folder (``confidence.json``) with what it was fitted on. Rows with a ``pano_id``
    (photos cut from the dataset's own panoramas, :mod:`perloc.localize.self_tuning`) are
    localized without that panorama's views. With ``priors``, a share of the rows is
    localized once more with a GPS prior drawn around its position, so that the map knows
    what a prior changes (``perloc localize --near``).

    A map already stored for the same model, queries (by checksum), settings and recipe is
    loaded, not fitted again, unless ``overwrite``."""
    if save:  # it writes into the model folder: one writer at a time, refused at once
        with writing(localizer.model.folder, "perloc fit-confidence"):
            path = localizer.model.folder / CONFIDENCE_FILE
            current = (None if overwrite else
                       current_confidence_map(path, localizer, queries_csv, recipe, priors))
            if current is not None:
                return current
            fitted = fit_confidence(localizer, queries_csv, runner, n_workers, progress, False,
                                    recipe, priors=priors)
            fitted.save(localizer.model.folder / CONFIDENCE_FILE)
            return fitted
    rows = read_query_table(queries_csv)
    plain = localizer.with_confidence(False)
    exclusions = panorama_exclusions(localizer, rows)
    drawn = dict(priors.draw(rows)) if priors is not None else {}
    # a photo with a prior right after its own first run: the worker's memo then has its
    # features and most of its matches (perloc.localize.verification.PhotoMemo)
    order: list[tuple[int, Prior | None]] = []
    for i in range(len(rows)):
        order += [(i, None), (i, drawn[i])] if i in drawn else [(i, None)]
    made = localize_photos(plain, [rows[i]["path"] for i, _ in order], runner,
                           n_workers=n_workers, progress=progress, confidence=None,
                           exclusions=[exclusions[i] for i, _ in order] if exclusions else None,
                           near=[p for _, p in order])
    # the answers without a prior in the rows' order, then those with one
    answers = ([a for (_, p), a in zip(order, made, strict=True) if p is None] +
               [a for (_, p), a in zip(order, made, strict=True) if p is not None])
    rows = rows + [rows[i] for i in sorted(drawn)]
    errors = position_errors(answers, rows)
    right = errors <= localizer.config.correct_radius
    X = np.array([evidence_vector(a.evidence) for a in answers])  # noqa: N806
    radius, scale = {}, {}
    sigma = np.array([a.evidence.position_sigma if a.evidence else np.nan for a in answers])
    for source in ("pose", "view"):
        m = right & np.array([a.position_source == source for a in answers])
        if m.sum() >= 5:
            radius[source] = float(np.quantile(errors[m], 0.9))
            ok = m & (sigma > 0)
            if ok.sum() >= 5:  # the radius of an answer: this times its own sigma
                scale[source] = float(np.quantile(errors[ok] / sigma[ok], 0.9))
    fitted_on = {"queries": str(Path(queries_csv).resolve()), "count": len(rows),
                 "right": int(right.sum()), "queries_checksum": file_digest(queries_csv),
                 "model_checksum": localizer.model_checksum,
                 "correct_radius": localizer.config.correct_radius,
                 "config": json.loads(_config_to_json(localizer.config))}
    if recipe is not None:  # how the tuning photos were made (self-supervised ones)
        fitted_on["self_tuning"] = recipe
    if priors is not None:  # count: the answers, those with a prior included
        fitted_on["priors"] = _priors_json(priors)
    if localizer.correspondences is not None:  # another matcher's inlier counts
        fitted_on["matches"] = _matches_json(localizer)
    return ConfidenceMap(fitted_on=fitted_on, radius=radius, radius_scale=scale).fit(X, right)


def fit_self_confidence(localizer: Localizer,
                        config: SelfTuningConfig = SelfTuningConfig(),
                        runner: Runner | None = None, n_workers: int | None = 0,
                        progress: bool = False,
                        overwrite: bool = False, priors: GpsError | None = GPS_ERROR):
    """The confidence map of ``localizer``'s model fitted on tuning photos cut from its own
    dataset (in ``MODEL/self_tuning/``), stored as ``confidence.json`` with the recipe; the
    stored map when it was fitted so already (unless ``overwrite``). ``priors``: a share of
    the photos localized once more with a drawn GPS prior (None: none)."""
    folder = localizer.model.folder
    # one cluster cuts the photos and localizes them (outside a shared one, each would
    # start its own)
    runner, own = local_runner(runner, None, n_workers)
    try:
        with writing(folder, "perloc fit-confidence"):
            out = folder / SELF_TUNING
            table = make_tuning_photos(localizer.dataset, out, config, progress, runner)
            recipe = json.loads((out / RECIPE_FILE).read_text())
            current = (None if overwrite else
                       current_confidence_map(folder / CONFIDENCE_FILE, localizer, table,
                                              recipe, priors))
            if current is not None:
                return current
            fitted = fit_confidence(localizer, table, runner, progress=progress, save=False,
                                    recipe=recipe, priors=priors)
            fitted.save(folder / CONFIDENCE_FILE)
            return fitted
    finally:
        if own:
            runner.close()
