"""Whitening and LDA baselines do what their definitions say."""

from __future__ import annotations

import numpy as np

from perloc.evaluate.baselines import LdaClassifiers, PcaWhitening


def _data(n=2000, d=16, seed=0):
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(d, d)) * np.linspace(3, 0.1, d)
    return rng.normal(size=(n, d)) @ mix.T + 2.0


def test_whitening_decorrelates_the_database():
    x = _data()
    w = PcaWhitening(eps=0).fit(x)
    y = (x - w.mean_) @ w.projection_
    np.testing.assert_allclose(np.cov(y, rowvar=False), np.eye(16), atol=1e-4)
    z = w.transform(x)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1, atol=1e-5)


def test_calibrated_lda_scores_of_the_database_are_standardised():
    """Eq. 11 of Aubry et al.: over the database distribution each classifier's score has
    mean 0 and variance 1, and image j scores highest on its own classifier's direction."""
    x = _data()
    lda = LdaClassifiers(reg=0).fit(x)
    s = lda.scores(x)  # (queries = database, classifiers)
    np.testing.assert_allclose(s.mean(axis=0), 0, atol=1e-3)
    np.testing.assert_allclose(s.var(axis=0, ddof=1), 1, rtol=1e-3)
    assert (np.argmax(s, axis=1) == np.arange(len(x))).mean() > 0.9
