"""The settings of ``perloc localize`` and what it can be given from elsewhere."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from perloc.errors import ConfigError, PerlocError
from perloc.features.dense import DenseConfig
from perloc.features.matching import MatchConfig
from perloc.geo.scale import WorldScale
from perloc.localize.pose import PoseConfig


class LocalizeError(PerlocError):
    """A model, dataset or setting that cannot localize photos."""


class Correspondences(Protocol):
    """Matches made outside perloc, used instead of its own in the verification: for a
    photo (its path, as given to :meth:`Localizer.localize`) and a database view (its
    dataset name), the matched pixels in each, (M, 2) arrays in the same order (empty for
    a pair it has no matches of). :class:`perloc.exchange.hloc.HlocMatches` reads hloc's
    ``matches.h5``. Dask workers get a pickled copy, and use it in a dictionary key:
    hashable and small (paths, not open files)."""

    def between(self, photo: str, view: str) -> tuple[np.ndarray, np.ndarray]: ...

    def to_json(self) -> dict:
        """Where the matches come from, as a confidence map records what it was fitted on."""
        ...


@dataclass(frozen=True)
class LocalizeConfig:
    # top database views verified: 30, all of them with dense matches (below), chosen on
    # real frames (Gardens Point night 000-049 and day_left, experiments/gardens_point.py),
    # where each rootSIFT-verified view cost recall; the synthetic city's 50 rootSIFT
    # views are --shortlist 50 --dense-candidates 0 (docs/localize.md)
    shortlist: int = 30
    calibration: str | None = None  # the model's default
    query_features: int = 2000  # strongest query keypoints matched
    database_features: int = 1000  # strongest keypoints of each candidate matched
    match: MatchConfig = MatchConfig()
    # "fundamental": each candidate verified 2D-2D (OpenCV USAC), one pose per place;
    # "pose": an absolute pose (pycolmap) for every candidate, ~30x slower with an unknown
    # focal length (COLMAP samples focal lengths)
    verification: str = "fundamental"
    verify_error: float = 3.0  # pixels, the 2D-2D threshold
    pose: PoseConfig = PoseConfig()
    # verified views this close to the best one are one place (None: the world's,
    # perloc.geo.scale: 25 m in a street-level world, two spacings in a sequence)
    place_radius: float | None = None
    pooled_views: int = 8  # at most this many views pool their matches into the pose
    places: int = 3  # the best places (by 2D-2D inliers) that get a pose to compare
    # the first ``dense_candidates`` views of the shortlist are verified with dense grid
    # matches (perloc.features.dense, matched like the sparse ones; 0: none): a grid does
    # not move in the dark, where DoG keypoints do (Torii et al. 2015, Fig. 2). On real
    # night photos (Gardens Point, docs/night.md) the DoG matches only add wrong inliers:
    # a dense candidate is verified by its dense matches alone unless ``dense_with_sparse``
    dense_candidates: int = 30
    dense_with_sparse: bool = False
    # past the first dense candidate with this many inliers only the views of its place
    # (within place_radius) are verified (0: all). A wrong view's dense matches rarely
    # verify (7-10% reach min_inliers on Gardens Point): at 60, recall@1 there is the same
    # and a day photo takes half the time, but on the synthetic demo city the confidence
    # map, which reads the other places' inliers, lost its 95% precision (89.4%): not the
    # default (docs/localize.md)
    dense_sure_inliers: int = 0
    # a coarse pass first (0: none): each dense candidate matched with a quarter of the
    # photo's grid (every other point along each axis, a quarter of the time), then only
    # the ``dense_refine`` with the most matches matched with the whole grid; the others
    # keep their coarse verification. 3, chosen on Gardens Point's tuning frames (night
    # 000-049, day_left) among 3, 5 and 8: no answer lost there, the verification in 0.56x
    # the time; the synthetic demo city within its noise (docs/localize.md)
    dense_refine: int = 3
    # the coarse pass takes a quarter of each view's grid too (a sixteenth of the pairs)
    dense_coarse_views: bool = False
    dense: DenseConfig = DenseConfig(sizes=(8,), step=8)
    # the views' dense descriptors kept in memory (float16) after their first use: a
    # view shortlisted again (the next photo of the same street) costs no second grid
    dense_cache_mb: int = 512
    correct_radius: float | None = None  # what the probability is about (None: the world's)
    precision: float = 0.95  # the target precision of "known" answers
    min_features: int = 20  # fewer query keypoints: "unknown" without trying

    def validate(self) -> LocalizeConfig:
        if self.shortlist < 1:
            raise ConfigError("shortlist", self.shortlist, "must be at least 1")
        if not 0 < self.precision <= 1:
            raise ConfigError("precision", self.precision, "must be in (0, 1]")
        if self.pose.fov is not None and not 0 < self.pose.fov < 180:
            raise ConfigError("fov", self.pose.fov, "must be in (0, 180) degrees")
        if self.verification not in ("fundamental", "pose"):
            raise ConfigError("verification", self.verification, "must be fundamental or pose")
        if not 0 < self.match.ratio <= 1:
            raise ConfigError("ratio", self.match.ratio, "must be in (0, 1]")
        if self.dense_candidates < 0:
            raise ConfigError("dense_candidates", self.dense_candidates, "must be 0 or more")
        if self.dense_sure_inliers < 0:
            raise ConfigError("dense_sure_inliers", self.dense_sure_inliers,
                              "must be 0 (never stop) or more")
        if self.dense_refine < 0:
            raise ConfigError("dense_refine", self.dense_refine, "must be 0 (no coarse pass) "
                              "or more")
        if self.dense_coarse_views and not self.dense_refine:
            raise ConfigError("dense_coarse_views", self.dense_coarse_views, "needs the "
                              "coarse pass (dense_refine > 0)")
        if self.dense_refine and self.dense_sure_inliers:
            raise ConfigError("dense_refine", self.dense_refine, "and dense_sure_inliers both "
                              "cut the whole-grid matches: set one of them")
        for name in ("place_radius", "correct_radius"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(name, value, "must be a positive distance")
        return self

    def in_world(self, scale: WorldScale) -> LocalizeConfig:
        """These settings with the distances left to the world (None) read from its scale."""
        return replace(self, place_radius=self.place_radius if self.place_radius is not None
                       else scale.place,
                       correct_radius=self.correct_radius if self.correct_radius is not None
                       else scale.right)
