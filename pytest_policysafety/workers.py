"""Rollouts of one spec: in this process, in worker processes, or on any ``Executor``.

Every rollout is a function of its parameters and reset seed alone (see
:class:`~pytest_policysafety.rollout.Simulator`), so where it runs never changes its result:
:meth:`Rollouts.map` returns the same trajectories, in the order asked, whatever the number of
workers or the executor. Whole episodes are the unit of work: stepping one environment from
another process costs more in traffic than the step itself.

With ``workers > 1`` the rollouts go to a pool of worker processes, started with ``fork`` where
the platform has it, so environments given as callables (lambdas in a test module) need no
pickling; each worker makes the environment once and reuses it. A worker that dies mid-rollout
(a crashing physics engine, the OOM killer) is replaced and its rollouts are retried once each;
:attr:`Rollouts.faults` says what happened. A rollout that overruns the job's ``timeout`` is
stopped by its own check between steps, or, stuck inside one call, by killing the pool (its
worker cannot be stopped otherwise); either way it comes back as a
:class:`~pytest_policysafety.errors.RolloutTimeout`. Leaving the context manager on an exception
(Ctrl-C, SIGTERM, a fault) terminates the workers instead of waiting for them, and workers die
with the process that started them (Linux), so none outlives the run. Any
``concurrent.futures.Executor`` can stand in for the pool (a Dask ``Client.get_executor()``,
say): then the job is pickled with every task, so the environment must be a gymnasium id or a
callable the executor's workers can unpickle.
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import EnvironmentFault, PolicyError, RolloutTimeout, SpecError
from .policies import Policy
from .rollout import Actor, EnvSettings, Simulator
from .space import ParameterSpace
from .trajectory import Trajectory


@dataclass(frozen=True)
class RolloutJob:
    """What a worker needs to roll out one spec's policy; ``token`` names it in worker caches."""

    settings: EnvSettings
    policy: Policy
    #: Seconds one rollout may take (None: no limit).
    timeout: float | None = None
    token: str = field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def spec_name(self) -> str:
        return self.settings.spec_name

    @property
    def space(self) -> ParameterSpace:
        return self.settings.space

    def bound(self) -> tuple[Simulator, Actor]:
        """A fresh simulator and the policy bound to its spaces (:class:`SpecError` on a mismatch)."""
        simulator = self.settings.simulator()
        env = simulator.env
        try:
            actor = self.policy.bind(env.observation_space, env.action_space)
        except PolicyError as exc:
            simulator.close()
            raise SpecError(self.spec_name, str(exc)) from exc
        return simulator, actor


@dataclass(frozen=True)
class _Raised:
    """An exception a rollout raised, carried back as a value so the batch's other results survive."""

    error: BaseException


# Per worker process (and thread): the simulators of the jobs seen last, by token.
_CACHE: OrderedDict[tuple[str, int], tuple[Simulator, Actor]] = OrderedDict()
_CACHE_SIZE = 4
_INSTALLED: dict[str, RolloutJob] = {}


def _simulator(job: RolloutJob) -> tuple[Simulator, Actor]:
    key = (job.token, threading.get_ident())
    if key in _CACHE:
        _CACHE.move_to_end(key)
    else:
        _CACHE[key] = job.bound()
        while len(_CACHE) > _CACHE_SIZE:
            _, (old, _) = _CACHE.popitem(last=False)
            old.close()
    return _CACHE[key]


def run_rollout(job: RolloutJob, x: np.ndarray, seed: int) -> Trajectory | _Raised:
    """One episode of ``job`` under parameter vector ``x`` (dim,) reset with ``seed``.

    The task an executor runs. An exception of the rollout comes back as a value.
    """
    try:
        simulator, actor = _simulator(job)
        trajectory = simulator.rollout(actor, job.space.to_params(x), seed, job.timeout)
        # channels may hold functions that do not pickle; the caller has the same ones
        return dataclasses.replace(trajectory, channels={})
    except Exception as exc:  # noqa: BLE001 - carried back to the caller, which re-raises it
        exc.add_note("raised in a worker process:\n" + traceback.format_exc().rstrip())
        return _Raised(exc)


def _install(job: RolloutJob, parent: int) -> None:
    """Pool initialiser: keep the job (sent once, not with every task). Ctrl-C is the parent's;
    SIGTERM (the parent's way to stop a worker) gets its default action back, since the parent's
    Python handler, inherited through fork, would wait for a hung call to return; and the
    worker dies with its parent (``PR_SET_PDEATHSIG``, Linux), so a parent killed outright
    (SIGKILL, xdist's teardown) leaves no worker behind."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # no prctl in this libc: the parent still terminates us
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    if "torch" in sys.modules:  # a forked child must not use the parent's OpenMP pool
        sys.modules["torch"].set_num_threads(1)
    _INSTALLED[job.token] = job


def _run_installed(token: str, x: np.ndarray, seed: int) -> Trajectory | _Raised:
    return run_rollout(_INSTALLED[token], x, seed)


def _context() -> multiprocessing.context.BaseContext:
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


class Rollouts:
    """Rollouts of one job with one reset seed; ``workers``: processes (1: this process).

    Guarantees: :meth:`map` yields one trajectory per point, in order, equal bit for bit to an
    in-process rollout of the same point; an exception raised by a rollout is re-raised when its
    turn comes, after the earlier points' results. Use as a context manager: the pool is shut
    down on exit, and terminated at once when the block exits on an exception.
    """

    def __init__(
        self, job: RolloutJob, seed: int, *, workers: int = 1, executor: Executor | None = None
    ) -> None:
        if workers < 1:
            raise SpecError(job.spec_name, f"workers must be at least 1, got {workers}")
        self.job = job
        self.seed = int(seed)
        self.workers = int(workers)
        self.executor = executor
        #: Worker deaths: one entry per rollout that was running in a worker that died.
        self.faults: list[dict[str, Any]] = []
        self._pool: ProcessPoolExecutor | None = None
        self._local: tuple[Simulator, Actor] | None = None

    @property
    def parallel(self) -> bool:
        return self.executor is not None or self.workers > 1

    def local(self) -> tuple[Simulator, Actor]:
        """This process's own simulator and actor (made on first use)."""
        if self._local is None:
            self._local = self.job.bound()
        return self._local

    def __enter__(self) -> Rollouts:
        return self

    def __exit__(self, exc_type: Any, *exc_info: Any) -> None:
        self.close(terminate=exc_type is not None)

    def close(self, terminate: bool = False) -> None:
        """Shut the pool down: wait for its workers, or with ``terminate`` stop them at once (an
        interrupted run must not wait on a rollout that may never end)."""
        if terminate:
            self._kill_pool()
        elif self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._local is not None:
            self._local[0].close()
            self._local = None

    def _submit(self, x: np.ndarray, seed: int) -> tuple[Future, Any]:
        """Submit one rollout; returns its future and the pool (or executor) that runs it."""
        if self.executor is not None:
            return self.executor.submit(run_rollout, self.job, x, seed), self.executor
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                self.workers, mp_context=_context(), initializer=_install, initargs=(self.job, os.getpid())
            )
        return self._pool.submit(_run_installed, self.job.token, x, seed), self._pool

    def _discard(self, pool: Any) -> None:
        """Forget ``pool`` if it is ours and broken, so the next submit starts a fresh one."""
        if pool is self._pool and self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def _kill_pool(self) -> None:
        """Terminate our pool's workers (SIGTERM, then SIGKILL after a second) without waiting for
        their rollouts, and forget the pool."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # The executor has no public handle on its processes; _processes is the one it keeps.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.join(timeout=1.0)
            if process.is_alive():
                process.kill()
                process.join(timeout=1.0)

    def _result(self, future: Future, pool: Any, x: np.ndarray, seed: int, since: float) -> Any:
        """The outcome of ``future``: a trajectory, a :class:`_Raised`, or the exception of a
        worker that died. With a timeout, a rollout that has run ``timeout`` seconds plus a grace
        (for its own check between steps to report first) without coming back is stuck inside
        one call: our pool is killed (the next submit starts a fresh one) and the rollout comes
        back as a :class:`RolloutTimeout` with no step. ``since``: when the previous point's
        outcome arrived; points run in order, so this one was running by then.
        """
        timeout = self.job.timeout
        try:
            if timeout is None:
                return future.result()
            return future.result(timeout=max(0.0, since + timeout * 1.1 + 2.0 - time.monotonic()))
        except FutureTimeout:
            stopped = "its worker process was killed and replaced"
            if pool is self._pool:
                self._kill_pool()
            else:  # another executor's task cannot be stopped from here
                future.cancel()
                stopped = "its task on the executor could not be stopped"
            params = self.job.space.to_params(x)
            return _Raised(
                RolloutTimeout(
                    self.job.spec_name,
                    params,
                    seed,
                    None,
                    f"the rollout ran longer than the rollout timeout of {timeout:g} s inside one "
                    f"call of the environment or policy; {stopped}",
                )
            )
        except Exception as exc:  # noqa: BLE001 - the worker died, not the rollout
            return exc

    def _retry(self, x: np.ndarray, seed: int, error: BaseException, pool: Any) -> Trajectory | _Raised:
        """Run ``x`` once more after its worker died; if it dies again, that is a finding about
        ``x`` (the environment crashes its process there): an :class:`EnvironmentFault`.

        From our own pool only a broken pool is a death (any other error, such as a result that
        does not pickle, is raised at once); from another executor any error of the task is.
        """
        params = self.job.space.to_params(x)
        if pool is self._pool and not isinstance(error, BrokenProcessPool):
            raise SpecError(
                self.job.spec_name,
                f"the rollout of params {params} (seed {seed}) could not come back from its "
                f"worker process: {type(error).__name__}: {error}",
            ) from error
        fault = {"params": params, "seed": seed, "error": f"{type(error).__name__}: {error}"}
        self.faults.append(fault)
        if isinstance(error, BrokenProcessPool):
            self._discard(pool)
        future, pool = self._submit(x, seed)
        outcome = self._result(future, pool, x, seed, time.monotonic())
        if isinstance(outcome, BaseException):  # the worker died again
            again = outcome
            fault["retried"] = "died again"
            if isinstance(again, BrokenProcessPool):
                self._discard(pool)
            raise EnvironmentFault(
                self.job.spec_name,
                params,
                seed,
                None,
                f"its worker process died twice running it ({type(again).__name__}: {again})",
            ) from again
        fault["retried"] = "ok"
        return outcome

    def _raise_here(self, x: np.ndarray, seed: int, raised: _Raised) -> None:
        """Re-raise a worker's exception, from a rerun in this process when the rerun raises too
        (rollouts are deterministic), so its traceback points into the user's code."""
        if isinstance(raised.error, RolloutTimeout):  # a rerun here could hang this process
            raise raised.error
        simulator, actor = self.local()
        try:
            simulator.rollout(actor, self.job.space.to_params(x), seed, self.job.timeout)
        except type(raised.error) as here:
            raise here from here.__cause__
        raise raised.error

    def map(self, points: Sequence[np.ndarray], seeds: Sequence[int] | None = None) -> Iterator[Trajectory]:
        """Trajectories of the parameter vectors ``points`` (each (dim,)), in order; each reset
        with its entry of ``seeds`` (default: every one with the seed these rollouts were made
        with), so stored counterexamples replay with their own episode seeds."""
        seeds = [self.seed] * len(points) if seeds is None else [int(s) for s in seeds]
        if len(seeds) != len(points):
            raise ValueError(f"{len(points)} points but {len(seeds)} seeds")
        if not self.parallel:
            simulator, actor = self.local()
            for x, seed in zip(points, seeds, strict=True):
                yield simulator.rollout(actor, self.job.space.to_params(x), seed, self.job.timeout)
            return
        xs = [np.asarray(x, dtype=float) for x in points]
        submitted = [self._submit(x, seed) for x, seed in zip(xs, seeds, strict=True)]
        try:
            outcomes: list[Trajectory | _Raised | BaseException] = []
            since = time.monotonic()
            for x, seed, (future, pool) in zip(xs, seeds, submitted, strict=True):
                outcomes.append(self._result(future, pool, x, seed, since))
                since = time.monotonic()
                if isinstance(outcomes[-1], _Raised) and isinstance(outcomes[-1].error, RolloutTimeout):
                    break  # raised in its turn, so the points after it are never asked for
            for x, seed, (_, pool), outcome in zip(xs, seeds, submitted, outcomes, strict=False):
                if isinstance(outcome, BaseException):
                    outcome = self._retry(x, seed, outcome, pool)
                if isinstance(outcome, _Raised):
                    self._raise_here(x, seed, outcome)
                yield dataclasses.replace(outcome, channels=self.local()[0].channels)
        finally:
            for future, _ in submitted:
                future.cancel()
