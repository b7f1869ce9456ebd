"""Exemplar SVMs (thesis eq. 4.3), many small problems solved at once.

For database image j the classifier (w_j, b_j) minimises

    ||w||^2 + C1 * sum_P h(w.x + b) + C2 * sum_N h(-w.x - b)

with h the squared hinge max(0, 1 - t)^2 (default) or the plain hinge, and an
unregularised bias. Every problem has a few hundred examples, all of them
database images, so the solution is kept in its dual form: coefficients
alpha_i >= 0 with w = sum_i alpha_i y_i x_i (what the compact BOW storage
W = X A needs).

Squared hinge: each problem reaches the solver as a factor Z of its Gram matrix
(Z Z^T = G; the examples themselves when they are dense and no longer than the
problem is wide, otherwise the eigen-factor of G from one sparse product), and
is solved by Newton's method on the piecewise quadratic objective in that
factor space (Chapelle 2007). With the active set (examples inside the margin)
fixed the objective is quadratic, so one linear solve gives its minimiser; the
method stops when the active set no longer changes, which is then an exact
optimum, usually after 3-8 steps. A batch of problems shares every step as
batched BLAS and LAPACK calls. At the optimum alpha_i = c_i * max(0, 1 - y_i f_i).

Plain hinge: libsvm (scikit-learn's SVC) on the precomputed Gram matrix, one
problem at a time; slower, an option kept for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from perloc.errors import ConfigError, PerlocError

LOSSES = ("squared_hinge", "hinge")


class SvmError(PerlocError):
    """Training data that cannot be used."""


@dataclass(frozen=True)
class Problems:
    """A batch of exemplar problems over the rows of a database matrix.

    ``examples`` (B, n) row indices (-1 pads), ``labels`` (B, n) +1/-1 (0 pads).
    """

    examples: np.ndarray
    labels: np.ndarray

    def __post_init__(self) -> None:
        if self.examples.shape != self.labels.shape or self.examples.ndim != 2:
            raise SvmError("problems: examples and labels must be (problems, examples) arrays")


@dataclass(frozen=True)
class Solution:
    """Dual coefficients alpha (B, n) aligned with the problems' examples, and biases (B,)."""

    alpha: np.ndarray
    bias: np.ndarray
    iterations: int


def objective(w: np.ndarray, b: float, x: np.ndarray, y: np.ndarray, c: np.ndarray,
              loss: str = "squared_hinge") -> float:
    """Thesis eq. 4.3 for one problem with per-example weights ``c`` (C1 or C2)."""
    margin = np.maximum(0.0, 1.0 - y * (np.asarray(x @ w).ravel() + b))
    penalty = margin ** 2 if loss == "squared_hinge" else margin
    return float(w @ w + np.sum(c * penalty))


def gram_factors(matrix, examples: np.ndarray) -> np.ndarray:
    """Z (B, n, r) with Z Z^T = Gram matrix of each problem's examples (zero rows for pads)."""
    b, n = examples.shape
    safe = np.where(examples >= 0, examples, 0)
    if not sp.issparse(matrix) and matrix.shape[1] <= n:
        z = np.asarray(matrix[safe.ravel()], np.float64).reshape(b, n, -1)
        z[examples < 0] = 0.0
        return z
    rows = matrix[safe.ravel()]
    gram = np.empty((b, n, n))
    for k in range(b):  # one sparse (or dense) product per problem
        block = rows[k * n:(k + 1) * n]
        g = block @ block.T
        gram[k] = g.toarray() if sp.issparse(g) else g
    gram[examples < 0] = 0.0
    gram.transpose(0, 2, 1)[examples < 0] = 0.0
    # pivoted Cholesky (LAPACK pstrf), G = P L L^T P^T with L of G's rank: 16x faster than an
    # eigendecomposition at 500 examples (2 ms against 31 ms on one core), which took 40% of
    # BOW100k's SVM time. The problem depends on Z only through Z Z^T, so any factor will do.
    factors, ranks = [], np.zeros(b, int)
    for k in range(b):
        lower, pivots, rank, _ = lapack.dpstrf(gram[k], lower=1, tol=-1.0)
        z = np.zeros((n, rank))
        z[pivots - 1] = np.tril(lower)[:, :rank]
        factors.append(z)
        ranks[k] = rank
    out = np.zeros((b, n, max(int(ranks.max(initial=0)), 1)))
    for k, z in enumerate(factors):  # lower-rank problems padded with zero columns
        out[k, :, :ranks[k]] = z
    out[examples < 0] = 0.0
    return out


def factor_norms(z: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """||w|| = ||Z^T (alpha y)|| of each problem, from :func:`gram_factors`' Z (B, n, r)."""
    return np.linalg.norm(np.einsum("bnr,bn->br", z, coef), axis=1)


def solve_squared_hinge(z: np.ndarray, y: np.ndarray, c: np.ndarray,
                        max_iter: int = 100, dtype=np.float32) -> Solution:
    """Newton on ||v||^2 + sum c_i max(0, 1 - y_i (z_i.v + b))^2 for each of B problems.

    The products run in ``dtype`` (float32 halves their time; the objective at the
    optimum is quadratic in the error, so it stays within 1e-9 of the float64
    optimum); objective values and the line search are float64. An example
    whose margin is within 1e-4 of 1 (1e-9 in float64) counts as settled on
    either side: its loss is at most c * 1e-8 there.
    """
    bsz, n, r = z.shape
    u = np.empty((bsz, n, r + 1), dtype)  # last column: the bias
    u[..., :r] = z
    u[..., r] = 1.0
    y, c = y.astype(np.float64), c.astype(np.float64)
    tol = 1e-4 if np.dtype(dtype) == np.float32 else 1e-9
    theta_out, alpha = np.zeros((bsz, r + 1)), np.zeros((bsz, n))
    # the problems still being solved; the arrays shrink as problems finish
    idx, yw, cw = np.arange(bsz), y, c
    theta = np.zeros((bsz, r + 1))
    active = (c > 0) & (y != 0)  # at theta = 0 every example is inside the margin
    value = np.sum(c, axis=1)  # the objective at theta = 0
    # sum over the active examples of c u u^T, kept up to date by the examples that change
    gram = np.matmul((u * c[..., None].astype(dtype)).transpose(0, 2, 1), u)
    diag = np.arange(r)
    it = 0
    for it in range(1, max_iter + 1):
        hess = gram.copy()
        hess[:, diag, diag] += 1.0  # ||v||^2; the bias is not regularised
        hess[:, r, r] += 1e-12  # no active example left: keep the bias defined
        rhs = np.matmul(np.where(active, cw * yw, 0.0).astype(dtype)[:, None, :], u)[:, 0]
        step = _spd_solve(hess, rhs).astype(np.float64)
        # Newton's step on a piecewise quadratic can overshoot: backtrack if it got worse
        t = np.ones(len(idx))
        for _ in range(40):
            cand = theta + t[:, None] * (step - theta)
            f = np.matmul(u, cand[..., None].astype(dtype))[..., 0].astype(np.float64)
            margin = np.maximum(0.0, 1.0 - yw * f)
            val = np.sum(cand[:, :r] ** 2, axis=1) + np.sum(cw * margin ** 2, axis=1)
            worse = val > value * (1 + 1e-7)  # float32 rounding is not an overshoot
            if not worse.any():
                break
            t = np.where(worse, t * 0.5, t)
        # a backtracked step that gains nothing is rounding noise around the optimum
        flat = value - val <= 1e-7 * value
        theta, value = cand, val
        new_active = (cw > 0) & (yw * f < 1.0)
        changed = new_active != active
        settled = changed & (np.abs(yw * f - 1.0) < tol)
        stable = ~(changed & ~settled).any(axis=1) & ((t == 1.0) | flat)
        if changed.any():
            gram += _rank_update(u, np.where(new_active, cw, -cw).astype(dtype), changed)
        active = new_active
        if stable.any() or it == max_iter:
            fin = stable if it < max_iter else np.ones(len(idx), bool)
            theta_out[idx[fin]] = theta[fin]
            alpha[idx[fin]] = cw[fin] * margin[fin]
            keep = ~fin
            if not keep.any():
                break
            idx, u, yw, cw = idx[keep], u[keep], yw[keep], cw[keep]
            theta, value, active, gram = theta[keep], value[keep], active[keep], gram[keep]
    return Solution(alpha=alpha, bias=theta_out[:, r].copy(), iterations=it)


def _spd_solve(hess: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve each SPD system by Cholesky (LAPACK posv: half the time of a batched LU)."""
    posv = lapack.sposv if hess.dtype == np.float32 else lapack.dposv
    out = np.empty_like(rhs)
    for k in range(len(hess)):
        _, x, info = posv(hess[k], rhs[k], lower=1)
        out[k] = x if info == 0 else np.linalg.lstsq(hess[k], rhs[k], rcond=None)[0]
    return out


def _rank_update(u: np.ndarray, weight: np.ndarray, changed: np.ndarray) -> np.ndarray:
    """sum over the changed examples of weight u u^T, per problem (changes padded to the most)."""
    counts = changed.sum(axis=1)
    m = int(counts.max())
    order = np.argsort(~changed, axis=1, kind="stable")[:, :m]  # changed examples first
    rows = np.take_along_axis(u, order[..., None], axis=1)
    w = np.take_along_axis(weight, order, axis=1) * (np.arange(m)[None] < counts[:, None])
    return np.matmul((rows * w[..., None]).transpose(0, 2, 1), rows)


def solve_hinge(matrix, problems: Problems, c: np.ndarray) -> Solution:
    """libsvm on each problem's precomputed Gram matrix (plain hinge)."""
    from sklearn.svm import SVC

    bsz, n = problems.examples.shape
    alpha, bias = np.zeros((bsz, n)), np.zeros(bsz)
    for k in range(bsz):
        keep = np.flatnonzero(problems.examples[k] >= 0)
        rows = matrix[problems.examples[k, keep]]
        gram = rows @ rows.T
        gram = gram.toarray() if sp.issparse(gram) else np.asarray(gram, np.float64)
        # libsvm minimises 1/2 ||w||^2 + sum C_i xi_i: eq. 4.3 halved
        svc = SVC(kernel="precomputed", C=1.0, tol=1e-8, max_iter=-1)
        svc.fit(gram, problems.labels[k, keep], sample_weight=c[k, keep] / 2)
        coef = np.zeros(len(keep))
        coef[svc.support_] = svc.dual_coef_[0]
        # scikit-learn orders classes -1, +1, so dual_coef = alpha * y
        alpha[k, keep] = coef * problems.labels[k, keep]
        bias[k] = svc.intercept_[0]
    return Solution(alpha=alpha, bias=bias, iterations=1)


@dataclass
class ExemplarSVM:
    """Eq. 4.3 with shared ``C1``, ``C2``; ``fit(matrix, problems)`` sets ``alpha_``, ``bias_``."""

    C1: float = 1.0  # the defaults of perloc train (thesis 5.1.3 tunes them)
    C2: float = 0.1
    loss: str = "squared_hinge"
    batch: int = 8  # small batches stay in cache: 1.5x faster per problem than 64

    def validate(self) -> ExemplarSVM:
        """The one check of the SVM parameters (TrainConfig delegates here)."""
        if self.loss not in LOSSES:
            raise ConfigError("loss", self.loss, f"use one of {', '.join(LOSSES)}")
        for name in ("C1", "C2"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, getattr(self, name), "must be positive")
        return self

    def weights(self, labels: np.ndarray) -> np.ndarray:
        return np.where(labels > 0, self.C1, np.where(labels < 0, self.C2, 0.0))

    def fit(self, matrix, problems: Problems) -> ExemplarSVM:
        self.validate()
        c = self.weights(problems.labels)
        alphas, biases, norms = [], [], []
        for s in range(0, len(problems.examples), self.batch):
            part = Problems(problems.examples[s:s + self.batch], problems.labels[s:s + self.batch])
            cp = c[s:s + self.batch]
            if self.loss == "hinge":
                sol = solve_hinge(matrix, part, cp)
            else:
                z = gram_factors(matrix, part.examples)
                sol = solve_squared_hinge(z, part.labels.astype(np.float64), cp)
                norms.append(factor_norms(z, sol.alpha * part.labels))
            alphas.append(sol.alpha)
            biases.append(sol.bias)
        self.alpha_ = np.concatenate(alphas) if alphas else np.zeros((0, 0))
        self.bias_ = np.concatenate(biases) if biases else np.zeros(0)
        # ||w|| of each problem while its factors are at hand (the hinge path has none):
        # computing the factors again for the norms took a fifth of BOW100k's SVM time
        self.norms_ = np.concatenate(norms) if norms else None
        self.problems_ = problems
        return self

    def coefficients(self, n_database: int) -> sp.csc_matrix:
        """A (N_database x problems), W = X^T A: column j holds alpha_i y_i of problem j."""
        return dual_coefficients(self.problems_, self.alpha_, n_database)


def dual_coefficients(problems: Problems, alpha: np.ndarray, n_database: int,
                      scale: np.ndarray | None = None) -> sp.csc_matrix:
    """Sparse A with column j = alpha_i y_i (/ scale_j) at the rows of problem j's examples."""
    ex, lab = problems.examples, problems.labels
    keep = (ex >= 0) & (alpha > 0)
    cols = np.broadcast_to(np.arange(len(ex))[:, None], ex.shape)
    coef = alpha * lab if scale is None else alpha * lab / scale[:, None]
    return sp.coo_matrix((coef[keep].astype(np.float32), (ex[keep], cols[keep])),
                         shape=(n_database, len(ex))).tocsc()


@dataclass
class Classifiers:
    """The N per-location classifiers of a database, stored compactly.

    ``weights`` is w_j / ||w_j|| as rows (N x d float32) for dense encodings, or the
    sparse dual coefficients A (N_database x N, columns scaled by 1 / ||w_j||) for BOW;
    ``norms`` ||w_j|| and ``biases`` b_j. Raw scores are ||w_j|| (q . w_j/||w_j||) + b_j.
    """

    weights: np.ndarray | sp.csc_matrix
    norms: np.ndarray
    biases: np.ndarray

    @property
    def dual(self) -> bool:
        return sp.issparse(self.weights)

    def __len__(self) -> int:
        return len(self.biases)
