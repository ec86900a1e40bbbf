"""Shrinking: move a counterexample towards nominal values and short decimals while it fails.

Guarantees for the result ``x`` of :func:`shrink`, started from a failing ``start``:

* ``x`` is inside the bounds and still fails (``still_fails(x)`` was observed true, or ``x`` is
  ``start``);
* ``|x_i - nominal_i| <= |start_i - nominal_i|`` in every dimension;
* at most ``budget`` calls of ``still_fails`` (one rollout each).

Passes, each try one rollout: all dimensions to nominal at once; each dimension to nominal;
bisection of each dimension towards nominal; then each value rounded towards nominal to as few
decimals as keep the failure, and stepped towards nominal on that decimal grid while it fails.
A candidate already tried is not run again (rollouts are deterministic), so a signal's many
control values, most of which go to nominal in the second pass, leave budget for the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .spec import Robustness


@dataclass(frozen=True)
class Shrunk:
    """``x`` (dim,) and its robustness; ``tries``: rollouts spent."""

    x: np.ndarray
    robustness: Robustness
    tries: int


def _toward(value: float, nominal: float, decimals: int) -> float:
    """``value`` rounded to ``decimals`` in the direction of ``nominal`` (never past it)."""
    q = 10.0 ** (-decimals)
    rounded = math.floor(value / q) * q if value > nominal else math.ceil(value / q) * q
    rounded = round(rounded, max(decimals, 0))
    if (rounded - nominal) * (value - nominal) < 0:
        return nominal
    return rounded


def shrink(
    still_fails: Callable[[np.ndarray], tuple[bool, Robustness]],
    start: np.ndarray,
    robustness: Robustness,
    nominal: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    budget: int,
) -> Shrunk:
    """Shrink the failing point ``start`` (dim,) towards ``nominal`` (dim,) within [low, high]."""
    x = np.array(start, dtype=float)
    best = dict(robustness)
    tries = 0
    tried: set[bytes] = set()  # candidates run, all of which passed (a failing one became x)

    def attempt(candidate: np.ndarray) -> bool:
        nonlocal x, best, tries
        candidate = np.clip(candidate, low, high)
        if tries >= budget or np.array_equal(candidate, x) or candidate.tobytes() in tried:
            return False
        if np.any(np.abs(candidate - nominal) > np.abs(x - nominal)):
            return False
        tried.add(candidate.tobytes())
        tries += 1
        fails, scores = still_fails(candidate)
        if fails:
            x, best = candidate, scores
        return fails

    dim = x.shape[0]
    attempt(nominal.copy())
    for i in range(dim):
        c = x.copy()
        c[i] = nominal[i]
        attempt(c)
    for i in range(dim):
        lo, hi = 0.0, 1.0  # fraction of the way from nominal to x[i]: hi fails, lo unknown
        origin = x[i]
        for _ in range(4):
            if x[i] == nominal[i]:
                break
            mid = (lo + hi) / 2
            c = x.copy()
            c[i] = nominal[i] + mid * (origin - nominal[i])
            if attempt(c):
                hi = mid
            else:
                lo = mid
    width = high - low
    for i in range(dim):
        if x[i] == nominal[i]:
            continue
        coarsest = -math.floor(math.log10(width[i]))
        for decimals in range(coarsest, coarsest + 5):
            c = x.copy()
            c[i] = _toward(float(x[i]), float(nominal[i]), decimals)
            if c[i] == x[i] or attempt(c):
                # then walk towards nominal on that decimal grid while it still fails
                step = math.copysign(10.0 ** (-decimals), nominal[i] - x[i])
                for _ in range(3):
                    c = x.copy()
                    c[i] = round(x[i] + step, max(decimals, 0))
                    if (c[i] - nominal[i]) * (x[i] - nominal[i]) < 0 or not attempt(c):
                        break
                break
    return Shrunk(x, best, tries)
