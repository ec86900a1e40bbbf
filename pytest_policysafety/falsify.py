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
from .failure_log import FailureLog
from .known import KnownCounterexamples, replay_stored, result_from_replays
from .modes import group_into_modes, represent_by
from .policies import Policy
from .result import Counterexample, SpecResult
from .search import DEFAULT_BATCH, SEARCH_NAMES
from .search.bo import BayesianSearch, RandomSearch
from .search.hypothesis_search import HypothesisSearch
from .search.regions import FailureRegions
from .shrink import shrink
from .spec import SafetySpec, spec_of
from .store import CounterexampleStore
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
    """Ctrl-C (or SIGTERM, under the plugin) at any phase of a spec's run: ``result`` holds every
    rollout and failure found before it, and ``result.phase`` the phase it stopped in.

    A ``KeyboardInterrupt``, so pytest still stops the session; the plugin first keeps the
    partial result (JSON report, counterexample store).
    """

    __module__ = "pytest_policysafety"

    def __init__(self, result: SpecResult, reason: str = "") -> None:
        by = f" by {reason}" if reason else ""  # "SIGTERM"; plain Ctrl-C gives no reason
        during = "" if result.phase == "search" else f" during {result.phase}"
        super().__init__(
            f"search of {result.spec!r} interrupted{by}{during} after {len(result.evaluations)} rollouts"
        )
        self.result = result
        self.reason = reason


def job_for(spec: SafetySpec, policy: Policy, timeout: float | None = None) -> RolloutJob:
    """The picklable description of ``spec``'s rollouts of ``policy``, for any worker;
    ``timeout``: seconds one rollout may take."""
    return RolloutJob(spec.settings, policy, timeout)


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
    batch: int = DEFAULT_BATCH,
    certify: float | None = None,
    confidence: float = 0.95,
    rollout_timeout: float | None = None,
    store: CounterexampleStore | None = None,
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
    points, the workers do not). ``certify``: after a search that finds nothing, certify that the
    failure rate under the spec's uncertainty model is below this rate at ``confidence``
    (:mod:`.certify`); a failing certification rollout is a counterexample, and
    ``result.certificate`` holds the claim. ``rollout_timeout``: seconds one rollout may take; a
    slower one is stopped and is an :class:`EnvironmentFault` (a
    :class:`~pytest_policysafety.errors.RolloutTimeout`).

    ``store``: a :class:`~.store.CounterexampleStore`; its entries are replayed first (phase
    ``"store replay"``, :mod:`.known`), each with its own episode seed, on the same rollouts as
    the search. When one still fails or faults, the result is the replays' (``result.stored``)
    and no search runs; otherwise the search runs, and what it found is recorded in the store
    (one entry per failure mode plus the shrunk and most severe, also after Ctrl-C).
    ``result.known`` says what the replay gave. The replays run on the search's own simulators:
    like the search, they rely on a rollout being a function of its params and seed alone (a
    ``setup`` must write everything it changes on every reset).

    Faults, one rule for every phase: an :class:`EnvironmentFault` (the environment raised,
    returned NaN or inf, overran the timeout, or killed its worker twice) is a finding about its
    params, recorded in ``result.faults`` with its phase, and nothing found before it is lost. In
    the search or certification it ends that phase and is ``result.fault``; the failures found
    before it are kept (with saddle steps) but not shrunk. In shrinking a faulting candidate
    counts as "does not fail there": the shrinker goes on, and its answer is the best failing
    point it saw. Ctrl-C at any phase raises :class:`SearchInterrupted` carrying the result so far
    (``interrupted`` set, ``phase`` the phase it stopped in, the shrunk counterexample the best
    one so far), after the worker processes are terminated.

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
    job = job_for(spec, policy, rollout_timeout)
    stopped: KeyboardInterrupt | None = None
    known = None
    with (
        threadpool_limits(limits=1, user_api="blas"),
        Rollouts(job, episode_seed, workers=workers, executor=executor) as rollouts,
    ):
        simulator, _ = rollouts.local()  # makes the environment and binds the policy, or fails here

        def new_result() -> SpecResult:
            return SpecResult(
                spec.name,
                search,
                seed,
                budget,
                simulator.horizon,
                spec.distinct_radius,
                episode_seed=episode_seed,
                batch=batch if search == "bo" else None,
            )

        result = new_result()
        try:
            if store is not None:
                known = KnownCounterexamples(store.path, store.shown_path)
                result.known, result.phase = known, "store replay"
                replay_stored(store, spec, rollouts, fixtures, known)
                if known.findings:  # the spec fails on what is known: no search
                    replays = new_result()  # built whole, then kept: Ctrl-C while building loses nothing
                    result_from_replays(known, spec, replays, fixtures)
                    replays.batch = None  # no search ran
                    result = replays
                    result.phase = "done"
            if not result.stored:
                result.phase = "search"
                _search(spec, rollouts, result, search, batch, fixtures, progress, certify, confidence)
        except KeyboardInterrupt as interrupt:
            rollouts.close(terminate=True)  # the workers stop now, without waiting for their rollouts
            stopped = interrupt
            if known is not None and result.phase == "store replay":  # the replays done before it
                known.interrupted = True
                result = new_result()
                result_from_replays(known, spec, result, fixtures)
            elif result.failures and not result.failure_modes:  # what was found before it, grouped
                group_into_modes(result, spec.space, lambda c: c)
            result.interrupted = True
        result.worker_faults = rollouts.faults
    if store is not None and known is not None:  # after the workers are gone, also on Ctrl-C
        store.record(known, result, spec)
    if stopped is not None:
        raise SearchInterrupted(result, str(stopped)) from None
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
    and shrink the most severe failure; ``result.phase`` names the phase running."""
    space = spec.space
    regions = FailureRegions(space.dim, spec.distinct_radius)
    log = FailureLog(result, space, regions)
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
        for _ in xs:
            started = time.perf_counter()
            try:
                trajectory = next(outcomes)
            except EnvironmentFault as fault:  # a finding: kept with every rollout before it
                result.record_fault(fault, "search", len(result.evaluations) + 1)
                raise
            finally:
                result.timing["rollout_s"] += time.perf_counter() - started
            robustness = spec.robustness(trajectory, fixtures)
            evaluation = log.rollout(trajectory, robustness, time.perf_counter() - search_started)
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
    finally:
        total = time.perf_counter() - search_started
        result.timing.setdefault("rollout_s", 0.0)
        result.timing["search_s"] = max(0.0, total - result.timing["rollout_s"])

    if certify is not None and not result.failures and result.fault is None:
        from .certify import certify_search

        result.phase = "certification"
        try:
            certify_search(spec, run, log, certify, confidence)
        except EnvironmentFault as fault:  # a finding, like one in the search
            result.record_fault(fault)

    if result.failures:
        result.phase = "saddle steps"
        group_into_modes(result, spec.space, lambda c: _with_saddle(spec, c, fixtures))
        if result.fault is None:  # after a fault, shrinking would run the faulty simulator again
            result.phase = "shrinking"
            _shrink(spec, result, lambda x: next(run([x])), fixtures)
            represent_by(result, result.shrunk, result.most_severe.region, spec.space)
    result.phase = "done"


def _with_saddle(spec: SafetySpec, c: Counterexample, fixtures: Mapping[str, Any] | None) -> Counterexample:
    return dataclasses.replace(c, saddle_step=spec.saddle_step(c.trajectory, fixtures))


def _shrink(spec: SafetySpec, result: SpecResult, run, fixtures) -> None:
    """Shrink ``result.most_severe`` into ``result.shrunk`` (with ``shrink_tries`` and
    ``timing["shrink_s"]``).

    A candidate whose rollout is an :class:`EnvironmentFault` is recorded in ``result.faults``
    (phase ``"shrinking"``) and counts as not failing, so shrinking goes on around it. On Ctrl-C
    ``result.shrunk`` is the best failing point found so far (saddle step not computed), or
    None when no candidate had failed yet; the interrupt propagates.
    """
    started = time.perf_counter()
    severe = result.most_severe
    assert severe is not None
    space = spec.space
    predicate = min(severe.robustness, key=severe.robustness.get)
    trajectories: dict[bytes, Trajectory] = {}
    best: list[Any] = []  # (x, robustness, trajectory) of the last failing candidate
    tries = 0

    seen: dict[bytes, tuple[bool, dict[str, float]]] = {}  # rollouts are deterministic: run each x once

    def still_fails(x: np.ndarray) -> tuple[bool, dict[str, float]]:
        nonlocal tries
        key = x.tobytes()
        if key in seen:
            return seen[key]
        tries += 1
        try:
            trajectory, robustness = run(x)
        except EnvironmentFault as fault:  # a finding about x; the shrinker looks elsewhere
            result.record_fault(fault, "shrinking", tries)
            seen[key] = (False, {})
            return seen[key]
        trajectories[key] = trajectory
        fails = robustness[predicate] < 0
        if fails:
            best[:] = [x.copy(), robustness, trajectory]
        seen[key] = (fails, robustness)
        return seen[key]

    def counterexample(x: np.ndarray, robustness: dict[str, float], trajectory, saddle) -> Counterexample:
        return Counterexample(space.to_params(x), robustness, saddle, trajectory, severe.region, None)

    start = space.to_vector(severe.params)
    try:
        shrunk = shrink(
            still_fails, start, severe.robustness, spec.nominal, space.low, space.high, spec.shrink_budget
        )
    except KeyboardInterrupt:
        if best:
            result.shrunk = counterexample(*best, None)
        result.shrink_tries = tries
        result.timing["shrink_s"] = time.perf_counter() - started
        raise
    trajectory = trajectories.get(shrunk.x.tobytes(), severe.trajectory)
    saddle = spec.saddle_step(trajectory, fixtures)
    result.shrunk = counterexample(shrunk.x, shrunk.robustness, trajectory, saddle)
    result.shrink_tries = tries
    result.timing["shrink_s"] = time.perf_counter() - started


def replay(
    spec: SafetySpec | Any,
    policy: Policy,
    params: Mapping[str, Any],
    seed: int | None = None,
    fixtures: Mapping[str, Any] | None = None,
    timeout: float | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    """Re-run one rollout of ``spec`` (a spec or a decorated test) under ``params``.

    Returns the trajectory and its robustness; with a reported counterexample's params and seed
    it reproduces that counterexample bit for bit (and a reported fault's, its
    :class:`EnvironmentFault`). ``timeout``: seconds the rollout may take.
    """
    spec = spec_of(spec)
    x = spec.space.to_vector(params)
    if not spec.space.contains(x):
        raise SpecError(spec.name, f"params {dict(params)} lie outside the bounds")
    with Rollouts(job_for(spec, policy, timeout), spec.seed if seed is None else int(seed)) as rollouts:
        trajectory = next(rollouts.map([x]))
    return trajectory, spec.robustness(trajectory, fixtures)
