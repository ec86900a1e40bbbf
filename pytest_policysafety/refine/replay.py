"""Reaching a recorded state again by replaying parameters, seed and action prefix.

Box2D environments cannot be set to a state directly, so a state of a recorded trajectory is
reached by resetting with the recorded parameters and seed and replaying the recorded actions,
under the episode's own disturbances (pushes, offsets: :meth:`Simulator.begin`). The replay is
checked against the recorded observations, bit for bit.
"""

from __future__ import annotations

import numpy as np

from ..rollout import Episode, Simulator
from ..trajectory import Trajectory


class ReplayMismatch(RuntimeError):
    """Replaying a trajectory did not reproduce its observations (the environment is not
    deterministic given parameters and seed, or the trajectory came from elsewhere)."""


def replay_to(simulator: Simulator, trajectory: Trajectory, steps: int) -> Episode:
    """Reset ``simulator`` and replay ``trajectory.actions[:steps]``; returns the episode, at
    ``observations[steps]`` (its ``observation``), to be stepped on from there.

    Raises :class:`ReplayMismatch` at the first observation that differs from the record.
    """
    if not 0 <= steps <= len(trajectory):
        raise ValueError(f"steps must be in [0, {len(trajectory)}], got {steps}")
    episode = simulator.begin(trajectory.params, trajectory.seed)
    obs = episode.observation
    _check(obs, trajectory, 0)
    for t in range(steps):
        obs = episode.step(trajectory.actions[t])[0]
        _check(obs, trajectory, t + 1)
    episode.observation = np.asarray(obs)
    return episode


def _check(obs: np.ndarray, trajectory: Trajectory, t: int) -> None:
    if not np.array_equal(np.asarray(obs), trajectory.observations[t]):
        raise ReplayMismatch(
            f"replaying params {trajectory.params} with seed {trajectory.seed} gave a different "
            f"observation at step {t}: {np.asarray(obs)} instead of {trajectory.observations[t]}"
        )
