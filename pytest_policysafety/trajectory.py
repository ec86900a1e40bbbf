"""The record of one episode, as a spec sees it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .space import Params


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One episode of a policy under fixed parameters.

    Attributes:
        observations: (T + 1, obs_dim), the initial observation first.
        actions: (T, *action_shape), ``actions[t]`` taken in ``observations[t]``.
        rewards: (T,), ``rewards[t]`` received for ``actions[t]``.
        params: the parameters the episode ran under, by bounds name.
        terminated: the environment ended the episode (a terminal state).
        truncated: the episode was cut at the time limit or the spec's horizon.
        seed: the ``reset`` seed; with ``params`` it determines the episode bit for bit.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    params: Params
    terminated: bool
    truncated: bool
    seed: int = 0
    channels: dict[str, int] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        """Number of steps T."""
        return int(self.rewards.shape[0])

    @property
    def total_reward(self) -> float:
        return float(np.sum(self.rewards, dtype=float))

    def signal(self, channel: int | str) -> np.ndarray:
        """Observation component over time, (T + 1,): by index, or by the adapter's channel name."""
        if isinstance(channel, str):
            if channel not in self.channels:
                raise KeyError(f"no observation channel {channel!r}; known: {sorted(self.channels)}")
            channel = self.channels[channel]
        return self.observations[:, channel]

    def prefix(self, steps: int) -> Trajectory:
        """The first ``steps`` steps: observations (steps + 1, obs_dim), actions (steps, ...).

        A prefix shorter than the episode is neither terminated nor truncated.
        """
        steps = max(0, min(steps, len(self)))
        whole = steps == len(self)
        return Trajectory(
            observations=self.observations[: steps + 1],
            actions=self.actions[:steps],
            rewards=self.rewards[:steps],
            params=self.params,
            terminated=self.terminated and whole,
            truncated=self.truncated and whole,
            seed=self.seed,
            channels=self.channels,
        )
