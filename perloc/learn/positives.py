"""Extra positives verified by geometry (thesis section 5.1.3).

An edge joins two database images within ``radius`` metres of each other; its
score is the number of rootSIFT matches (nearest neighbour with Lowe's ratio
test, faiss) that are inliers of a fundamental matrix fitted by RANSAC (OpenCV):
:mod:`perloc.features.matching`.
Edges with fewer than ``min_matches`` are dropped; each image
takes up to ``max_extra`` of its best remaining neighbours as extra positives. A pair
with fewer ratio-test matches than ``min_matches`` cannot be an edge (its inliers are a
subset of them), so it is not sent to RANSAC and its count is its number of matches: 72%
of the tiny benchmark's candidate pairs, and most of RANSAC's time, since a pair that
fails runs all its iterations. The edges, and so the models, are the same.
Only the ``candidates`` most similar images within the radius are verified:
verifying every close pair would cost hours at 24 views per panorama, and
dissimilar pairs fail verification anyway.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perloc.features.matching import MatchConfig, fundamental_inliers, match_descriptors
from perloc.features.store import FeatureStore
from perloc.io import write_npz
from perloc.learn.negatives import far_mask, similarities


@dataclass(frozen=True)
class PositiveConfig:
    radius: float = 50.0
    min_matches: int = 40
    max_extra: int = 5
    candidates: int = 10
    max_features: int = 1500  # the strongest keypoints of each image take part
    ratio: float = 0.8
    ransac_px: float = 2.0
    block: int = 1024

    def to_json(self) -> dict:
        return asdict(self)


class VerifiedPairs:
    """Verified match counts by pair of image names, kept per :class:`PositiveConfig`: what
    :func:`perloc.learn.train.mine_positives` verified on one dataset's features. A pair's
    count depends on its two images and the config only (``tests/learn/test_positives.py``),
    so a pipeline that trains several encodings of a dataset, or one encoding several times,
    hands one of these to each training and verifies each pair once. In memory, one per
    dataset (its features unchanged while it lives)."""

    def __init__(self) -> None:
        self._counts: dict[tuple, dict[tuple[str, str], int]] = {}

    def known(self, config: PositiveConfig) -> dict[tuple[str, str], int]:
        """The counts verified with ``config`` so far (mine_positives' ``known``: it adds
        to them)."""
        return self._counts.setdefault(tuple(sorted(config.to_json().items())), {})


def verified_matches(kp1: np.ndarray, d1: np.ndarray, kp2: np.ndarray, d2: np.ndarray,
                     config: PositiveConfig = PositiveConfig()) -> int:
    """Number of ratio-test matches that are RANSAC inliers of a fundamental matrix; the
    number of matches itself where it is below ``config.min_matches`` (no edge either way)."""
    if len(d1) < 8 or len(d2) < 8:
        return 0
    matches = match_descriptors(d1, d2, MatchConfig(ratio=config.ratio, mutual=False))
    if len(matches) < config.min_matches:
        return len(matches)
    inliers = fundamental_inliers(kp1[matches[:, 0], :2], kp2[matches[:, 1], :2],
                                  config.ransac_px, seed=0)
    return 0 if inliers is None else int(np.count_nonzero(inliers))


def candidate_pairs(matrix, positions: np.ndarray, config: PositiveConfig) -> np.ndarray:
    """(P, 2) pairs i < k within the radius, each among the other's most similar candidates."""
    n = matrix.shape[0]
    pairs = set()
    for start in range(0, n, config.block):
        rows = slice(start, min(start + config.block, n))
        sim = similarities(matrix, rows)
        sim[far_mask(positions, rows, config.radius)] = -np.inf
        sim[np.arange(sim.shape[0]), np.arange(rows.start, rows.stop)] = -np.inf
        k = min(config.candidates, n - 1)
        if k <= 0:
            break
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        for i, row in enumerate(top):
            for j in row:
                if np.isfinite(sim[i, j]):
                    a, b = sorted((start + i, int(j)))
                    pairs.add((a, b))
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)


def verify_batch(features: str, names: list[str], pairs: np.ndarray,
                 config: PositiveConfig) -> np.ndarray:
    """Verified match counts of ``pairs`` (indices into ``names``); runs on a Dask worker."""
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    out = np.zeros(len(pairs), np.int32)
    with FeatureStore(features) as store:
        def get(i: int):
            if i not in cache:
                kp, d = store.get(names[i])
                cache[i] = kp[:config.max_features], d[:config.max_features]
            return cache[i]

        for t, (a, b) in enumerate(pairs):
            out[t] = verified_matches(*get(int(a)), *get(int(b)), config)
    return out


def positives_from_graph(n: int, pairs: np.ndarray, matches: np.ndarray,
                         config: PositiveConfig) -> list[list[int]]:
    """Each image's extra positives: its best verified neighbours, at most ``max_extra``."""
    keep = matches >= config.min_matches
    neighbours: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for (a, b), m in zip(pairs[keep], matches[keep], strict=True):
        neighbours[a].append((-int(m), int(b)))
        neighbours[b].append((-int(m), int(a)))
    return [[k for _, k in sorted(nb)[:config.max_extra]] for nb in neighbours]


def graph_statistics(n: int, pairs: np.ndarray, matches: np.ndarray,
                     config: PositiveConfig) -> dict:
    keep = matches >= config.min_matches
    degree = np.bincount(pairs[keep].ravel(), minlength=n) if n else np.zeros(0)
    return {"pairs_verified": int(len(pairs)), "edges": int(keep.sum()),
            "isolated_images": int((degree == 0).sum()),
            "mean_degree": float(degree.mean()) if n else 0.0,
            "median_matches": float(np.median(matches)) if len(matches) else 0.0}


def save_graph(path: Path, pairs: np.ndarray, matches: np.ndarray) -> None:
    write_npz(path, pairs=pairs, matches=matches)
