"""``perloc localize``: where a photo was taken, which way it looks, and how sure.

For one photo (thesis' classifiers first, geometry second):

1. **Shortlist**: rootSIFT of the photo, encoded as the model's database, scored by
   its classifiers and calibration; the top ``shortlist`` database views.
2. **Verification**: the photo's descriptors matched to each candidate's stored
   features (faiss nearest neighbours, ratio test, mutual check); each candidate's
   keypoints get 3D points from its panorama's depth model
   (:mod:`perloc.localize.geometry`) and the matches are verified by an absolute
   pose with LO-RANSAC (pycolmap). Views without depth are verified 2D-2D (OpenCV
   USAC) and give their panorama's position instead of a pose.
3. **Pose**: the verified views of the best place (within ``place_radius`` of the
   best-verified view) pool their inlier matches into one pose: position,
   heading, pitch and the focal length.
4. **Confidence**: evidence features of the answer mapped to the probability that
   it is within ``correct_radius`` metres (:mod:`perloc.localize.confidence`);
   below the threshold of the target precision the verdict is ``unknown``.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np
from threadpoolctl import threadpool_limits

from perloc.features.sift import SiftConfig
from perloc.features.store import FeatureStore
from perloc.geo.naming import from_utm, utm_zone
from perloc.geo.prior import Prior
from perloc.geo.scale import WorldScale
from perloc.io import file_digest
from perloc.layout import FEATURES, MANIFEST
from perloc.learn.model import Model, load_model
from perloc.localize.answer import KNOWN, UNKNOWN, Localization, Support
from perloc.localize.confidence import CONFIDENCE_FILE, ConfidenceMap, Evidence, evidence_vector
from perloc.localize.config import Correspondences, LocalizeConfig, LocalizeError
from perloc.localize.geometry import DatasetGeometry, GeometryError
from perloc.localize.places import (
    best_place,
    group_places,
    position_of,
    position_sigma,
    shortlist_spread,
)
from perloc.localize.verification import (
    Candidate,
    PhotoMemo,
    Query,
    Verifier,
    photo_features,
)

# an answer's error radius is a scale times its position's sigma: the scale fitted with the
# confidence map (90% of right tuning answers within it), or without a map the radius of a
# 2-D Gaussian's 90% circle, sqrt(-2 ln 0.1) = 2.146 sigma
GAUSSIAN_90 = 2.146


class Localizer:
    """A trained model with its dataset's features and depth, loaded once.

    >>> loc = Localizer("demo_output/dataset/models/fv128")
    >>> answer = loc.localize(cv2.imread("photo.jpg"))
    >>> answer.lat, answer.lng, answer.heading, answer.probability, answer.verdict
    """

    def __init__(self, model: Model | str | Path, config: LocalizeConfig = LocalizeConfig(),
                 dataset: str | Path | None = None,
                 confidence: ConfidenceMap | str | Path | bool | None = None) -> None:
        self.model = model if isinstance(model, Model) else load_model(model)
        db = self.model.database
        if db.kind == "import":
            raise LocalizeError(f"{db.encoding.folder}: imported descriptors have no encoder "
                                "and no local features to verify with")
        root = Path(dataset) if dataset is not None else db.dataset
        if root is None:
            raise LocalizeError(f"{self.model.folder}: its dataset is out of reach (the model "
                                "was moved); give it with --dataset")
        self.dataset = root
        if not (root / FEATURES).is_file():
            raise LocalizeError(f"{root}: no local features ({FEATURES}); run 'perloc "
                                "features' on the dataset")
        self.features = FeatureStore(root / FEATURES)
        self._encoder: list = []  # loaded on first use, shared with the copies (with_config)
        try:
            self.geometry = DatasetGeometry(root)
        except GeometryError:
            self.geometry = None  # a folder of images: positions from names, no depth
        self.verifier = Verifier(root, self.features, self.geometry)
        self._memo = PhotoMemo()
        self.has_depth = self.verifier.has_depth
        self.latlng = self.model.latlng(np.arange(len(db)))
        self.positions = np.asarray(db.positions, np.float64)
        finite = np.isfinite(self.latlng).all(axis=1)
        self.scale = WorldScale.of(self.positions, geographic=bool(finite.any()))
        self._zone = None  # the UTM zone of a world with geography
        if finite.any():
            lat, lng = self.latlng[np.flatnonzero(finite)[0]]
            self._zone = utm_zone(float(lat), float(lng))[0], bool(lat < 0)
        self.correspondences: Correspondences | None = None  # None: perloc's own matches
        self.config = config.validate().in_world(self.scale)
        self.confidence = self._threshold = None
        self._set_confidence(self.load_confidence(confidence))

    @property
    def encoder(self):
        """The model's encoder (DenseVLAD's: 155 MB), loaded when a photo first needs it: a
        process that hands its photos to workers never does."""
        if not self._encoder:
            self._encoder.append(self.model.database.encoding.encoder())
        return self._encoder[0]

    @property
    def sift(self) -> SiftConfig:
        """The photo's rootSIFT settings: the dataset's (a dense encoder fits pixels)."""
        enc = self.encoder
        return SiftConfig.from_json(self.features.config if enc.pixels else enc.sift_ or {})

    def load_confidence(self, confidence) -> ConfidenceMap | None:
        """A map given, or the one at a path, or (None) the model folder's if it has one;
        False: none (``fit-confidence`` replaces the folder's, readable or not)."""
        return confidence_map_of(self.model, confidence, self.model_checksum)

    def _set_confidence(self, confidence: ConfidenceMap | None) -> None:
        self.confidence = confidence
        self._threshold = (confidence.threshold(self.config.precision)
                           if confidence is not None else None)

    @property
    def model_checksum(self) -> str:
        """The digest of the model's manifest, which holds the digests of all its files."""
        return file_digest(self.model.folder / MANIFEST) if self.model.folder else ""

    def with_config(self, **changes) -> Localizer:
        """The same loaded model with other settings (``precision``, ``shortlist``...)."""
        other = copy.copy(self)  # the loaded model, features, depth and dense grids shared
        other.config = replace(self.config, **changes).validate().in_world(self.scale)
        other._memo = PhotoMemo()  # other settings, other features and matches
        other._set_confidence(self.confidence)
        return other

    def with_confidence(self, confidence: ConfidenceMap | str | Path | bool | None
                        ) -> Localizer:
        """The same loaded model with another confidence map (one, a path to one, or
        False: none; its threshold read for this localizer's precision)."""
        other = copy.copy(self)
        other._set_confidence(self.load_confidence(confidence if confidence is not None
                                                   else False))
        return other

    def with_correspondences(self, correspondences: Correspondences | None) -> Localizer:
        """The same loaded model verifying with matches made elsewhere (None: its own),
        which replace all of its own, the dense grid's too.
        The confidence map stays the one it has: its ``fitted_on["matches"]`` says which
        matches it was fitted on (absent: perloc's own)."""
        other = copy.copy(self)
        other.correspondences, other._memo = correspondences, PhotoMemo()
        return other

    def localize(self, image: np.ndarray, photo: str = "photo",
                 exclude: Sequence[int] = (), near: Prior | None = None) -> Localization:
        """The answer for one photo (a BGR or gray array), on one core: photos run in
        parallel on Dask workers (:func:`perloc.localize.batch.localize_photos`), and
        OpenMP threads would fight over the cores for matrices this small (7x slower).

        ``exclude``: database indices left out of the shortlist, as if they were not in the
        database (a tuning photo cut from a panorama never sees that panorama's views).
        ``near``: a position prior (a GPS fix and its radius): the shortlist holds only views
        within it, and an answer outside it is "unknown"."""
        threads = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(1)
        try:
            with threadpool_limits(1):
                outside = near.outside(self.positions) if near is not None else ()
                answer = self._localize(image, photo, np.union1d(outside, exclude)
                                        if near is not None else exclude)
                if near is not None and answer.evidence is not None:
                    # evidence of its own: a shortlist from fewer views has fewer confusers,
                    # and a map fitted with priors (perloc.localize.batch) weighs that
                    answer.evidence.prior_excluded = len(outside) / max(len(self.positions), 1)
                if answer.evidence is not None:
                    answer = self._decide(answer)
                return answer if near is None else within_prior(answer, near)
        finally:
            faiss.omp_set_num_threads(threads)

    def _shortlist(self, row: np.ndarray, exclude: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """The top ``shortlist`` database indices and their calibrated scores, without
        ``exclude`` (calibrated per database image, so leaving some out moves no score)."""
        n = self.config.shortlist
        top = min(n + len(exclude), len(self.model.database))
        idx, scores = self.model.query(row, top=top, calibration=self.config.calibration)
        idx, scores = idx[0], scores[0]
        if len(exclude):
            keep = ~np.isin(idx, np.asarray(exclude, np.int64))
            idx, scores = idx[keep], scores[keep]
        return idx[:n], scores[:n]

    def _localize(self, image: np.ndarray, photo: str, exclude: Sequence[int] = ()
                  ) -> Localization:
        cfg = self.config
        timings: dict[str, float] = {}
        t = time.perf_counter()
        # matches given from elsewhere (hloc's) replace perloc's own, its dense ones too
        grid = cfg.dense if cfg.dense_candidates > 0 and self.correspondences is None else None
        memo = self._memo.get(image, lambda: photo_features(image, self.sift, grid))
        kps, desc, dense_query = memo["kps"], memo["desc"], memo["dense"]
        timings["features"] = time.perf_counter() - t
        # a dense shortlist and dense matches need no keypoints; the others do
        dense_only = self.encoder.pixels and dense_query is not None
        if len(kps) < cfg.min_features and not (dense_only and
                                                len(dense_query[0]) >= cfg.min_features):
            return Localization(photo, UNKNOWN, f"too few features ({len(kps)} keypoints, "
                                f"needs {cfg.min_features})", timings=timings)
        t = time.perf_counter()
        # a dense encoder describes the pixels itself; the others encode the photo's rootSIFT
        if "row" not in memo:
            memo["row"] = self.encoder.encode_photo(image, desc)
        idx, scores = self._shortlist(memo["row"], exclude)
        if not len(idx):
            return Localization(photo, UNKNOWN, "every database view was left out",
                                timings=timings)
        timings["shortlist"] = time.perf_counter() - t
        t = time.perf_counter()
        names = self.model.database.names
        query = Query(photo, kps[: cfg.query_features, :2], desc[: cfg.query_features],
                      dense_query, (image.shape[1], image.shape[0]),
                      self.verifier.origin(names[int(idx[0])], self.positions[idx[0]]),
                      memo["matches"])
        cands = self.verifier.verify_shortlist(cfg, idx, scores, names, self.positions, query,
                                               self.correspondences)
        timings["verification"] = time.perf_counter() - t
        t = time.perf_counter()
        answer = self._answer(photo, cands, scores, query)
        timings["pose"] = time.perf_counter() - t
        answer.timings = {**timings, **answer.timings}
        return answer

    def _answer(self, photo: str, cands: list[Candidate], scores: np.ndarray,
                query: Query) -> Localization:
        """The answer from the verified shortlist, in steps: the verified views grouped
        into places, the best place by its pooled pose, its position and heading, the
        evidence (the decision on its probability is :meth:`_decide`'s)."""
        cfg, pos = self.config, self.positions
        min_inliers = cfg.pose.min_inliers
        verified = sorted((c for c in cands if c.n_inliers >= min_inliers),
                          key=lambda c: (-c.n_inliers, c.rank))
        # the verified views by support, then the others in the shortlist's order (a few
        # inliers below the threshold are noise, not evidence to re-rank by)
        unverified = [c.index for c in cands if c.n_inliers < min_inliers]
        top = pos[[c.index for c in cands]]
        evidence = Evidence(top_score=float(scores[0]), second_score=float(scores[1])
                            if len(scores) > 1 else float("nan"))
        shortlist = [c.index for c in cands]
        if not verified:
            evidence = replace(evidence, **shortlist_spread(top, top[0], cfg.place_radius))
            return Localization(
                photo, UNKNOWN, f"no shortlisted view verified (at least {min_inliers} "
                "inliers)", ranking=unverified, shortlist=shortlist, evidence=evidence)
        place, pose, second_place = best_place(group_places(verified, pos, cfg.place_radius),
                                               query.size, cfg)
        best, others = place[0], [c for c in verified if c not in place]
        fix = position_of(best, pose, query.origin, pos, self.geometry, cfg.place_radius)
        group = place[: cfg.pooled_views]
        evidence = replace(
            evidence, pose_inliers=float(pose.n_inliers if pose is not None else 0),
            best_inliers=float(best.n_inliers),
            other_place_inliers=float(max([second_place] + [c.n_inliers for c in others])),
            supporting_views=float(len(place)), best_score=float(best.score),
            position_sigma=position_sigma(fix, pose, pos[[c.index for c in group]]),
            **shortlist_spread(top, np.array([fix.east, fix.north]), cfg.place_radius))
        radius_scale = (self.confidence.radius_scale.get(fix.source)
                        if self.confidence is not None else None)
        lat, lng = from_utm(fix.east, fix.north, *self._zone) if self._zone else (None, None)
        reason = (f"pose from {int(evidence.pose_inliers)} inliers of {len(group)} views"
                  if fix.source == "pose" else "position of the best-verified view"
                  + ("" if self.has_depth else " (the dataset has no depth)"))
        return Localization(
            photo=photo, verdict=KNOWN, reason=reason, lat=lat, lng=lng,
            heading=float(fix.heading), pitch=float(fix.pitch),
            error_radius=float((radius_scale or GAUSSIAN_90) * evidence.position_sigma),
            position_source=fix.source, best_view=best.name, focal=fix.focal, east=fix.east,
            north=fix.north, units=self.scale.units, evidence=evidence,
            supports=[Support(c.name, c.rank, c.score, c.matches, c.n_inliers,
                              *(float(v) for v in self.latlng[c.index]),
                              *(float(v) for v in pos[c.index])) for c in verified],
            ranking=[c.index for c in place] + [c.index for c in others] + unverified,
            shortlist=shortlist,
            inlier_query_xy=best.query_xy[best.inliers].tolist(),
            inlier_database_xy=best.database_xy[best.inliers].tolist())

    def _decide(self, answer: Localization) -> Localization:
        if self.confidence is None:
            if answer.verdict == KNOWN:
                answer.reason += (
                    f"; no confidence map: known because {answer.evidence.best_inliers:.0f} "
                    f"matches verified the best view (at least {self.config.pose.min_inliers} "
                    "needed), not a probability (run 'perloc fit-confidence')")
            return answer
        p = float(self.confidence.predict_proba(evidence_vector(answer.evidence))[0])
        answer.probability = p
        if answer.verdict == KNOWN and p < self._threshold:
            answer.verdict = UNKNOWN
            answer.reason += (f"; probability {p:.2f} below {self._threshold:.2f}, the "
                              f"threshold for precision {self.config.precision:g}")
        return answer


def confidence_map_of(model: Model, confidence, checksum: str) -> ConfidenceMap | None:
    """The confidence map given, or at a path, or (None) the model folder's if it has one;
    False: none. A map fitted for another model (``checksum``) is refused."""
    if isinstance(confidence, ConfidenceMap):
        return confidence
    if confidence is False:
        return None
    path = Path(confidence) if confidence is not None else \
        (model.folder / CONFIDENCE_FILE if model.folder else None)
    if path is None or not path.is_file():
        if confidence is not None:
            raise LocalizeError(f"{path}: no such confidence map")
        return None
    m = ConfidenceMap.load(path)
    if m.fitted_on.get("model_checksum") not in (None, checksum):
        raise LocalizeError(f"{path}: fitted for another model (it was retrained); refit "
                            "it with 'perloc fit-confidence'")
    return m


def within_prior(answer: Localization, near: Prior) -> Localization:
    """The answer kept within a position prior: "unknown" when it lies outside."""
    if answer.evidence is not None:
        answer.evidence.prior_radius = near.radius
    if answer.east is None:
        answer.reason += f"; {near.describe()}"
        return answer
    off = float(near.offset(answer.east, answer.north))
    if answer.verdict == KNOWN and off > near.radius:
        answer.verdict = UNKNOWN
        answer.reason += f"; {off:.0f} m from the position prior, outside its radius"
    else:
        answer.reason += f"; {near.describe()}"
    return answer
