"""Expected Improvement for minimisation."""

from __future__ import annotations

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
