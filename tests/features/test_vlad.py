"""VLAD and whitening (perloc.features.vlad): equal to plain numpy."""

from __future__ import annotations

import numpy as np

from perloc.features.vlad import VladEncoder, Whitening


def _direct_vlad(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """VLAD written out plainly: nearest word, residual sums, L2 per word, L2."""
    x, c = x.astype(np.float64), centroids.astype(np.float64)
    words = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
    v = np.zeros_like(c)
    for k in range(len(c)):
        if (words == k).any():
            v[k] = (x[words == k] - c[k]).sum(axis=0)
            v[k] /= np.linalg.norm(v[k])
    v = v.ravel()
    return v / np.linalg.norm(v)


def test_vlad_equals_a_direct_numpy_implementation():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(12, 16))
    train = (centres[rng.integers(0, 12, 3000)] + 0.3 * rng.normal(size=(3000, 16)))
    vlad = VladEncoder(8, seed=0).fit(train.astype(np.float32))
    for n in (1, 7, 500):  # one descriptor: one block; few: empty words stay zero
        x = (centres[rng.integers(0, 12, n)] + 0.3 * rng.normal(size=(n, 16))).astype(np.float32)
        ours = vlad.transform_one(x)
        assert ours.shape == (8 * 16,) and ours.dtype == np.float32
        np.testing.assert_allclose(ours, _direct_vlad(x, vlad.centroids_), atol=1e-6)
        # the residual sums add up over chunks (one bin size at a time)
        chunks = sum(vlad.residuals(part) for part in np.array_split(x, 3))
        np.testing.assert_allclose(vlad.normalise(chunks), ours, atol=1e-6)
    assert not vlad.transform_one(np.zeros((0, 16), np.float32)).any()
    np.testing.assert_allclose(vlad.transform([x, x[:3]])[0], ours)


def test_whitening_whitens_caps_its_dimension_and_regularises():
    rng = np.random.default_rng(1)
    scales = np.geomspace(10, 0.01, 20)
    x = rng.normal(size=(400, 20)) * scales  # more vectors than dimensions
    w = Whitening(dim=8, regularisation=0.0).fit(x)
    y = (x - w.mean_) @ w.projection_.T.astype(np.float64)
    np.testing.assert_allclose(np.cov(y.T, bias=True), np.eye(8), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(w.transform(x), axis=1), 1, atol=1e-5)
    # fewer vectors than dimensions (the Gram matrix route): the same eigenvalues as the
    # covariance's, and at most n - 1 dimensions
    few = rng.normal(size=(15, 20)) * scales
    gram = Whitening(dim=64, regularisation=0.0).fit(few)
    cov = np.linalg.eigvalsh(np.cov(few.T, bias=True))[::-1][:14]
    assert gram.dim_ == 14
    # (float32 products: the smallest within float32 precision of the largest)
    np.testing.assert_allclose(gram.eigenvalues_, cov, rtol=1e-4, atol=1e-7 * cov[0])
    # regularised: each direction's gain is 1 / sqrt(lambda + eps), eps a fraction of the
    # mean eigenvalue, so the smallest directions are no longer blown up
    reg = Whitening(dim=64, regularisation=0.1).fit(few)
    gains = np.linalg.norm(reg.projection_, axis=1)
    eps = 0.1 * reg.eigenvalues_.mean()
    np.testing.assert_allclose(gains, 1 / np.sqrt(reg.eigenvalues_ + eps), rtol=1e-4)
    plain = np.linalg.norm(gram.projection_, axis=1)
    assert plain[-1] / plain[0] > 100 > gains[-1] / gains[0]
    # arrays in, arrays out: the same projection
    again = Whitening(64, 0.1).set_arrays(**reg.arrays())
    assert np.array_equal(again.transform(few), reg.transform(few))
