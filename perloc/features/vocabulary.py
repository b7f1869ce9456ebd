"""Visual vocabulary: approximate k-means with faiss, and fast word assignment.

Training uses faiss' k-means (Lloyd iterations with BLAS, on a sample of
descriptors); assignment of descriptors to words is exact (a flat inner
product index) for small vocabularies and approximate (HNSW graph) for large
ones, the approximate nearest neighbour that the thesis' 100k-word
vocabularies need.
"""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np

from perloc.errors import PerlocError

HNSW_FROM = 4096  # vocabularies at least this big are searched approximately


class VocabularyError(PerlocError):
    """A vocabulary that cannot be trained or used."""


@dataclass
class Vocabulary:
    """k-means vocabulary. ``fit(X)`` learns ``centroids_``; ``assign(X)`` gives word ids."""

    n_words: int = 1000
    n_iter: int = 20
    seed: int = 0
    hnsw_m: int = 32
    hnsw_ef_search: int = 64
    n_threads: int | None = None

    def fit(self, descriptors: np.ndarray) -> Vocabulary:
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if x.ndim != 2 or len(x) < self.n_words:
            raise VocabularyError(
                f"vocabulary: {len(x)} descriptors cannot make {self.n_words} words "
                "(need at least as many descriptors as words)")
        if self.n_threads:
            faiss.omp_set_num_threads(self.n_threads)
        kmeans = faiss.Kmeans(x.shape[1], self.n_words, niter=self.n_iter, seed=self.seed,
                              verbose=False, spherical=False,
                              max_points_per_centroid=max(256, len(x) // self.n_words + 1))
        kmeans.train(x)
        self.centroids_ = kmeans.centroids.copy()
        self.inertia_ = float(self.inertia(x))
        self._index = None
        return self

    def _build_index(self):
        d = self.centroids_.shape[1]
        if len(self.centroids_) >= HNSW_FROM:
            index = faiss.IndexHNSWFlat(d, self.hnsw_m)
            index.hnsw.efConstruction = 80
            index.add(self.centroids_)
            index.hnsw.efSearch = self.hnsw_ef_search
        else:
            index = faiss.IndexFlatL2(d)
            index.add(self.centroids_)
        self._index = index
        return index

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """Nearest word (int64) of each descriptor."""
        index = getattr(self, "_index", None) or self._build_index()
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if len(x) == 0:
            return np.zeros(0, np.int64)
        _, words = index.search(x, 1)
        return words[:, 0]

    def inertia(self, descriptors: np.ndarray) -> float:
        """Sum of squared distances to the nearest centroid (exact)."""
        index = faiss.IndexFlatL2(self.centroids_.shape[1])
        index.add(self.centroids_)
        dist, _ = index.search(np.ascontiguousarray(descriptors, dtype=np.float32), 1)
        return float(dist.sum())

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_index", None)
        return state
