"""Algorithm 2: refine pi_old on the failures the falsifier found, then measure the change."""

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

from ..falsify import find_counterexamples
from ..policies import MlpPolicy, Policy
from ..result import Counterexample, SpecResult
from ..rollout import Simulator
from ..spec import SafetySpec
from .correction import CorrectionData, correct
from .distance import variation_distance
from .network import export, to_network
from .subpolicy import Start, StartsBeforeSaddle, train_subpolicy


@dataclass(frozen=True)
class RefineSettings:
    """Knobs of the refinement, with the defaults used in ``docs/refinement.md``.

    beta: weight of the spec penalty in pi_c's reward, per typical violation.
    window: states before each saddle point that pi_c may start from.
    subpolicy_steps: PPO environment steps for pi_c.
    init: "old" starts pi_c from pi_old's actor weights (SB3 policies), "fresh" from scratch.
    clip, learning_rate, epochs, retention: the correction (see ``correction``).
    samples: actions drawn from pi_c per corrected state.
    starts_per_failure: corrected rollouts per failure, from evenly spaced pre-saddle states.
    paired_rollouts, nominal_rollouts: rollouts for the variation distance and the reward.
    workers: processes for the re-checks' rollouts (results do not depend on it).
    rollout_timeout: seconds one re-check rollout may take (None: no limit); a slower one is a
        fault of that re-check, as in any search.
    """

    beta: float = 10.0
    window: int = 25
    subpolicy_steps: int = 20_000
    init: str = "old"
    clip: float = 0.2
    learning_rate: float = 1e-3
    epochs: int = 30
    retention: float = 1.0
    samples: int = 4
    starts_per_failure: int = 3
    paired_rollouts: int = 20
    nominal_rollouts: int = 10
    seed: int = 0
    workers: int = 1
    rollout_timeout: float | None = None


@dataclass(frozen=True)
class SpecFailures:
    """One spec's failures (with trajectories and saddle steps) and the fixtures it ran with."""

    spec: SafetySpec
    failures: Sequence[Counterexample]
    fixtures: Mapping[str, Any] | None = None


@dataclass
class Refinement:
    """pi_new and what it cost; figures are filled by :func:`measure`."""

    policy: Policy
    starts: int
    corrected_trajectories: int
    corrected_states: int
    subpolicy_steps: int
    wall_s: float
    stats: dict[str, float] = field(default_factory=dict)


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


def _starts(groups: Sequence[SpecFailures]) -> list[Start]:
    starts = []
    for group in groups:
        violations = [abs(min(c.robustness.values())) for c in group.failures]
        scale = float(np.median(violations)) if violations else 1.0
        for c in group.failures:
            saddle = c.saddle_step
            if saddle is None:
                saddle = group.spec.saddle_step(c.trajectory, group.fixtures)
            if not saddle:  # None, or violated in the initial state: no policy action can help
                continue
            starts.append(Start(group.spec, c.trajectory, saddle, group.fixtures, max(scale, 1e-9)))
    return starts


def _corrected_data(
    env: StartsBeforeSaddle, model: Any, settings: RefineSettings
) -> tuple[CorrectionData, int]:
    """pi_c's rollouts from evenly spaced pre-saddle states; keeps those that satisfy the spec."""
    torch.manual_seed(settings.seed)
    states, actions, log_probs, kept = [], [], [], 0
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
                action, _ = model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
            if min(start.spec.robustness(env.episode(), start.fixtures).values()) < 0:
                continue
            kept += 1
            batch = torch.as_tensor(np.stack(visited))
            with torch.no_grad():
                distribution = model.policy.get_distribution(batch)
                for _ in range(settings.samples):
                    sample = distribution.sample()
                    states.append(batch.numpy())
                    actions.append(sample.numpy())
                    log_probs.append(distribution.log_prob(sample).numpy())
    if not states:
        return CorrectionData(np.empty((0,)), np.empty((0,)), np.empty((0,))), 0
    return CorrectionData(np.concatenate(states), np.concatenate(actions), np.concatenate(log_probs)), kept


def _nominal_params(spec: SafetySpec, simulator: Simulator) -> dict[str, Any]:
    """Parameters of a nominal rollout: the environment's own values for what the adapter knows
    (so reset's own randomness stays), the spec's nominal values for the rest."""
    known = simulator.adapter.parameters if simulator.adapter else {}
    nominal = spec.space.to_params(spec.nominal)
    return {k: v for k, v in nominal.items() if k not in known}


def nominal_states_and_reward(
    spec: SafetySpec, policy: Policy, rollouts: int, seed: int
) -> tuple[np.ndarray, float]:
    """States visited (N, obs_dim) and mean return of ``rollouts`` nominal episodes of ``policy``."""
    simulator = spec.simulator()
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
    params = _nominal_params(spec, simulator)
    trajectories = [simulator.rollout(actor, params, seed + i) for i in range(rollouts)]
    simulator.close()
    states = np.concatenate([t.observations[:-1] for t in trajectories])
    return states, float(np.mean([t.total_reward for t in trajectories]))


def refine_policy(
    policy: Policy, groups: Sequence[SpecFailures], settings: RefineSettings = RefineSettings()
) -> Refinement:
    """Train pi_c on every failure of every spec in ``groups``, then correct pi_old towards it.

    Returns pi_new in the same format as ``policy``; ``policy`` itself is not modified.
    """
    started = time.perf_counter()
    torch.set_num_threads(1)
    starts = _starts(groups)
    if not starts:  # every failure violates the spec in its initial state: nothing to learn
        return Refinement(policy, 0, 0, 0, 0, time.perf_counter() - started)
    env = StartsBeforeSaddle(starts, settings.beta, settings.window)
    init = (
        to_network(policy, env.action_space)
        if settings.init == "old" and isinstance(policy, MlpPolicy)
        else None
    )
    model = train_subpolicy(env, settings.subpolicy_steps, settings.seed, init=init)
    data, kept = _corrected_data(env, model, settings)
    network = init if init is not None else to_network(policy, env.action_space)  # pi_c only read init
    stats: dict[str, float] = {}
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
            learning_rate=settings.learning_rate,
            epochs=settings.epochs,
            retention=settings.retention,
            seed=settings.seed,
        )
    return Refinement(
        export(network, policy),
        len(starts),
        kept,
        int(data.states.shape[0]),
        settings.subpolicy_steps,
        time.perf_counter() - started,
        stats,
    )


def paired_distance(
    spec: SafetySpec, old: Policy, new: Policy, failures: Sequence[Counterexample], rollouts: int, seed: int
) -> float:
    """D_v(pi_old || pi_new) on ``rollouts`` uniform parameter draws plus every failure's own
    parameters and seed, each run by both policies."""
    simulator = spec.simulator()
    spaces = (simulator.env.observation_space, simulator.env.action_space)
    old_actor, new_actor = old.bind(*spaces), new.bind(*spaces)
    rng = np.random.default_rng([seed, 0xD5])
    cases = [
        (spec.space.to_params(spec.space.from_unit(rng.random(spec.space.dim))), spec.seed)
        for _ in range(rollouts)
    ]
    cases += [(c.params, c.trajectory.seed) for c in failures]
    pairs = [
        (simulator.rollout(old_actor, p, s).observations, simulator.rollout(new_actor, p, s).observations)
        for p, s in cases
    ]
    simulator.close()
    return variation_distance(pairs)


#: Each re-check uses a fresh falsifier seed: the run's seed plus this times the iteration.
RECHECK_SEED_STRIDE = 1000


@dataclass(frozen=True)
class SpecRun:
    """A spec's first run against pi_old: its result, fixtures, budget and seed."""

    nodeid: str
    spec: SafetySpec
    result: SpecResult
    fixtures: Mapping[str, Any] | None
    budget: int
    seed: int


@dataclass
class Outcome:
    """The best policy of :func:`refine_until_safe` and every iteration's figures."""

    policy: Policy
    best_iteration: int
    failing: int
    before: dict[str, dict[str, Any]]
    after: dict[str, dict[str, Any]]
    iterations: list[dict[str, Any]]
    wall_s: float


def _figures(result: SpecResult, reward: float) -> dict[str, Any]:
    return {
        "failing_evaluations": len(result.failures),
        "distinct_counterexamples": len(result.counterexamples),
        "evaluations": len(result.evaluations),
        "seed": result.seed,
        "nominal_reward": reward,
    }


def refine_until_safe(
    original: Policy, runs: Sequence[SpecRun], settings: RefineSettings, iterations: int
) -> Outcome:
    """Refine, re-check every spec with a fresh falsifier seed, and repeat from the refined policy
    on every failure found so far, until nothing fails or ``iterations`` are spent.

    The best policy has the fewest failing re-check rollouts, then the highest nominal reward.
    """
    started = time.perf_counter()
    reward = lambda spec, policy: nominal_states_and_reward(spec, policy, settings.nominal_rollouts, 0)[1]  # noqa: E731
    before = {run.nodeid: _figures(run.result, reward(run.spec, original)) for run in runs}
    failures = {run.nodeid: list(run.result.failures) for run in runs}
    current, records, best = original, [], None
    for iteration in range(1, iterations + 1):
        groups = [
            SpecFailures(run.spec, failures[run.nodeid], run.fixtures) for run in runs if failures[run.nodeid]
        ]
        refined = refine_policy(
            current, groups, dataclasses.replace(settings, seed=settings.seed + iteration)
        )
        after = {}
        for run in runs:
            # a fresh search seed, in the same world (reset seed) the failures were found in
            recheck = find_counterexamples(
                run.spec,
                refined.policy,
                budget=run.budget,
                search=run.result.search,
                seed=run.seed + RECHECK_SEED_STRIDE * iteration,
                fixtures=run.fixtures,
                episode_seed=run.seed,
                workers=settings.workers,
                rollout_timeout=settings.rollout_timeout,
            )
            distance = paired_distance(
                run.spec, original, refined.policy, run.result.failures, settings.paired_rollouts, 0
            )
            after[run.nodeid] = {
                **_figures(recheck, reward(run.spec, refined.policy)),
                "variation_distance": distance,
            }
            failures[run.nodeid].extend(recheck.failures)  # nothing found is lost
        failing = sum(f["failing_evaluations"] for f in after.values())
        mean_reward = float(np.mean([f["nominal_reward"] for f in after.values()]))
        records.append(
            {
                "iteration": iteration,
                "failing_evaluations": failing,
                "subpolicy_steps": refined.subpolicy_steps,
                "corrected_trajectories": refined.corrected_trajectories,
                "corrected_states": refined.corrected_states,
                "wall_s": refined.wall_s,
                "specs": after,
            }
        )
        if best is None or (failing, -mean_reward) < (best[0], -best[1]):
            best = (failing, mean_reward, iteration, refined.policy, after)
        if failing == 0:
            break
        current = refined.policy
    assert best is not None
    failing, _, iteration, policy, after = best
    return Outcome(policy, iteration, failing, before, after, records, time.perf_counter() - started)
