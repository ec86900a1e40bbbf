"""The falsifier end to end on CartPole with the committed PPO policy (real rollouts, real GPs)."""

import numpy as np
import pytest

from pytest_policysafety import find_counterexamples, replay, safety_spec

HEAVY_POLE = {
    "masspole": (0.05, 0.25),
    "length": (0.4, 0.75),
    "force_mag": (7.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}


@safety_spec(env="CartPole-v1", bounds=HEAVY_POLE, budget=40, shrink_budget=40)
def upright(trajectory):
    return {
        "angle": 0.2 - np.abs(trajectory.signal("theta")).max(),
        "position": 2.4 - np.abs(trajectory.signal("x")).max(),
    }


@pytest.fixture(scope="module", params=["bo", "random"])
def result(request, cartpole_policy):
    return find_counterexamples(upright.safety_spec, cartpole_policy, search=request.param, seed=1)


def test_budget_is_honoured_and_every_evaluation_recorded(result):
    assert len(result.evaluations) == 40
    assert [e.index for e in result.evaluations] == list(range(1, 41))
    assert all(set(e.robustness) == {"angle", "position"} for e in result.evaluations)
    assert len(result.failures) == sum(e.failed for e in result.evaluations)
    assert result.first_failure_at == next(e.index for e in result.evaluations if e.failed)


def test_the_heavy_pole_spec_really_fails_and_its_failures_fall_into_modes(result):
    assert result.failures, "the committed policy should tilt the pole past 0.2 rad somewhere"
    modes = result.failure_modes
    assert 1 <= len(modes) == len(result.counterexamples) <= len(result.failures)
    assert sum(m.count for m in modes) == len(result.failures)
    assert [m.count for m in modes] == sorted((m.count for m in modes), reverse=True)
    space = upright.safety_spec.space
    for i, mode in enumerate(modes):
        members = [c for c in result.failures if c.region == i]
        assert len(members) == mode.count
        low, high = space.to_vector(mode.lower), space.to_vector(mode.upper)
        assert all(np.all((low <= x) & (x <= high)) for x in (space.to_vector(c.params) for c in members))
        assert set(mode.predicates) == {k for c in members for k in c.violated}
        assert mode.representative is result.counterexamples[i]
    # the shrunk counterexample represents the mode of the most severe failure
    assert modes[result.most_severe.region].representative is result.shrunk


def test_every_counterexample_replays_bit_for_bit(result, cartpole_policy):
    for c in [*result.counterexamples, result.most_severe, result.shrunk]:
        trajectory, robustness = replay(upright, cartpole_policy, c.params, seed=c.trajectory.seed)
        assert np.array_equal(trajectory.observations, c.trajectory.observations)
        assert robustness == c.robustness
        assert min(robustness.values()) < 0


def test_saddle_step_is_the_first_violating_prefix(result):
    spec = upright.safety_spec
    for c in result.counterexamples:
        t = c.saddle_step
        assert t is not None
        assert min(spec.robustness(c.trajectory.prefix(t)).values()) < 0
        assert min(spec.robustness(c.trajectory.prefix(t - 1)).values()) >= 0


def test_shrunk_counterexample_is_in_bounds_fails_and_is_no_farther_from_nominal(result):
    spec = upright.safety_spec
    shrunk = spec.space.to_vector(result.shrunk.params)
    severe = spec.space.to_vector(result.most_severe.params)
    assert spec.space.contains(shrunk)
    assert np.all(np.abs(shrunk - spec.nominal) <= np.abs(severe - spec.nominal) + 1e-12)
    predicate = min(result.most_severe.robustness, key=result.most_severe.robustness.get)
    assert result.shrunk.robustness[predicate] < 0
    assert 0 < result.shrink_tries <= 40


def test_same_seed_same_counterexamples(result, cartpole_policy):
    again = find_counterexamples(upright.safety_spec, cartpole_policy, search=result.search, seed=1)
    assert [e.params for e in again.evaluations] == [e.params for e in result.evaluations]
    assert [e.robustness for e in again.evaluations] == [e.robustness for e in result.evaluations]
    assert again.shrunk.params == result.shrunk.params


def test_a_different_seed_searches_differently(result, cartpole_policy):
    other = find_counterexamples(upright.safety_spec, cartpole_policy, search=result.search, seed=2)
    assert [e.params for e in other.evaluations] != [e.params for e in result.evaluations]


def test_timing_separates_rollouts_search_grouping_and_shrinking(result):
    timing = result.timing
    assert set(timing) == {"rollout_s", "search_s", "modes_s", "shrink_s"}  # the spec fails
    assert timing["rollout_s"] > 0 and timing["search_s"] >= 0 and timing["shrink_s"] > 0
    assert timing["modes_s"] > 0
    elapsed = [e.elapsed_s for e in result.evaluations]
    assert elapsed == sorted(elapsed)


def test_hypothesis_search_records_at_most_the_budget(cartpole_policy):
    found = find_counterexamples(upright.safety_spec, cartpole_policy, search="hypothesis", budget=25, seed=0)
    assert 0 < len(found.evaluations) <= 25
    assert found.search == "hypothesis"
    again = find_counterexamples(upright.safety_spec, cartpole_policy, search="hypothesis", budget=25, seed=0)
    assert [e.params for e in again.evaluations] == [e.params for e in found.evaluations]


def test_the_search_runs_blas_single_threaded_whatever_the_caller_set(cartpole_policy):
    """Threaded BLAS changed a search's results by rounding and slowed it 4-110 times
    (docs/benchmarks.md): inside the search BLAS has one thread, so two settings give one result."""
    from threadpoolctl import threadpool_info, threadpool_limits

    seen = []

    @safety_spec(env="CartPole-v1", bounds=HEAVY_POLE, budget=24)
    def records_threads(trajectory):
        seen.append({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
        return 0.2 - np.abs(trajectory.signal("theta")).max()

    runs = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            runs.append(find_counterexamples(records_threads.safety_spec, cartpole_policy, seed=3))
            assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {threads}
    assert seen and all(s == {1} for s in seen)
    assert [e.robustness for e in runs[0].evaluations] == [e.robustness for e in runs[1].evaluations]
