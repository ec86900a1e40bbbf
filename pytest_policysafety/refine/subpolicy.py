"""The sub-policy pi_c: trained with PPO from the states before each failure's saddle point.

Its environment (:class:`StartsBeforeSaddle`) resets into a recorded failure: it picks a failure,
replays it to a step in the window of ``window`` steps before the saddle step, and hands control
to the learner there. Rewards are shaped by the spec (Algorithm 2: ``R + beta * phi``)::

    r'_t = r_t + beta * (min(0, rho_t) - min(0, rho_{t-1})) / s

with ``rho_t`` the spec's lowest robustness over the episode so far and ``s`` the start's
robustness scale (the median violation of the spec's failures). Over an episode the shaping sums
to ``beta * (min(0, rho_T) - min(0, rho_start)) / s``; a start precedes the saddle point, where
the spec still holds, so that is ``beta * min(0, rho_T) / s``: the paper's ``beta * phi_val`` in
units of a typical violation when the episode violates the spec, nothing when it satisfies it.
It is paid at the steps where the violation deepens, not every step, so ending an episode early
never avoids it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ..rollout import Episode, Simulator
from ..spec import SafetySpec
from ..trajectory import Trajectory
from .replay import replay_to


@dataclass(frozen=True)
class Start:
    """A failure to start from: its spec, the recorded trajectory and its saddle step."""

    spec: SafetySpec
    trajectory: Trajectory
    saddle_step: int
    fixtures: Mapping[str, Any] | None = None
    scale: float = 1.0  # robustness unit of the shaping: a violation of -scale costs beta

    def steps(self, window: int) -> range:
        """Steps whose states precede the saddle point, at most ``window`` of them."""
        return range(max(0, self.saddle_step - window), max(self.saddle_step, 1))

    @property
    def episode(self) -> tuple[Mapping[str, Any], int]:
        """The recorded episode as (params, reset seed): what a replay of it runs."""
        return self.trajectory.params, int(self.trajectory.seed)


def episode_starts(
    spec: SafetySpec,
    scale: float,
    episodes: Iterable[tuple[Mapping[str, Any], int]],
    fixtures: Mapping[str, Any] | None = None,
) -> list[Start]:
    """Starts at step 0 of ``episodes``, each given as (params, reset seed).

    A start's pre-saddle states are ``range(0, saddle_step)``; with ``saddle_step = 1`` its only
    state is the initial one, so :class:`StartsBeforeSaddle` begins an ordinary episode there,
    with the spec's penalty in units of ``scale``.
    """
    simulator = spec.simulator()
    space = simulator.env.action_space
    adapter = simulator.adapter
    starts = []
    for params, seed in episodes:
        obs = simulator.reset(dict(params), seed)
        extras = adapter.extras(simulator.env) if adapter else {}
        record = Trajectory(
            observations=np.array(obs)[None],
            actions=np.empty((0, *(space.shape or ())), dtype=space.dtype),
            rewards=np.empty(0),
            params=dict(params),
            terminated=False,
            truncated=False,
            seed=seed,
            extras={k: np.array([v]) for k, v in extras.items()},
            channels=simulator.channels,
        )
        starts.append(Start(spec, record, 1, fixtures, scale))
    simulator.close()
    return starts


def box_starts(
    spec: SafetySpec,
    count: int,
    scale: float,
    world: int,
    rng: np.random.Generator,
    fixtures: Mapping[str, Any] | None = None,
) -> list[Start]:
    """``count`` :func:`episode_starts` of uniform draws of ``spec``'s box (from ``rng``), reset
    with seed ``world``: ordinary episodes of the box."""
    draws = [spec.space.uniform(rng) for _ in range(count)]
    return episode_starts(spec, scale, ((params, world) for params in draws), fixtures)


def half_and_half(episodes: Sequence[Start], failures: Sequence[Start]) -> list[Start]:
    """``episodes`` followed by ``failures`` repeated to about as many (at least once): a
    :class:`StartsBeforeSaddle` over them begins about half its episodes at each kind."""
    return list(episodes) + list(failures) * max(1, round(len(episodes) / len(failures)))


class _Record:
    """Observations, actions and rewards of one episode, in preallocated arrays."""

    def __init__(
        self,
        start: Start,
        steps: int,
        horizon: int,
        action_space: gym.Space,
        disturbances: dict[str, np.ndarray],
    ) -> None:
        record = start.trajectory
        self.disturbances = disturbances  # label -> (H,), the episode's whole schedule
        self.observations = np.empty((horizon + 1, *record.observations.shape[1:]), record.observations.dtype)
        self.actions = np.empty((horizon, *(action_space.shape or ())), dtype=record.actions.dtype)
        self.rewards = np.empty(horizon)
        self.extras = {k: np.empty(horizon + 1) for k in record.extras}
        self.observations[: steps + 1] = record.observations[: steps + 1]
        self.actions[:steps] = record.actions[:steps]
        self.rewards[:steps] = record.rewards[:steps]
        for k, values in self.extras.items():
            values[: steps + 1] = record.extras[k][: steps + 1]
        self.t = steps
        self.record = record
        self.terminated = self.truncated = False  # the episode's real flags, set by each step

    def append(self, obs: np.ndarray, action: Any, reward: float, extras: Mapping[str, float]) -> None:
        self.actions[self.t] = action
        self.rewards[self.t] = reward
        self.t += 1
        self.observations[self.t] = obs
        for k, values in self.extras.items():
            values[self.t] = extras[k]

    def trajectory(self) -> Trajectory:
        """The episode so far, with the flags of its last step (a spec may read them)."""
        t = self.t
        return Trajectory(
            self.observations[: t + 1],
            self.actions[:t],
            self.rewards[:t],
            self.record.params,
            self.terminated,
            self.truncated,
            self.record.seed,
            extras={k: v[: t + 1] for k, v in self.extras.items()},
            channels=self.record.channels,
            disturbances={k: v[:t] for k, v in self.disturbances.items()},
        )


class StartsBeforeSaddle(gym.Env):
    """Episodes that begin just before a recorded failure's saddle point.

    Observation and action spaces are those of the spec's environment. Each start's simulator is
    made once; ``reset`` replays (checked bit for bit) and ``step`` shapes the reward as above.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, starts: Sequence[Start], beta: float, window: int) -> None:
        if not starts:
            raise ValueError("no failures to start from")
        self.starts = list(starts)
        self.beta = float(beta)
        self.window = int(window)
        self._simulators: dict[int, Simulator] = {}
        first = self._simulator(self.starts[0])
        self.observation_space = first.env.observation_space
        self.action_space = first.env.action_space
        self._start: Start | None = None
        self._run: Episode | None = None  # the environment's episode, stepped with its disturbances
        self._episode: _Record | None = None  # what it recorded, replayed prefix included

    def _simulator(self, start: Start) -> Simulator:
        key = id(start.spec)
        if key not in self._simulators:
            self._simulators[key] = start.spec.simulator()
        return self._simulators[key]

    def begin(self, start: Start, step: int) -> np.ndarray:
        """Replay ``start`` to ``step`` and begin an episode there; returns what the policy sees
        (the observation, plus the spec's observation offset if it has one)."""
        simulator = self._simulator(start)
        self._run = replay_to(simulator, start.trajectory, step)
        self._start = start
        self._episode = _Record(start, step, simulator.horizon, self.action_space, self._run.disturbances)
        self._penalty = self._violation(self._episode.trajectory())
        return self._run.view(self._run.observation)

    def _violation(self, trajectory: Trajectory) -> float:
        """``min(0, rho) / s`` of the current start's spec on ``trajectory``."""
        start = self._start
        assert start is not None
        return min(0.0, start.spec.prefix_robustness(trajectory, start.fixtures)) / start.scale

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        start = self.starts[int(self.np_random.integers(len(self.starts)))]
        steps = start.steps(self.window)
        step = int(steps[int(self.np_random.integers(len(steps)))])
        return self.begin(start, step), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self._start is not None and self._episode is not None and self._run is not None, "reset first"
        simulator = self._simulator(self._start)
        obs, reward, terminated, truncated, info = self._run.step(action)  # the episode's disturbances
        episode = self._episode
        adapter = simulator.adapter
        episode.append(obs, action, float(reward), adapter.extras(simulator.env) if adapter else {})
        truncated = truncated or episode.t >= simulator.horizon
        episode.terminated, episode.truncated = bool(terminated), bool(truncated)
        penalty = self._violation(episode.trajectory())
        shaped = float(reward) + self.beta * (penalty - self._penalty)
        self._penalty = penalty
        return self._run.view(obs), shaped, bool(terminated), bool(truncated), info

    def episode(self) -> Trajectory:
        """The current episode from step 0, replayed prefix included, with its real
        ``terminated``/``truncated`` flags (``truncated`` also at the spec's horizon)."""
        assert self._episode is not None
        return self._episode.trajectory()


#: Environments pi_c's PPO steps in lock-step: one forward pass of its networks serves them all
#: (SB3 costs about a millisecond per forward pass, far more than a CartPole step).
SUBPOLICY_ENVS = 8
#: PPO steps between updates, over all the environments together.
SUBPOLICY_ROLLOUT = 512


def train_subpolicy(
    envs: Sequence[StartsBeforeSaddle],
    steps: int,
    seed: int,
    *,
    init: Any = None,
    rollout: int = SUBPOLICY_ROLLOUT,
    critic_warmup: int = 0,
    snapshots: list[tuple[int, dict[str, Any]]] | None = None,
    **ppo: Any,
) -> Any:
    """Train pi_c with Stable-Baselines3 PPO on ``envs`` (copies of one
    :class:`StartsBeforeSaddle`, stepped together) for ``steps`` environment steps in all.

    ``init``: a ``PolicyNetwork`` of pi_old whose weights (hidden layers, head, log std) start
    pi_c's actor, or None for a fresh network of the same default shape. ``rollout``: PPO steps
    between updates, over all environments; ``ppo``: other arguments of SB3's ``PPO`` (its
    defaults but ``batch_size=64, n_epochs=10`` otherwise). ``critic_warmup``: steps
    (counted in ``steps``) during which only pi_c's value function learns, the actor held at
    pi_old's weights, so the first actor updates follow advantages of a fitted critic rather
    than of a fresh one. ``snapshots``: if given, gets ``(steps, state_dict)`` of the SB3 policy
    after each update of the actor but the last (the model returned is the last), a copy that
    training does not touch; taking them changes nothing in the training. Returns the SB3 model.
    Deterministic for a given ``seed`` and number of environments.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    kwargs: dict[str, Any] = {}
    if init is not None:
        hidden = [m.out_features for m in init.body if isinstance(m, torch.nn.Linear)][:-1]
        activation = next((type(m) for m in init.body if not isinstance(m, torch.nn.Linear)), torch.nn.Tanh)
        kwargs["policy_kwargs"] = {"net_arch": {"pi": hidden, "vf": [64, 64]}, "activation_fn": activation}
    vector = DummyVecEnv([(lambda e=e: e) for e in envs])
    model = PPO(
        "MlpPolicy",
        vector,
        seed=seed,
        device="cpu",
        verbose=0,
        n_steps=max(1, rollout // len(envs)),
        **{"batch_size": 64, "n_epochs": 10, **kwargs, **ppo},
    )
    if init is not None:
        _copy_actor(init, model.policy)
    warmup = min(critic_warmup, steps)
    if warmup:
        actor = _actor_parameters(model.policy)
        for p in actor:
            p.requires_grad_(False)
        model.learn(total_timesteps=warmup)
        for p in actor:
            p.requires_grad_(True)

    class Snapshots(BaseCallback):
        def _on_rollout_start(self) -> None:  # the actor's update of the rollout before is done
            if self.model.num_timesteps > warmup:
                state = {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}
                snapshots.append((int(self.model.num_timesteps), state))

        def _on_step(self) -> bool:
            return True

    if steps > warmup:
        model.learn(
            total_timesteps=steps - warmup,
            reset_num_timesteps=not warmup,
            callback=None if snapshots is None else Snapshots(),
        )
    return model


def _actor_parameters(policy: Any) -> list[Any]:
    """The parameters of an SB3 actor-critic policy that set its action distribution."""
    import torch

    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    if isinstance(getattr(policy, "log_std", None), torch.nn.Parameter):
        params.append(policy.log_std)
    return params


def subpolicy_as_policy(model: Any) -> Any:
    """pi_c's actor as a numpy :class:`~..policies.MlpPolicy` (a copy of its weights), acting as
    SB3's ``predict(obs, deterministic=True)`` does: SB3's ``predict`` costs about a millisecond
    a call."""
    import torch

    from ..policies import MlpPolicy, sb3_actor_layers

    state = model.policy.state_dict()
    layers = [
        (state[f"{n}.weight"].numpy().copy(), state[f"{n}.bias"].numpy().copy())
        for n in sb3_actor_layers(state)
    ]
    hidden = model.policy.mlp_extractor.policy_net
    activation = next((type(m).__name__ for m in hidden if not isinstance(m, torch.nn.Linear)), "Identity")
    return MlpPolicy("pi_c", "sb3", layers, activation)


def deterministic_actor(model: Any, env: gym.Env) -> Any:
    """pi_c's deterministic action for one observation, as SB3's ``predict(obs,
    deterministic=True)`` gives it (the most probable action, or the mean clipped to the action
    space), computed by :func:`subpolicy_as_policy`'s numpy copy of its actor."""
    return subpolicy_as_policy(model).bind(env.observation_space, env.action_space)


def _copy_actor(network: Any, policy: Any) -> None:
    import torch

    source = [m for m in network.body if isinstance(m, torch.nn.Linear)]
    target = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)] + [
        policy.action_net
    ]
    with torch.no_grad():
        for s, t in zip(source, target, strict=True):
            t.weight.copy_(s.weight)
            t.bias.copy_(s.bias)
        if hasattr(policy, "log_std") and network.log_std.numel():
            policy.log_std.copy_(network.log_std)
