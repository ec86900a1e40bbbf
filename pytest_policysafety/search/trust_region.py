"""A trust region for Bayesian optimisation in many dimensions (after TuRBO-1, Eriksson et al.,
NeurIPS 2019), scaled by the GP's ARD length scales.

The region is a box around a centre ``c`` (the lowest robustness seen outside the found
failure modes), with side ``L * w_j`` in dimension ``j``::

    w_j = l_j / (prod_i l_i)^(1/d)          (the ARD length scales, geometric mean 1)
    box = [c - L w / 2, c + L w / 2] clipped to [0, 1]^d

so a dimension the predicate is sensitive to (short ``l_j``) gets a narrow side and one it
ignores a wide side. Candidates are Sobol points of the box of which each coordinate replaces
the centre's with probability ``min(1, 20 / d)`` (at least one per candidate): in 40 dimensions
a candidate moves about 20 of them, as TuRBO does.

``L`` starts at :data:`INITIAL_LENGTH`; it doubles (up to :data:`MAX_LENGTH`) after
:data:`SUCCESS_TOLERANCE` batches in a row that lower the best value, and halves after
``ceil(max(4 / q, d / q))`` batches in a row that do not (``q``: the batch size). Below
:data:`MIN_LENGTH` it starts again at :data:`INITIAL_LENGTH`. Everything is a function of the
calls made and the generator passed in: the same calls give the same boxes and candidates.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import qmc

INITIAL_LENGTH = 0.8
MAX_LENGTH = 1.6
MIN_LENGTH = 2.0**-7
SUCCESS_TOLERANCE = 3
#: Coordinates a candidate changes, in expectation (TuRBO's perturbation of 20 dimensions).
PERTURBED = 20.0


class TrustRegion:
    """The side length ``L`` and its success and failure counts, for batches of ``batch`` points."""

    def __init__(self, dim: int, batch: int) -> None:
        self.dim = dim
        self.length = INITIAL_LENGTH
        self.failure_tolerance = math.ceil(max(4.0 / batch, dim / batch))
        self._successes = 0
        self._failures = 0

    def restart(self) -> None:
        """Back to :data:`INITIAL_LENGTH`, counts cleared."""
        self.length = INITIAL_LENGTH
        self._successes = self._failures = 0

    def bounds(self, centre: np.ndarray, length_scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box ``(low (dim,), high (dim,))`` of side ``L * w`` around ``centre`` (dim,), in the cube."""
        log_scales = np.log(length_scales)
        weights = np.exp(log_scales - log_scales.mean())
        half = 0.5 * self.length * weights
        return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)

    def candidates(
        self, centre: np.ndarray, length_scales: np.ndarray, n: int, rng: np.random.Generator
    ) -> np.ndarray:
        """``n`` candidates (n, dim) in the box, each differing from ``centre`` in at least one
        coordinate and in ``min(d, 20)`` of them in expectation."""
        low, high = self.bounds(centre, length_scales)
        sobol = qmc.Sobol(self.dim, scramble=True, seed=rng).random_base2(max(0, math.ceil(math.log2(n))))[:n]
        raw = low + sobol * (high - low)
        mask = rng.random((n, self.dim)) < min(1.0, PERTURBED / self.dim)
        mask[np.arange(n), rng.integers(self.dim, size=n)] = True
        return np.where(mask, raw, centre)

    def update(self, improved: bool) -> bool:
        """Record a batch that did (``improved``) or did not lower the best value; grow, shrink or
        restart ``L``. Returns True when it restarted."""
        if improved:
            self._successes, self._failures = self._successes + 1, 0
        else:
            self._successes, self._failures = 0, self._failures + 1
        if self._successes >= SUCCESS_TOLERANCE:
            self.length, self._successes = min(2.0 * self.length, MAX_LENGTH), 0
        elif self._failures >= self.failure_tolerance:
            self.length, self._failures = self.length / 2.0, 0
        if self.length < MIN_LENGTH:
            self.restart()
            return True
        return False
