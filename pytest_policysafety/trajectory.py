"""The record of one episode, as a spec sees it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .space import Params


class UnknownSignal(KeyError):
    """``Trajectory.signal`` was given a name the trajectory does not know.

    ``name``: the name asked for; ``known``: the names it knows (sorted); ``width``: how many
    observation components ``signal(i)`` can index (0 for structured observations).
    """

    def __init__(self, name: str, known: list[str], width: int) -> None:
        self.name, self.known, self.width = name, known, width
        super().__init__(name)

    def __str__(self) -> str:
        known = f"known names: {self.known}" if self.known else "no names are known (no adapter names them)"
        index = f"signal(i) reads observation component i (0-{self.width - 1})" if self.width else ""
        return f"no signal {self.name!r} in this trajectory; {known}" + (f"; {index}" if index else "")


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
        extras: name -> (T + 1,) values the environment's adapter records beside the
            observations (for example BipedalWalker's ``hull_x``, which is not observed).
        channels: name -> observation index, or a function of the trajectory giving (T + 1,)
            values; the adapter's names for ``signal``.
        disturbances: label -> (T,) value of each disturbance before step t (``push``,
            ``action_offset[0]``; :mod:`.disturbances`); ``actions`` stay the policy's own, and
            ``observations`` the true ones.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    params: Params
    terminated: bool
    truncated: bool
    seed: int = 0
    extras: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    channels: dict[str, int | Callable[[Trajectory], np.ndarray]] = field(default_factory=dict, repr=False)
    disturbances: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        """Number of steps T."""
        return int(self.rewards.shape[0])

    @property
    def total_reward(self) -> float:
        return float(np.sum(self.rewards, dtype=float))

    def signal(self, channel: int | str) -> np.ndarray:
        """One signal over time, (T + 1,): an observation index, or a name the adapter gives
        (an observation channel, a derived signal or a recorded extra)."""
        if isinstance(channel, str):
            if channel in self.extras:
                return self.extras[channel]
            if channel not in self.channels:
                width = self.observations.shape[1] if self.observations.ndim == 2 else 0
                raise UnknownSignal(channel, sorted([*self.channels, *self.extras]), width)
            source = self.channels[channel]
            return source(self) if callable(source) else self.observations[:, source]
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
            extras={k: v[: steps + 1] for k, v in self.extras.items()},
            channels=self.channels,
            disturbances={k: v[:steps] for k, v in self.disturbances.items()},
        )

    def named_signals(self) -> dict[str, np.ndarray]:
        """name -> (T + 1,) for the adapter's named channels (observation components, derived
        signals) and recorded extras; observation components without a name are left out."""
        out: dict[str, np.ndarray] = {}
        indices: set[int] = set()  # an observation component under two names is drawn once
        for name, source in self.channels.items():
            if isinstance(source, int):
                if source in indices:
                    continue
                indices.add(source)
            try:
                values = np.asarray(self.signal(name), dtype=float)
            except Exception:  # a derived signal that does not apply to this episode
                continue
            if values.shape == (len(self) + 1,):
                out[name] = values
        for name, values in self.extras.items():
            out.setdefault(name, np.asarray(values, dtype=float))
        return out
