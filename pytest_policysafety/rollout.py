"""Run a policy for one episode under given parameters, in one reused environment."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from .adapters import EnvAdapter, adapter_for
from .disturbances import GENERIC, DisturbancePlan, check_signals
from .errors import EnvironmentFault, RolloutTimeout, SpecError
from .space import ParameterSpace, Params
from .trajectory import Trajectory

EnvSource = str | Callable[[], gym.Env]
Setup = Callable[[gym.Env, Params], Any]
Actor = Callable[[np.ndarray], Any]

#: Wrappers ``gym.make`` adds by default. Episodes step beneath them when they are the only ones:
#: the rollout loop enforces the horizon itself, always resets first, and the checker only looks
#: at the first step; skipping them saves about 0.7 us per step, a tenth of CartPole's own step.
_DEFAULT_WRAPPERS = (
    gym.wrappers.TimeLimit,
    gym.wrappers.OrderEnforcing,
    gym.wrappers.PassiveEnvChecker,
)


def _stepper(env: gym.Env) -> Callable[[Any], tuple]:
    """``env.step``, or the unwrapped environment's when only default wrappers sit above it."""
    inner = env
    while isinstance(inner, gym.Wrapper):
        if type(inner) not in _DEFAULT_WRAPPERS:
            return env.step
        inner = inner.env
    return inner.step


@dataclass(frozen=True)
class EnvSettings:
    """How one spec's environment is made: everything a :class:`Simulator` needs, in one place.

    Picklable when ``env`` and ``setup`` are (a gymnasium id, module-level functions), so rollout
    workers receive it; :meth:`simulator` is the one constructor of a spec's simulators (search,
    workers, store replay, rendering).
    """

    spec_name: str
    env: EnvSource
    space: ParameterSpace
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    setup: Setup | None = None
    horizon: int | None = None

    def simulator(self, render_mode: str | None = None) -> Simulator:
        """A fresh :class:`Simulator`; ``render_mode`` is passed to ``gymnasium.make`` for an
        environment id (an env callable renders as it makes the environment)."""
        kwargs = dict(self.env_kwargs)
        if render_mode is not None and isinstance(self.env, str):
            kwargs["render_mode"] = render_mode
        return Simulator(
            self.spec_name, self.env, self.space, env_kwargs=kwargs, setup=self.setup, horizon=self.horizon
        )


def _unchanged(observation: np.ndarray) -> np.ndarray:
    return observation


@dataclass
class Episode:
    """One episode, just reset (:meth:`Simulator.begin`), to be stepped by its caller.

    ``observation``: the true observation the episode is at. ``step(action)``: applies the
    disturbances of the next step (the action offset, then the adapter's physics) and steps the
    environment, returning its 5-tuple. ``view(observation)``: what the policy sees of it before
    the next step (``observation + observation_offset``; the observation itself without an
    offset). ``disturbances``: label -> (H,) value of each disturbance before step t ({} without).
    """

    observation: np.ndarray
    step: Callable[[Any], tuple]
    view: Callable[[np.ndarray], np.ndarray] = _unchanged
    disturbances: dict[str, np.ndarray] = field(default_factory=dict)


class Simulator:
    """Episodes of one spec's environment, made once and reset for every rollout.

    Guarantees: ``rollout(actor, params, seed)`` is a function of its arguments, bit for bit —
    the environment is reset with ``seed`` and every parameter is written after each reset, so
    nothing carries over from an earlier episode. An exception from ``env.reset`` or
    ``env.step``, a NaN or infinite observation or reward, or an episode still running after
    ``timeout`` seconds raises :class:`EnvironmentFault` with the params, seed and step (the
    earliest fault of the episode). Disturbances (:mod:`.disturbances`) are applied before every
    step; a spec without disturbances runs the plain step loop, unchanged.
    """

    def __init__(
        self,
        spec_name: str,
        env: EnvSource,
        space: ParameterSpace,
        *,
        env_kwargs: Mapping[str, Any] | None = None,
        setup: Setup | None = None,
        horizon: int | None = None,
    ) -> None:
        self.spec_name = spec_name
        self.env_source = env
        self.space = space
        self.env_kwargs = dict(env_kwargs or {})
        self.setup = setup
        self.requested_horizon = horizon
        self._env: gym.Env | None = None
        self._adapter: EnvAdapter | None = None
        self._horizon: int | None = None
        self._step: Callable[[Any], tuple] | None = None
        self._disturbances: DisturbancePlan | None = None

    @property
    def env(self) -> gym.Env:
        """The environment, created on first use and checked against the spec's bounds."""
        if self._env is None:
            self._env = self._make()
        return self._env

    @property
    def adapter(self) -> EnvAdapter | None:
        self.env  # noqa: B018 - the adapter is known once the environment exists
        return self._adapter

    @property
    def channels(self) -> dict[str, Any]:
        """The adapter's named observation channels ({} without an adapter)."""
        adapter = self.adapter
        return adapter.channels if adapter is not None else {}

    @property
    def horizon(self) -> int:
        self.env  # noqa: B018
        assert self._horizon is not None
        return self._horizon

    def _make(self) -> gym.Env:
        if isinstance(self.env_source, str):
            kwargs = dict(self.env_kwargs)
            if self.requested_horizon is not None:
                kwargs["max_episode_steps"] = self.requested_horizon
            try:
                env = gym.make(self.env_source, **kwargs)
            except Exception as exc:  # unknown id or module, bad env_kwargs: the spec's to fix
                detail = str(exc) if isinstance(exc, gym.error.Error) else f"{type(exc).__name__}: {exc}"
                raise SpecError(
                    self.spec_name,
                    f"cannot make environment {self.env_source!r} with env_kwargs {self.env_kwargs}: {detail}"
                    if self.env_kwargs
                    else f"cannot make environment {self.env_source!r}: {detail}",
                ) from exc
        else:
            env = self.env_source()
            if not isinstance(env, gym.Env):
                raise SpecError(
                    self.spec_name,
                    f"env callable returned {type(env).__name__}, not a gymnasium.Env",
                )
        env_id = env.spec.id if env.spec is not None else None
        self._adapter = adapter_for(env_id)
        if self._adapter is not None:
            self._adapter.check(self.spec_name, self.space, has_setup=self.setup is not None)
        else:
            signals = [p.name for p in self.space.parameters if p.is_signal and p.name not in GENERIC]
            if signals:
                raise SpecError(
                    self.spec_name,
                    f"signal parameters {signals} need an adapter that applies them during the episode "
                    f"(setup= runs only at reset); without one, only {sorted(GENERIC)} can be signals",
                )
            if self.setup is None and any(n not in GENERIC for n in self.space.names):
                raise SpecError(
                    self.spec_name,
                    f"no parameter adapter is registered for environment {env_id!r}, so parameters "
                    f"{list(self.space.names)} cannot be applied: pass setup=... or register an adapter",
                )
        limit = env.spec.max_episode_steps if env.spec is not None else None
        horizon = self.requested_horizon or limit
        if horizon is None:
            raise SpecError(self.spec_name, "the environment has no time limit: pass horizon=...")
        if int(horizon) < 1:
            raise SpecError(self.spec_name, f"horizon must be at least 1, got {horizon}")
        self._horizon = int(horizon)
        self._step = _stepper(env)
        if DisturbancePlan.needed(self.space, self._adapter):
            check_signals(self.spec_name, self.space, self.requested_horizon)
            self._disturbances = DisturbancePlan(
                self.spec_name, self.space, env, self._adapter, self._horizon
            )
        return env

    def reset(self, params: Params, seed: int) -> np.ndarray:
        """Reset with ``seed`` and apply ``params``; returns the initial observation."""
        env = self.env
        if self._adapter is not None:
            self._adapter.prepare(env, params)
        try:
            obs, _ = env.reset(seed=seed)
        except Exception as exc:
            raise EnvironmentFault(
                self.spec_name, params, seed, 0, f"env.reset raised {type(exc).__name__}: {exc}"
            ) from exc
        if self._adapter is not None:
            applied = self._adapter.apply(env, params)
            if applied is not None:
                obs = applied
        if self.setup is not None:
            applied = self.setup(env, params)
            if applied is not None:
                obs = applied
        return obs

    def begin(self, params: Params, seed: int) -> Episode:
        """Reset with ``seed`` and ``params`` and bind the episode's disturbances: the one way
        an episode starts, for rollouts and for refinement's replays alike."""
        obs = self.reset(params, seed)
        assert self._step is not None  # set with the environment, which reset made
        if self._disturbances is None:  # nothing per step: the plain step
            return Episode(obs, self._step)
        view, step, recorded = self._disturbances.bind(self.env, self._step, params)
        return Episode(obs, step, view or _unchanged, recorded)

    def rollout(self, actor: Actor, params: Params, seed: int, timeout: float | None = None) -> Trajectory:
        """One episode of at most ``horizon`` steps with the deterministic ``actor``.

        ``timeout``: seconds the episode may take, checked after reset and after every step (a
        ``time.monotonic`` call, about 0.05 us); a single call that never returns (a hung C
        extension) is not stopped here, only by running the rollout in a worker process.
        """
        env = self.env
        deadline = None if timeout is None else time.monotonic() + timeout
        episode = self.begin(params, seed)
        obs, step_env, view = episode.observation, episode.step, episode.view
        if view is not _unchanged:  # an observation offset: the policy sees the offset observation
            policy = actor

            def actor(observation: np.ndarray) -> Any:
                return policy(view(observation))

        observations = [np.array(obs)]
        actions, rewards = [], []
        record = self._adapter.extras if self._adapter is not None else None
        extras = [record(env)] if record is not None else []
        terminated = truncated = False
        for step in range(1, self.horizon + 1):
            action = actor(obs)
            try:
                obs, reward, terminated, truncated, _ = step_env(action)
            except Exception as exc:
                self._check_nan(params, seed, np.stack(observations), np.asarray(rewards, dtype=float))
                raise EnvironmentFault(
                    self.spec_name, params, seed, step, f"env.step raised {type(exc).__name__}: {exc}"
                ) from exc
            observations.append(np.array(obs))  # a copy: some environments reuse their buffer
            actions.append(action)
            rewards.append(float(reward))
            if record is not None:
                extras.append(record(env))
            if terminated or truncated:
                break
            if deadline is not None and time.monotonic() > deadline:
                self._check_nan(params, seed, np.stack(observations), np.asarray(rewards, dtype=float))
                raise RolloutTimeout(
                    self.spec_name,
                    params,
                    seed,
                    step,
                    f"the rollout ran longer than the rollout timeout of {timeout:g} s; stopped",
                )
        else:
            truncated = True
        space = env.action_space
        action_shape = space.shape if space.shape is not None else ()
        stacked, returns = np.stack(observations), np.asarray(rewards, dtype=float)
        self._check_nan(params, seed, stacked, returns)
        return Trajectory(
            observations=stacked,
            actions=np.asarray(actions) if actions else np.empty((0, *action_shape)),
            rewards=returns,
            params=params,
            terminated=bool(terminated),
            truncated=bool(truncated and not terminated),
            seed=seed,
            extras={k: np.array([e[k] for e in extras]) for k in (extras[0] if extras and extras[0] else {})},
            channels=self.channels,
            disturbances={k: v[: len(rewards)] for k, v in episode.disturbances.items()},
        )

    def _check_nan(self, params: Params, seed: int, observations: np.ndarray, rewards: np.ndarray) -> None:
        """Raise :class:`EnvironmentFault` at the first step whose observation (of ``observations``,
        (T + 1, ...)) or reward (of ``rewards``, (T,)) is NaN or infinite. Checked once per episode,
        as a check per step would slow the fastest simulators noticeably (docs/reliability.md).

        Infinite values are the environment's fault too (gymnasium's own checker warns on them):
        a spec scoring them would return an infinite robustness, wrongly blamed on the spec."""
        flat = observations.reshape(len(observations), -1)
        bad_obs = ~np.isfinite(flat).all(axis=1) if flat.dtype.kind in "fc" else np.zeros(len(flat), bool)
        bad_rewards = ~np.isfinite(rewards)
        obs_step = int(bad_obs.argmax()) if bad_obs.any() else None
        reward_step = int(bad_rewards.argmax()) + 1 if bad_rewards.any() else None
        if reward_step is not None and (obs_step is None or reward_step < obs_step):
            value = rewards[reward_step - 1]
            what = "NaN" if np.isnan(value) else f"{float(value)} (not finite)"
            raise EnvironmentFault(
                self.spec_name, params, seed, reward_step, f"the reward of step {reward_step} is {what}"
            )
        if obs_step is not None:
            values = observations[obs_step].tolist()
            what = "NaN" if np.isnan(flat[obs_step]).any() else "inf"
            raise EnvironmentFault(
                self.spec_name, params, seed, obs_step, f"observation {obs_step} contains {what}: {values}"
            )

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
            self._step = None
            self._disturbances = None
