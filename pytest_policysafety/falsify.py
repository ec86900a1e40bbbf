"""Falsify one spec against one policy: search, record, group failures into modes, shrink."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import Executor
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from .errors import EnvironmentFault, SpecError
from .modes import group_into_modes, represent_by
from .policies import Policy
from .result import Counterexample, Evaluation, SpecResult
from .search import SEARCH_NAMES
from .search.bo import BayesianSearch, RandomSearch
from .search.hypothesis_search import HypothesisSearch
from .search.regions import FailureRegions
from .shrink import shrink
from .spec import SafetySpec, spec_of
from .trajectory import Trajectory
from .workers import RolloutJob, Rollouts

SEARCHES = {s.name: s for s in (BayesianSearch, RandomSearch, HypothesisSearch)}
assert tuple(SEARCHES) == SEARCH_NAMES


class SafetySpecFailure(AssertionError):
    """A spec was violated; the counterexamples are in ``result`` and in the exception notes."""

    __module__ = "pytest_policysafety"

    def __init__(self, message: str, result: SpecResult) -> None:
        super().__init__(message)
        self.result = result


class SearchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a search: ``result`` holds every rollout and failure found before it.

    A ``KeyboardInterrupt``, so pytest still stops the session; the plugin first keeps the
    partial result (JSON report, counterexample store).
    """

    __module__ = "pytest_policysafety"

    def __init__(self, result: SpecResult) -> None:
        super().__init__(f"search of {result.spec!r} interrupted after {len(result.evaluations)} rollouts")
        self.result = result


def job_for(spec: SafetySpec, policy: Policy) -> RolloutJob:
    """The picklable description of ``spec``'s rollouts of ``policy``, for any worker."""
    return RolloutJob(spec.name, spec.env, spec.space, spec.env_kwargs, spec.setup, spec.horizon, policy)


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
    workers: int = 1,
    executor: Executor | None = None,
    batch: int = 4,
    certify: float | None = None,
    confidence: float = 0.95,
) -> SpecResult:
    """Search ``spec``'s bounds for rollouts of ``policy`` that violate it.

    Guarantees: exactly ``budget`` search rollouts for ``bo`` and ``random`` (at most that for
    ``hypothesis``), every one recorded in ``result.evaluations``; the same arguments give the
    same result, whatever ``workers`` and ``executor``. ``budget`` and ``seed`` default to the
    spec's own. ``episode_seed`` (default: ``seed``) seeds every rollout's ``reset``: the world the
    search runs in (terrain, wind phase); give it to search the same world with a different
    search seed. ``progress(done, budget, lowest)`` is called after every search rollout with the
    lowest robustness seen so far. Rollouts run in ``workers`` processes (1: this one), or on
    ``executor``; BO proposes ``batch`` points at a time (part of the search: it changes the
    points, the workers do not). An :class:`EnvironmentFault` (the environment raised or returned
    NaN) ends the search: it is kept as ``result.fault`` with every rollout before it; the
    failures found before it are kept but not shrunk. ``certify``: after a search that finds
    nothing, certify that the failure rate under the spec's uncertainty model is below this rate
    at ``confidence`` (:mod:`.certify`); a failing certification rollout is a counterexample, and
    ``result.certificate`` holds the claim.

    BLAS runs single-threaded in this process for the whole call: the search's matrices (a few
    hundred rows) gain nothing from threads, and threaded BLAS made a CartPole search 110 times
    slower when another process held the second core, and changed its results by rounding
    (docs/benchmarks.md, "BLAS threads").
    """
    if search not in SEARCHES:
        raise SpecError(spec.name, f"unknown search {search!r}; choose one of {sorted(SEARCHES)}")
    budget = spec.budget if budget is None else int(budget)
    seed = spec.seed if seed is None else int(seed)
    episode_seed = seed if episode_seed is None else int(episode_seed)
    with (
        threadpool_limits(limits=1, user_api="blas"),
        Rollouts(job_for(spec, policy), episode_seed, workers=workers, executor=executor) as rollouts,
    ):
        simulator, _ = rollouts.local()  # makes the environment and binds the policy, or fails here
        result = SpecResult(
            spec.name,
            search,
            seed,
            budget,
            simulator.horizon,
            spec.distinct_radius,
            episode_seed=episode_seed,
        )
        _search(spec, rollouts, result, search, batch, fixtures, progress, certify, confidence)
        result.worker_faults = rollouts.faults
    return result


def _search(
    spec: SafetySpec,
    rollouts: Rollouts,
    result: SpecResult,
    search: str,
    batch: int,
    fixtures: Mapping[str, Any] | None,
    progress: Callable[[int, int, float], None] | None,
    certify: float | None,
    confidence: float,
) -> None:
    """Run the search into ``result``, certify a clean one (when asked), then find saddle steps
    and shrink the most severe failure."""
    space = spec.space
    regions = FailureRegions(space.dim, spec.distinct_radius)
    budget = result.budget

    def run(xs: list[np.ndarray]) -> Iterator[tuple[Trajectory, dict[str, float]]]:
        for trajectory in rollouts.map(xs):
            yield trajectory, spec.robustness(trajectory, fixtures)

    search_started = time.perf_counter()
    lowest = float("inf")

    def evaluate(us: np.ndarray) -> list[dict[str, float]]:
        nonlocal lowest
        if result.fault is not None:  # the first fault ends the search (Hypothesis calls again to replay)
            raise result.fault
        xs = [space.from_unit(u) for u in us]
        outcomes = rollouts.map(xs)
        out = []
        for x in xs:
            started = time.perf_counter()
            try:
                trajectory = next(outcomes)
            except EnvironmentFault as fault:  # a finding: kept with every rollout before it
                fault.evaluation = len(result.evaluations) + 1
                result.fault = fault
                raise
            finally:
                result.timing["rollout_s"] += time.perf_counter() - started
            robustness = spec.robustness(trajectory, fixtures)
            evaluation = Evaluation(
                len(result.evaluations) + 1,
                trajectory.params,
                robustness,
                time.perf_counter() - search_started,
            )
            result.evaluations.append(evaluation)
            if evaluation.failed:
                regions.add(space.to_unit(x))
                failure = Counterexample(
                    trajectory.params, robustness, None, trajectory, None, evaluation.index
                )
                result.failures.append(failure)
            out.append(robustness)
            if progress is not None:
                lowest = min(lowest, evaluation.lowest)
                progress(len(result.evaluations), budget, lowest)
        return out

    searcher = SEARCHES[search](batch=batch) if search != "hypothesis" else SEARCHES[search]()
    try:
        searcher.run(evaluate, regions, budget, result.seed)
    except EnvironmentFault:  # recorded in result.fault by evaluate
        pass
    except KeyboardInterrupt:
        result.interrupted = True
        if result.failures:  # what was found before Ctrl-C, grouped (one GP fit per predicate)
            group_into_modes(result, spec.space, lambda c: c)
        raise SearchInterrupted(result) from None
    finally:
        total = time.perf_counter() - search_started
        result.timing.setdefault("rollout_s", 0.0)
        result.timing["search_s"] = max(0.0, total - result.timing["rollout_s"])

    if certify is not None and not result.failures and result.fault is None:
        from .certify import certify_search

        try:
            certify_search(spec, run, result, certify, confidence)
        except EnvironmentFault as fault:  # a finding, like one in the search
            result.fault = fault

    if result.failures:
        with_saddle = lambda c: dataclasses.replace(  # noqa: E731
            c, saddle_step=spec.saddle_step(c.trajectory, fixtures)
        )
        group_into_modes(result, spec.space, with_saddle)
        if result.fault is None:
            result.shrunk, result.shrink_tries, result.timing["shrink_s"] = _shrink(
                spec, result.most_severe, lambda x: next(run([x])), fixtures
            )
            represent_by(result, result.shrunk, result.most_severe.region)


def _shrink(spec, severe: Counterexample, run, fixtures) -> tuple[Counterexample, int, float]:
    started = time.perf_counter()
    space = spec.space
    predicate = min(severe.robustness, key=severe.robustness.get)
    trajectories: dict[bytes, Trajectory] = {}

    def still_fails(x: np.ndarray) -> tuple[bool, dict[str, float]]:
        trajectory, robustness = run(x)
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
    spec = spec_of(spec)
    x = spec.space.to_vector(params)
    if not spec.space.contains(x):
        raise SpecError(spec.name, f"params {dict(params)} lie outside the bounds")
    with Rollouts(job_for(spec, policy), spec.seed if seed is None else int(seed)) as rollouts:
        trajectory = next(rollouts.map([x]))
    return trajectory, spec.robustness(trajectory, fixtures)
