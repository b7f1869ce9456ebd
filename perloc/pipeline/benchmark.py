"""``perloc benchmark``: the thesis' effects on cities no setting was chosen on.

1. A **tuning city** (its own seed) is built, crawled and encoded; the training
   settings (C1, C2 and the number of hard negatives) are chosen on its queries by
   recall@1, per encoding, and frozen in ``OUT/settings.json`` with the tuning seed.
2. Each **test city** (other seeds; a settings file whose tuning seed is a test seed is
   refused) is built, trained with the frozen settings and evaluated on its queries.
3. Every method's recall@K per city and pooled over the cities, with 95% bootstrap
   intervals over queries, and recall@1 against the raw descriptor of the same encoding
   (paired difference with its interval, exact McNemar test): a method "beats raw" only
   where both say so. Recall@1 by query condition. Tables (Markdown, CSV) and figures in
   ``OUT/``; reruns reuse every city, encoding and model already done.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from perloc.collect.dataset import SETTINGS_VIEWS, SETTINGS_ZOOM, ViewConfig
from perloc.errors import PerlocError
from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
from perloc.evaluate.recall import (
    MethodResult,
    load_results,
    query_order,
    recall_from_ranks,
    results_with_conditions,
)
from perloc.evaluate.stats import compare, conditions_markdown, intervals_markdown, recall_intervals
from perloc.evaluate.tune import (
    AUTO,
    FrozenSettings,
    SettingsSearch,
    choose_settings,
    train_config,
)
from perloc.evaluate.worlds import ImportedWorld, prepare_gardens_point, prepare_nordland
from perloc.features.dense import DenseConfig
from perloc.features.encode import PER_IMAGE, SAMPLE_IMAGES, encoding_step
from perloc.features.encoding_folder import Encoding
from perloc.features.extract import extract_features
from perloc.features.images import list_images
from perloc.features.methods import parse_method
from perloc.features.sift import SiftConfig
from perloc.io import atomic_write_text
from perloc.layout import CONFIDENCE_FILE, FEATURES, MODELS, SETTINGS_FILE
from perloc.learn.calibration import CALIBRATIONS
from perloc.learn.database import load_database
from perloc.learn.negatives import fitting_radius
from perloc.learn.positives import VerifiedPairs
from perloc.learn.train import training_step
from perloc.localize import ConfidenceMap, Localizer, fit_confidence
from perloc.locks import writing
from perloc.parallel import shared_cluster
from perloc.sim.build import write_queries
from perloc.sim.city import City, CityConfig
from perloc.sim.config import DEFAULT_CAPTURES, UNKNOWN_SEED_OFFSET
from perloc.sim.crawl import crawl_city

KS = (1, 5, 10, 20)


class BenchmarkError(PerlocError):
    """A benchmark that cannot run as configured."""




@dataclass(frozen=True)
class BenchmarkConfig:
    tuning_seed: int = 100
    test_seeds: tuple[int, ...] = (1, 2, 3)
    blocks: tuple[int, int] = (2, 2)
    captures: int = 0  # the cities' first N captures of DEFAULT_CAPTURES (0: all of them)
    queries: int = 480
    tuning_queries: int = 240
    # sparse detected rootSIFT, dense grid descriptors (Torii et al.'s DenseVLAD) and their
    # fusion; the tuning city chooses which one localization's shortlist uses
    encodings: tuple[str, ...] = ("bow10k", "fv128", "densevlad4096", "fv128+densevlad4096")
    zoom: int = SETTINGS_ZOOM
    views: ViewConfig = SETTINGS_VIEWS
    # what the tuning city's search tries (perloc.evaluate.tune.SettingsSearch's defaults)
    negative_radius: float = SettingsSearch.negative_radius
    negative_counts: tuple[int, ...] = SettingsSearch.negative_counts
    negative_radii: tuple[float, ...] = SettingsSearch.negative_radii
    try_positives: bool = SettingsSearch.try_positives
    pvalue_ks: tuple[int, ...] = SettingsSearch.pvalue_ks
    grid_c1: tuple[float, ...] = SettingsSearch.grid_c1
    grid_c2: tuple[float, ...] = SettingsSearch.grid_c2
    pvalue_k: int = SettingsSearch.pvalue_k
    sample_images: int = SAMPLE_IMAGES  # the encoders' training sample
    per_image: int = PER_IMAGE
    dense_step: int = 2  # the dense grid's step in pixels (DenseVLAD's, vl_phow's default)
    threshold: float = SettingsSearch.threshold  # metres for a right answer
    # the localization step: its shortlist's encoding ("auto": the one with the best
    # recall@1 on the tuning city, at its chosen settings) and confidence map are chosen
    # and fitted on the tuning city and frozen; on every test city photos of another city
    # (seed + 1000) are the unknown places
    localize_encoding: str | None = AUTO
    unknown_photos: int = 160
    unknown_seed_offset: int = UNKNOWN_SEED_OFFSET
    imported: tuple[str, ...] = ()  # folders of imported worlds (perloc.evaluate.worlds)
    nordland: str | None = None  # a folder with Nordland's summer/ and winter/ frames
    nordland_frames: int = 2400
    # a folder with Gardens Point Walking's day_right/, day_left/, night_right/ frames: its
    # worlds (perloc.evaluate.worlds.GARDENS_POINT) beside the cities, localized
    gardens_point: str | None = None
    gardens_point_worlds: tuple[str, ...] = ("night", "night-tuning", "day_left")
    gardens_point_frames: int | None = None  # None: all; a short run's first queries
    # a settings file frozen by an earlier run on the same tuning city (perloc benchmark
    # --settings): its choices are used instead of choosing them again
    settings: str | None = None

    def city(self, seed: int):
        """The :class:`perloc.sim.city.CityConfig` of the city of ``seed``."""
        captures = DEFAULT_CAPTURES[:self.captures] if self.captures else DEFAULT_CAPTURES
        return CityConfig(seed=seed, blocks=self.blocks, captures=captures)

    def search(self) -> SettingsSearch:
        """What the tuning city's choice searches."""
        return SettingsSearch(self.negative_radius, self.negative_counts, self.negative_radii,
                              self.try_positives, self.pvalue_ks, self.grid_c1, self.grid_c2,
                              self.pvalue_k, self.threshold)

    def validate(self) -> BenchmarkConfig:
        if self.tuning_seed in self.test_seeds:
            raise BenchmarkError(f"tuning seed {self.tuning_seed} is also a test seed: "
                                 "settings must not be chosen on a city they are reported on")
        if not self.test_seeds:
            raise BenchmarkError("no test cities (--seeds)")
        if self.queries < 1 or self.tuning_queries < 1:
            raise BenchmarkError("cities need query photos (--queries, --tuning-queries)")
        if not 0 <= self.captures <= len(DEFAULT_CAPTURES):
            raise BenchmarkError(f"captures {self.captures}: 1 to {len(DEFAULT_CAPTURES)} "
                                 "(0: all of them)")
        if self.localize_encoding not in (None, AUTO, *self.encodings):
            raise BenchmarkError(f"localize encoding {self.localize_encoding}: not one of the "
                                 f"benchmark's encodings {', '.join(self.encodings)}")
        for seed in self.test_seeds:
            if seed + self.unknown_seed_offset in (*self.test_seeds, self.tuning_seed):
                raise BenchmarkError(f"city {seed}: its unknown places (seed "
                                     f"{seed + self.unknown_seed_offset}) would be a "
                                     "benchmark city")
        return self


def prepare_city(out: Path, seed: int, config: BenchmarkConfig, n_queries: int,
                 progress: bool = True) -> tuple[Path, Path]:
    """A city built, served, crawled, with features and every encoding (its encoded
    queries too); (dataset, queries.csv). Reuses what is there."""
    city = config.city(seed)
    dataset = crawl_city(out, city, config.zoom, n_queries, config.views,
                         writer="perloc benchmark")
    root, names = list_images(dataset)
    extract_features(root, names, dataset / FEATURES, progress=progress)
    for name in config.encodings:
        encoding_step(dataset, name, out / "city" / "queries",
                      sample_images=config.sample_images, per_image=config.per_image,
                      progress=progress, dense=DenseConfig(step=config.dense_step))
    return dataset, out / "city" / "queries.csv"


def encoding_recalls(results: list[MethodResult], frozen: FrozenSettings) -> dict[str, float]:
    """Each frozen encoding's recall@1 in a world's results: its model's default calibration
    (w-norm; p-value for BOW), the row its shortlist is."""
    out = {}
    for name in frozen.per_encoding:
        calibration = train_config(frozen.per_encoding[name]).default_calibration(
            parse_method(name).sparse)
        label = f"{name.upper()} {CALIBRATIONS[calibration].label}"
        row = next((r for r in results if r.method == label), None)
        if row is not None:
            out[name] = row.recall[1]
    return out


def run_benchmark(config: BenchmarkConfig, out: str | Path, progress: bool = True) -> dict:
    """The whole benchmark into ``out``; the summary (tables as text, settings)."""
    config = config.validate()
    out = Path(out)
    # each city's extra positives verified once, whichever training needs them first
    verified: dict[Path, VerifiedPairs] = {}
    # one writer per folder; the steps' Dask workers started once
    with writing(out, "perloc benchmark"), shared_cluster():
        imported = imported_worlds(out, config)  # a world that cannot be used: say so first
        settings_path = out / SETTINGS_FILE
        if config.settings and not settings_path.is_file():
            given = FrozenSettings.load(config.settings)  # refused with one line if not one
            if given.tuning_seed != config.tuning_seed:
                raise BenchmarkError(f"{config.settings}: chosen on city {given.tuning_seed}, "
                                     f"not the tuning city {config.tuning_seed}")
            given.save(settings_path)
        if settings_path.is_file():
            frozen = FrozenSettings.load(settings_path)
            if frozen.tuning_seed != config.tuning_seed:
                raise BenchmarkError(f"{settings_path}: chosen on city {frozen.tuning_seed}, not "
                                     f"{config.tuning_seed}; use another output folder")
        else:
            dataset, queries = prepare_city(out / f"tuning{config.tuning_seed}",
                                            config.tuning_seed, config, config.tuning_queries,
                                            progress)
            frozen = choose_settings(dataset, queries, config.encodings, config.search(),
                                     config.tuning_seed, progress,
                                     verified.setdefault(dataset, VerifiedPairs()))
            frozen.save(settings_path)
        worlds = {}
        if frozen.localize_encoding is not None and not frozen.localize_choice:
            # (settings frozen before the rule recorded how it chose)
            frozen.localize_choice = {"chosen": frozen.localize_encoding,
                                      "by": "the settings file, frozen before the rule"}
        if frozen.localize_encoding is None and config.localize_encoding:
            # the real tuning worlds first: the rule chooses on them where they are there
            worlds = {w.name: run_world(w, frozen, config, progress) for w in imported
                      if w.tuning}
            real = {name: encoding_recalls(results, frozen)
                    for name, results in worlds.items()}
            frozen.localize_encoding = frozen.choose_localize_encoding(
                config.localize_encoding, real)
            frozen.save(settings_path)
        frozen.check(config.test_seeds, str(settings_path))
        localize_encoding = frozen.localize_encoding if config.localize_encoding else None
        if localize_encoding is not None and localize_encoding not in config.encodings:
            raise BenchmarkError(f"{settings_path}: localization was frozen on "
                                 f"{localize_encoding}, not among the encodings "
                                 f"{', '.join(config.encodings)}; use another output folder")
        confidence = (frozen_confidence(out, config, frozen, progress, verified)
                      if localize_encoding else None)
        per_city: dict[int, tuple[list[MethodResult], list[str]]] = {}
        localization: dict[str, dict] = {}
        for seed in config.test_seeds:
            city_dir = out / f"city{seed}"
            dataset, queries = prepare_city(city_dir, seed, config, config.queries, progress)
            models = {}
            city_pairs = verified.setdefault(dataset, VerifiedPairs())
            for name in config.encodings:
                models[name] = training_step(Encoding.of(dataset, name), dataset / MODELS / name,
                                             train_config(frozen.per_encoding[name]),
                                             progress=progress, verified=city_pairs)
            eval_dir = city_dir / "evaluation"
            if not (eval_dir / "results.csv").is_file():
                evaluate_models(list(models.values()), queries, eval_dir,
                                EvaluateOptions(ks=KS, threshold=config.threshold))
            results, conditions = results_with_conditions(eval_dir, queries)
            if confidence is not None:
                summary = localize_city(city_dir, seed, models[localize_encoding],
                                        confidence, config, progress)
                localization[f"city {seed}"] = summary
                results.append(verified_result(summary, query_order(eval_dir, results)))
            per_city[seed] = (results, conditions)
        worlds |= {w.name: run_world(w, frozen, config, progress) for w in imported
                   if w.name not in worlds}
        return write_tables(out, per_city, frozen, config, localization, worlds)


def frozen_confidence(out: Path, config: BenchmarkConfig, frozen: FrozenSettings,
                      progress: bool = True, verified: dict[Path, VerifiedPairs] | None = None):
    """The localization's confidence map, fitted on the tuning city's queries with its model
    of the frozen settings, stored in ``OUT/confidence.json``: later used unchanged on the
    test cities."""
    path = out / CONFIDENCE_FILE
    if path.is_file():
        return ConfidenceMap.load(path)
    name = frozen.localize_encoding
    # (the settings may come from another run's file: the tuning city is built if missing)
    dataset, queries = prepare_city(out / f"tuning{config.tuning_seed}", config.tuning_seed,
                                    replace(config, encodings=(name,)),
                                    config.tuning_queries, progress)
    city_pairs = verified.setdefault(dataset, VerifiedPairs()) if verified is not None else None
    model = training_step(Encoding.of(dataset, name), dataset / MODELS / name,
                          train_config(frozen.per_encoding[name]), progress=progress,
                          verified=city_pairs)
    fitted = fit_confidence(Localizer(model), queries, n_workers=None, progress=progress,
                            save=False)
    fitted.fitted_on["tuning_seed"] = config.tuning_seed
    fitted.save(path)
    return fitted


def localize_city(city_dir: Path, seed: int, model: Path, confidence, config: BenchmarkConfig,
                  progress: bool = True) -> dict:
    """``perloc localize`` on a test city's queries and unknown-place photos with the frozen
    confidence map; its summary (kept in the city's evaluation folder)."""
    from perloc.evaluate.localization import evaluate_localization, load_summary

    eval_dir = city_dir / "evaluation"
    try:
        return load_summary(eval_dir)
    except (OSError, ValueError):
        pass
    unknown = city_dir / "city" / "unknown.csv"
    if not unknown.is_file():
        other = City(config.city(seed + config.unknown_seed_offset))
        write_queries(other, city_dir / "city", config.unknown_photos, folder="unknown",
                      query_pano_width=2048, progress=progress, workers=os.cpu_count() or 1)
    return evaluate_localization(Localizer(model, confidence=confidence),
                                 city_dir / "city" / "queries.csv", eval_dir,
                                 unknown_csv=unknown, ks=KS, n_workers=None,
                                 progress=progress)


def verified_result(summary: dict, order: list[str]) -> MethodResult:
    """The localization's ranks as a method, in the evaluation's query ``order`` (file
    names), so that it is paired with the other methods query by query."""
    with open(Path(summary["folder"]) / "answers.csv", newline="") as f:
        files = [Path(r["file"]).name for r in csv.DictReader(f)]
    by_name = dict(zip(files, summary["first_rank_after"], strict=True))
    first = np.asarray([by_name[Path(n).name] for n in order], np.int64)
    return MethodResult(summary["method"], recall_from_ranks(first, KS), first, 0)


def imported_worlds(out: Path, config: BenchmarkConfig) -> list:
    worlds = [ImportedWorld.load(folder) for folder in config.imported]
    if config.gardens_point:
        worlds[:0] = [prepare_gardens_point(config.gardens_point, out / f"gardens_point_{w}",
                                            w, config.gardens_point_frames, config.encodings)
                      for w in config.gardens_point_worlds]
    if config.nordland:
        worlds.insert(0, prepare_nordland(config.nordland, out / "nordland",
                                          config.nordland_frames))
    return worlds


def run_world(world, frozen: FrozenSettings, config: BenchmarkConfig,
              progress: bool = True) -> list[MethodResult]:
    """An imported world with the frozen settings of each of its encodings (its own
    negative radius and threshold: its positions' units are not the cities' metres; no
    extra positives, whose radius is in metres) and the benchmark's dense grid."""
    db = world.database
    root, names = list_images(db)
    sift = SiftConfig.from_json({**SiftConfig().to_json(), **world.sift})
    extract_features(root, names, db / FEATURES, sift, progress=progress)
    models = []
    for name in world.encodings:
        if name not in frozen.per_encoding:
            raise BenchmarkError(f"{world.folder}: encoding {name} has no frozen settings "
                                 f"(the benchmark chose {', '.join(frozen.per_encoding)})")
        enc = encoding_step(db, name, world.folder / "queries",
                            sample_images=world.sample_images, per_image=world.per_image,
                            progress=progress, dense=DenseConfig(step=config.dense_step))
        cfg = train_config(frozen.per_encoding[name])
        # the world's radius, narrowed where a small world (a short Nordland excerpt)
        # would leave an image fewer far images than the negatives asked for
        positions = load_database(enc, world.folder / "database.csv").positions
        radius = fitting_radius(positions, world.negative_radius, cfg.negatives.count)
        cfg = replace(cfg, negatives=replace(cfg.negatives, radius=radius),
                      use_positives=False)
        models.append(training_step(enc, db / MODELS / name, cfg, progress=progress,
                                    positions_csv=world.folder / "database.csv"))
    eval_dir = world.folder / "evaluation"
    if not (eval_dir / "results.csv").is_file():
        evaluate_models(models, world.queries_csv, eval_dir,
                        EvaluateOptions(ks=KS, threshold=world.threshold,
                                        localize=world.localize))
    return load_results(eval_dir)


def _pooled(per_city: dict) -> tuple[list[MethodResult], list[str]]:
    methods = [r.method for r in next(iter(per_city.values()))[0]]
    pooled, conditions = [], []
    for _, cond in per_city.values():
        conditions += cond
    for m in methods:
        first = np.concatenate([next(r for r in res if r.method == m).first_rank
                                for res, _ in per_city.values()])
        pooled.append(MethodResult(m, recall_from_ranks(first, KS), first, 0))
    return pooled, conditions


def _answers(summary: dict) -> dict[str, np.ndarray]:
    with open(Path(summary["folder"]) / "answers.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {"probability": np.array([float(r["probability"]) if r["probability"] else np.nan
                                     for r in rows]),
            "right": np.array([r["right"] == "1" for r in rows]),
            "answered": np.array([r["verdict"] == "known" for r in rows])}


def localization_markdown(localization: dict[str, dict]) -> str:
    """Per test city and pooled: the frozen confidence map's AUC-PR and ECE (95% bootstrap
    intervals), the share answered and their precision, unknown places rejected, the pose."""
    from perloc.evaluate import answers as am

    head = ["world", "queries", "AUC-PR [95% CI]", "ECE [95% CI]", "answered",
            "precision of answers [95% CI]", "unknown places answered 'unknown'",
            "right with a pose: median error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    pooled = {k: [] for k in ("probability", "right", "answered")}
    unknown = [0, 0]

    def row(label: str, a: dict, rejected: tuple[int, int], pose: str) -> str:
        p, y, ans = a["probability"], a["right"], a["answered"]
        ok = np.isfinite(p)
        auc = am.auc_pr(np.where(ok, p, -1.0), y)
        auc_ci = am.bootstrap_interval(lambda p_, y_: am.auc_pr(np.where(np.isfinite(p_), p_,
                                                                         -1.0), y_), p, y, n=300)
        ece = am.expected_calibration_error(p[ok], y[ok]) if ok.any() else float("nan")
        ece_ci = (am.bootstrap_interval(am.expected_calibration_error, p[ok], y[ok], n=300)
                  if ok.any() else (float("nan"),) * 2)
        prec = float(y[ans].mean()) if ans.any() else float("nan")
        prec_ci = (am.bootstrap_interval(np.mean, y[ans].astype(float), n=300)
                   if ans.any() else (float("nan"),) * 2)
        unk = f"{100 * rejected[0] / rejected[1]:.1f}% of {rejected[1]}" if rejected[1] else "-"
        return (f"| {label} | {len(p)} | {auc:.3f} [{auc_ci[0]:.3f}, {auc_ci[1]:.3f}] | "
                f"{ece:.3f} [{ece_ci[0]:.3f}, {ece_ci[1]:.3f}] | {100 * ans.mean():.1f}% | "
                f"{100 * prec:.1f} [{100 * prec_ci[0]:.1f}, {100 * prec_ci[1]:.1f}] | {unk} | "
                f"{pose} |")

    for label, summary in localization.items():
        a = _answers(summary)
        for k in pooled:
            pooled[k].append(a[k])
        u = summary.get("unknown_places") or {}
        rej = (round((u.get("answered_unknown") or 0) * u.get("count", 0)), u.get("count", 0))
        unknown = [unknown[0] + rej[0], unknown[1] + rej[1]]
        ps = summary["pose"]
        pose = (f"{100 * ps['share_of_queries']:.1f}% of queries: "
                f"{ps.get('median_answered_m', float('nan')):.2f} m, "
                f"{ps.get('median_heading_deg', float('nan')):.2f} deg")
        lines.append(row(label, a, rej, pose))
    if len(localization) > 1:
        lines.append(row("pooled", {k: np.concatenate(v) for k, v in pooled.items()},
                         tuple(unknown), ""))
    lines += ["", "Intervals: percentiles of the statistic over 300 resamplings of the "
                  "queries. The ECE of a resample is biased upward (its bins hold noise), so "
                  "its interval can lie above the estimate."]
    return "\n".join(lines) + "\n"


def write_tables(out: Path, per_city: dict, frozen: FrozenSettings, config: BenchmarkConfig,
                 localization: dict[str, dict] | None = None,
                 worlds: dict[str, list[MethodResult]] | None = None) -> dict:
    from perloc.evaluate.benchmark_figures import condition_bars, recall_curves_with_bands

    pooled, conditions = _pooled(per_city)
    parts = [f"# perloc benchmark\n\nSettings chosen on city {frozen.tuning_seed} (its own "
             f"seed) and frozen in {SETTINGS_FILE}; test cities {list(per_city)}, "
             f"{config.blocks[0]}x{config.blocks[1]} blocks, {config.queries} queries each.\n"]
    for seed, (results, _) in per_city.items():
        parts.append(f"## City {seed}\n\n{intervals_markdown(results, KS, None)}")
    parts.append(f"## Pooled over {len(per_city)} cities ({len(conditions)} queries)\n\n"
                 f"{intervals_markdown(pooled, KS, None)}")
    parts.append(f"## Recall@1 by query condition (pooled)\n\n"
                 f"{conditions_markdown(pooled, conditions)}")
    if localization:
        parts.append(f"## Localization with the confidence map of city {frozen.tuning_seed}"
                     f"\n\nThe '+ verification' rows above; the map was fitted on the tuning "
                     f"city and used unchanged ({CONFIDENCE_FILE}).\n\n"
                     f"{localization_markdown(localization)}")
    choice = frozen.localize_choice
    if choice.get("chosen"):
        line = f"The localization's shortlist: {choice['chosen']}, chosen by {choice['by']}"
        if choice.get("real_choice"):
            scores = choice["scores"]
            line += (" (mean recall@1 there: " + ", ".join(
                f"{n} {100 * v:.1f}" for n, v in scores["real mean"].items()) +
                f"); the synthetic tuning city chose {choice['synthetic_choice']} (" +
                ", ".join(f"{n} {100 * v:.1f}" for n, v in scores["synthetic"].items()) +
                "): " + ("they agree" if choice["agree"] else "they disagree, and real wins"))
        parts.append(f"## The localization's encoding\n\n{line}.\n")
    for name, results in (worlds or {}).items():
        parts.append(f"## {name}\n\n{intervals_markdown(results, KS)}")
    text = "\n".join(parts)
    groups = {f"city {s}": res for s, (res, _) in per_city.items()}
    if len(per_city) > 1:
        groups["pooled"] = pooled
    recall_curves_with_bands(groups, out / "recall_curves.png", ks=(1, 2, 3, 5, 10, 15, 20),
                             title="recall@K on the test cities (95% bootstrap bands)")
    condition_bars(pooled, conditions, out / "recall_by_condition.png",
                   title="recall@1 by query condition, pooled test cities")
    atomic_write_text(out / "benchmark.md", text)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["city", "method", *[f"recall@{k}" for k in KS],
                *[f"recall@{k}_low" for k in KS], *[f"recall@{k}_high" for k in KS],
                "vs_raw_difference", "vs_raw_low", "vs_raw_high", "mcnemar_p", "verdict"])
    groups = [*((str(s), res) for s, (res, _) in per_city.items()), ("pooled", pooled),
              *(worlds or {}).items()]
    for city, results in groups:
        raw = {r.method[:-4]: r for r in results if r.method.endswith(" raw")}
        for r in results:
            ci = recall_intervals(r.first_rank, KS)
            base = next((b for e, b in raw.items() if r.method.startswith(e + " ")), None)
            cmp = compare(r.first_rank == 1, base.first_rank == 1) \
                if base is not None and base is not r else None
            w.writerow([city, r.method, *[f"{r.recall[k]:.4f}" for k in KS],
                        *[f"{ci[k][0]:.4f}" for k in KS], *[f"{ci[k][1]:.4f}" for k in KS],
                        *(["", "", "", "", ""] if cmp is None else
                          [f"{cmp.difference:.4f}", f"{cmp.low:.4f}", f"{cmp.high:.4f}",
                           f"{cmp.test.p_value:.4g}", cmp.verdict])])
    atomic_write_text(out / "benchmark.csv", buf.getvalue())
    return {"markdown": text, "settings": asdict(frozen), "cities": list(per_city),
            "worlds": list(worlds or {})}


def tiny(config: BenchmarkConfig = BenchmarkConfig()) -> BenchmarkConfig:
    """Two 1x1 cities of two captures with a few queries and small grids (the dense one a
    quarter of the points): the whole code path in minutes."""
    return replace(config, test_seeds=(1,), tuning_seed=100, blocks=(1, 1), captures=2,
                   queries=16,
                   tuning_queries=12,
                   encodings=("bow1k", "fv128", "densevlad64", "fv128+densevlad64"), zoom=1,
                   views=ViewConfig(yaws=4, pitches=(8.0,), size=(320, 240)),
                   negative_radius=25.0, negative_radii=(25.0, 40.0), negative_counts=(20,),
                   grid_c1=(1.0,), grid_c2=(0.1,), pvalue_k=50, pvalue_ks=(20, 50),
                   sample_images=100, per_image=100, dense_step=4, unknown_photos=6,
                   nordland_frames=60, gardens_point_worlds=("night",),
                   gardens_point_frames=12)
