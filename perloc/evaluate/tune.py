"""The choice of C1, C2 by recall@1 on held-out queries (thesis 5.1.3): ``perloc train --tune``.

:func:`grid_search` returns a selector for :func:`perloc.learn.train.train`: it
trains the classifiers for every (C1, C2) of the grid (with the model's default
calibration, and its p-value tables when that is the calibration), scores the
held-out queries and keeps the best recall@1. Choose on queries that the
reported results are not measured on.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.evaluate.recall import recall_at_k
from perloc.features.encoding_folder import Encoding, QuerySet
from perloc.io import atomic_write_json
from perloc.layout import SETTINGS_FILE
from perloc.learn import NegativeConfig, build_problems, load_database, mine_negatives
from perloc.learn.calibration import CALIBRATIONS, rank
from perloc.learn.database import Database
from perloc.learn.model import Model
from perloc.learn.negatives import SYNTHETIC_CITY_RADIUS
from perloc.learn.positives import PositiveConfig, VerifiedPairs, positives_from_graph
from perloc.learn.svm import Classifiers, Problems
from perloc.learn.train import Selector, TrainConfig, fit_classifiers, mine_positives
from perloc.parallel import Runner

DEFAULT_GRID_C1 = (0.1, 1.0, 10.0)
DEFAULT_GRID_C2 = (0.01, 0.1, 1.0)


def grid_search(queries: QuerySet, threshold: float = 20.0,
                grid: tuple[tuple[float, ...], tuple[float, ...]] = (DEFAULT_GRID_C1,
                                                                      DEFAULT_GRID_C2),
                progress: bool = True) -> Selector:
    """A selector that picks (C1, C2) of ``grid`` by recall@1 on ``queries``."""

    def select(db: Database, problems: Problems, config: TrainConfig, runner: Runner
               ) -> tuple[TrainConfig, dict]:
        calibration = config.default_calibration(db.sparse)
        results, best = [], None
        for c1 in grid[0]:
            for c2 in grid[1]:
                cfg = replace(config, C1=c1, C2=c2)
                classifiers = fit_classifiers(db, problems, cfg, runner)
                r1 = held_out_recall(db, classifiers, cfg, runner, queries, threshold)
                results.append({"C1": c1, "C2": c2, "recall@1": r1})
                if progress:
                    print(f"tune: C1={c1:g} C2={c2:g} recall@1 {r1:.3f}")
                if best is None or r1 > best[0]:
                    best = (r1, c1, c2)
        return (replace(config, C1=best[1], C2=best[2]),
                {"calibration": calibration, "grid": results, "C1": best[1], "C2": best[2],
                 "queries": len(queries), "threshold_m": threshold})

    return select


def held_out_recall(db: Database, classifiers: Classifiers, config: TrainConfig,
                    runner: Runner, queries: QuerySet, threshold: float = 20.0,
                    calibration: str | None = None) -> float:
    """Recall@1 on ``queries`` of ``classifiers`` ranked with ``calibration`` (default: the
    model's), its tables trained with ``config`` when it learns any."""
    calibration = calibration or config.default_calibration(db.sparse)
    cals = {}
    if CALIBRATIONS[calibration].files:  # a calibration that learns: train it
        cals[calibration] = CALIBRATIONS[calibration]().fit(classifiers, db, config, runner)
    model = Model.from_parts(db, classifiers, cals, calibration)
    cal, raw, group = model.scores(queries.matrix)
    ranked = rank(cal, raw, group, 1)
    return recall_at_k(ranked, db.positions, queries.positions, (1,), threshold)[1]


def choose_across_worlds(synthetic: dict[str, float], real: dict[str, dict[str, float]]
                         ) -> dict:
    """The rule that chooses one of several candidates (e.g. the localization's shortlist
    encoding) on tuning worlds, real ones among them (issue 36): each candidate's recall@1
    on the synthetic tuning city (``synthetic``) and on each real tuning world (``real``:
    world -> candidate -> recall@1). Where real tuning worlds are there, the best mean over
    them is chosen (the synthetic city breaks ties): a synthetic result is a hypothesis,
    and where the worlds disagree, real wins. Without them the synthetic city chooses.
    Returns the choice, each world's own choice, whether they agree, and the scores."""
    candidates = list(synthetic)
    synthetic_choice = max(candidates, key=lambda c: synthetic[c])
    usable = {w: scores for w, scores in real.items() if all(c in scores for c in candidates)}
    if not usable:
        return {"chosen": synthetic_choice, "by": "synthetic tuning city",
                "synthetic_choice": synthetic_choice, "real_choice": None, "agree": None,
                "scores": {"synthetic": synthetic}}
    mean = {c: sum(scores[c] for scores in usable.values()) / len(usable) for c in candidates}
    real_choice = max(candidates, key=lambda c: (mean[c], synthetic[c]))
    return {"chosen": real_choice, "by": "real tuning worlds: " + ", ".join(usable),
            "synthetic_choice": synthetic_choice, "real_choice": real_choice,
            "agree": real_choice == synthetic_choice,
            "scores": {"synthetic": synthetic, **usable, "real mean": mean}}


# --- the benchmark's settings: chosen on a tuning city, frozen, and read by perloc build ---

# the localization's shortlist encoding chosen by the rule below (choose_across_worlds)
AUTO = "auto"


class SettingsError(PerlocError):
    """A settings file that cannot be used as asked."""


@dataclass(frozen=True)
class SettingsSearch:
    """What :func:`choose_training` searches, per encoding: the number of hard negatives,
    C1 and C2 on the full grid, then one at a time the negatives' radius, verified extra
    positives and the p-value tables' K (perloc benchmark's; defaults there)."""

    negative_radius: float = SYNTHETIC_CITY_RADIUS
    negative_counts: tuple[int, ...] = (25, 50, 100)
    negative_radii: tuple[float, ...] = (40.0, 80.0)  # tried at the chosen (count, C1, C2)
    try_positives: bool = True
    pvalue_ks: tuple[int, ...] = (100, 300, 1000)
    grid_c1: tuple[float, ...] = DEFAULT_GRID_C1
    grid_c2: tuple[float, ...] = DEFAULT_GRID_C2
    pvalue_k: int = 300
    threshold: float = 20.0  # metres for a right answer


@dataclass
class FrozenSettings:
    """The training settings chosen on the tuning city, per encoding."""

    tuning_seed: int
    per_encoding: dict[str, dict] = field(default_factory=dict)  # name -> TrainConfig fields
    chosen_on: dict = field(default_factory=dict)  # what the choice saw (grid, recall@1)
    localize_encoding: str | None = None  # the shortlist's encoding for localization
    localize_choice: dict = field(default_factory=dict)  # how it was chosen (the rule's record)

    def choose_localize_encoding(self, wanted: str | None,
                                 real: dict[str, dict[str, float]] | None = None) -> str | None:
        """``wanted``, or for "auto" the encoding the rule of
        :func:`perloc.evaluate.tune.choose_across_worlds` chooses: by its recall@1 on the real
        tuning worlds (``real``: world -> encoding -> recall@1 at the frozen settings) where
        there are any, else on the tuning city's queries."""
        if wanted != AUTO:
            self.localize_choice = {"chosen": wanted, "by": "asked for"}
            return wanted
        synthetic = {name: self.chosen_on[name]["recall@1"] for name in self.per_encoding}
        self.localize_choice = choose_across_worlds(synthetic, real or {})
        return self.localize_choice["chosen"]

    def check(self, test_seeds: tuple[int, ...], source: str = SETTINGS_FILE) -> None:
        if self.tuning_seed in test_seeds:
            raise SettingsError(f"{source}: chosen on city {self.tuning_seed}, which is a "
                                 "test city; choose the settings on another seed")

    def save(self, path: Path) -> Path:
        """Written by the run that chose them: with that run's command and perloc's commit,
        and a checksum of the settings, which :meth:`load` checks (a hand edit is refused)."""
        d = {"format": "perloc-frozen-settings", "version": 1, **asdict(self),
             "written_by": {"command": " ".join(sys.argv), "commit": source_commit()}}
        return atomic_write_json(path, {**d, "checksum": _settings_checksum(d)})

    @classmethod
    def load(cls, path: Path) -> FrozenSettings:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise SettingsError(f"{path}: not a readable settings file ({exc})") from None
        if not isinstance(d, dict) or d.get("format") != "perloc-frozen-settings":
            raise SettingsError(f"{path}: not a perloc settings file")
        checksum = d.pop("checksum", None)
        if checksum is not None and checksum != _settings_checksum(d):
            raise SettingsError(f"{path}: its settings do not match their checksum (edited "
                                "by hand?): a settings file is the one the run wrote")
        return cls(int(d["tuning_seed"]), d["per_encoding"], d.get("chosen_on", {}),
                   d.get("localize_encoding"), d.get("localize_choice", {}))


def _settings_checksum(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def source_commit() -> str | None:
    """The commit of the perloc checkout this code runs from (None: not a git checkout)."""
    try:
        run = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return run.stdout.strip() or None if run.returncode == 0 else None


def train_config(fields: dict):
    f = dict(fields)
    f["negatives"] = NegativeConfig(**f["negatives"])
    f["positives"] = PositiveConfig(**f["positives"])
    return TrainConfig(**f)


def choose_settings(dataset: Path, queries_csv: Path, encodings: tuple[str, ...],
                    search: SettingsSearch, tuning_seed: int, progress: bool = True,
                    verified: VerifiedPairs | None = None) -> FrozenSettings:
    """The training settings with the best recall@1 on the tuning queries, per encoding
    (see :func:`choose_training`); ``verified``: the dataset's verified pairs so far."""
    frozen = FrozenSettings(tuning_seed)
    # the extra positives' verified pairs, shared by the encodings
    verified = verified if verified is not None else VerifiedPairs()
    with Runner() as runner:
        for name in encodings:
            enc = Encoding.of(dataset, name)
            chosen, record = choose_training(load_database(enc), enc.load_queries(queries_csv),
                                             search, runner, progress, label=name,
                                             verified=verified)
            frozen.per_encoding[name] = asdict(chosen)
            frozen.chosen_on[name] = record
    return frozen


def choose_training(db, queries, search: SettingsSearch, runner, progress: bool = True,
                    label: str = "", verified: VerifiedPairs | None = None):
    """(TrainConfig, record): first (number of negatives, C1, C2) on the full grid, then
    one at a time at that choice the negatives' radius, verified extra positives, and the
    p-value tables' K (scored with the p-value calibration, the one it changes). A later
    step keeps the earlier choice unless a candidate does strictly better. ``verified``:
    the extra positives' verified pairs of earlier encodings of the same dataset, kept and
    added to."""
    def say(text: str) -> None:
        if progress:
            print(f"settings: {label}: {text}", flush=True)

    mined: dict[tuple[float, int], np.ndarray] = {}

    def problems_for(cfg: TrainConfig, extra=None):
        key = (cfg.negatives.radius, cfg.negatives.count)
        if key not in mined:
            mined[key] = mine_negatives(db.matrix, db.positions, cfg.negatives)
        return build_problems(len(db), mined[key], extra)

    best, seen = None, []
    for count in search.negative_counts:
        base = TrainConfig(negatives=NegativeConfig(radius=search.negative_radius, count=count),
                           pvalue_k=search.pvalue_k, use_positives=False)
        select = grid_search(queries, search.threshold, (search.grid_c1, search.grid_c2),
                             progress=progress)
        chosen, record = select(db, problems_for(base), base, runner)
        r1 = max(g["recall@1"] for g in record["grid"])
        seen.append({"negatives": count, **record})
        if best is None or r1 > best[0]:
            best = (r1, chosen)
    r1, chosen = best
    refined: list[dict] = []

    def trial(cfg: TrainConfig, extra=None) -> float:
        classifiers = fit_classifiers(db, problems_for(cfg, extra), cfg, runner)
        return held_out_recall(db, classifiers, cfg, runner, queries, search.threshold)

    for radius in search.negative_radii:
        if radius != chosen.negatives.radius:
            cfg = replace(chosen, negatives=replace(chosen.negatives, radius=radius))
            score = trial(cfg)
            refined.append({"negative_radius": radius, "recall@1": score})
            say(f"negatives farther than {radius:g} m: recall@1 {score:.3f}")
            if score > r1:
                r1, chosen = score, cfg
    extra = None
    if search.try_positives:
        pairs, matches = mine_positives(db, PositiveConfig(), runner, progress,
                                        verified.known(PositiveConfig()) if verified else None)
        candidate = positives_from_graph(len(db), pairs, matches, PositiveConfig())
        cfg = replace(chosen, use_positives=True)
        score = trial(cfg, candidate)
        refined.append({"extra_positives": True, "recall@1": score})
        say(f"with verified extra positives: recall@1 {score:.3f}")
        if score > r1:
            r1, chosen, extra = score, cfg, candidate
    classifiers = fit_classifiers(db, problems_for(chosen, extra), chosen, runner)
    k_best = None
    for k in search.pvalue_ks:
        score = held_out_recall(db, classifiers, replace(chosen, pvalue_k=k), runner, queries,
                                search.threshold, "pvalue")
        refined.append({"pvalue_k": k, "pvalue recall@1": score})
        say(f"p-value K={k}: recall@1 {score:.3f}")
        if k_best is None or score > k_best[0]:
            k_best = (score, k)
    chosen = replace(chosen, pvalue_k=k_best[1])
    say(f"chose {chosen.negatives.count} negatives farther than {chosen.negatives.radius:g} "
        f"m, C1 {chosen.C1:g}, C2 {chosen.C2:g}, extra positives "
        f"{bool(chosen.use_positives)}, p-value K {chosen.pvalue_k}")
    return chosen, {"recall@1": r1, "queries": len(queries), "searched": seen,
                    "refined": refined}


