"""The probability that an answer is right, from its evidence.

A logistic regression on a few evidence features of each answer (inliers of the
pooled pose, of the best view and of the best competing place, how many views
of the place agree, the calibrated retrieval score, how concentrated the
shortlist is around the answer), fitted on tuning queries whose true positions
are known. Logistic rather than isotonic: isotonic regression maps one score
and needs many samples per step; the evidence is several numbers and the tuning
sets are a few hundred photos, where a monotone staircase overfits and its
flat steps tie many answers at one probability (bad for a precision threshold).
Its regularisation is chosen by cross-validation on the tuning
answers themselves. The map's reliability is checked on held-out queries (ECE,
reliability diagram) by ``perloc evaluate --localize``.

The fitted map is stored next to the model (``confidence.json``) with what it
was fitted on, and the tuning queries' probabilities and outcomes, from which a
threshold for any target precision is read.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.io import atomic_write_json
from perloc.layout import CONFIDENCE_FILE  # noqa: F401 - re-exported: the map's file

# prior_excluded: the share of the database a position prior left out of the shortlist (0
# without one): with fewer views there are fewer confusers, so the same inliers mean more
EVIDENCE = ("pose_inliers", "best_inliers", "other_place_inliers", "supporting_views",
            "top_score", "best_score", "shortlist_agreement", "shortlist_spread",
            "prior_excluded")
# maps fitted before the prior was evidence: read with the prior's weight 0 (what they were)
_EVIDENCE_BEFORE_PRIORS = list(EVIDENCE[:-1])
FORMAT = "perloc-confidence"
VERSION = 2


class ConfidenceError(PerlocError):
    """A confidence map that cannot be fitted or used."""


@dataclass
class Evidence:
    """What an answer rests on: the map's features (:data:`EVIDENCE`, read by field, so a
    renamed one fails loudly) and what else the answer measured."""

    pose_inliers: float = 0.0  # of the best place's pooled pose
    best_inliers: float = 0.0  # of the best-verified view of the best place
    other_place_inliers: float = 0.0  # of the best competing place
    supporting_views: float = 0.0  # verified views of the best place
    top_score: float = 0.0  # calibrated retrieval score of the shortlist's first view
    best_score: float = 0.0  # ... and of the best-verified view
    shortlist_agreement: float = 0.0  # share of the top 10 within the place radius
    shortlist_spread: float = 0.0  # their median distance from the answer
    prior_excluded: float = 0.0  # share of the database a position prior left out
    second_score: float = float("nan")  # the shortlist's second score
    position_sigma: float = float("nan")  # the position's uncertainty (world units)
    prior_radius: float | None = None  # the position prior's radius, if one was given


def evidence_vector(evidence: Evidence | None) -> np.ndarray:
    """The features of one answer in the order of :data:`EVIDENCE` (log-counts); an answer
    that measured nothing (None: too few features) has the zero evidence."""
    evidence = evidence if evidence is not None else Evidence()
    v = np.array([float(getattr(evidence, k)) for k in EVIDENCE], np.float64)
    for i, k in enumerate(EVIDENCE):
        if k.endswith("inliers") or k in ("supporting_views", "shortlist_spread"):
            v[i] = np.log1p(max(v[i], 0.0))
    return v


@dataclass
class ConfidenceMap:
    """sklearn-style: ``fit(evidence rows, correct) -> self``, ``predict_proba(rows)``."""

    C: float | None = None  # None: chosen by 5-fold cross-validation on the tuning answers
    fitted_on: dict = field(default_factory=dict)
    # 90th percentile of the position error of right tuning answers, by position source
    radius: dict = field(default_factory=dict)
    # by position source, the 90th percentile of error / position_sigma of right tuning
    # answers: an answer's error radius is this times its own sigma (perloc.localize)
    radius_scale: dict = field(default_factory=dict)

    def fit(self, X: np.ndarray, y: np.ndarray) -> ConfidenceMap:  # noqa: N803 - sklearn
        X, y = np.asarray(X, np.float64), np.asarray(y, bool)  # noqa: N806
        if len(y) < 10 or y.all() or not y.any():
            raise ConfidenceError(
                f"{len(y)} tuning answers, {int(y.sum())} right: the confidence map needs at "
                "least 10, with both right and wrong ones")
        self.mean_ = X.mean(axis=0)
        self.scale_ = np.where(X.std(axis=0) > 1e-9, X.std(axis=0), 1.0)
        Z = (X - self.mean_) / self.scale_  # noqa: N806
        # (scikit-learn imported here: a second of CPU that every perloc command would pay)
        from sklearn.linear_model import LogisticRegression, LogisticRegressionCV

        if self.C is None:
            # the regularisation that predicts held-out tuning answers best (log-loss): a few
            # hundred answers and nine features overfit without it
            folds = int(min(5, y.sum(), (~y).sum()))
            with warnings.catch_warnings():  # sklearn 1.8's notices of coming API changes
                warnings.simplefilter("ignore", FutureWarning)
                lr = LogisticRegressionCV(Cs=np.logspace(-3, 2, 11), cv=max(folds, 2),
                                          scoring="neg_log_loss", max_iter=1000).fit(Z, y)
            self.C_ = float(lr.C_[0])
        else:
            self.C_ = float(self.C)
            lr = LogisticRegression(C=self.C_, max_iter=1000).fit(Z, y)
        self.coef_ = lr.coef_.ravel().copy()
        self.intercept_ = float(lr.intercept_[0])
        self.tuning_probability_ = self.predict_proba(X)
        self.tuning_correct_ = y.copy()
        return self

    def predict_proba(self, X: np.ndarray) -> np.ndarray:  # noqa: N803
        """P(answer within the correct radius) of each evidence row."""
        z = ((np.atleast_2d(X) - self.mean_) / self.scale_) @ self.coef_ + self.intercept_
        return 1.0 / (1.0 + np.exp(-z))

    def threshold(self, precision: float) -> float:
        """The lowest probability whose answers, on the tuning queries, are right at least
        ``precision`` of the time (answers at or above it are given); above 1 when no
        threshold reaches it."""
        if not 0 < precision <= 1:
            raise ConfidenceError(f"precision {precision}: must be in (0, 1]")
        p, y = self.tuning_probability_, self.tuning_correct_
        order = np.argsort(-p, kind="stable")
        hits = np.cumsum(y[order])
        prec = hits / np.arange(1, len(p) + 1)
        # a threshold must not split tied probabilities: use the last of each tie
        last = np.r_[p[order][1:] != p[order][:-1], True]
        ok = np.flatnonzero((prec >= precision) & last)
        return float(p[order][ok[-1]]) if len(ok) else 1.0 + 1e-9

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "evidence": list(EVIDENCE), "C": self.C,
                "chosen_C": self.C_,
                "mean": self.mean_.tolist(), "scale": self.scale_.tolist(),
                "coef": self.coef_.tolist(), "intercept": self.intercept_,
                "tuning_probability": self.tuning_probability_.tolist(),
                "tuning_correct": self.tuning_correct_.astype(int).tolist(),
                "fitted_on": self.fitted_on, "radius": self.radius,
                "radius_scale": self.radius_scale}

    @classmethod
    def from_json(cls, d: dict, source: str = "confidence map") -> ConfidenceMap:
        if d.get("format") != FORMAT or d.get("version") != VERSION or \
                d.get("evidence") not in (list(EVIDENCE), _EVIDENCE_BEFORE_PRIORS):
            raise ConfidenceError(f"{source}: not a confidence map of this perloc; refit it "
                                  "with 'perloc fit-confidence'")
        if d["evidence"] == _EVIDENCE_BEFORE_PRIORS:
            d = {**d, "mean": [*d["mean"], 0.0], "scale": [*d["scale"], 1.0],
                 "coef": [*d["coef"], 0.0]}
        m = cls(C=d["C"], fitted_on=d.get("fitted_on", {}), radius=d.get("radius", {}),
                radius_scale=d.get("radius_scale", {}))
        m.C_ = float(d["chosen_C"])
        m.mean_ = np.asarray(d["mean"], np.float64)
        m.scale_ = np.asarray(d["scale"], np.float64)
        m.coef_ = np.asarray(d["coef"], np.float64)
        m.intercept_ = float(d["intercept"])
        m.tuning_probability_ = np.asarray(d["tuning_probability"], np.float64)
        m.tuning_correct_ = np.asarray(d["tuning_correct"], bool)
        return m

    def save(self, path: str | Path) -> Path:
        return atomic_write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> ConfidenceMap:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfidenceError(f"{path}: not a readable confidence map ({exc})") from None
        return cls.from_json(d, str(path))
