"""Reaching a recorded state again by replaying parameters, seed and action prefix.

Box2D environments cannot be set to a state directly, so a state of a recorded trajectory is
reached by resetting with the recorded parameters and seed and replaying the recorded actions.
The replay is checked against the recorded observations, bit for bit.
"""

from __future__ import annotations

import numpy as np

from ..rollout import Simulator
from ..trajectory import Trajectory


class ReplayMismatch(RuntimeError):
    """Replaying a trajectory did not reproduce its observations (the environment is not
    deterministic given parameters and seed, or the trajectory came from elsewhere)."""


def replay_to(simulator: Simulator, trajectory: Trajectory, steps: int) -> np.ndarray:
    """Reset ``simulator`` and replay ``trajectory.actions[:steps]``; returns ``observations[steps]``.

    Afterwards ``simulator.env`` is in the recorded state at step ``steps``. Raises
    :class:`ReplayMismatch` at the first observation that differs from the record.
    """
    if not 0 <= steps <= len(trajectory):
        raise ValueError(f"steps must be in [0, {len(trajectory)}], got {steps}")
    obs = simulator.reset(trajectory.params, trajectory.seed)
    _check(obs, trajectory, 0)
    env = simulator.env
    for t in range(steps):
        obs = env.step(trajectory.actions[t])[0]
        _check(obs, trajectory, t + 1)
    return np.asarray(obs)


def _check(obs: np.ndarray, trajectory: Trajectory, t: int) -> None:
    if not np.array_equal(np.asarray(obs), trajectory.observations[t]):
        raise ReplayMismatch(
            f"replaying params {trajectory.params} with seed {trajectory.seed} gave a different "
            f"observation at step {t}: {np.asarray(obs)} instead of {trajectory.observations[t]}"
        )
