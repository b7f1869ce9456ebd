"""VLAD (Jegou et al. 2010) with intra-normalisation (Arandjelovic and Zisserman 2013),
and PCA-whitening: DenseVLAD's aggregation (Torii et al., TPAMI 2018, section 6.1).

descriptors -> nearest of K words (faiss k-means, :class:`Vocabulary`; hard
assignment) -> per word, the sum of the residuals ``x - c_k`` of its descriptors ->
each word's block L2-normalised (intra-normalisation; an empty word stays zero) -> L2
(K x D dimensions: 16,384 for 128 words of 128-D rootSIFT) -> PCA-whitening to d,
learned on a sample of database vectors -> L2; images are ranked by dot product.

The residual sums are additive: :meth:`VladEncoder.residuals` of a few chunks of an
image's descriptors (one bin size at a time) add up to those of all of them, so an
image's 250,000 dense descriptors are never held at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from perloc.errors import PerlocError
from perloc.features.vocabulary import Vocabulary


class VladError(PerlocError):
    """VLAD models that cannot be trained or used."""


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


@dataclass
class VladEncoder:
    """``fit(sample descriptors)`` learns the words; ``transform_one(descriptors)`` gives an
    image's intra-normalised, L2-normalised VLAD (float32, ``n_words * D``)."""

    n_words: int = 128
    seed: int = 0
    n_iter: int = 20

    def fit(self, descriptors: np.ndarray) -> VladEncoder:
        vocabulary = Vocabulary(self.n_words, n_iter=self.n_iter, seed=self.seed).fit(
            descriptors)
        return self.set_arrays(vocabulary.centroids_)

    def set_arrays(self, centroids: np.ndarray) -> VladEncoder:
        """Set the fitted state: the words (n_words, D)."""
        self.centroids_ = np.ascontiguousarray(centroids, dtype=np.float32)
        if self.centroids_.shape[0] != self.n_words:
            raise VladError(f"VLAD: {self.centroids_.shape[0]} centroids for {self.n_words} "
                            "words")
        self.vocabulary_ = Vocabulary(self.n_words, n_iter=self.n_iter, seed=self.seed)
        self.vocabulary_.centroids_ = self.centroids_
        return self

    def arrays(self) -> dict[str, np.ndarray]:
        return {"centroids": self.centroids_}

    @property
    def dimension(self) -> int:
        return int(self.centroids_.size)

    def residuals(self, descriptors: np.ndarray) -> np.ndarray:
        """(n_words, D) float64: per word, the sum of ``x - c_word`` over the descriptors
        assigned to it (hard assignment to the nearest word)."""
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        k, d = self.centroids_.shape
        if len(x) == 0:
            return np.zeros((k, d))
        words = self.vocabulary_.assign(x)
        # sum x per word (a sparse one-hot product: one row per descriptor, a 1 in its word's
        # column), then n_k c_k off in float64: 3x faster than forming every x - c_word,
        # within 1e-5 of it (relative to the largest sum) on real dense rootSIFT
        onehot = sp.csr_matrix((np.ones(len(x), np.float32), words, np.arange(len(x) + 1)),
                               shape=(len(x), k))
        sums = np.asarray(onehot.T @ x, dtype=np.float64)
        counts = np.bincount(words, minlength=k).astype(np.float64)
        sums -= counts[:, None] * self.centroids_
        return sums

    @staticmethod
    def normalise(sums: np.ndarray) -> np.ndarray:
        """Intra-normalisation (L2 per word) then L2, flattened to float32."""
        blocks = _l2(np.asarray(sums, np.float64))
        return _l2(blocks.ravel()).astype(np.float32)

    def transform_one(self, descriptors: np.ndarray) -> np.ndarray:
        return self.normalise(self.residuals(descriptors))

    def transform(self, descriptor_lists: list[np.ndarray]) -> np.ndarray:
        return np.stack([self.transform_one(d) for d in descriptor_lists])


@dataclass
class Whitening:
    """PCA-whitening to ``dim`` learned on database vectors, then L2.

    ``y = diag(1 / sqrt(lambda_i + eps)) U^T (x - mean)``, U and lambda the leading
    eigenvectors and eigenvalues of the sample's covariance, and
    ``eps = regularisation * mean(lambda)`` (the mean over the sample's rank).

    Why regularise: a sample of n vectors has at most n - 1 non-zero eigenvalues, and
    the trailing ones of a sample smaller than the dimension are far below the true
    variances (they are mostly the sample's noise), so plain whitening (eps = 0) would
    scale those directions up the most. Adding eps to every eigenvalue (the covariance
    shrunk towards a multiple of the identity) caps that gain at
    ``sqrt(lambda_1 / eps + 1)`` of the first direction's; directions whose variance is well
    above eps are still whitened, those below it are kept near their PCA scale. 0 is the
    unregularised whitening, a large value plain PCA. ``dim`` is capped at the sample's
    rank (``dim_``): a city with 500 images cannot support a 4,096-D whitening.

    The default, eps = the mean eigenvalue (``regularisation=1``), was chosen on the
    demo city (2,340 database views whitened on themselves to their 2,339 dimensions, 120
    query photos; a recall@1 point is about one query): unregularised whitening gave
    recall@1/5/20 of 15.0/38.3/69.2, against 25.0/40.8/63.3 for the raw 16,384-D VLAD
    and 25.8/42.5/69.2 for plain PCA; 0.01 gave 19.2/41.7/70.8, 0.1 21.7/40.8/71.7,
    1 22.5/40.8/74.2, 10 25.8/43.3/73.3. From 1 on, recall@1 is within the noise of PCA's
    and recall@20 above it; 1 keeps the most whitening of those. Truncated to 1,024
    dimensions, every value from 0 to 10 gave 22.5-25.0 recall@1: truncation regularises
    too.
    """

    dim: int = 4096
    regularisation: float = 1.0
    seed: int = 0

    def fit(self, vectors: np.ndarray) -> Whitening:
        x = np.asarray(vectors, dtype=np.float32)
        n, d = x.shape
        if n < 2:
            raise VladError(f"whitening: {n} vectors are too few to learn a projection")
        mean = x.mean(axis=0, dtype=np.float64)
        xc = x - mean.astype(np.float32)
        rank = min(n - 1, d)
        if n <= d:  # the Gram matrix (n x n) has the covariance's non-zero eigenvalues
            values, vectors_ = np.linalg.eigh((xc @ xc.T).astype(np.float64))
        else:
            values, vectors_ = np.linalg.eigh((xc.T @ xc).astype(np.float64))
        order = np.argsort(values)[::-1][:rank]
        values = np.maximum(values[order], 0.0) / n
        if values[0] <= 0:
            raise VladError(f"whitening: the {n} vectors are all the same")
        kept = values > values[0] * 1e-12  # the sample's rank, numerically
        values, vectors_ = values[kept], vectors_[:, order[kept]]
        dim = min(self.dim, len(values))
        if n <= d:
            # covariance eigenvectors from the Gram's: U = Xc^T V / ||Xc^T V||
            components = (xc.T @ vectors_[:, :dim].astype(np.float32)).T.astype(np.float64)
            components /= np.linalg.norm(components, axis=1, keepdims=True)
        else:
            components = vectors_[:, :dim].T
        # a sign convention, so that equal samples give equal projections
        flip = np.sign(components[np.arange(dim), np.abs(components).argmax(axis=1)])
        components *= flip[:, None]
        eps = self.regularisation * float(values.mean())
        scale = 1.0 / np.sqrt(values[:dim] + eps)
        return self.set_arrays(mean, (components * scale[:, None]).astype(np.float32),
                               values.astype(np.float64))

    def set_arrays(self, mean: np.ndarray, projection: np.ndarray,
                   eigenvalues: np.ndarray) -> Whitening:
        """Set the fitted state: the mean, the whitening projection (dim_, D: components
        already divided by ``sqrt(lambda + eps)``) and the sample's eigenvalues."""
        self.mean_ = np.asarray(mean, np.float64)
        self.projection_ = np.ascontiguousarray(projection, dtype=np.float32)
        self.eigenvalues_ = np.asarray(eigenvalues, np.float64)
        self.dim_ = int(self.projection_.shape[0])
        self._offset = (self.projection_.astype(np.float64) @ self.mean_).astype(np.float32)
        return self

    def arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean_, "projection": self.projection_,
                "eigenvalues": self.eigenvalues_}

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(vectors, np.float32))
        y = x @ self.projection_.T
        y -= self._offset
        return _l2(y).astype(np.float32)
