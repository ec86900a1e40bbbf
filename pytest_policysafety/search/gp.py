"""A Gaussian-process model of one predicate's robustness over the unit cube.

Kernel, with one length scale ``l_j`` per input dimension (automatic relevance determination)::

    k(x, x') = s^2 * M(r) + n^2 * [x == x'],   M(r) = (1 + sqrt(5) r + 5/3 r^2) exp(-sqrt(5) r),
    r^2 = sum_j ((x_j - x'_j) / l_j)^2                      (Matern, nu = 5/2)

Inputs are points of ``[0, 1]^d``; outputs are standardised (``y' = (y - m) / sd``) before
fitting, so the hyperparameter bounds hold for any predicate's scale.

Posterior of the latent function at test points ``X*`` given data ``(X, y')``, with
``K = k(X, X) + 1e-10 I = L L^T`` (Rasmussen & Williams, eq. 2.25-2.26)::

    mean(X*) = m + sd * k(X*, X) alpha,            alpha = K^-1 y'
    var(X*)  = sd^2 * (s^2 - || L^-1 k(X, X*) ||^2)

The hyperparameters ``theta = log(s^2, l_1..l_d, n^2)`` maximise the log marginal likelihood
(eq. 2.30, 5.9)::

    log p(y' | X, theta) = -1/2 y'^T alpha - sum_i log L_ii - n/2 log(2 pi)
    d/d theta_p          = 1/2 tr((alpha alpha^T - K^-1) dK/d theta_p)
    dK/d log s^2 = s^2 M(r),   dK/d log n^2 = n^2 I,
    dK/d log l_j = s^2 * 5/3 (1 + sqrt(5) r) exp(-sqrt(5) r) * ((x_j - x'_j) / l_j)^2

by L-BFGS-B in ``theta``, at most :data:`REFIT_ITERATIONS` iterations, on at most
:data:`REFIT_POINTS` of the data. Every refit starts cold, from :data:`INITIAL`: a refit
warm-started from the previous optimum stays there once it has every length scale at its lower
bound (the kernel matrix is then diagonal and the gradient vanishes), and such runs found a
quarter fewer distinct failures (``benchmarks/results/search_settings/polish-and-refit-start.json``,
from ``benchmarks/search_settings.py`` as of commit 90bd2c3). Between refits the
hyperparameters stay fixed; when the new data extend the previous data (new rows appended,
as in a BO loop or a batch of fantasies), the Cholesky factor is extended by the new rows instead
of recomputed: O(n^2 k) for k new points instead of O(n^3).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cho_solve
from scipy.linalg.blas import dtrmm
from scipy.linalg.lapack import dpotrf, dpotri, dtrtri
from scipy.optimize import minimize

_SQRT5 = np.sqrt(5.0)
_LOG_2PI = np.log(2.0 * np.pi)
_JITTER = 1e-10  # keeps K positive definite when the noise sits at its lower bound

#: Initial hyperparameters: amplitude s^2, length scale (every dimension), noise n^2.
INITIAL = (1.0, 0.3, 1e-4)
#: Box for (s^2, l_j, n^2) during the refit.
BOUNDS = ((1e-2, 1e2), (1e-2, 1e2), (1e-8, 1e-1))
#: L-BFGS-B iterations per refit (from :data:`INITIAL`).
REFIT_ITERATIONS = 25
#: Points the hyperparameters are fitted on: above this, a random subset (seeded by the GP's seed
#: and n) stands for the data, so a refit never costs more than at this n (each likelihood
#: evaluation is O(n^3)). The posterior always uses all the data.
REFIT_POINTS = 256


def matern52(a: np.ndarray, b: np.ndarray, length_scales: np.ndarray) -> np.ndarray:
    """Unit-amplitude Matern-5/2 kernel matrix ``M(r)`` between ``a`` (m, d) and ``b`` (n, d): (m, n)."""
    scale = _SQRT5 / length_scales
    b = b * scale
    return _matern52_scaled(a * scale, b, (b * b).sum(1))


def _matern52_scaled(a: np.ndarray, b: np.ndarray, b_norms: np.ndarray) -> np.ndarray:
    """``M(r)`` between points already multiplied by ``sqrt(5) / l``; ``b_norms = (b * b).sum(1)``."""
    t = _distance(a, b, b_norms)  # sqrt(5) r
    m = t * t
    m *= 1.0 / 3.0
    m += t
    m += 1.0
    np.negative(t, out=t)
    np.exp(t, out=t)
    m *= t
    return m


def _distance(a: np.ndarray, b: np.ndarray, b_norms: np.ndarray) -> np.ndarray:
    """``||a_i - b_j||`` for ``a`` (m, d), ``b`` (n, d), ``b_norms = (b * b).sum(1)``: (m, n)."""
    t = (-2.0 * a) @ b.T
    t += (a * a).sum(1)[:, None]
    t += b_norms
    np.maximum(t, 0.0, out=t)
    np.sqrt(t, out=t)
    return t


def _cholesky(k: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of the symmetric ``k`` (n, n), or None when it is not positive definite."""
    chol, info = dpotrf(k, lower=True, clean=True, overwrite_a=False)
    return chol if info == 0 else None


def log_marginal_likelihood(theta: np.ndarray, x: np.ndarray, z: np.ndarray) -> tuple[float, np.ndarray]:
    """``log p(z | x, theta)`` and its gradient (d + 2,) in ``theta = log(s^2, l_1..l_d, n^2)``.

    ``x`` (n, d), ``z`` (n,). Returns ``(-inf, 0)`` when the kernel matrix is not positive definite.
    """
    amplitude, length_scales, noise = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
    n = len(z)
    xs = x * (_SQRT5 / length_scales)
    t = _distance(xs, xs, (xs * xs).sum(1))  # sqrt(5) r
    decay = np.exp(-t)
    slope = t + 1.0
    slope *= decay  # (1 + sqrt(5) r) exp(-sqrt(5) r)
    unit = t * t
    unit *= decay
    unit *= 1.0 / 3.0
    unit += slope  # M(r)
    k = unit * amplitude
    k.flat[:: n + 1] += noise + _JITTER
    chol, info = dpotrf(k.T, lower=1, clean=1, overwrite_a=1)  # k is symmetric: k.T is k, in LAPACK's order
    if info != 0:
        return -np.inf, np.zeros_like(theta)
    alpha = cho_solve((chol, True), z, check_finite=False)
    value = -0.5 * z @ alpha - np.log(np.diag(chol)).sum() - 0.5 * n * _LOG_2PI
    lower_inv, info = dpotri(chol, lower=1, overwrite_c=1)  # K^-1 in the lower triangle, zeros above
    if info != 0:
        return -np.inf, np.zeros_like(theta)
    w = lower_inv + lower_inv.T
    w.flat[:: n + 1] *= 0.5
    np.subtract(np.outer(alpha, alpha), w, out=w)  # alpha alpha^T - K^-1 = 2 d log p / dK
    grad = np.empty_like(theta)
    grad[0] = 0.5 * amplitude * np.vdot(w, unit)
    grad[-1] = 0.5 * noise * np.trace(w)
    # with P = 1/2 W * dK/d log l_j / D_j and D_j = (xs_aj - xs_bj)^2 / 5:
    # sum_ab P_ab D_j,ab = 2/5 (sum_a xs_aj^2 (P 1)_a - xs_j^T P xs_j)
    w *= slope
    w *= 0.5 * amplitude / 3.0
    grad[1:-1] = 2.0 * (w.sum(1) @ (xs * xs) - (xs * (w @ xs)).sum(0))
    return float(value), grad


class PredicateGP:
    """GP posterior for one predicate.

    Guarantees after :meth:`fit`: ``predict`` returns the exact posterior of the kernel above
    with the current hyperparameters (``amplitude``, ``length_scales``, ``noise``); the same
    calls in the same order give the same results. ``theta`` (dim + 2,) holds
    ``log(s^2, l_1..l_d, n^2)``. The factor kept is ``W = L^-1`` (lower triangular), so a
    prediction is one triangular matrix product, not a triangular solve.
    """

    def __init__(self, dim: int, seed: int, max_length_scale: float = BOUNDS[1][1]) -> None:
        """``max_length_scale``: the length scales' upper bound in the refit (lower bound and the
        other hyperparameters' bounds from :data:`BOUNDS`)."""
        self.dim = dim
        self.seed = seed
        s2, length, n2 = INITIAL
        self._initial = np.log(np.array([s2, *[length] * dim, n2]))
        self.theta = self._initial.copy()
        length_bounds = (BOUNDS[1][0], max_length_scale)
        self._bounds = np.log([BOUNDS[0], *[length_bounds] * dim, BOUNDS[2]])
        self._x: np.ndarray | None = None

    @property
    def amplitude(self) -> float:
        """Signal variance ``s^2`` of the standardised GP."""
        return float(np.exp(self.theta[0]))

    @property
    def length_scales(self) -> np.ndarray:
        """ARD length scales (dim,), in unit-cube units: small means the predicate is sensitive."""
        return np.exp(self.theta[1:-1])

    @property
    def noise(self) -> float:
        """Noise variance ``n^2`` of the standardised GP."""
        return float(np.exp(self.theta[-1]))

    @property
    def y_scale(self) -> float:
        """Standard deviation of the fitted outputs: the unit of the standardised GP."""
        return self._sd

    def fit(self, x: np.ndarray, y: np.ndarray, *, optimise: bool) -> None:
        """Condition on ``x`` (n, dim) in the unit cube and ``y`` (n,).

        ``optimise``: refit the hyperparameters first (from :data:`INITIAL`, so the result does
        not depend on earlier fits). Without it, costs O(n^2 k) when ``x`` is the previously
        fitted ``x`` with ``k`` rows appended, O(n^3) otherwise.
        """
        x = np.array(x, dtype=float)
        y = np.asarray(y, dtype=float)
        self._mean = float(np.mean(y))
        sd = float(np.std(y))
        self._sd = sd if sd > 1e-12 else 1.0
        z = (y - self._mean) / self._sd
        if optimise:
            self._refit(x, z)
            self._inverse_factor = self._factor(x)
        elif self._extends(x):
            self._inverse_factor = self._extend(x)
        else:
            self._inverse_factor = self._factor(x)
        w = self._inverse_factor
        self._alpha = w.T @ (w @ z)
        self._x = x
        self._scaled_x = x * (_SQRT5 / self.length_scales)
        self._scaled_norms = (self._scaled_x * self._scaled_x).sum(1)

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (m,) and standard deviation (m,) at ``x`` (m, dim), in y's units."""
        mean, var, _ = self._posterior(x)
        return mean, self._sd * np.sqrt(var)

    def believer(self, x: np.ndarray) -> Believer:
        """The posterior at the fixed points ``x`` (m, dim), ready to be conditioned on
        fantasised observations at some of them (:class:`Believer`)."""
        mean, var, v = self._posterior(x)
        return Believer(self, x * (_SQRT5 / self.length_scales), mean, self._sd**2 * var, v)

    def _posterior(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At ``x`` (m, dim): the posterior mean (m,) in y's units, the variance (m,) of the
        standardised GP, and ``L^-1 k(X, x)`` (n, m)."""
        assert self._x is not None, "fit before predict"
        k_star = _matern52_scaled(x * (_SQRT5 / self.length_scales), self._scaled_x, self._scaled_norms)
        k_star *= self.amplitude
        v = dtrmm(1.0, self._inverse_factor, k_star.T, lower=1)
        var = np.maximum(self.amplitude - np.einsum("ij,ij->j", v, v), 1e-18)
        return self._mean + self._sd * (k_star @ self._alpha), var, v

    def predict_mean(self, x: np.ndarray) -> np.ndarray:
        """Posterior mean (m,) at ``x`` (m, dim), in y's units: :meth:`predict`'s mean without the
        variance's triangular product (O(m n) instead of O(m n^2))."""
        assert self._x is not None, "fit before predict"
        k_star = _matern52_scaled(x * (_SQRT5 / self.length_scales), self._scaled_x, self._scaled_norms)
        return self._mean + self._sd * self.amplitude * (k_star @ self._alpha)

    def _refit(self, x: np.ndarray, z: np.ndarray) -> None:
        n = len(x)
        if n > REFIT_POINTS:
            subset = np.sort(np.random.default_rng([self.seed, n]).choice(n, REFIT_POINTS, replace=False))
            x, z = x[subset], z[subset]

        def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = log_marginal_likelihood(theta, x, z)
            return -value, -grad

        result = minimize(
            objective,
            self._initial,
            method="L-BFGS-B",
            jac=True,
            bounds=self._bounds,
            options={"maxiter": REFIT_ITERATIONS},
        )
        if np.isfinite(result.fun):
            self.theta = result.x

    def _kernel(self, a: np.ndarray, b: np.ndarray, noise: bool) -> np.ndarray:
        k = matern52(a, b, self.length_scales)
        k *= self.amplitude
        if noise:
            k[np.diag_indices_from(k)] += self.noise + _JITTER
        return k

    def _factor(self, x: np.ndarray) -> np.ndarray:
        """``L^-1`` (n, n) for ``K(x, x) = L L^T``."""
        chol = _cholesky(self._kernel(x, x, noise=True))
        if chol is None:
            raise LinAlgError(f"GP kernel matrix of {len(x)} points is not positive definite")
        return dtrtri(chol, lower=1)[0]

    def _extends(self, x: np.ndarray) -> bool:
        old = self._x
        return old is not None and len(x) >= len(old) and np.array_equal(x[: len(old)], old)

    def _extend(self, x: np.ndarray) -> np.ndarray:
        """``L^-1`` for ``K(x, x)`` from the stored one of its leading block (block Cholesky).

        With ``L = [[L11, 0], [L21, L22]]``: ``L21 = (L11^-1 K12)^T``,
        ``L22 L22^T = K22 - L21 L21^T``, and ``L^-1 = [[L11^-1, 0], [-L22^-1 L21 L11^-1, L22^-1]]``.
        """
        old, w11 = self._x, self._inverse_factor
        n_old = len(old)
        if n_old == len(x):
            return w11
        new = x[n_old:]
        cross = dtrmm(1.0, w11, self._kernel(old, new, noise=False), lower=1)  # L21^T: (n_old, k)
        corner = _cholesky(self._kernel(new, new, noise=True) - cross.T @ cross)
        if corner is None:  # rounding in the update: factor from scratch
            return self._factor(x)
        w22 = dtrtri(corner, lower=1)[0]
        w = np.zeros((len(x), len(x)), order="F")  # LAPACK's order: no copy per product
        w[:n_old, :n_old] = w11
        w[n_old:, :n_old] = -w22 @ (cross.T @ w11)
        w[n_old:, n_old:] = w22
        return w


class Believer:
    """A :class:`PredicateGP`'s posterior over ``m`` fixed points, conditioned in turn on
    observations at some of them that equal their own posterior mean (the Kriging believer,
    Ginsbourger et al. 2010), at the GP's current hyperparameters.

    Guarantees: ``mean`` (m,) never changes (a fantasy at the mean moves no mean); after
    :meth:`observe` at points ``p_1..p_t``, ``std`` (m,) is the posterior standard deviation
    given the fitted data and noisy observations at ``p_1..p_t``, with the GP's
    hyperparameters and output scale (what :meth:`PredicateGP.predict` gives for the data
    alone), up to rounding. Each observation costs O(m (n + t + dim)).
    """

    def __init__(
        self, gp: PredicateGP, scaled: np.ndarray, mean: np.ndarray, var: np.ndarray, v: np.ndarray
    ) -> None:
        self._gp = gp
        self._scaled = scaled  # the points in the kernel's units (m, dim)
        self._v = v  # L^-1 k(X, points): (n, m)
        self.mean = mean
        self._var = var  # in y's units squared
        self._updates: list[np.ndarray] = []  # one (m,) per observation: cov(., p) / sqrt(var(p) + noise)

    @property
    def std(self) -> np.ndarray:
        """Posterior standard deviation (m,), in y's units, given the observations so far."""
        return np.sqrt(self._var)

    def observe(self, j: int) -> None:
        """Condition on a noisy observation at point ``j`` equal to ``mean[j]``: the variance
        at every point drops by ``c(., j)^2 / (var(j) + noise)``, ``c`` the covariance given the
        data and the earlier observations."""
        gp = self._gp
        p = self._scaled[j : j + 1]
        prior = _matern52_scaled(self._scaled, p, (p * p).sum(1))[:, 0] * gp.amplitude  # (m,)
        cov = gp._sd**2 * (prior - self._v.T @ self._v[:, j])
        for update in self._updates:
            cov -= update * update[j]
        update = cov / np.sqrt(max(self._var[j], 0.0) + gp._sd**2 * (gp.noise + _JITTER))
        self._updates.append(update)
        self._var = np.maximum(self._var - update * update, 1e-18 * gp._sd**2)
