"""The choice of C1, C2 by recall@1 on held-out queries (thesis 5.1.3): ``perloc train --tune``.

:func:`grid_search` returns a selector for :func:`perloc.learn.train.train`: it
trains the classifiers for every (C1, C2) of the grid (with the model's default
calibration, and its p-value tables when that is the calibration), scores the
held-out queries and keeps the best recall@1. Choose on queries that the
reported results are not measured on.
"""

from __future__ import annotations

from dataclasses import replace

from perloc.evaluate.recall import recall_at_k
from perloc.features.encoding_folder import QuerySet
from perloc.learn.calibration import CALIBRATIONS, rank
from perloc.learn.database import Database
from perloc.learn.model import Model
from perloc.learn.svm import Classifiers, Problems
from perloc.learn.train import Selector, TrainConfig, fit_classifiers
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
