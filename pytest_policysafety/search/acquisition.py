"""Expected Improvement for minimisation, and its maximisation over the unit cube."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.special import ndtr

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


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
    rng: np.random.Generator,
    *,
    local_points: int = 128,
    radii: tuple[float, ...] = (0.05, 0.015, 0.005),
) -> np.ndarray | None:
    """The best allowed point found of ``acquisition`` (m, dim) -> (m,) over ``[0, 1]^dim``.

    Scores the ``candidates`` (m, dim); then, for each radius in ``radii``, scores
    ``local_points`` uniform points in the cube of that half-width around the incumbent and
    moves to the best allowed one if it scores higher. Each round is one vectorised call, which
    costs less than a gradient-based polish with numerical derivatives. Returns (dim,), or None
    when no candidate is allowed.
    """
    scores = np.where(allowed(candidates), acquisition(candidates), -np.inf)
    i = int(np.argmax(scores))
    if not np.isfinite(scores[i]):
        return None
    best, best_score = candidates[i], scores[i]
    if best_score <= 0:
        return best
    dim = candidates.shape[1]
    for radius in radii:
        local = np.clip(best + rng.uniform(-radius, radius, size=(local_points, dim)), 0.0, 1.0)
        local_scores = np.where(allowed(local), acquisition(local), -np.inf)
        j = int(np.argmax(local_scores))
        if local_scores[j] > best_score:
            best, best_score = local[j], local_scores[j]
    return best
