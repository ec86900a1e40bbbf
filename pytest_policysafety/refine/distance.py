"""The variation distance between two policies (equation 6 of the paper)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def trajectory_distance(a: np.ndarray, b: np.ndarray) -> float:
    """``sqrt(sum_t ||a_t - b_t||^2)`` for state sequences a (T1, d) and b (T2, d).

    States are paired by step; when the lengths differ, the shorter sequence is extended with
    its last state (an episode that ended stays where it ended).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n = max(len(a), len(b))
    if len(a) < n:
        a = np.vstack([a, np.repeat(a[-1:], n - len(a), axis=0)])
    if len(b) < n:
        b = np.vstack([b, np.repeat(b[-1:], n - len(b), axis=0)])
    return float(np.sqrt(((a - b) ** 2).sum()))


def variation_distance(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> float:
    """``D_v = (1/n) sum_i sqrt(sum_t |s_t - s'_t|^2)`` over n paired trajectories (same seeds and
    parameters, one run by pi_old and one by pi_new)."""
    distances = [trajectory_distance(a, b) for a, b in pairs]
    return float(np.mean(distances)) if distances else 0.0
