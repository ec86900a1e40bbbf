"""Rollouts in worker processes and on executors: same results, worker deaths retried once."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np
import psutil
import pytest

from pytest_policysafety import EnvironmentFault, find_counterexamples, safety_spec
from pytest_policysafety.errors import RolloutTimeout
from pytest_policysafety.falsify import job_for
from pytest_policysafety.workers import Rollouts

BOUNDS = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "state": [(-0.05, 0.05)] * 4}


@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=24, shrink_budget=10, horizon=200)
def upright(trajectory):
    return {
        "angle": 0.1 - np.abs(trajectory.signal("theta")).max(),
        "position": 2.4 - np.abs(trajectory.signal("x")).max(),
    }


def comparable(result) -> str:
    """The result's JSON without wall-clock figures."""
    record = result.to_json()
    record.pop("timing")
    for entry in record["history"]:
        entry.pop("elapsed_s")
    return json.dumps(record, sort_keys=True)


@pytest.fixture(scope="module")
def serial(cartpole_policy):
    return find_counterexamples(upright.safety_spec, cartpole_policy, seed=3, workers=1)


def test_the_spec_fails_so_the_comparison_covers_counterexamples_and_shrinking(serial):
    assert serial.failures and serial.shrunk is not None and serial.shrink_tries > 0


@pytest.mark.parametrize("workers", [2, 3])
def test_worker_processes_give_the_serial_result_bit_for_bit(serial, cartpole_policy, workers):
    parallel = find_counterexamples(upright.safety_spec, cartpole_policy, seed=3, workers=workers)
    assert comparable(parallel) == comparable(serial)
    for a, b in zip(parallel.failures, serial.failures, strict=True):
        assert np.array_equal(a.trajectory.observations, b.trajectory.observations)
        assert np.array_equal(a.trajectory.actions, b.trajectory.actions)


def test_any_executor_gives_the_serial_result(serial, cartpole_policy):
    with ThreadPoolExecutor(2) as executor:
        threaded = find_counterexamples(upright.safety_spec, cartpole_policy, seed=3, executor=executor)
    assert comparable(threaded) == comparable(serial)


def test_a_dask_cluster_gives_the_serial_result(serial, cartpole_policy):
    distributed = pytest.importorskip("distributed")
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        on_dask = find_counterexamples(
            upright.safety_spec, cartpole_policy, seed=3, executor=client.get_executor()
        )
        ran_on = client.run(lambda: os.getpid())
    assert os.getpid() not in ran_on.values()  # the rollouts really left this process
    assert comparable(on_dask) == comparable(serial)


def test_the_batch_size_is_part_of_the_search_and_changes_it(serial, cartpole_policy):
    one_at_a_time = find_counterexamples(upright.safety_spec, cartpole_policy, seed=3, batch=1)
    assert len(one_at_a_time.evaluations) == len(serial.evaluations)
    design = 8  # the Sobol design is the same; the proposals after it differ
    assert [e.params for e in one_at_a_time.evaluations[:design]] == [
        e.params for e in serial.evaluations[:design]
    ]
    assert [e.params for e in one_at_a_time.evaluations] != [e.params for e in serial.evaluations]


class _DiesOnce(gym.Wrapper):
    """CartPole whose process dies (as under the OOM killer) in the first reset with a long pole."""

    def __init__(self, marker: Path, always: bool) -> None:
        super().__init__(gym.make("CartPole-v1"))
        self.marker = marker
        self.always = always

    def step(self, action):
        if self.env.unwrapped.length > 0.3 and (self.always or not self.marker.exists()):
            self.marker.touch()
            os._exit(9)
        return self.env.step(action)


def _dying_spec(marker: Path, always: bool):
    @safety_spec(
        env=lambda: _DiesOnce(marker, always),
        bounds={"length": (0.1, 0.5)},
        horizon=50,
    )
    def stays_up(trajectory):
        return 0.2 - np.abs(trajectory.observations[:, 2]).max()

    return stays_up.safety_spec


def test_a_worker_that_dies_is_replaced_and_its_rollout_retried_once(tmp_path, cartpole_policy):
    spec = _dying_spec(tmp_path / "died", always=False)
    points = [np.array([0.2]), np.array([0.45]), np.array([0.15])]
    with Rollouts(job_for(spec, cartpole_policy), 0, workers=2) as rollouts:
        trajectories = list(rollouts.map(points))
    assert (tmp_path / "died").exists()
    assert [t.params["length"] for t in trajectories] == [0.2, 0.45, 0.15]
    retried = [f for f in rollouts.faults if f["params"] == {"length": 0.45}]
    assert retried and retried[0]["retried"] == "ok" and "BrokenProcessPool" in retried[0]["error"]
    with Rollouts(job_for(spec, cartpole_policy), 0) as local:
        assert np.array_equal(next(local.map([points[1]])).observations, trajectories[1].observations)


def test_a_rollout_that_kills_its_worker_twice_is_an_environment_fault_with_its_params(
    tmp_path, cartpole_policy
):
    spec = _dying_spec(tmp_path / "died", always=True)
    with Rollouts(job_for(spec, cartpole_policy), 0, workers=2) as rollouts:
        results = rollouts.map([np.array([0.2]), np.array([0.45])])
        assert next(results).params == {"length": 0.2}
        with pytest.raises(EnvironmentFault, match=r"'length': 0\.45.*its worker process died twice") as info:
            next(results)
    assert info.value.params == {"length": 0.45} and info.value.step is None


def test_an_exception_in_a_worker_is_raised_here_with_a_traceback_into_the_users_code(cartpole_policy):
    def broken_setup(env, params):
        raise RuntimeError("the setup hook is broken")

    @safety_spec(env="CartPole-v1", bounds={"length": (0.1, 0.5)}, setup=broken_setup, horizon=10)
    def spec(trajectory):
        return 1.0

    with Rollouts(job_for(spec.safety_spec, cartpole_policy), 0, workers=2) as rollouts:
        with pytest.raises(RuntimeError, match="the setup hook is broken") as raised:
            list(rollouts.map([np.array([0.2])]))
    assert "broken_setup" in [entry.name for entry in raised.traceback]  # rerun here, so real frames


PLUGIN_SPECS = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25), "length": (0.4, 0.75)},
             budget=16, shrink_budget=8, horizon=200)
def test_upright(trajectory):
    return 0.1 - np.abs(trajectory.signal("theta")).max()
"""

DASK_CONFTEST = """
import pytest

@pytest.fixture(scope="session")
def safety_executor():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            yield client.get_executor()
"""


def _report(pytester, policy, path, *args):
    result = pytester.runpytest(f"--policy={policy}", f"--safety-report={path}", "--safety-store=none", *args)
    result.assert_outcomes(failed=1)
    report = json.loads(path.read_text())
    for spec in report["specs"]:
        spec.pop("timing")
        for entry in spec["history"]:
            entry.pop("elapsed_s")
    return report


def test_safety_workers_and_a_dask_executor_fixture_give_the_same_report(
    pytester, cartpole_policy_path, tmp_path
):
    pytest.importorskip("distributed")
    pytester.makepyfile(test_specs=PLUGIN_SPECS)
    serial = _report(pytester, cartpole_policy_path, tmp_path / "serial.json", "--safety-workers=1")
    pool = _report(pytester, cartpole_policy_path, tmp_path / "pool.json", "--safety-workers=2")
    pytester.makeconftest(DASK_CONFTEST)  # the recipe of docs/scaling.md
    dask = _report(pytester, cartpole_policy_path, tmp_path / "dask.json")
    assert serial["specs"][0]["failing_evaluations"] > 0
    assert serial == pool == dask


def test_an_environment_fault_in_a_worker_is_the_same_finding_as_in_process(cartpole_policy):
    def nan_setup(env, params):
        if params["length"] > 0.3:
            env.unwrapped.state = np.array([np.nan, 0.0, 0.0, 0.0])
            return np.array([np.nan, 0.0, 0.0, 0.0], dtype=np.float32)
        return None

    @safety_spec(env="CartPole-v1", bounds={"length": (0.1, 0.5)}, setup=nan_setup, horizon=20, budget=12)
    def spec(trajectory):
        return 1.0

    results = [
        find_counterexamples(spec.safety_spec, cartpole_policy, workers=w, search="random") for w in (1, 2)
    ]
    faults = [r.fault for r in results]
    assert all(f is not None for f in faults)
    assert faults[0].to_json() == faults[1].to_json()
    assert comparable(results[0]) == comparable(results[1])


class _Slow(gym.Wrapper):
    """CartPole whose steps take ``delay`` seconds once the pole is longer than 0.3 (``hang``: the
    step never returns, like a C extension stuck in a loop)."""

    def __init__(self, delay: float, hang: bool = False) -> None:
        super().__init__(gym.make("CartPole-v1"))
        self.delay, self.hang = delay, hang

    def step(self, action):
        if self.env.unwrapped.length > 0.3:
            time.sleep(3600 if self.hang else self.delay)
        return self.env.step(action)


def _slow_spec(delay: float, hang: bool = False):
    @safety_spec(env=lambda: _Slow(delay, hang), bounds={"length": (0.1, 0.5)}, horizon=200)
    def stays_up(trajectory):
        return 0.2 - np.abs(trajectory.observations[:, 2]).max()

    return stays_up.safety_spec


def test_a_slow_rollout_in_process_is_stopped_between_steps_as_a_timeout_fault(cartpole_policy):
    job = job_for(_slow_spec(0.05), cartpole_policy, timeout=0.5)
    with Rollouts(job, 0) as rollouts:
        results = rollouts.map([np.array([0.2]), np.array([0.45]), np.array([0.15])])
        assert next(results).params == {"length": 0.2}
        with pytest.raises(RolloutTimeout) as info:
            next(results)
        fault = info.value
        assert isinstance(fault, EnvironmentFault) and fault.params == {"length": 0.45}
        assert fault.step is not None and 0 < fault.step < 200
        assert fault.problem == "the rollout ran longer than the rollout timeout of 0.5 s; stopped"
        assert next(rollouts.map([np.array([0.15])])).params == {"length": 0.15}  # the env is still usable


def _children() -> set[int]:
    return {child.pid for child in psutil.Process().children(recursive=True)}


def test_a_rollout_stuck_in_one_call_kills_and_replaces_its_worker(cartpole_policy):
    before = _children()
    job = job_for(_slow_spec(0.0, hang=True), cartpole_policy, timeout=1.0)
    with Rollouts(job, 0, workers=2) as rollouts:
        results = rollouts.map([np.array([0.2]), np.array([0.45])])
        assert next(results).params == {"length": 0.2}
        pool = _children() - before
        with pytest.raises(RolloutTimeout) as info:
            next(results)
        assert info.value.params == {"length": 0.45} and info.value.step is None
        assert "inside one call of the environment or policy; its worker process was killed and replaced" in (
            info.value.problem
        )
        assert not pool & _children()  # the stuck worker and its pool are gone
        assert [t.params for t in rollouts.map([np.array([0.15]), np.array([0.25])])] == [
            {"length": 0.15},
            {"length": 0.25},
        ]  # a fresh pool
    assert not (_children() - before)


def test_leaving_rollouts_on_an_exception_terminates_a_worker_stuck_in_a_rollout(cartpole_policy):
    before = _children()
    job = job_for(_slow_spec(0.0, hang=True), cartpole_policy)  # no timeout: it would never return
    with pytest.raises(RuntimeError, match="stop here"):
        with Rollouts(job, 0, workers=2) as rollouts:
            rollouts._submit(np.array([0.45]), 0)  # a rollout that never ends, running in a worker
            time.sleep(0.5)
            assert _children() - before
            raise RuntimeError("stop here")  # as Ctrl-C would, this exits without waiting for it
    assert not (_children() - before)
