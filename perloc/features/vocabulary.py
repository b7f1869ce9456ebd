"""Visual vocabulary: approximate k-means with faiss, and fast word assignment.

Training uses faiss' k-means (Lloyd iterations with BLAS, on a sample of
descriptors); assignment of descriptors to words is exact (a flat index) for
small vocabularies and approximate for large ones: an inverted file over the
words (IVF, ``4 sqrt(k)`` lists, ``nprobe`` of them searched), the
approximate nearest neighbour that the thesis' 100k-word vocabularies need.
On 100k words it finds the exact nearest word for about 97% of real rootSIFT
descriptors at ``nprobe=4``, 12x faster than exhaustive search.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import faiss
import numpy as np
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.parallel import FIT_THREADS

APPROXIMATE_FROM = 4096  # vocabularies at least this big are searched approximately


class VocabularyError(PerlocError):
    """A vocabulary that cannot be trained or used."""


@dataclass
class Vocabulary:
    """k-means vocabulary. ``fit(X)`` learns ``centroids_``; ``assign(X)`` gives word ids."""

    n_words: int = 1000
    n_iter: int = 20
    seed: int = 0
    nprobe: int = 4
    n_threads: int | None = None
    progress: bool = False  # a bar of the k-means iterations (100k words: 45 s each)

    def fit(self, descriptors: np.ndarray) -> Vocabulary:
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if x.ndim != 2 or len(x) < self.n_words:
            raise VocabularyError(
                f"vocabulary: {len(x)} descriptors cannot make {self.n_words} words "
                "(need at least as many descriptors as words)")
        # the same centroids on every machine: faiss' k-means depends on its thread count
        threads = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(self.n_threads or FIT_THREADS)
        try:
            self._fit(x)
        finally:
            faiss.omp_set_num_threads(threads)
        return self

    def _fit(self, x: np.ndarray) -> None:
        d = x.shape[1]
        clus = faiss.Clustering(d, self.n_words)
        clus.niter = self.n_iter
        clus.seed = self.seed
        clus.max_points_per_centroid = max(256, len(x) // self.n_words + 1)
        if self.n_words >= APPROXIMATE_FROM:
            # Lloyd iterations with approximate assignment (an HNSW graph over the
            # current centroids, rebuilt each iteration): exhaustive search of 2M
            # descriptors against 100k centroids would cost minutes per iteration.
            index = faiss.IndexHNSWFlat(d, 16)
            index.hnsw.efConstruction = 40
            index.hnsw.efSearch = 16
        else:
            index = faiss.IndexFlatL2(d)
        _train(clus, x, index, self.n_iter, f"vocabulary of {self.n_words} words"
               if self.progress else None)
        self.centroids_ = faiss.vector_to_array(clus.centroids).reshape(self.n_words, d).copy()
        self._index = None
        # The inertia of the assignment the encodings use: exact below APPROXIMATE_FROM,
        # through the IVF index above (7% above exact at 4096 real words, see the tests). The
        # exhaustive search of inertia() took minutes at 100k words and 1.6M descriptors.
        dist, _ = self._build_index().search(x, 1)
        self.inertia_ = float(dist.sum())

    def _build_index(self):
        d = self.centroids_.shape[1]
        k = len(self.centroids_)
        if k >= APPROXIMATE_FROM:
            nlist = int(4 * np.sqrt(k))
            index = faiss.IndexIVFFlat(faiss.IndexFlatL2(d), d, nlist)
            index.cp.seed = self.seed
            # k centroids are few points for the coarse k-means: faiss warns, needlessly (the
            # result is the same; only its subsampling above 256 points per list would differ)
            index.cp.min_points_per_centroid = 1
            index.train(self.centroids_)
            index.add(self.centroids_)
            index.nprobe = self.nprobe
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


def _train(clus: faiss.Clustering, x: np.ndarray, index: faiss.Index, n_iter: int,
           bar_label: str | None) -> None:
    """``clus.train(x, index)``; with a label, under a bar of its iterations. faiss has no
    callback, but it releases the GIL while it trains: a thread trains and this one reads the
    number of iterations done (a read racing faiss' append may be off; it is only shown when
    it lies between the bar's count and ``n_iter``)."""
    if bar_label is None:
        clus.train(x, index)
        return
    failure: list[BaseException] = []

    def train() -> None:
        try:
            clus.train(x, index)
        except BaseException as e:  # re-raised in the calling thread
            failure.append(e)

    worker = threading.Thread(target=train, name="faiss k-means", daemon=True)
    with tqdm(total=n_iter, desc=bar_label, unit="iteration") as bar:
        worker.start()
        while worker.is_alive():
            worker.join(1.0)
            done = int(clus.iteration_stats.size())
            if bar.n < done <= n_iter:
                bar.update(done - bar.n)
    if failure:
        raise failure[0]
