"""Verification of a shortlisted database view against a photo: their matches (the
dataset's sparse rootSIFT, a dense grid, or matches given from elsewhere) and the
geometry that keeps the right ones (a 2D-2D model, or an absolute pose on the view's
depth)."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from perloc.features.dense import DenseConfig, dense_sift, subsample_grid
from perloc.features.matching import match_descriptors
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore, FeatureStoreError
from perloc.layout import DENSE_GRIDS
from perloc.localize.config import Correspondences, LocalizeConfig
from perloc.localize.geometry import DatasetGeometry
from perloc.localize.pose import estimate_pose, verify_2d


@dataclass
class Query:
    """What a photo brings to the verification of each of its candidates."""

    photo: str  # its path or name (the key of matches given from elsewhere)
    xy: np.ndarray  # (N, 2) its strongest keypoints
    desc: np.ndarray  # (N, 128) their rootSIFT
    dense: tuple[np.ndarray, np.ndarray] | None  # its dense grid (pixels, descriptors)
    size: tuple[int, int]  # width, height
    origin: tuple[float, float, float]  # east, north, elevation the poses are relative to
    # the photo's matches made so far, by kind, view and grid (shared by its coarse pass
    # and by its localizations again: with a prior, with other views left out)
    matches: dict = field(default_factory=dict)


def photo_features(image: np.ndarray, sift: SiftConfig, grid: DenseConfig | None) -> dict:
    """A photo's rootSIFT and dense grid (``grid`` None: none), for :class:`PhotoMemo`."""
    kps, desc = extract(image, sift)
    return {"kps": kps, "desc": desc, "dense": dense_sift(image, grid) if grid else None,
            "matches": {}}


class PhotoMemo:
    """What the last few photos computed (features, encoding, matches), by the image's
    bytes: a photo localized again (the tuning photos with a drawn prior) recomputes none
    of it. The same photo gives the same features, so an answer does not change."""

    def __init__(self, size: int = 2) -> None:
        self.size = size
        self._items: OrderedDict[bytes, dict] = OrderedDict()
        self._lock = threading.Lock()  # the server localizes on several threads

    def get(self, image: np.ndarray, make: Callable[[], dict]) -> dict:
        key = hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16,
                              person=str(image.shape).encode()[:16]).digest()
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        made = make()
        with self._lock:
            self._items[key] = made
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return made


@dataclass
class Candidate:
    """A shortlisted view and what verified it."""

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

    @classmethod
    def unverified(cls, index: int, rank: int, score: float, name: str) -> Candidate:
        empty = np.zeros((0, 2), np.float32)
        return cls(index, rank, score, name, empty, empty, None, np.zeros(0, bool))


class Verifier:
    """The dataset's features, depth and images, and the views' dense grids once made."""

    def __init__(self, dataset: Path, features: FeatureStore,
                 geometry: DatasetGeometry | None) -> None:
        self.dataset, self.features, self.geometry = dataset, features, geometry
        self.has_depth = geometry is not None and geometry.has_depth
        self._dense_cache: dict = {}  # shared by localizers with other settings
        self._grids: dict = {}  # the dataset's stored dense grids, per grid setting

    def stored_grids(self, config) -> FeatureStore | None:
        """The dataset's dense grids made with ``config`` (``dense.h5``, written with the
        features by ``perloc build`` and ``perloc features --dense``), else None."""
        if config not in self._grids:
            store = None
            path = self.dataset / DENSE_GRIDS
            if path.is_file():
                try:
                    store = FeatureStore(path)
                except FeatureStoreError:
                    store = None  # unreadable: the grids are made from the images instead
                if store is not None and store.config != config.to_json():
                    store.close()
                    store = None
            self._grids[config] = store
        return self._grids[config]

    def origin(self, name: str, position: np.ndarray) -> tuple[float, float, float]:
        """The point a photo's poses are computed relative to: the view's panorama, or
        without depth its position at height 0."""
        placement = self.geometry.placement(name) if self.geometry is not None else None
        if placement is not None:
            return placement.east, placement.north, placement.elevation
        return float(position[0]), float(position[1]), 0.0

    def verify(self, cfg: LocalizeConfig, index: int, rank: int, score: float, name: str,
               query: Query, given: Correspondences | None = None,
               coarse: bool = False) -> Candidate:
        """The view's matches with the photo and which of them its geometry keeps
        (``coarse``: the coarse pass, on a quarter of the view's grid where
        ``cfg.dense_coarse_views``)."""
        dense = query.dense is not None and rank <= cfg.dense_candidates
        coarse_view = coarse and cfg.dense_coarse_views

        def dense_matches():
            key = ("dense", name, len(query.dense[0]), coarse_view)
            if key not in query.matches:
                query.matches[key] = self.dense_matches(cfg, name, query.dense, coarse_view)
            return query.matches[key]

        if dense and not cfg.dense_with_sparse:
            query_xy, database_xy = dense_matches()
        else:
            if given is not None:
                query_xy, database_xy = self.sparse_matches(cfg, name, query, given)
            else:
                if ("sparse", name) not in query.matches:
                    query.matches["sparse", name] = self.sparse_matches(cfg, name, query)
                query_xy, database_xy = query.matches["sparse", name]
            if dense:
                dq, dd = dense_matches()
                query_xy = np.concatenate([query_xy, dq])
                database_xy = np.concatenate([database_xy, dd])
        query_xy = np.asarray(query_xy, np.float32)
        database_xy = np.asarray(database_xy, np.float32)
        cand = Candidate(index, rank, score, name, query_xy, database_xy,
                         None, np.zeros(len(query_xy), bool), len(query_xy))
        if len(query_xy) < cfg.pose.min_inliers:
            return cand
        world = (self.geometry.world_points(name, cand.database_xy, query.origin)
                 if self.has_depth else None)
        if world is not None and cfg.verification == "pose":
            ok = np.isfinite(world).all(axis=1)
            cand.query_xy, cand.database_xy = cand.query_xy[ok], cand.database_xy[ok]
            cand.world = world[ok]
            cand.inliers = np.zeros(int(ok.sum()), bool)
            pose = estimate_pose(cand.query_xy, cand.world, *query.size, cfg.pose)
            if pose is not None:
                cand.inliers = pose.inliers
        else:
            # 2D-2D: needs no focal length, so it is fast; the pose comes once per place
            cand.world = world
            inliers = verify_2d(cand.query_xy, cand.database_xy, max_error=cfg.verify_error,
                                min_inliers=cfg.pose.min_inliers)
            if inliers is not None:
                cand.inliers = inliers
        return cand

    def verify_shortlist(self, cfg: LocalizeConfig, idx: np.ndarray, scores: np.ndarray,
                         names: list[str], positions: np.ndarray, query: Query,
                         given: Correspondences | None = None) -> list[Candidate]:
        """The shortlist's views verified in its order. Past a view of ``dense_sure_inliers``
        only its own place's views are verified (the rest stay unverified); with
        ``dense_refine`` the dense candidates are verified on a quarter of the photo's
        grid first and the most matched of them again on all of it."""
        coarse = query
        if cfg.dense_refine and query.dense is not None:
            coarse = replace(query, dense=subsample_grid(*query.dense))
        cands: list[Candidate] = []
        sure = None  # the position of a view verified beyond doubt, once there is one
        for r, (j, s) in enumerate(zip(idx.tolist(), scores.tolist(), strict=True)):
            if sure is not None and np.hypot(*(positions[j] - sure)) > cfg.place_radius:
                cands.append(Candidate.unverified(j, r + 1, s, names[j]))
                continue
            cands.append(self.verify(cfg, j, r + 1, s, names[j], coarse, given,
                                     coarse is not query))
            if (sure is None and cfg.dense_sure_inliers > 0 and query.dense is not None and
                    r + 1 <= cfg.dense_candidates and
                    cands[-1].n_inliers >= cfg.dense_sure_inliers):
                sure = positions[j]
        if coarse is not query:
            dense = [c for c in cands if c.rank <= cfg.dense_candidates]
            # by matches, not inliers: a quarter of a night view's few matches often fits
            # no model, yet their number still ranks it (on Gardens Point night 000-049 the
            # best view of the whole grid is among the 3 most matched in 47 of 50 photos,
            # among the 3 with most inliers in 37)
            for c in sorted(dense, key=lambda c: (-c.matches, c.rank))[:cfg.dense_refine]:
                cands[c.rank - 1] = self.verify(cfg, c.index, c.rank, c.score, c.name, query,
                                                given)
        return cands

    def sparse_matches(self, cfg: LocalizeConfig, name: str, query: Query,
                       given: Correspondences | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Query and database pixels of the photo's matches with view ``name``: its
        rootSIFT matched to the view's stored features, or the correspondences given."""
        if given is not None:
            return given.between(query.photo, name)
        try:
            kps, desc = self.features.get(name)
        except FeatureStoreError:
            kps, desc = np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32)
        kps, desc = kps[:cfg.database_features], desc[:cfg.database_features]
        pairs = match_descriptors(query.desc, desc, cfg.match)
        return query.xy[pairs[:, 0]], kps[pairs[:, 1], :2]

    def dense_matches(self, cfg: LocalizeConfig, name: str,
                      dense_query: tuple[np.ndarray, np.ndarray], coarse_view: bool = False
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Query and database pixels of the dense grid matches with view ``name`` (with
        ``coarse_view``, a quarter of the view's grid)."""
        xy, desc = self.view_dense(cfg, name)
        if coarse_view:
            xy, desc = subsample_grid(xy, desc)
        pairs = match_descriptors(dense_query[1], desc, cfg.match)
        return dense_query[0][pairs[:, 0], :2], xy[pairs[:, 1]]

    def view_dense(self, cfg: LocalizeConfig, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A view's dense grid (pixels, descriptors): on first use from the dataset's stored
        grids, or made from its image where they lack it; then from memory while the cache
        holds it (oldest dropped first)."""
        cache = self._dense_cache
        key = (name, cfg.dense)
        if key in cache:
            cache[key] = cache.pop(key)  # the most recently used last
            return cache[key]
        stored = self.stored_grids(cfg.dense)
        if stored is not None and name in stored:
            kps, desc = stored.stored(name)  # float16, as the cache keeps them
        else:
            image = cv2.imread(str(self.dataset / name), cv2.IMREAD_GRAYSCALE)
            if image is None:
                return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float16)
            kps, desc = dense_sift(image, cfg.dense)
        budget = cfg.dense_cache_mb * 2 ** 20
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
