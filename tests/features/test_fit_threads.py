"""Fitted encoders do not depend on the caller's thread count (FIT_THREADS): the GMM of a
Fisher encoder and faiss' k-means gave other results on one thread than on two."""

from __future__ import annotations

import faiss
import numpy as np
from threadpoolctl import threadpool_limits

from perloc.features.fisher import FisherEncoder
from perloc.features.vocabulary import Vocabulary


def _sample(n: int, d: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.normal(size=(n, d)) * rng.uniform(0.5, 2, d)
            + rng.integers(0, 3, (n, 1))).astype(np.float32)


def test_fisher_encoder_is_the_same_on_one_thread_and_on_two():
    # at this size a bare GaussianMixture's means differ between one and two threads
    x = _sample(20000, 32)
    fits = []
    for threads in (1, 2):
        with threadpool_limits(threads):
            f = FisherEncoder(pca_dim=32, n_components=32, seed=0).fit(x)
        fits.append(f)
    assert np.array_equal(fits[0].gmm_.means_, fits[1].gmm_.means_)
    assert np.array_equal(fits[0].pca_.components_, fits[1].pca_.components_)


def test_vocabulary_fits_on_fit_threads_and_puts_the_callers_faiss_threads_back():
    x = _sample(40000, 128)
    before = faiss.omp_get_max_threads()
    words = []
    for threads in (1, 2):
        faiss.omp_set_num_threads(threads)
        words.append(Vocabulary(256, seed=0).fit(x).centroids_)
        assert faiss.omp_get_max_threads() == threads  # the caller's setting is put back
    faiss.omp_set_num_threads(before)
    assert np.array_equal(words[0], words[1])
