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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol

import cv2
import faiss
import numpy as np
from threadpoolctl import threadpool_limits

from perloc.errors import PerlocError
from perloc.features.dense import DenseConfig, dense_sift
from perloc.features.matching import MatchConfig, match_descriptors
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore, FeatureStoreError
from perloc.geo.naming import from_utm, to_utm, utm_zone
from perloc.geo.scale import WorldScale
from perloc.io import file_digest
from perloc.layout import FEATURES, MANIFEST
from perloc.learn.model import Model, load_model
from perloc.localize.confidence import (
    CONFIDENCE_FILE,
    ConfidenceMap,
    evidence_vector,
)
from perloc.localize.geometry import DatasetGeometry, GeometryError
from perloc.localize.pose import Pose, PoseConfig, estimate_pose, verify_2d

UNKNOWN, KNOWN = "unknown", "known"
# an answer's error radius is a scale times its position's sigma: the scale fitted with the
# confidence map (90% of right tuning answers within it), or without a map the radius of a
# 2-D Gaussian's 90% circle, sqrt(-2 ln 0.1) = 2.146 sigma
GAUSSIAN_90 = 2.146
MIN_SIGMA = {"pose": 0.05, "view": 1.0}  # metres: below, the sigma is not to be believed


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
    dense: DenseConfig = DenseConfig(sizes=(8,), step=8)
    # the views' dense descriptors kept in memory (float16) after their first use: a
    # view shortlisted again (the next photo of the same street) costs no second grid
    dense_cache_mb: int = 512
    correct_radius: float | None = None  # what the probability is about (None: the world's)
    precision: float = 0.95  # the target precision of "known" answers
    min_features: int = 20  # fewer query keypoints: "unknown" without trying

    def validate(self) -> LocalizeConfig:
        from perloc.errors import ConfigError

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


# a phone's EXIF GPS fix as a prior: its stated horizontal error is about one sigma, and in
# streets between buildings the error is often several times that; without a stated error,
# 50 m covers most urban fixes
EXIF_PRIOR_SIGMAS = 3.0
EXIF_PRIOR_MIN = 20.0
EXIF_PRIOR_DEFAULT = 50.0


@dataclass(frozen=True)
class Prior:
    """A rough position of the photo (a phone's GPS fix): lat, lng and a radius in metres
    within which the photo was taken."""

    lat: float
    lng: float
    radius: float

    def __post_init__(self) -> None:
        from perloc.errors import ConfigError

        if not (-90 <= self.lat <= 90 and -180 <= self.lng <= 180):
            raise ConfigError("near", f"{self.lat},{self.lng}", "not a latitude, longitude")
        if not self.radius > 0:
            raise ConfigError("near", self.radius, "the radius must be positive metres")

    @classmethod
    def parse(cls, text: str) -> Prior:
        try:
            lat, lng, radius = (float(v) for v in text.split(","))
        except ValueError:
            from perloc.errors import ConfigError

            raise ConfigError("near", text, "must be LAT,LNG,RADIUS_M") from None
        return cls(lat, lng, radius)

    @classmethod
    def from_exif(cls, photo, accuracy: float | None = None) -> Prior | None:
        """The photo's own EXIF GPS fix as a prior: within ``EXIF_PRIOR_SIGMAS`` times the
        accuracy the phone wrote (at least ``EXIF_PRIOR_MIN`` metres), or
        ``EXIF_PRIOR_DEFAULT`` metres when it wrote none; None without a fix."""
        from perloc.geo.exif import read_gps

        fix = read_gps(photo)
        if fix is None:
            return None
        given = accuracy if accuracy is not None else fix.accuracy
        radius = (max(EXIF_PRIOR_SIGMAS * given, EXIF_PRIOR_MIN) if given is not None
                  else EXIF_PRIOR_DEFAULT)
        return cls(fix.lat, fix.lng, radius)

    def describe(self) -> str:
        return f"with a position prior of {self.radius:g} m"

    @classmethod
    def around(cls, lat: float, lng: float, sigma: float, radius: float,
               rng: np.random.Generator) -> Prior:
        """A GPS fix drawn around a true position (2-D Gaussian error of ``sigma`` metres
        on each axis), with a prior of ``radius`` metres around the fix."""
        utm = to_utm(lat, lng)
        de, dn = rng.normal(0.0, sigma, 2)
        flat, flng = from_utm(utm.easting + de, utm.northing + dn, utm.zone, lat < 0)
        return cls(flat, flng, radius)


@dataclass(frozen=True)
class GpsError:
    """How phones' GPS fixes err, for tuning photos localized with a prior so that the
    confidence map learns what a prior changes: a ``share`` of the tuning photos is
    localized a second time with a fix drawn around its true position, its sigma (the
    accuracy the phone states) uniform in ``sigma`` metres (urban fixes: 5 m in the open,
    tens of metres between tall buildings), the prior's radius by the EXIF rule
    (:meth:`Prior.from_exif`)."""

    share: float = 0.5
    sigma: tuple[float, float] = (5.0, 25.0)
    seed: int = 0

    def draw(self, rows: Sequence[dict]) -> list[tuple[int, Prior]]:
        """(row index, its prior) for the drawn share of ``rows`` (with ``lat``, ``lng``)."""
        rng = np.random.default_rng(self.seed)
        picked = np.flatnonzero(rng.random(len(rows)) < self.share)
        out = []
        for i in picked.tolist():
            sigma = float(rng.uniform(*self.sigma))
            radius = max(EXIF_PRIOR_SIGMAS * sigma, EXIF_PRIOR_MIN)
            out.append((i, Prior.around(float(rows[i]["lat"]), float(rows[i]["lng"]), sigma,
                                        radius, rng)))
        return out


# the tuning photos cut from a dataset are localized with these priors too (perloc build)
GPS_ERROR = GpsError()


@dataclass
class Support:
    """One shortlisted view and what verified it."""

    image: str
    retrieval_rank: int  # 1-based, in the shortlist
    score: float  # calibrated retrieval score
    matches: int  # tentative matches
    inliers: int  # geometrically verified matches
    lat: float  # NaN (null in JSON) in a world without geography
    lng: float
    x: float = float("nan")  # the view's position in the world's units
    y: float = float("nan")


@dataclass(frozen=True)
class _Fix:
    """An answer's position (UTM metres), direction and where they came from."""

    east: float
    north: float
    heading: float
    pitch: float
    focal: float | None
    source: str  # "pose" or "view"


@dataclass
class Localization:
    """The answer for one photo: a position and heading with a probability, or unknown."""

    photo: str
    verdict: str  # "known" or "unknown"
    reason: str  # why unknown, or how the position was found
    lat: float | None = None
    lng: float | None = None
    heading: float | None = None  # degrees clockwise from north
    pitch: float | None = None
    error_radius: float | None = None  # in ``units``
    probability: float | None = None  # P(within correct_radius); None without a map
    position_source: str = "none"  # "pose", "view" or "none"
    best_view: str | None = None
    focal: float | None = None  # pixels, estimated or given
    east: float | None = None  # the database positions' coordinates: UTM metres, or the
    north: float | None = None  # world's own (``units``)
    units: str = "m"  # of east, north and error_radius: "m", or a world's own ("frames")
    evidence: dict[str, float] = field(default_factory=dict)
    supports: list[Support] = field(default_factory=list)  # verified views, best first
    ranking: list[int] = field(default_factory=list)  # database indices after verification
    shortlist: list[int] = field(default_factory=list)  # database indices before
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    # the best view's inlier matches (query and database pixels), to draw them
    inlier_query_xy: list = field(default_factory=list)
    inlier_database_xy: list = field(default_factory=list)

    def to_json(self) -> dict:
        """The answer as strict JSON: what is not known (a heading without depth, lat/lng
        of a world without geography) is null, never NaN, which JSON does not have
        (``JSON.parse``, ``jq`` and strict parsers refuse it). ``x``, ``y`` are the
        database positions' coordinates (UTM metres, or the world's own units: metres,
        frames), ``units`` says which; ``error_radius`` is in the same units."""
        d = asdict(self)
        for internal in ("ranking", "shortlist", "east", "north", "inlier_query_xy",
                         "inlier_database_xy"):
            d.pop(internal)
        d["x"], d["y"] = self.east, self.north
        return _finite_or_null(d)

    def line(self) -> str:
        """One line: position, heading, radius, probability, verdict, best view."""
        p = "-" if self.probability is None else f"{self.probability:.3f}"
        if self.east is None:
            return f"{self.photo}  {self.verdict}  p={p}  ({self.reason})"
        unit = _UNIT_SYMBOL.get(self.units, f" {self.units}")
        where = (f"{self.lat:.7f},{self.lng:.7f}" if _finite(self.lat) and _finite(self.lng)
                 else f"x={self.east:g},y={self.north:g} {self.units}")
        heading = f"heading {self.heading:.1f}" if _finite(self.heading) else "heading -"
        return (f"{self.photo}  {where}  {heading}  ±{self.error_radius:.1f}{unit}  p={p}  "
                f"{self.verdict}  {self.best_view}"
                + ("" if self.verdict == KNOWN else f"  ({self.reason})"))


_UNIT_SYMBOL = {"m": " m"}


def _finite(v: float | None) -> bool:
    return v is not None and bool(np.isfinite(v))


def _finite_or_null(value):
    """``value`` with every non-finite float (NaN, inf) made None, in dicts and lists."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


@dataclass
class _Candidate:
    index: int
    rank: int
    score: float
    name: str
    query_xy: np.ndarray  # (M, 2) matched query keypoints
    database_xy: np.ndarray  # (M, 2) the candidate's matched keypoints
    world: np.ndarray | None  # (M, 3) their 3D points (None: no depth)
    inliers: np.ndarray  # (M,) bool
    matches: int = 0

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _utm_of(lat: float, lng: float) -> tuple[int, bool]:
    return utm_zone(lat, lng)[0], lat < 0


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
        self.encoder = db.encoding.encoder()
        # the sparse features the photo is matched with are the dataset's (a dense encoder
        # was fitted on pixels, not on them)
        self.sift = SiftConfig.from_json(self.features.config if self.encoder.pixels
                                         else self.encoder.sift_ or {})
        try:
            self.geometry = DatasetGeometry(root)
        except GeometryError:
            self.geometry = None  # a folder of images: positions from names, no depth
        self.has_depth = self.geometry is not None and self.geometry.has_depth
        self.latlng = self.model.latlng(np.arange(len(db)))
        self.positions = np.asarray(db.positions, np.float64)
        finite = np.isfinite(self.latlng).all(axis=1)
        self.scale = WorldScale.of(self.positions, geographic=bool(finite.any()))
        self.config = config.validate().in_world(self.scale)
        self.confidence = self.load_confidence(confidence)
        self._threshold = (self.confidence.threshold(self.config.precision)
                           if self.confidence is not None else None)
        if finite.any():
            lat, lng = self.latlng[np.flatnonzero(finite)[0]]
            self._zone = _utm_of(float(lat), float(lng))
        else:
            self._zone = None
        self.correspondences: Correspondences | None = None  # None: perloc's own matches

    def load_confidence(self, confidence) -> ConfidenceMap | None:
        """A map given, or the one at a path, or (None) the model folder's if it has one;
        False: none (``fit-confidence`` replaces the folder's, readable or not)."""
        if isinstance(confidence, ConfidenceMap):
            return confidence
        if confidence is False:
            return None
        path = Path(confidence) if confidence is not None else \
            (self.model.folder / CONFIDENCE_FILE if self.model.folder else None)
        if path is None or not path.is_file():
            if confidence is not None:
                raise LocalizeError(f"{path}: no such confidence map")
            return None
        m = ConfidenceMap.load(path)
        if m.fitted_on.get("model_checksum") not in (None, self.model_checksum):
            raise LocalizeError(f"{path}: fitted for another model (it was retrained); refit "
                                "it with 'perloc fit-confidence'")
        return m

    @property
    def model_checksum(self) -> str:
        """The digest of the model's manifest, which holds the digests of all its files."""
        return file_digest(self.model.folder / MANIFEST) if self.model.folder else ""

    def with_config(self, **changes) -> Localizer:
        """The same loaded model with other settings (``precision``, ``shortlist``...)."""
        other = copy.copy(self)  # the loaded model, features and depth are shared
        other.config = replace(self.config, **changes).validate().in_world(self.scale)
        return other.with_confidence(self.confidence)

    def with_confidence(self, confidence: ConfidenceMap | str | Path | bool | None
                        ) -> Localizer:
        """The same loaded model with another confidence map (one, a path to one, or
        False: none; its threshold read for this localizer's precision)."""
        other = copy.copy(self)
        other.confidence = self.load_confidence(confidence if confidence is not None
                                                else False)
        other._threshold = (other.confidence.threshold(other.config.precision)
                            if other.confidence is not None else None)
        return other

    def with_correspondences(self, correspondences: Correspondences | None) -> Localizer:
        """The same loaded model verifying with matches made elsewhere (None: its own),
        which replace all of its own, the dense grid's too.
        The confidence map stays the one it has: its ``fitted_on["matches"]`` says which
        matches it was fitted on (absent: perloc's own)."""
        other = copy.copy(self)
        other.correspondences = correspondences
        return other

    # -- the steps ----------------------------------------------------------------

    def _latlng_of(self, east: float, north: float) -> tuple[float | None, float | None]:
        """The lat/lng of a position, None in a world without geography."""
        if self._zone is None:
            return None, None
        return from_utm(east, north, *self._zone)

    def _origin(self, index: int) -> tuple[float, float, float]:
        placement = self.geometry.placement(self.model.database.names[index]) \
            if self.geometry is not None else None
        if placement is not None:
            return placement.east, placement.north, placement.elevation
        e, n = self.positions[index]
        return float(e), float(n), 0.0

    def _dense_matches(self, name: str, dense_query: tuple[np.ndarray, np.ndarray]
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Query and database pixels of the dense grid matches with view ``name``."""
        xy, desc = self._view_dense(name)
        pairs = match_descriptors(dense_query[1], desc, self.config.match)
        return dense_query[0][pairs[:, 0], :2], xy[pairs[:, 1]]

    def _view_dense(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A view's dense grid (pixels, descriptors), from its image on first use, then
        from memory while the cache holds it (oldest dropped first)."""
        cache = self.__dict__.setdefault("_dense_cache", {})
        key = (name, self.config.dense)
        if key in cache:
            cache[key] = cache.pop(key)  # the most recently used last
            return cache[key]
        image = cv2.imread(str(self.dataset / name), cv2.IMREAD_GRAYSCALE)
        if image is None:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float16)
        kps, desc = dense_sift(image, self.config.dense)
        budget = self.config.dense_cache_mb * 2 ** 20
        if budget <= 0:  # no cache: the grid's own float32 descriptors
            return np.ascontiguousarray(kps[:, :2], np.float32), desc
        # float16 halves the cache; a rootSIFT entry in [0, 1] keeps 3 decimal digits, and
        # the same best views (tests/localize/test_frame_worlds.py)
        entry = (np.ascontiguousarray(kps[:, :2], np.float32), desc.astype(np.float16))
        size = sum(a.nbytes + b.nbytes for a, b in cache.values())
        while cache and size + entry[1].nbytes > budget:
            old = cache.pop(next(iter(cache)))
            size -= old[0].nbytes + old[1].nbytes
        if entry[1].nbytes <= budget:
            cache[key] = entry
        return entry

    def _sparse_matches(self, photo: str, name: str, qxy: np.ndarray, qdesc: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Query and database pixels of the photo's matches with view ``name``: its
        rootSIFT matched to the view's stored features, or the correspondences given."""
        if self.correspondences is not None:
            return self.correspondences.between(photo, name)
        try:
            kps, desc = self.features.get(name)
        except FeatureStoreError:
            kps, desc = np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32)
        m = self.config.database_features
        kps, desc = kps[:m], desc[:m]
        pairs = match_descriptors(qdesc, desc, self.config.match)
        return qxy[pairs[:, 0]], kps[pairs[:, 1], :2]

    def _unverified(self, index: int, rank: int, score: float) -> _Candidate:
        empty = np.zeros((0, 2), np.float32)
        return _Candidate(index, rank, score, self.model.database.names[index], empty, empty,
                          None, np.zeros(0, bool))

    def _candidate(self, index: int, rank: int, score: float, qxy: np.ndarray,
                   qdesc: np.ndarray, origin: tuple[float, float, float],
                   size: tuple[int, int],
                   dense_query: tuple[np.ndarray, np.ndarray] | None = None,
                   photo: str = "photo") -> _Candidate:
        name = self.model.database.names[index]
        dense = dense_query is not None and rank <= self.config.dense_candidates
        if dense and not self.config.dense_with_sparse:
            query_xy, database_xy = self._dense_matches(name, dense_query)
        else:
            query_xy, database_xy = self._sparse_matches(photo, name, qxy, qdesc)
            if dense:
                dq, dd = self._dense_matches(name, dense_query)
                query_xy = np.concatenate([query_xy, dq])
                database_xy = np.concatenate([database_xy, dd])
        query_xy = np.asarray(query_xy, np.float32)
        database_xy = np.asarray(database_xy, np.float32)
        cand = _Candidate(index, rank, score, name, query_xy, database_xy,
                          None, np.zeros(len(query_xy), bool), len(query_xy))
        if len(query_xy) < self.config.pose.min_inliers:
            return cand
        world = (self.geometry.world_points(name, cand.database_xy, origin)
                 if self.has_depth else None)
        if world is not None and self.config.verification == "pose":
            ok = np.isfinite(world).all(axis=1)
            cand.query_xy, cand.database_xy = cand.query_xy[ok], cand.database_xy[ok]
            cand.world = world[ok]
            cand.inliers = np.zeros(int(ok.sum()), bool)
            pose = estimate_pose(cand.query_xy, cand.world, *size, self.config.pose)
            if pose is not None:
                cand.inliers = pose.inliers
        else:
            # 2D-2D: needs no focal length, so it is fast; the pose comes once per place
            cand.world = world
            inliers = verify_2d(cand.query_xy, cand.database_xy,
                                max_error=self.config.verify_error,
                                min_inliers=self.config.pose.min_inliers)
            if inliers is not None:
                cand.inliers = inliers
        return cand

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
                outside = self.outside(near) if near is not None else ()
                answer = self._localize(image, photo, np.union1d(outside, exclude)
                                        if near is not None else exclude)
                if near is not None and answer.evidence:
                    # evidence of its own: a shortlist from fewer views has fewer confusers,
                    # and a map fitted with priors (perloc.localize.batch) weighs that
                    answer.evidence["prior_excluded"] = len(outside) / max(len(self.positions), 1)
                if answer.evidence:
                    answer = self._decide(answer)
                return answer if near is None else self._within(answer, near)
        finally:
            faiss.omp_set_num_threads(threads)

    def outside(self, near: Prior) -> np.ndarray:
        """Database indices farther than the prior's radius from its position."""
        utm = to_utm(near.lat, near.lng)
        d = np.hypot(self.positions[:, 0] - utm.easting, self.positions[:, 1] - utm.northing)
        return np.flatnonzero(~(d <= near.radius))

    def _within(self, answer: Localization, near: Prior) -> Localization:
        answer.evidence["prior_radius"] = near.radius
        if answer.east is None:
            answer.reason += f"; {near.describe()}"
            return answer
        utm = to_utm(near.lat, near.lng)
        off = float(np.hypot(answer.east - utm.easting, answer.north - utm.northing))
        if answer.verdict == KNOWN and off > near.radius:
            answer.verdict = UNKNOWN
            answer.reason += f"; {off:.0f} m from the position prior, outside its radius"
        else:
            answer.reason += f"; {near.describe()}"
        return answer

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
        kps, desc = extract(image, self.sift)
        # matches given from elsewhere (hloc's) replace perloc's own, its dense ones too
        dense_query = (dense_sift(image, cfg.dense) if cfg.dense_candidates > 0 and
                       self.correspondences is None else None)
        timings["features"] = time.perf_counter() - t
        # a dense shortlist and dense matches need no keypoints; the others do
        dense_only = self.encoder.pixels and dense_query is not None
        if len(kps) < cfg.min_features and not (dense_only and
                                                len(dense_query[0]) >= cfg.min_features):
            return Localization(photo, UNKNOWN, f"too few features ({len(kps)} keypoints, "
                                f"needs {cfg.min_features})", timings=timings)
        t = time.perf_counter()
        # a dense encoder describes the pixels itself; the others encode the photo's rootSIFT
        row = self.encoder.encode_photo(image, desc)
        idx, scores = self._shortlist(row, exclude)
        if not len(idx):
            return Localization(photo, UNKNOWN, "every database view was left out",
                                timings=timings)
        timings["shortlist"] = time.perf_counter() - t
        t = time.perf_counter()
        qxy, qdesc = kps[: cfg.query_features, :2], desc[: cfg.query_features]
        size = (image.shape[1], image.shape[0])
        origin = self._origin(int(idx[0]))
        cands: list[_Candidate] = []
        sure = None  # the position of a view verified beyond doubt, once there is one
        for r, (j, s) in enumerate(zip(idx, scores, strict=True)):
            if sure is not None and np.hypot(*(self.positions[j] - sure)) > cfg.place_radius:
                # past a sure view only its own place's views are verified (which of them is
                # the best); the rest of the shortlist stays in it, unverified
                cands.append(self._unverified(int(j), r + 1, float(s)))
                continue
            cands.append(self._candidate(int(j), r + 1, float(s), qxy, qdesc, origin, size,
                                         dense_query, photo))
            if (sure is None and cfg.dense_sure_inliers > 0 and dense_query is not None and
                    r + 1 <= cfg.dense_candidates and
                    cands[-1].n_inliers >= cfg.dense_sure_inliers):
                sure = self.positions[j]
        timings["verification"] = time.perf_counter() - t
        t = time.perf_counter()
        answer = self._answer(photo, cands, scores, origin, size)
        timings["pose"] = time.perf_counter() - t
        answer.timings = {**timings, **answer.timings}
        return answer

    def _answer(self, photo: str, cands: list[_Candidate], scores: np.ndarray,
                origin: tuple[float, float, float], size: tuple[int, int]) -> Localization:
        """The answer from the verified shortlist, in steps: the verified views grouped
        into places, the best place by its pooled pose, its position and heading, the
        evidence (the decision on its probability is :meth:`_decide`'s)."""
        min_inliers = self.config.pose.min_inliers
        verified = sorted((c for c in cands if c.n_inliers >= min_inliers),
                          key=lambda c: (-c.n_inliers, c.rank))
        # the verified views by support, then the others in the shortlist's order (a few
        # inliers below the threshold are noise, not evidence to re-rank by)
        unverified = [c.index for c in cands if c.n_inliers < min_inliers]
        evidence = dict.fromkeys(("pose_inliers", "best_inliers", "other_place_inliers",
                                  "supporting_views", "best_score"), 0.0)
        evidence["top_score"] = float(scores[0])
        evidence["second_score"] = float(scores[1]) if len(scores) > 1 else float("nan")
        shortlist = [c.index for c in cands]
        if not verified:
            evidence.update(self._spread(cands, self.positions[cands[0].index]))
            return Localization(
                photo, UNKNOWN, f"no shortlisted view verified (at least {min_inliers} "
                "inliers)", ranking=[c.index for c in verified] + unverified,
                shortlist=shortlist, evidence=evidence)
        place, pose, second_place = self._best_place(self._places(verified), size)
        best = place[0]
        others = [c for c in verified if c not in place]
        fix = self._position(best, pose, origin)
        group = place[: self.config.pooled_views]
        far = max((c.n_inliers for c in others), default=0)
        evidence.update({
            "pose_inliers": float(pose.n_inliers if pose is not None else 0),
            "best_inliers": float(best.n_inliers),
            "other_place_inliers": float(max(second_place, far)),
            "supporting_views": float(len(place)),
            "best_score": float(best.score),
        })
        centre = np.array([fix.east, fix.north])
        evidence.update(self._spread(cands, centre))
        sigma = self._position_sigma(fix.source, pose, group, centre)
        evidence["position_sigma"] = sigma
        radius_scale = (self.confidence.radius_scale.get(fix.source)
                        if self.confidence is not None else None)
        lat, lng = self._latlng_of(fix.east, fix.north)
        reason = (f"pose from {int(evidence['pose_inliers'])} inliers of {len(group)} views"
                  if fix.source == "pose" else
                  "position of the best-verified view" + ("" if self.has_depth else
                                                          " (the dataset has no depth)"))
        answer = Localization(
            photo=photo, verdict=KNOWN, reason=reason, lat=lat, lng=lng,
            heading=float(fix.heading), pitch=float(fix.pitch),
            error_radius=float((radius_scale or GAUSSIAN_90) * sigma),
            position_source=fix.source, best_view=best.name, focal=fix.focal, east=fix.east,
            north=fix.north, units=self.scale.units,
            evidence=evidence,
            supports=[Support(c.name, c.rank, c.score, c.matches, c.n_inliers,
                              float(self.latlng[c.index, 0]), float(self.latlng[c.index, 1]),
                              *(float(v) for v in self.positions[c.index]))
                      for c in verified],
            ranking=[c.index for c in place] + [c.index for c in others] + unverified,
            shortlist=shortlist,
            inlier_query_xy=best.query_xy[best.inliers].tolist(),
            inlier_database_xy=best.database_xy[best.inliers].tolist())
        return answer

    def _places(self, verified: list[_Candidate]) -> list[list[_Candidate]]:
        """The verified views grouped around the best-verified view not yet grouped."""
        pos = self.positions
        places: list[list[_Candidate]] = []
        for c in verified:
            for place in places:
                if np.hypot(*(pos[c.index] - pos[place[0].index])) <= self.config.place_radius:
                    place.append(c)
                    break
            else:
                places.append([c])
        return places

    def _best_place(self, places: list[list[_Candidate]], size: tuple[int, int]
                    ) -> tuple[list[_Candidate], Pose | None, int]:
        """The best few places each get a pooled pose; the one with most pose inliers wins
        (then most view inliers). That place, its pose, and the runner-up's pose inliers."""
        scored = []
        for place in places[: self.config.places]:
            pose = self._place_pose(place[: self.config.pooled_views], size)
            support = pose.n_inliers if pose is not None else 0
            scored.append((support, sum(c.n_inliers for c in place), place, pose))
        scored.sort(key=lambda t: (-t[0], -t[1]))
        _, _, place, pose = scored[0]
        return place, pose, (scored[1][0] if len(scored) > 1 else 0)

    def _position(self, best: _Candidate, pose: Pose | None,
                  origin: tuple[float, float, float]) -> _Fix:
        """Where the photo was taken and which way it faced: the pose, unless there is none
        or it lies far from the views that support it (a wrong solution); else the best
        view's own position and direction."""
        east, north = (float(v) for v in self.positions[best.index])
        placement = self.geometry.placement(best.name) if self.geometry is not None else None
        view = _Fix(east, north, placement.view.yaw if placement is not None else float("nan"),
                    placement.view.pitch if placement is not None else float("nan"), None,
                    "view")
        if pose is None:
            return view
        c = pose.centre
        if np.hypot(c[0] + origin[0] - east, c[1] + origin[1] - north) > \
                2 * self.config.place_radius:
            return view
        return _Fix(float(c[0] + origin[0]), float(c[1] + origin[1]), pose.heading, pose.pitch,
                    pose.focal, "pose")

    def _place_pose(self, group: list[_Candidate], size: tuple[int, int]) -> Pose | None:
        """One pose from the verified matches of a place's views (None without depth)."""
        if group[0].world is None:
            return None
        keep = [c.inliers & np.isfinite(c.world).all(axis=1) for c in group]
        qxy = np.concatenate([c.query_xy[k] for c, k in zip(group, keep, strict=True)])
        world = np.concatenate([c.world[k] for c, k in zip(group, keep, strict=True)])
        return estimate_pose(qxy, world, *size, self.config.pose)

    def _position_sigma(self, source: str, pose: Pose | None, group: list[_Candidate],
                        centre: np.ndarray) -> float:
        """How uncertain the answer's position is (m): a pose's refined covariance (its least
        certain ground direction), or for a view's position the spread of the place's
        verified views around it; at least ``MIN_SIGMA`` of the source."""
        if source == "pose" and pose is not None and pose.position_sigma is not None:
            return max(pose.position_sigma, MIN_SIGMA["pose"])
        d = np.hypot(*(self.positions[[c.index for c in group]] - centre).T)
        return max(float(np.sqrt(np.mean(d ** 2))), MIN_SIGMA["view"])

    def _spread(self, cands: list[_Candidate], centre: np.ndarray) -> dict[str, float]:
        """How the top-10 shortlist gathers around ``centre`` (SUE-like spatial evidence)."""
        top = np.array([self.positions[c.index] for c in cands[:10]])
        d = np.hypot(*(top - centre).T)
        return {"shortlist_agreement": float(np.mean(d <= self.config.place_radius)),
                "shortlist_spread": float(np.median(d))}

    def _decide(self, answer: Localization) -> Localization:
        if self.confidence is None:
            if answer.verdict == KNOWN:
                answer.reason += (
                    f"; no confidence map: known because {answer.evidence['best_inliers']:.0f} "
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


def angle_difference(a: float, b: float) -> float:
    """The absolute difference of two compass angles, degrees in [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)
