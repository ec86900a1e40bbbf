"""Falsify one spec against one policy: search, record, count distinct failures, shrink."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .errors import PolicyError, SpecError
from .policies import Policy
from .result import Counterexample, Evaluation, SpecResult
from .rollout import Actor, Simulator
from .search import SEARCH_NAMES
from .search.bo import BayesianSearch, RandomSearch
from .search.hypothesis_search import HypothesisSearch
from .search.regions import FailureRegions
from .shrink import shrink
from .spec import SafetySpec
from .trajectory import Trajectory

SEARCHES = {s.name: s for s in (BayesianSearch, RandomSearch, HypothesisSearch)}
assert tuple(SEARCHES) == SEARCH_NAMES


class SafetySpecFailure(AssertionError):
    """A spec was violated; the counterexamples are in ``result`` and in the exception notes."""

    __module__ = "pytest_policysafety"

    def __init__(self, message: str, result: SpecResult) -> None:
        super().__init__(message)
        self.result = result


def _bind(spec: SafetySpec, policy: Policy, simulator: Simulator) -> Actor:
    env = simulator.env
    try:
        return policy.bind(env.observation_space, env.action_space)
    except PolicyError as exc:
        raise SpecError(spec.name, str(exc)) from exc


def find_counterexamples(
    spec: SafetySpec,
    policy: Policy,
    *,
    budget: int | None = None,
    seed: int | None = None,
    search: str = "bo",
    fixtures: Mapping[str, Any] | None = None,
    episode_seed: int | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    certify: float | None = None,
    confidence: float = 0.95,
) -> SpecResult:
    """Search ``spec``'s bounds for rollouts of ``policy`` that violate it.

    Guarantees: exactly ``budget`` search rollouts for ``bo`` and ``random`` (at most that for
    ``hypothesis``), every one recorded in ``result.evaluations``; the same arguments give the
    same result. ``budget`` and ``seed`` default to the spec's own. ``episode_seed`` (default:
    ``seed``) seeds every rollout's ``reset``: the world the search runs in (terrain, wind phase);
    give it to search the same world with a different search seed. ``progress(done, budget,
    lowest)`` is called after every search rollout with the lowest robustness seen so far.
    ``certify``: after a search that finds nothing, certify that the failure rate under the spec's
    uncertainty model is below this rate at ``confidence`` (:mod:`.certify`); a failing
    certification rollout is a counterexample, and ``result.certificate`` holds the claim.
    """
    if search not in SEARCHES:
        raise SpecError(spec.name, f"unknown search {search!r}; choose one of {sorted(SEARCHES)}")
    budget = spec.budget if budget is None else int(budget)
    seed = spec.seed if seed is None else int(seed)
    space = spec.space
    simulator = spec.simulator()
    actor = _bind(spec, policy, simulator)
    episode_seed = seed if episode_seed is None else int(episode_seed)
    result = SpecResult(
        spec.name, search, seed, budget, simulator.horizon, spec.distinct_radius, episode_seed=episode_seed
    )
    regions = FailureRegions(space.dim, spec.distinct_radius)

    def run(x: np.ndarray) -> tuple[Trajectory, dict[str, float], float]:
        started = time.perf_counter()
        trajectory = simulator.rollout(actor, space.to_params(x), episode_seed)
        rollout_s = time.perf_counter() - started
        return trajectory, spec.robustness(trajectory, fixtures), rollout_s

    search_started = time.perf_counter()
    spent = {"rollout_s": 0.0}
    lowest = {"value": float("inf")}

    def evaluate(u: np.ndarray) -> dict[str, float]:
        x = space.from_unit(u)
        trajectory, robustness, rollout_s = run(x)
        spent["rollout_s"] += rollout_s
        evaluation = Evaluation(
            len(result.evaluations) + 1, trajectory.params, robustness, time.perf_counter() - search_started
        )
        result.evaluations.append(evaluation)
        if evaluation.failed:
            region, new = regions.add(space.to_unit(x))
            failure = Counterexample(
                trajectory.params, robustness, None, trajectory, region, evaluation.index
            )
            result.failures.append(failure)
            if new:
                result.counterexamples.append(failure)
        if progress is not None:
            lowest["value"] = min(lowest["value"], evaluation.lowest)
            progress(len(result.evaluations), budget, lowest["value"])
        return robustness

    SEARCHES[search]().run(evaluate, regions, budget, seed)
    total = time.perf_counter() - search_started
    result.timing["rollout_s"] = spent["rollout_s"]
    result.timing["search_s"] = max(0.0, total - spent["rollout_s"])

    if certify is not None and not result.failures:
        from .certify import certify_search

        certify_search(spec, run, result, regions, certify, confidence)

    if result.failures:
        with_saddle = lambda c: dataclasses.replace(  # noqa: E731
            c, saddle_step=spec.saddle_step(c.trajectory, fixtures)
        )
        result.counterexamples = [with_saddle(c) for c in result.counterexamples]
        severe = min(result.failures, key=lambda c: min(c.robustness.values()))
        result.most_severe = with_saddle(severe)
        result.shrunk, result.shrink_tries, result.timing["shrink_s"] = _shrink(
            spec, result.most_severe, run, fixtures
        )
    simulator.close()
    return result


def _shrink(spec, severe: Counterexample, run, fixtures) -> tuple[Counterexample, int, float]:
    started = time.perf_counter()
    space = spec.space
    predicate = min(severe.robustness, key=severe.robustness.get)
    trajectories: dict[bytes, Trajectory] = {}

    def still_fails(x: np.ndarray) -> tuple[bool, dict[str, float]]:
        trajectory, robustness, _ = run(x)
        trajectories[x.tobytes()] = trajectory
        return robustness[predicate] < 0, robustness

    start = space.to_vector(severe.params)
    shrunk = shrink(
        still_fails, start, severe.robustness, spec.nominal, space.low, space.high, spec.shrink_budget
    )
    trajectory = trajectories.get(shrunk.x.tobytes(), severe.trajectory)
    counterexample = Counterexample(
        space.to_params(shrunk.x),
        shrunk.robustness,
        spec.saddle_step(trajectory, fixtures),
        trajectory,
        severe.region,
        None,
    )
    return counterexample, shrunk.tries, time.perf_counter() - started


def replay(
    spec: SafetySpec | Any,
    policy: Policy,
    params: Mapping[str, Any],
    seed: int | None = None,
    fixtures: Mapping[str, Any] | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    """Re-run one rollout of ``spec`` (a spec or a decorated test) under ``params``.

    Returns the trajectory and its robustness; with a reported counterexample's params and seed
    it reproduces that counterexample bit for bit.
    """
    spec = getattr(spec, "safety_spec", spec)
    x = spec.space.to_vector(params)
    if not spec.space.contains(x):
        raise SpecError(spec.name, f"params {dict(params)} lie outside the bounds")
    simulator = spec.simulator()
    try:
        trajectory = simulator.rollout(
            _bind(spec, policy, simulator), spec.space.to_params(x), spec.seed if seed is None else int(seed)
        )
    finally:
        simulator.close()
    return trajectory, spec.robustness(trajectory, fixtures)
