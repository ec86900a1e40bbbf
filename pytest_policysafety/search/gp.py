"""A Gaussian-process model of one predicate's robustness over the unit cube.

Kernel, with one length scale ``l_j`` per input dimension (automatic relevance determination)::

    k(x, x') = s^2 * (1 + sqrt(5) r + 5/3 r^2) * exp(-sqrt(5) r) + n^2 * [x == x'],
    r^2 = sum_j ((x_j - x'_j) / l_j)^2                      (Matern, nu = 5/2)

Inputs are points of ``[0, 1]^d``; outputs are standardised (``y' = (y - m) / sd``) before
fitting, so the hyperparameter bounds hold for any predicate's scale.

Posterior of the latent function at test points ``X*`` given data ``(X, y')``, with
``K = k(X, X) = L L^T`` (Rasmussen & Williams, eq. 2.25-2.26)::

    mean(X*) = m + sd * k(X*, X) K^-1 y'
    var(X*)  = sd^2 * (s^2 - || L^-1 k(X, X*) ||^2)

The hyperparameters ``(s, l, n)`` maximise the log marginal likelihood (scikit-learn's
objective and gradient, L-BFGS-B warm-started from the previous fit, at most 25 iterations).
Between refits they stay fixed and a new observation costs one Cholesky factorisation.
Prediction is computed here in numpy, without scikit-learn's per-call input validation, because
the acquisition optimiser calls it thousands of times per iteration.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular
from scipy.optimize import minimize
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Kernel, Matern, WhiteKernel

_SQRT5 = np.sqrt(5.0)
_JITTER = 1e-10  # the diagonal term scikit-learn adds (its alpha default)


def default_kernel(dim: int) -> Kernel:
    """ARD Matern-5/2 times a constant, plus white noise, for standardised outputs on the cube."""
    return ConstantKernel(1.0, (1e-2, 1e2)) * Matern(
        length_scale=np.full(dim, 0.3), length_scale_bounds=(1e-2, 1e2), nu=2.5
    ) + WhiteKernel(1e-4, (1e-8, 1e-1))


#: Iterations of L-BFGS-B per hyperparameter refit. Refits start from the previous optimum, so a
#: few iterations suffice; uncapped, a refit at n = 200 took up to 2 s.
REFIT_ITERATIONS = 25


def _warm_optimiser(objective, initial_theta: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, float]:
    """scikit-learn's optimiser protocol: minimise the negative log marginal likelihood."""
    result = minimize(
        objective,
        initial_theta,
        method="L-BFGS-B",
        jac=True,
        bounds=bounds,
        options={"maxiter": REFIT_ITERATIONS},
    )
    return result.x, float(result.fun)


def matern52(a: np.ndarray, b: np.ndarray, length_scales: np.ndarray) -> np.ndarray:
    """Unit-amplitude Matern-5/2 kernel matrix between ``a`` (m, d) and ``b`` (n, d): (m, n)."""
    a = a / length_scales
    b = b / length_scales
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    r = np.sqrt(np.maximum(sq, 0.0))
    return (1.0 + _SQRT5 * r + (5.0 / 3.0) * r * r) * np.exp(-_SQRT5 * r)


class PredicateGP:
    """GP posterior for one predicate.

    Guarantees after :meth:`fit`: ``predict`` returns the exact posterior of the kernel above
    with the current hyperparameters; ``length_scales`` are those hyperparameters.
    """

    def __init__(self, dim: int, seed: int) -> None:
        self.dim = dim
        self.seed = seed
        self.kernel: Kernel = default_kernel(dim)
        self._x: np.ndarray | None = None

    @property
    def amplitude(self) -> float:
        return float(self.kernel.k1.k1.constant_value)

    @property
    def length_scales(self) -> np.ndarray:
        """ARD length scales (dim,), in unit-cube units: small means the predicate is sensitive."""
        return np.broadcast_to(np.asarray(self.kernel.k1.k2.length_scale, dtype=float), (self.dim,)).copy()

    @property
    def noise(self) -> float:
        return float(self.kernel.k2.noise_level)

    @property
    def y_scale(self) -> float:
        """Standard deviation of the fitted outputs: the unit of the standardised GP."""
        return self._sd

    def fit(self, x: np.ndarray, y: np.ndarray, *, optimise: bool) -> None:
        """Condition on ``x`` (n, dim) in the unit cube and ``y`` (n,).

        ``optimise``: refit the hyperparameters first, starting from the current ones.
        """
        self._mean = float(np.mean(y))
        sd = float(np.std(y))
        self._sd = sd if sd > 1e-12 else 1.0
        z = (y - self._mean) / self._sd
        if optimise:
            model = GaussianProcessRegressor(
                kernel=self.kernel, normalize_y=False, optimizer=_warm_optimiser, random_state=self.seed
            )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                model.fit(x, z)
            self.kernel = model.kernel_
        k = self.amplitude * matern52(x, x, self.length_scales)
        k[np.diag_indices_from(k)] += self.noise + _JITTER
        self._chol = cholesky(k, lower=True)
        self._alpha = cho_solve((self._chol, True), z)
        self._x = x

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (m,) and standard deviation (m,) at ``x`` (m, dim), in y's units."""
        assert self._x is not None, "fit before predict"
        k_star = self.amplitude * matern52(x, self._x, self.length_scales)
        mean = k_star @ self._alpha
        v = solve_triangular(self._chol, k_star.T, lower=True)
        var = np.maximum(self.amplitude - (v * v).sum(0), 1e-18)
        return self._mean + self._sd * mean, self._sd * np.sqrt(var)
