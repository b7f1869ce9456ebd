"""Baselines of the thesis (section 5.2.4) on dense encodings.

- raw: the descriptors' dot products (for BOW, the inverted file's).
- PCA whitening (Jegou & Chum 2012): x -> L2(Lambda^-1/2 V^T (x - mu)), learned on the
  database.
- LDA (Aubry et al. 2014, eq. 11): w_j = Sigma^-1 (x_j - mu) with the covariance of the
  whole database, scored by the calibrated LDA score
  (w_j.q - w_j.mu) / sqrt(w_j^T Sigma w_j).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


def raw_similarities(matrix, queries) -> np.ndarray:
    s = queries @ matrix.T
    return np.asarray(s.toarray() if sp.issparse(s) else s, np.float32)


@dataclass
class PcaWhitening:
    """``fit(X)`` learns mean and whitening; ``transform`` whitens and L2-normalises."""

    dim: int | None = None
    eps: float = 1e-6  # relative to the largest eigenvalue: keeps noise from exploding

    def fit(self, x: np.ndarray) -> PcaWhitening:
        x = np.asarray(x, np.float64)
        self.mean_ = x.mean(axis=0)
        cov = np.cov(x - self.mean_, rowvar=False)
        values, vectors = np.linalg.eigh(cov)
        order = np.argsort(values)[::-1][: self.dim or x.shape[1]]
        values = values[order] + self.eps * values.max()
        self.projection_ = (vectors[:, order] / np.sqrt(values)).astype(np.float32)
        return self

    def transform(self, x) -> np.ndarray:
        y = (np.asarray(x, np.float32) - self.mean_.astype(np.float32)) @ self.projection_
        return y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)


@dataclass
class LdaClassifiers:
    """One LDA classifier per database image with the calibrated LDA score."""

    reg: float = 1e-3  # ridge on the covariance, relative to its mean eigenvalue

    def fit(self, x: np.ndarray) -> LdaClassifiers:
        x = np.asarray(x, np.float64)
        self.mean_ = x.mean(axis=0)
        cov = np.cov(x - self.mean_, rowvar=False)
        cov += self.reg * np.trace(cov) / len(cov) * np.eye(len(cov))
        w = np.linalg.solve(cov, (x - self.mean_).T).T  # Sigma^-1 (x_j - mu)
        scale = np.sqrt(np.einsum("ij,ij->i", w, x - self.mean_))  # sqrt(w^T Sigma w)
        self.weights_ = (w / scale[:, None]).astype(np.float32)
        self.offsets_ = (self.weights_ @ self.mean_.astype(np.float32)).astype(np.float32)
        return self

    def scores(self, queries) -> np.ndarray:
        return np.asarray(queries, np.float32) @ self.weights_.T - self.offsets_
