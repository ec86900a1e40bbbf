"""Expected Improvement for minimisation, and its maximisation over the unit cube."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize
from scipy.special import ndtr

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
_STEP = 1e-6  # forward-difference step in the unit cube
#: The polish stops when an iteration raises EI by less than this fraction. SciPy's default
#: (2.2e-9) took twice the evaluations for no fewer rollouts to the first failure; 1e-4 took
#: more rollouts (``benchmarks/search_settings.py``).
POLISH_FTOL = 1e-6


def expected_improvement(mean: np.ndarray, std: np.ndarray, best: float) -> np.ndarray:
    """EI of a minimisation at points with posterior ``mean`` (m,) and ``std`` (m,).

    ``EI(x) = E[max(0, best - f(x))] = (best - mu) * Phi(z) + sigma * phi(z)``,
    ``z = (best - mu) / sigma``. Returns (m,), every value >= 0.

    Example:
        >>> float(expected_improvement(np.array([0.0]), np.array([1.0]), 0.0)[0])  # phi(0)
        0.3989422804014327
    """
    std = np.maximum(std, 1e-12)
    improvement = best - mean
    z = improvement / std
    pdf = _INV_SQRT_2PI * np.exp(-0.5 * z * z)
    return np.maximum(improvement * ndtr(z) + std * pdf, 0.0)


def maximise(
    acquisition: Callable[[np.ndarray], np.ndarray],
    candidates: np.ndarray,
    allowed: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator | None = None,
    *,
    polish_iterations: int = 40,
) -> np.ndarray | None:
    """The best allowed point found of ``acquisition`` (m, dim) -> (m,) over ``[0, 1]^dim``.

    Scores the ``candidates`` (m, dim), then polishes the best allowed one with one L-BFGS-B run
    in the cube (at most ``polish_iterations`` iterations) on forward-difference gradients: each
    gradient is one vectorised call on ``dim + 1`` points. The polished point is returned when it
    is allowed and scores higher; otherwise the best candidate. Returns (dim,), or None when no
    candidate is allowed. Deterministic: ``rng`` is accepted for callers and not used.

    Lower caps than the default 40 iterations found the rare CartPole failure later
    (``benchmarks/search_settings.py``).
    """
    scores = np.where(allowed(candidates), acquisition(candidates), -np.inf)
    i = int(np.argmax(scores))
    if not np.isfinite(scores[i]):
        return None
    best, best_score = candidates[i], float(scores[i])
    if best_score <= 0:
        return best
    polished, polished_score = _polish(acquisition, best, best_score, polish_iterations)
    if polished_score > best_score and allowed(polished[None, :])[0]:
        return polished
    return best


def _polish(
    acquisition: Callable[[np.ndarray], np.ndarray], start: np.ndarray, score: float, iterations: int
) -> tuple[np.ndarray, float]:
    """L-BFGS-B ascent of ``acquisition`` from ``start`` (dim,) whose value is ``score`` > 0."""
    dim = len(start)

    def objective(u: np.ndarray) -> tuple[float, np.ndarray]:
        step = np.where(u + _STEP <= 1.0, _STEP, -_STEP)  # stay inside the cube
        values = acquisition(np.vstack([u, u + np.diag(step)])) / -score  # about -1: well scaled
        return float(values[0]), (values[1:] - values[0]) / step

    result = minimize(
        objective,
        start,
        method="L-BFGS-B",
        jac=True,
        bounds=[(0.0, 1.0)] * dim,
        options={"maxiter": iterations, "ftol": POLISH_FTOL},
    )
    return np.clip(result.x, 0.0, 1.0), -float(result.fun) * score
