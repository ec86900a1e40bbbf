"""Algorithm 2, one refinement: train pi_c from the states before each failure's saddle step
(and, in box mode, over the spec's box), keep its rollouts that satisfy the spec, and correct
pi_old towards them by the PPO-clip objective."""

from __future__ import annotations

import contextlib
import dataclasses
import random
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..policies import MlpPolicy, Policy
from ..result import Counterexample
from ..spec import SafetySpec
from .correction import CorrectionData, correct, reference_samples
from .evidence import Known, known_of, merge_known, nominal_states_and_reward, replay_known, reward_line
from .network import PolicyNetwork, export, to_network
from .settings import RefineSettings
from .subpolicy import (
    SUBPOLICY_ENVS,
    SUBPOLICY_ROLLOUT,
    Start,
    StartsBeforeSaddle,
    box_starts,
    deterministic_actor,
    half_and_half,
    subpolicy_as_policy,
    train_subpolicy,
)


@dataclass(frozen=True)
class SpecFailures:
    """One spec's failures (with trajectories and saddle steps) and the fixtures it ran with."""

    spec: SafetySpec
    failures: Sequence[Counterexample]
    fixtures: Mapping[str, Any] | None = None


@dataclass
class Refinement:
    """pi_new and what it cost: ``wall_s`` in all, ``subpolicy_s`` of it training pi_c and
    collecting its corrected rollouts, ``correction_s`` the correction step."""

    policy: Policy
    starts: int
    corrected_trajectories: int
    corrected_states: int
    subpolicy_steps: int
    wall_s: float
    stats: dict[str, Any] = field(default_factory=dict)
    subpolicy_s: float = 0.0
    correction_s: float = 0.0
    #: The PPO arguments pi_c trained with beyond ``train_subpolicy``'s defaults (box mode).
    subpolicy_ppo: dict[str, Any] = field(default_factory=dict)
    #: Box mode, pi_c trained here from pi_old's weights: pi_c's actor in pi_old's format (its
    #: deterministic actions; pi_old's std), a candidate beside pi_new. None otherwise.
    subpolicy_policy: Policy | None = None
    #: ``settings.subpolicy_checkpoints`` > 1: each of pi_c's judged checkpoints (``steps``,
    #: ``failing`` of ``judged``, ``rewards`` per spec, ``keeps_reward``, ``judge_s``), the one
    #: kept marked ``kept``.
    subpolicy_checkpoints: list[dict[str, Any]] = field(default_factory=list)


@contextlib.contextmanager
def global_state_kept() -> Iterator[None]:
    """Restore Python's, numpy's and torch's global random states and torch's thread count on
    exit: SB3 reseeds them all, and the user's later tests must not notice."""
    python, legacy, generator, threads = (
        random.getstate(),
        np.random.get_state(),
        torch.get_rng_state(),
        torch.get_num_threads(),
    )
    try:
        yield
    finally:
        random.setstate(python)
        np.random.set_state(legacy)
        torch.set_rng_state(generator)
        torch.set_num_threads(threads)


def _robustness_scale(group: SpecFailures) -> float:
    """The spec's robustness unit for pi_c's shaping: the median violation of its failures."""
    violations = [abs(min(c.robustness.values())) for c in group.failures]
    return max(float(np.median(violations)) if violations else 1.0, 1e-9)


def saddle_starts(groups: Sequence[SpecFailures]) -> list[Start]:
    starts = []
    for group in groups:
        scale = _robustness_scale(group)
        for c in group.failures:
            saddle = c.saddle_step
            if saddle is None:
                saddle = group.spec.saddle_step(c.trajectory, group.fixtures)
            if not saddle:  # None, or violated in the initial state: no policy action can help
                continue
            starts.append(Start(group.spec, c.trajectory, saddle, group.fixtures, scale))
    return starts


def _box_starts(
    groups: Sequence[SpecFailures], starts: Sequence[Start], settings: RefineSettings, train_pi_c: bool
) -> tuple[list[Start], list[Start]]:
    """``subpolicy="box"``: pi_c's training starts (``settings.box_draws`` uniform draws of each
    spec's box in its failures' world, and ``starts`` repeated to as many; only ``starts``
    unless ``train_pi_c``) and the ``settings.box_corrected`` other draws per spec its corrected
    rollouts also begin at. The draws depend on ``settings.seed`` only."""
    train: list[Start] = []
    corrected: list[Start] = []
    for index, group in enumerate(groups):
        if not group.failures:
            continue
        world, scale = int(group.failures[0].trajectory.seed), _robustness_scale(group)
        draws = settings.box_draws if train_pi_c else 0
        for out, count, purpose in ((train, draws, 0), (corrected, settings.box_corrected, 1)):
            rng = np.random.default_rng([settings.seed, index, purpose, 0xB0])
            out.extend(box_starts(group.spec, count, scale, world, rng, group.fixtures))
    return half_and_half(train, starts), corrected


def _subpolicy_ppo(policy: Policy, settings: RefineSettings) -> dict[str, Any]:
    """``train_subpolicy``'s PPO arguments: none for ``subpolicy="windows"``; for "box", the
    settings pi_old's archive records (``MlpPolicy.trained_with``), its rollout ``n_steps`` per
    environment, the first rollout a critic warm-up."""
    if settings.subpolicy != "box":
        return {}
    trained = dict(getattr(policy, "trained_with", None) or {})
    rollout = int(trained.pop("n_steps", SUBPOLICY_ROLLOUT // SUBPOLICY_ENVS)) * SUBPOLICY_ENVS
    return {"rollout": rollout, "critic_warmup": rollout, **trained}


def judges_checkpoints(policy: Policy, settings: RefineSettings) -> bool:
    """Whether :func:`refine_policy` judges pi_c's checkpoints (:func:`_keep_best_checkpoint`):
    box mode, ``settings.subpolicy_checkpoints`` > 1, and pi_c trained from ``policy``'s weights
    (``init`` "old" and an :class:`MlpPolicy`; from any other it trains from scratch)."""
    return (
        settings.subpolicy == "box"
        and settings.subpolicy_checkpoints > 1
        and settings.init == "old"
        and isinstance(policy, MlpPolicy)
    )


def _keep_best_checkpoint(
    model: Any,
    snapshots: Sequence[tuple[int, dict[str, Any]]],
    policy: MlpPolicy,
    groups: Sequence[SpecFailures],
    checked: Sequence[Start],
    settings: RefineSettings,
) -> list[dict[str, Any]]:
    """Leave ``model`` (pi_c, trained from ``policy``'s weights) at the best of
    ``settings.subpolicy_checkpoints`` evenly spaced of its ``snapshots`` and its final weights
    (the last always among them): the one whose actor fails fewest of the groups' failures and of
    the box draws ``checked``, each replayed once, among those whose nominal reward on every spec
    keeps ``settings.reward_kept`` of ``policy``'s (the earliest on a tie; the final one if none
    keeps it). Returns each judged checkpoint's figures, in training order."""
    final = (int(model.num_timesteps), {k: v.detach().clone() for k, v in model.policy.state_dict().items()})
    every = [*snapshots, final]
    picks = np.unique(np.linspace(0, len(every) - 1, settings.subpolicy_checkpoints).round().astype(int))
    judged: list[tuple[SpecFailures, list[Known], float]] = []  # each spec's replays and reward line
    for group in groups:
        known: list[Known] = []
        merge_known(known, known_of(group.failures))
        merge_known(known, [s.episode for s in checked if s.spec is group.spec])
        old = nominal_states_and_reward(group.spec, policy, settings.reward_rollouts, 0)[1]
        judged.append((group, known, reward_line(old, settings.reward_kept)))
    replays = sum(len(known) for _, known, _ in judged)
    figures = []
    for index in picks:
        judging = time.perf_counter()
        steps, state = every[index]
        model.policy.load_state_dict(state)
        actor = dataclasses.replace(policy, layers=subpolicy_as_policy(model).layers)
        failing = sum(
            sum(replay_known(g.spec, actor, known, g.fixtures, settings.rollout_timeout))
            for g, known, _ in judged
        )
        rewards = [
            nominal_states_and_reward(g.spec, actor, settings.reward_rollouts, 0)[1] for g, _, _ in judged
        ]
        keeps = settings.reward_kept <= 0 or all(
            r >= line for r, (_, _, line) in zip(rewards, judged, strict=True)
        )
        figures.append(
            {
                "steps": steps,
                "failing": failing,
                "judged": replays,
                "rewards": rewards,
                "keeps_reward": keeps,
                "judge_s": time.perf_counter() - judging,
            }
        )
    keeping = [f for f in figures if f["keeps_reward"]]
    best = min(keeping, key=lambda f: (f["failing"], f["steps"])) if keeping else figures[-1]
    model.policy.load_state_dict(every[int(picks[figures.index(best)])][1])
    for f in figures:
        f["kept"] = f is best
    return figures


def _corrected_data(
    env: StartsBeforeSaddle, model: Any, settings: RefineSettings, old: PolicyNetwork
) -> tuple[CorrectionData, list[Start]]:
    """pi_c's rollouts from evenly spaced pre-saddle states of ``env.starts``; keeps those that
    satisfy the spec (scored with the episodes' real flags). Returns the correction's samples
    and the start of each rollout kept.

    Actions and their reference log-probabilities: :func:`reference_samples` (continuous actions
    take the std of pi_old's network ``old``).
    """
    torch.manual_seed(settings.seed)
    actor = deterministic_actor(model, env)
    states, actions, log_probs, kept = [], [], [], []
    for start in env.starts:
        steps = start.steps(env.window)
        picks = np.unique(
            np.linspace(steps.start, steps.stop - 1, settings.starts_per_failure).round().astype(int)
        )
        for step in picks:
            obs = env.begin(start, int(step))
            visited = []
            done = False
            while not done:
                visited.append(np.asarray(obs, dtype=np.float32))
                obs, _, terminated, truncated, _ = env.step(actor(obs))
                done = terminated or truncated
            if min(start.spec.robustness(env.episode(), start.fixtures).values()) < 0:
                continue
            kept.append(start)
            batch = torch.as_tensor(np.stack(visited))
            with torch.no_grad():
                subpolicy = model.policy.get_distribution(batch).distribution
                for action, log_prob in reference_samples(subpolicy, old, settings.samples):
                    states.append(batch.numpy())
                    actions.append(action.numpy())
                    log_probs.append(log_prob.numpy())
    if not states:
        return CorrectionData(np.empty((0,)), np.empty((0,)), np.empty((0,))), []
    return CorrectionData(np.concatenate(states), np.concatenate(actions), np.concatenate(log_probs)), kept


def refine_policy(
    policy: Policy,
    groups: Sequence[SpecFailures],
    settings: RefineSettings | None = None,
    subpolicy: Any = None,
) -> Refinement:
    """Train pi_c on every failure of every spec in ``groups`` (and, with ``settings.subpolicy``
    "box", on uniform draws of their boxes), then correct pi_old towards it.

    ``subpolicy``: a pi_c already trained (an SB3 PPO model on these specs' observation and
    action spaces) to correct towards instead; ``settings.subpolicy_steps`` is then not used.
    Returns pi_new in the same format as ``policy``; ``policy`` itself is not modified. In box
    mode with pi_c trained here from pi_old's weights, also pi_c's actor in that format
    (``subpolicy_policy``), at the checkpoint :func:`_keep_best_checkpoint` keeps when
    ``settings.subpolicy_checkpoints`` > 1 (``subpolicy_checkpoints``: the figures of each
    judged). ``settings`` default: ``RefineSettings()``.
    """
    settings = settings or RefineSettings()
    started = time.perf_counter()
    torch.set_num_threads(1)
    starts = saddle_starts(groups)
    if not starts:  # every failure violates the spec in its initial state: nothing to learn
        return Refinement(policy, 0, 0, 0, 0, time.perf_counter() - started)
    checked: list[Start] = []  # box starts of the corrected rollouts, whose kept ones are checked too
    train_starts, pi_c, checkpoints = starts, None, []
    if settings.subpolicy == "box":
        train_starts, checked = _box_starts(groups, starts, settings, train_pi_c=subpolicy is None)
    env = StartsBeforeSaddle(starts + checked, settings.beta, settings.window)
    network = to_network(policy, env.action_space)
    init = network if settings.init == "old" and isinstance(policy, MlpPolicy) else None
    if subpolicy is None:
        envs = [
            StartsBeforeSaddle(train_starts, settings.beta, settings.window) for _ in range(SUBPOLICY_ENVS)
        ]
        ppo = _subpolicy_ppo(policy, settings)
        snapshots: list[tuple[int, dict[str, Any]]] | None = (
            [] if judges_checkpoints(policy, settings) else None
        )
        model = train_subpolicy(
            envs, settings.subpolicy_steps, settings.seed, init=init, snapshots=snapshots, **ppo
        )
        if snapshots is not None:
            checkpoints = _keep_best_checkpoint(model, snapshots, policy, groups, checked, settings)
        steps = settings.subpolicy_steps
        if settings.subpolicy == "box" and init is not None:  # pi_c has pi_old's layers: a candidate
            pi_c = dataclasses.replace(policy, layers=subpolicy_as_policy(model).layers)
    else:
        model, steps, ppo = subpolicy, int(subpolicy.num_timesteps), {}
    data, kept_starts = _corrected_data(env, model, settings, network)  # pi_c only read the network
    kept = len(kept_starts)
    subpolicy_s = time.perf_counter() - started
    stats: dict[str, Any] = {}

    correctable: dict[int, tuple[SafetySpec, Mapping[str, Any] | None, list[Known]]] = {}
    box = {id(s) for s in checked}
    for start in starts + [s for s in kept_starts if id(s) in box]:
        # the failures with a state before their saddle step, and the box draws pi_c passes
        entry = correctable.setdefault(id(start.spec), (start.spec, start.fixtures, []))
        entry[2].append(start.episode)

    def still_failing(candidate: PolicyNetwork) -> int:
        """How many of the failures pi_theta is corrected on (and of the box draws pi_c passes)
        it still fails, replayed (the round's acceptance asks for none of the failures, and
        more): the correction stops at none, and keeps its best pass. A failure violated at
        reset is left out: no policy can pass it."""
        new = export(candidate, policy)
        return sum(
            sum(replay_known(spec, new, known, fixtures, settings.rollout_timeout))
            for spec, fixtures, known in correctable.values()
        )

    if kept:
        retention_states = np.concatenate(
            [
                nominal_states_and_reward(g.spec, policy, settings.nominal_rollouts, settings.seed)[0]
                for g in groups
            ]
        )
        stats = correct(
            network,
            data,
            retention_states,
            clip=settings.clip,
            learning_rate=settings.correction_learning_rate,
            epochs=settings.epochs,
            retention=settings.retention,
            seed=settings.seed,
            failing=still_failing if settings.early_stop else None,
            patience=settings.patience,
        )
    wall_s = time.perf_counter() - started
    return Refinement(
        export(network, policy),
        len(starts),
        kept,
        int(data.states.shape[0]),
        steps,
        wall_s,
        stats,
        subpolicy_s,
        wall_s - subpolicy_s,
        ppo,
        pi_c,
        checkpoints,
    )
