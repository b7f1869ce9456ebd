"""Exemplar SVMs against scikit-learn on random dense and sparse problems."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from sklearn.exceptions import ConvergenceWarning
from sklearn.svm import SVC, LinearSVC

from perloc.learn.svm import ExemplarSVM, Problems, objective


def _database(kind: str, n: int = 600, d: int = 64, seed: int = 0):
    rng = np.random.default_rng(seed)
    if kind == "dense":
        x = rng.normal(size=(n, d)).astype(np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)
    x = sp.random(n, 2000, density=0.02, random_state=seed, format="csr", dtype=np.float64)
    norms = np.sqrt(np.asarray(x.multiply(x).sum(axis=1)).ravel())
    return sp.csr_matrix(sp.diags(1 / norms) @ x)


def _problems(n: int, count: int, width: int, seed: int = 0, positives: int = 1) -> Problems:
    """Exemplar problems: image j (and neighbours j+1.. as extra positives) vs random others."""
    rng = np.random.default_rng(seed)
    ex, lab = [], []
    for j in range(count):
        pos = [(j + k) % n for k in range(positives)]
        others = np.setdiff1d(np.arange(n), pos)
        neg = rng.choice(others, width - positives, replace=False)
        ex.append(np.concatenate([pos, neg]))
        lab.append(np.concatenate([np.ones(positives), -np.ones(width - positives)]))
    return Problems(np.array(ex), np.array(lab))


def _dense_rows(x, idx):
    rows = x[idx]
    return rows.toarray() if sp.issparse(rows) else np.asarray(rows, np.float64)


def _lbfgs(xs: np.ndarray, y: np.ndarray, c: np.ndarray) -> np.ndarray:
    from scipy.optimize import minimize

    def f(theta):
        w, b = theta[:-1], theta[-1]
        m = np.maximum(0.0, 1.0 - y * (xs @ w + b))
        g = -2 * c * m * y
        return w @ w + np.sum(c * m ** 2), np.concatenate([2 * w + xs.T @ g, [g.sum()]])

    res = minimize(f, np.zeros(xs.shape[1] + 1), jac=True, method="L-BFGS-B",
                   options={"maxiter": 20000, "ftol": 1e-15, "gtol": 1e-10})
    return res.x


@pytest.mark.parametrize("kind", ["dense", "sparse"])
@pytest.mark.parametrize("c1,c2", [(1.0, 0.01), (10.0, 1.0), (0.1, 0.1)])
def test_squared_hinge_objective_at_most_sklearn(kind, c1, c2):
    x = _database(kind)
    problems = _problems(x.shape[0], 6, 121, positives=2)
    svm = ExemplarSVM(c1, c2).fit(x, problems)
    w_all = (x.T @ svm.coefficients(x.shape[0])).T
    w_all = w_all.toarray() if sp.issparse(w_all) else np.asarray(w_all)
    for k in range(len(problems.examples)):
        xs, y = _dense_rows(x, problems.examples[k]), problems.labels[k]
        c = svm.weights(y)
        ours = objective(w_all[k], svm.bias_[k], xs, y, c)
        # liblinear minimises 1/2 ||w||^2 + C sum s_i xi_i^2, i.e. eq. 4.3 halved; its bias is
        # regularised, which a large intercept_scaling makes negligible
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            ref = LinearSVC(C=1.0, loss="squared_hinge", dual=True, tol=1e-12, max_iter=100000,
                            intercept_scaling=100.0, random_state=0
                            ).fit(xs, y, sample_weight=c / 2)
        theirs = objective(ref.coef_[0], ref.intercept_[0], xs, y, c)
        assert ours <= theirs * (1 + 1e-6)
        ours_dec = xs @ w_all[k] + svm.bias_[k]
        # liblinear's regularised bias (and its stopping short at this scaling) shifts its
        # decisions by up to a few hundredths of the margin...
        np.testing.assert_allclose(ours_dec, ref.decision_function(xs), atol=5e-2)
        # ... an exact solver of eq. 4.3 (smooth for the squared hinge) agrees closely
        exact = _lbfgs(xs, y, c)
        np.testing.assert_allclose(ours_dec, xs @ exact[:-1] + exact[-1], atol=1e-4)
        # optimality of the dual form: sum alpha_i y_i = 0 and w = sum alpha_i y_i x_i
        alpha = svm.alpha_[k]
        assert abs(np.sum(alpha * y)) < 1e-4 * max(1.0, np.sum(alpha))
        margin = np.maximum(0, 1 - y * ours_dec)
        np.testing.assert_allclose(alpha, c * margin, atol=1e-4 * max(1.0, alpha.max()))


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_hinge_matches_libsvm_on_features(kind):
    x = _database(kind, n=300)
    problems = _problems(300, 4, 81)
    svm = ExemplarSVM(1.0, 0.1, loss="hinge").fit(x, problems)
    w_all = (x.T @ svm.coefficients(300)).T
    w_all = w_all.toarray() if sp.issparse(w_all) else np.asarray(w_all)
    for k in range(4):
        xs, y = _dense_rows(x, problems.examples[k]), problems.labels[k]
        c = svm.weights(y)
        ref = SVC(kernel="linear", C=1.0, tol=1e-8).fit(xs, y, sample_weight=c / 2)
        ours = objective(w_all[k], svm.bias_[k], xs, y, c, "hinge")
        theirs = objective(ref.coef_[0], ref.intercept_[0], xs, y, c, "hinge")
        assert ours <= theirs * (1 + 1e-6)


def test_small_c2_limit_points_at_the_exemplar():
    """Thesis 4.5: as C2 -> 0, w / ||w|| tends to the positive x+.

    With the unregularised bias the exact limit is 2 C2 (n x+ - sum of the n negatives):
    b -> 1, every negative's margin violation -> 2, and w = sum_i c_i xi_i y_i x_i. That is
    x+ up to the negatives' mean, which is small for unrelated images.
    """
    x = _database("dense", n=400, d=32)
    problems = _problems(400, 5, 201)
    to_pos, to_limit = [], []
    for c2 in (1.0, 1e-2, 1e-5):
        svm = ExemplarSVM(1.0, c2).fit(x, problems)
        w = np.asarray((x.T @ svm.coefficients(400)).T)
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        pos = x[problems.examples[:, 0]]
        neg = x[problems.examples[:, 1:]].sum(axis=1)
        limit = 200 * pos - neg
        limit /= np.linalg.norm(limit, axis=1, keepdims=True)
        to_pos.append(np.einsum("ij,ij->i", w, pos).min())
        to_limit.append(np.einsum("ij,ij->i", w, limit).min())
    assert to_pos[0] < to_pos[1] and to_pos[2] > 0.99
    assert to_limit[0] < to_limit[1] < to_limit[2]
    assert to_limit[2] > 0.99999


def test_batches_give_the_same_classifiers():
    x = _database("dense")
    problems = _problems(600, 10, 61)
    a = ExemplarSVM(1.0, 0.1, batch=3).fit(x, problems)
    b = ExemplarSVM(1.0, 0.1, batch=10).fit(x, problems)
    np.testing.assert_allclose(a.alpha_, b.alpha_, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(a.bias_, b.bias_, rtol=1e-5, atol=1e-7)


def test_bad_parameters_are_refused():
    from perloc.errors import ConfigError

    x = _database("dense", n=50)
    with pytest.raises(ConfigError, match="positive") as err:
        ExemplarSVM(0.0, 1.0).fit(x, _problems(50, 1, 11))
    assert err.value.field == "C1"  # the error names the field (the CLI names its flag)
    with pytest.raises(ConfigError, match="loss"):
        ExemplarSVM(1.0, 1.0, loss="log").fit(x, _problems(50, 1, 11))


def test_norms_kept_from_the_fit_are_those_of_the_explicit_weights():
    x = _database("sparse")
    problems = _problems(x.shape[0], 20, 60, positives=2)
    svm = ExemplarSVM(1.0, 0.1).fit(x, problems)
    w = (x.T @ svm.coefficients(x.shape[0])).toarray()  # d x problems, W = X^T A
    assert svm.norms_.shape == (20,)
    np.testing.assert_allclose(svm.norms_, np.linalg.norm(w, axis=0), rtol=1e-6)
    assert ExemplarSVM(1.0, 0.1, loss="hinge").fit(x, problems).norms_ is None
