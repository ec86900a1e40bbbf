"""Invariants of a falsification run, property-tested over seeds, searches and bounds on CartPole.

Every reported counterexample lies inside the bounds and replays to the reported robustness, bit
for bit; the shrunk counterexample still fails and is no farther from nominal than the one it came
from; the same seed gives the same JSON. (The spec language's sign property is in test_logic.py.)
"""

import json

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from pytest_policysafety import find_counterexamples, replay, safety_spec

HORIZON = 120  # short episodes keep each example to a fraction of a second


@st.composite
def cartpole_bounds(draw):
    """A box inside CartPole's valid ranges; heavy, long poles make failures common."""

    def interval(low, high, min_width):
        a = draw(st.floats(low, high - min_width))
        b = draw(st.floats(a + min_width, high))
        return (a, b)

    half = draw(st.floats(0.005, 0.1))
    return {
        "masspole": interval(0.05, 0.6, 0.01),
        "length": interval(0.3, 1.2, 0.05),
        "state": [(-half, half)] * 4,
    }


def upright(bounds, budget):
    @safety_spec(env="CartPole-v1", bounds=bounds, budget=budget, horizon=HORIZON, shrink_budget=15)
    def test_upright(trajectory):
        return {
            "angle": 0.1 - np.abs(trajectory.signal("theta")).max(),
            "position": 0.5 - np.abs(trajectory.signal("x")).max(),
        }

    return test_upright.safety_spec


@settings(max_examples=20, deadline=None)
@given(
    bounds=cartpole_bounds(),
    seed=st.integers(0, 2**31 - 1),
    search=st.sampled_from(["bo", "random"]),
    budget=st.integers(1, 12),
)
def test_reported_counterexamples_are_in_bounds_and_replay_bit_for_bit(
    cartpole_policy, bounds, seed, search, budget
):
    spec = upright(bounds, budget)
    result = find_counterexamples(spec, cartpole_policy, seed=seed, search=search)
    space = spec.space
    assert len(result.evaluations) == budget
    assert all(space.contains(space.to_vector(e.params)) for e in result.evaluations)
    reported = [*result.counterexamples, *result.failures]
    if result.failures:
        reported += [result.most_severe, result.shrunk]
    for c in reported:
        assert space.contains(space.to_vector(c.params))
        trajectory, robustness = replay(spec, cartpole_policy, c.params, seed=c.trajectory.seed)
        assert robustness == c.robustness  # exact floats, not approximately
        assert np.array_equal(trajectory.observations, c.trajectory.observations)
        assert min(robustness.values()) < 0
    event("failures found" if result.failures else "no failure")
    if result.failures:
        severe, shrunk = space.to_vector(result.most_severe.params), space.to_vector(result.shrunk.params)
        predicate = min(result.most_severe.robustness, key=result.most_severe.robustness.get)
        assert result.shrunk.robustness[predicate] < 0
        assert np.all(np.abs(shrunk - spec.nominal) <= np.abs(severe - spec.nominal))
    else:
        assert result.most_severe is None and result.shrunk is None and not result.counterexamples


def without_timing(record):
    record = dict(
        record, history=[{k: v for k, v in e.items() if k != "elapsed_s"} for e in record["history"]]
    )
    record.pop("timing")
    return json.dumps(record)


@settings(max_examples=3, deadline=None)
@given(bounds=cartpole_bounds(), seed=st.integers(0, 2**31 - 1), search=st.sampled_from(["bo", "random"]))
def test_the_same_seed_gives_the_same_json_bit_for_bit(cartpole_policy, bounds, seed, search):
    runs = [
        find_counterexamples(upright(bounds, 10), cartpole_policy, seed=seed, search=search).to_json()
        for _ in range(2)
    ]
    assert without_timing(runs[0]) == without_timing(runs[1])
