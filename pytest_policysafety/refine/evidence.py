"""The evidence a candidate policy is judged on: its known failures replayed, its nominal
reward against pi_old's, and its variation distance from pi_old (equation 6)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import EnvironmentFault
from ..policies import Policy
from ..report import percent
from ..result import Counterexample
from ..rollout import Simulator
from ..space import Params
from ..spec import SafetySpec
from ..trajectory import Trajectory
from .distance import variation_distance

#: Known failures: the params and episode seed of a rollout to replay on every pi_new.
Known = tuple[Params, int]


def nominal_params(spec: SafetySpec, simulator: Simulator) -> dict[str, Any]:
    """Parameters of a nominal rollout: the environment's own values for what the adapter sets
    at reset (so reset's own randomness stays), the spec's nominal values for the rest; a
    disturbance's nominal is none (every control value 0)."""
    known = simulator.adapter.parameters if simulator.adapter else {}
    nominal = spec.space.to_params(spec.nominal)
    return {k: v for k, v in nominal.items() if k not in known or known[k].varies}


def nominal_trajectories(spec: SafetySpec, policy: Policy, rollouts: int, seed: int) -> list[Trajectory]:
    """``rollouts`` nominal episodes of ``policy`` (no disturbances), reset seeds ``seed``,
    ``seed + 1``, ...: the same episodes for every policy given the same seed."""
    simulator = spec.simulator()
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
    params = nominal_params(spec, simulator)
    trajectories = [simulator.rollout(actor, params, seed + i) for i in range(rollouts)]
    simulator.close()
    return trajectories


def nominal_states_and_reward(
    spec: SafetySpec, policy: Policy, rollouts: int, seed: int
) -> tuple[np.ndarray, float]:
    """States visited (N, obs_dim) and mean return of ``rollouts`` nominal episodes of ``policy``."""
    trajectories = nominal_trajectories(spec, policy, rollouts, seed)
    states = np.concatenate([t.observations[:-1] for t in trajectories])
    return states, float(np.mean([t.total_reward for t in trajectories]))


def paired_distance(
    spec: SafetySpec, old: Policy, new: Policy, failures: Sequence[Counterexample], rollouts: int, seed: int
) -> float:
    """D_v(pi_old || pi_new) on ``rollouts`` uniform parameter draws plus every failure's own
    parameters and seed, each run by both policies."""
    simulator = spec.simulator()
    spaces = (simulator.env.observation_space, simulator.env.action_space)
    old_actor, new_actor = old.bind(*spaces), new.bind(*spaces)
    rng = np.random.default_rng([seed, 0xD5])
    cases = [(spec.space.uniform(rng), spec.seed) for _ in range(rollouts)]
    cases += [(c.params, c.trajectory.seed) for c in failures]
    pairs = [
        (simulator.rollout(old_actor, p, s).observations, simulator.rollout(new_actor, p, s).observations)
        for p, s in cases
    ]
    simulator.close()
    return variation_distance(pairs)


def replay_known(
    spec: SafetySpec,
    policy: Policy,
    known: Sequence[Known],
    fixtures: Mapping[str, Any] | None = None,
    timeout: float | None = None,
) -> list[bool]:
    """Whether ``policy`` fails each of ``known``, replayed once with its params and episode seed.

    A replay that is an :class:`EnvironmentFault` counts as failing (a fault is a finding). With
    the policy that failed them, every known failure fails again: rollouts are deterministic.
    """
    return [r < 0 for r in replay_robustness(spec, policy, known, fixtures, timeout)]


def replay_robustness(
    spec: SafetySpec,
    policy: Policy,
    known: Sequence[Known],
    fixtures: Mapping[str, Any] | None = None,
    timeout: float | None = None,
) -> list[float]:
    """The spec's lowest robustness for ``policy`` on each of ``known``, replayed once with its
    params and episode seed; ``-inf`` for a replay that is an :class:`EnvironmentFault`."""
    with contextlib.closing(replay_trajectories(spec, policy, known, timeout)) as rollouts:
        return [
            float("-inf") if trajectory is None else min(spec.robustness(trajectory, fixtures).values())
            for trajectory in rollouts
        ]


def replay_trajectories(
    spec: SafetySpec, policy: Policy, known: Sequence[Known], timeout: float | None = None
) -> Iterator[Trajectory | None]:
    """``policy``'s rollout of each of ``known`` with its params and episode seed, in order, one
    at a time (a caller keeps only what it needs); None for a replay that is an
    :class:`EnvironmentFault`. The simulator is closed when the iterator ends or is closed
    (``contextlib.closing``, so that an exception in the caller's loop closes it at once)."""
    simulator = spec.simulator()
    try:
        actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
        for params, seed in known:
            try:
                yield simulator.rollout(actor, params, seed, timeout)
            except EnvironmentFault:
                yield None
    finally:
        simulator.close()


def known_of(failures: Sequence[Counterexample]) -> list[Known]:
    return [(c.params, int(c.trajectory.seed)) for c in failures]


def known_key(k: Known) -> str:
    """The identity of a known failure: its params' values (a list and an array of the same
    values are the same) and its episode seed."""
    return repr(({name: np.asarray(v).tolist() for name, v in k[0].items()}, k[1]))


def merge_known(known: list[Known], more: Sequence[Known]) -> None:
    """Append the entries of ``more`` that ``known`` does not hold yet (same params and seed)."""
    seen = {known_key(k) for k in known}
    for k in more:
        key = known_key(k)
        if key not in seen:
            known.append(k)
            seen.add(key)


def reward_line(old: float, reward_kept: float) -> float:
    """The nominal reward a candidate must reach to keep ``reward_kept`` of ``old``:
    ``old - (1 - reward_kept) * |old|``, so negative rewards too."""
    return old - (1.0 - reward_kept) * abs(old)


def reward_shortfall(
    rewards: Mapping[str, float],
    before: Mapping[str, Mapping[str, Any]],
    reward_kept: float,
    whose: str,
) -> str:
    """Why a candidate (``whose``: "its", "pi_c's") with nominal ``rewards`` per spec does not
    keep pi_old's: one is under the line ``old - (1 - reward_kept) * |old|`` (``reward_kept``
    of pi_old's reward when it is positive; negative rewards too), named with its value; "" if
    it keeps them, or if ``reward_kept`` is 0 (no line)."""
    if reward_kept <= 0:
        return ""
    for nodeid, new in rewards.items():
        old = before[nodeid]["nominal_reward"]
        line = reward_line(old, reward_kept)
        if new < line:
            share = (
                f"{percent(reward_kept)} of pi_old's {old:.4g}"
                if old > 0
                else f"pi_old's {old:.4g} less {percent(1.0 - reward_kept)} of its magnitude"
            )
            return f"{whose} nominal reward {new:.4g} on {nodeid} is under {line:.4g} ({share})"
    return ""
