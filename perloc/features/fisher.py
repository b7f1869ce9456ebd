"""Fisher vectors of rootSIFT descriptors (thesis section 5.1.2; Perronnin et al. 2010).

descriptors -> PCA to 64 -> diagonal GMM with 256 components -> gradients with
respect to the means and variances (2 x 256 x 64 = 32,768 dimensions) ->
power ("signed square root") and L2 normalisation -> PCA to d, learned on
the database vectors -> L2 normalisation.

The gradients follow scikit-image's ``fisher_vector`` exactly (including its
sign of the variance term), without its K mixture-weight entries; the
posteriors and statistics are computed with four float32 matrix products, so
an image of 3,000 descriptors takes a few milliseconds.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.parallel import FIT_THREADS

# scikit-learn is imported where a model is fitted, not here: importing it (and the
# scipy.stats it loads) takes about a second of CPU, which every perloc command and every
# Dask worker would pay, and encoding with a fitted model does not use it


class FisherError(PerlocError):
    """Fisher vector models that cannot be trained or used."""


class GmmTerms:
    """A diagonal GMM's parameters arranged for two matrix products per image.

    log w_k N(x | mu_k, var_k) = [x, x^2] @ W[:, k] + c_k with
    W = [mu / var ; -1 / (2 var)] (2D x K) and c the per-component constant.
    """

    def __init__(self, weights: np.ndarray, means: np.ndarray, variances: np.ndarray) -> None:
        self.weights, self.means, self.variances = weights, means, variances
        prec = 1.0 / variances
        self.w = np.ascontiguousarray(
            np.concatenate([(means * prec).T, (-0.5 * prec).T]), dtype=np.float32)
        self.const = (-0.5 * (np.sum(means ** 2 * prec, axis=1) + np.sum(np.log(variances), 1)
                              + means.shape[1] * np.log(2 * np.pi))
                      + np.log(weights)).astype(np.float32)
        self.sqrt_w = np.sqrt(weights)[:, None]


def fisher_gradients(x: np.ndarray, weights: np.ndarray, means: np.ndarray,
                     variances: np.ndarray, terms: GmmTerms | None = None) -> np.ndarray:
    """Raw FV (means then variances, K*D each) of descriptors ``x`` (N, D), float64 out."""
    terms = terms or GmmTerms(weights, means, variances)
    n, d = len(x), means.shape[1]
    if n == 0:
        return np.zeros(2 * means.size)
    xx = np.empty((n, 2 * d), np.float32)
    xx[:, :d] = x
    np.multiply(xx[:, :d], xx[:, :d], out=xx[:, d:])
    gamma = xx @ terms.w  # log-likelihoods (N, K) ...
    gamma += terms.const
    gamma -= gamma.max(axis=1, keepdims=True)
    # far-off components would underflow into denormals, which make exp ten times slower
    np.maximum(gamma, -80.0, out=gamma)
    np.exp(gamma, out=gamma)
    gamma /= gamma.sum(axis=1, keepdims=True)  # ... turned into posteriors in place
    stats = (gamma.T @ xx).astype(np.float64) / n  # (K, 2D): [sum g x, sum g x^2] / N
    s0 = gamma.mean(axis=0, dtype=np.float64)[:, None]
    s1, s2 = stats[:, :d], stats[:, d:]
    d_mu = s1 - s0 * means
    d_sigma = -s2 - s0 * means ** 2 + s0 * variances + 2 * s1 * means
    d_mu /= terms.sqrt_w * np.sqrt(variances)
    d_sigma /= np.sqrt(2) * terms.sqrt_w * variances
    return np.concatenate([d_mu.ravel(), d_sigma.ravel()])


def power_l2(v: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    v = np.sign(v) * np.abs(v) ** alpha
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-12)


_COUNTED_MIXTURE: type | None = None


def counted_mixture() -> type:
    """``CountedMixture``: scikit-learn's GaussianMixture that ticks its ``bar_`` after each
    EM iteration's M-step. (Before, one-iteration warm-started fits gave the bar: the same
    parameters, but each fit ends with an E-step of its own for the labels, which doubled
    the E-steps: 1.5x the time of one fit, benchmarks/bench_fv_vocabulary.py.) Made on
    first use, as scikit-learn is imported where a model is fitted; a module attribute by
    its name (``__getattr__`` below), so that a fitted encoder pickles and unpickles."""
    global _COUNTED_MIXTURE
    if _COUNTED_MIXTURE is None:
        from sklearn.mixture import GaussianMixture

        class CountedMixture(GaussianMixture):
            def _m_step(self, *args, **kwargs):
                super()._m_step(*args, **kwargs)
                bar = getattr(self, "bar_", None)
                if bar is not None:
                    bar.update(1)

        CountedMixture.__qualname__ = "CountedMixture"
        CountedMixture.__module__ = __name__
        _COUNTED_MIXTURE = CountedMixture
    return _COUNTED_MIXTURE


def __getattr__(name: str):
    if name == "CountedMixture":  # pickle finds the class by its name
        return counted_mixture()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class FisherEncoder:
    """``fit(sample descriptors)`` learns the PCA and GMM; ``transform`` gives raw-normalised FVs.

    The final projection to ``dim`` (learned on database vectors) is
    :class:`FisherProjection`.
    """

    pca_dim: int = 64
    n_components: int = 256
    seed: int = 0
    gmm_iter: int = 100

    def fit(self, descriptors: np.ndarray, progress: bool = False) -> FisherEncoder:
        """The PCA, then the GMM by EM in one scikit-learn ``fit``; ``progress`` shows a
        bar of its iterations (a large sample's fit took minutes behind a still bar)."""
        x = np.asarray(descriptors, dtype=np.float32)
        if len(x) < max(self.n_components * 4, self.pca_dim):
            raise FisherError(f"Fisher vectors: {len(x)} descriptors are too few to learn "
                              f"{self.n_components} components")
        from sklearn.decomposition import PCA  # (here, not at the top: see there)
        from sklearn.exceptions import ConvergenceWarning

        with threadpool_limits(FIT_THREADS):  # the same GMM on every machine
            self.pca_ = PCA(self.pca_dim, random_state=self.seed).fit(x)
            y = self.pca_.transform(x)
            self.gmm_ = counted_mixture()(self.n_components, covariance_type="diag",
                                          max_iter=self.gmm_iter, random_state=self.seed,
                                          reg_covar=1e-4)
            with tqdm(total=self.gmm_iter, desc="FV vocabulary (EM)", unit="iteration",
                      disable=not progress) as bar, warnings.catch_warnings():
                # EM stopped at gmm_iter iterations is what the encoder is (converged_ says)
                warnings.simplefilter("ignore", ConvergenceWarning)
                self.gmm_.bar_ = bar
                self.gmm_.fit(y)
                del self.gmm_.bar_
        # the fitted state is these five arrays (what an encoder file stores)
        self.set_arrays(self.pca_.mean_, self.pca_.components_, self.gmm_.weights_,
                        self.gmm_.means_, self.gmm_.covariances_)
        return self

    def set_arrays(self, pca_mean: np.ndarray, pca_components: np.ndarray,
                   weights: np.ndarray, means: np.ndarray, variances: np.ndarray
                   ) -> FisherEncoder:
        """Set the fitted state: the PCA (mean, components) and the GMM (weights, means,
        diagonal variances)."""
        self.pca_mean_, self.pca_components_ = pca_mean, pca_components
        self.weights_, self.means_, self.variances_ = weights, means, variances
        self._mean = np.asarray(pca_mean, np.float32)
        self._proj = np.ascontiguousarray(np.asarray(pca_components).T, dtype=np.float32)
        self._terms = GmmTerms(weights, means, variances)
        return self

    def arrays(self) -> dict[str, np.ndarray]:
        return {"pca_mean": self.pca_mean_, "pca_components": self.pca_components_,
                "weights": self.weights_, "means": self.means_, "variances": self.variances_}

    def project(self, descriptors: np.ndarray) -> np.ndarray:
        return (np.asarray(descriptors, np.float32) - self._mean) @ self._proj

    def raw(self, descriptors: np.ndarray) -> np.ndarray:
        """Unnormalised gradients (2 K D) of one image's descriptors."""
        return fisher_gradients(self.project(descriptors), self.weights_, self.means_,
                                self.variances_, self._terms)

    def transform_one(self, descriptors: np.ndarray) -> np.ndarray:
        return power_l2(self.raw(descriptors)).astype(np.float32)

    def transform(self, descriptor_lists: list[np.ndarray]) -> np.ndarray:
        return np.stack([self.transform_one(d) for d in descriptor_lists])


@dataclass
class FisherProjection:
    """PCA of database Fisher vectors to ``dim``, then L2 (the thesis' FV128, FV512, ...)."""

    dim: int = 128
    seed: int = 0

    def fit(self, vectors: np.ndarray) -> FisherProjection:
        from sklearn.decomposition import PCA  # (here, not at the top: see there)

        dim = min(self.dim, vectors.shape[0], vectors.shape[1])
        pca = PCA(dim, random_state=self.seed, svd_solver="auto").fit(vectors)
        return self.set_arrays(pca.mean_, pca.components_)

    def set_arrays(self, mean: np.ndarray, components: np.ndarray) -> FisherProjection:
        self.mean_, self.components_ = mean, components
        self.dim_ = int(components.shape[0])
        return self

    def arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean_, "components": self.components_}

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        # scikit-learn's PCA.transform, operation for operation (project, then subtract the
        # projected mean), so that stored and freshly fitted projections agree to the bit
        x = np.atleast_2d(np.asarray(vectors))
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        y = x @ self.components_.T
        y -= np.reshape(self.mean_, (1, -1)) @ self.components_.T
        y = y.astype(np.float32)
        return y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
