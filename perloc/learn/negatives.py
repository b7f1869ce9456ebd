"""Hard negatives mined with geotags (thesis section 5.1.3).

For database image j: the images farther than ``radius`` metres from j, ranked
by descriptor dot product with x_j, the top ``count`` kept. The similarities are
computed a block of rows at a time, so memory stays at about
``block * N * 16`` bytes (400 MB at N = 25,000) whatever N is (BLAS for dense matrices, a sparse
product for BOW).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

# perloc's synthetic cities span ~150 m, where the thesis' 200 m would leave an image no
# negatives: the benchmark chooses among radii from this one, and the demo trains with it
SYNTHETIC_CITY_RADIUS = 40.0


@dataclass(frozen=True)
class NegativeConfig:
    radius: float = 200.0  # metres (the thesis'): closer images may show the same place
    count: int = 500
    block: int = 1024


def similarities(matrix, rows: slice) -> np.ndarray:
    """x_i . x_k for i in ``rows`` and every database image k, dense float32."""
    part = matrix[rows]
    sim = part @ matrix.T
    return (sim.toarray() if sp.issparse(sim) else np.asarray(sim)).astype(np.float32, copy=False)


def squared_distances(positions: np.ndarray, rows: slice) -> np.ndarray:
    """(rows, N) float32 squared distances in metres from images ``rows`` to every image."""
    pos = np.asarray(positions, np.float64)
    pos = (pos - pos.mean(axis=0)).astype(np.float32)  # UTM eastings do not fit float32
    d2 = np.subtract.outer(pos[rows, 0], pos[:, 0])
    d2 *= d2
    dy = np.subtract.outer(pos[rows, 1], pos[:, 1])
    dy *= dy
    d2 += dy
    return d2


def far_mask(positions: np.ndarray, rows: slice, radius: float) -> np.ndarray:
    """True where database image k is farther than ``radius`` from image i (block of rows)."""
    return squared_distances(positions, rows) > radius * radius


def images_without_far_images(positions: np.ndarray, radius: float, block: int = 1024) -> int:
    """How many images have no image farther than ``radius`` (nothing to mine from)."""
    n = len(positions)
    return sum(int((~(squared_distances(positions, slice(s, min(s + block, n)))
                      > radius * radius).any(axis=1)).sum()) for s in range(0, n, block))


def radius_limit(positions: np.ndarray, count: int = 1, block: int = 1024) -> float:
    """The distance below which every radius leaves each image at least ``count`` images
    farther away: over the images, the smallest distance to its ``count``-th farthest."""
    n = len(positions)
    count = max(1, min(count, n - 1))
    if n < 2:
        return 0.0
    least = np.inf
    for start in range(0, n, block):
        d2 = squared_distances(positions, slice(start, min(start + block, n)))
        kth = np.partition(d2, n - count, axis=1)[:, n - count]  # the count-th largest
        least = min(least, float(kth.min()))
    return float(np.sqrt(least))


def mine_negatives(matrix, positions: np.ndarray, config: NegativeConfig = NegativeConfig(),
                   progress: bool = False) -> np.ndarray:
    """(N, count) indices of each image's hardest far-away images, most similar first.

    Rows with fewer far-away images than ``count`` are padded with -1.
    """
    n = matrix.shape[0]
    count = min(config.count, n)
    out = np.full((n, count), -1, np.int32)
    with tqdm(range(0, n, config.block), desc="negatives", unit="block",
              disable=not progress) as starts:
        for start in starts:
            rows = slice(start, min(start + config.block, n))
            sim = similarities(matrix, rows)
            far = far_mask(positions, rows, config.radius)
            sim[~far] = -np.inf
            if count < n:
                top = np.argpartition(-sim, count - 1, axis=1)[:, :count]
            else:
                top = np.broadcast_to(np.arange(n), sim.shape)
            values = np.take_along_axis(sim, top, axis=1)
            # most similar first; equal similarities by index, so the result is unique
            order = np.lexsort((top, -values), axis=1)
            top = np.take_along_axis(top, order, axis=1)
            values = np.take_along_axis(values, order, axis=1)
            out[rows] = np.where(np.isfinite(values), top, -1)
    return out


def fitting_radius(positions: np.ndarray, radius: float, count: int,
                   step: float = 10.0) -> float:
    """``radius``, or if it would leave some image fewer than ``count`` images farther
    away (a world smaller than the radius was meant for), the widest multiple of
    ``step`` that does not (half the limit when even ``step`` is too wide)."""
    limit = radius_limit(positions, count)
    if limit > radius:
        return float(radius)
    narrower = step * np.floor((limit - 1e-6) / step)
    return float(narrower if narrower > 0 else limit / 2)
