"""Shrinking guarantees, on analytic failure regions (property-based) and on CartPole."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_policysafety.shrink import shrink

LOW, HIGH = np.zeros(3), np.array([1.0, 10.0, 0.2])


def box_failure(centre, half_width):
    """Fails inside an axis-aligned box around ``centre``; robustness is the signed distance."""

    def still_fails(x):
        margin = float(np.max(np.abs(x - centre) - half_width))
        return margin < 0, {"margin": margin}

    return still_fails


unit3 = st.lists(st.floats(0, 1), min_size=3, max_size=3).map(np.array)


@settings(max_examples=200, deadline=None)
@given(unit3, unit3, unit3, st.floats(0.02, 0.5), st.integers(0, 80))
def test_shrunk_point_is_in_bounds_still_fails_and_is_no_farther_from_nominal(a, b, c, width, budget):
    centre = LOW + a * (HIGH - LOW)
    half = width * (HIGH - LOW)
    start = np.clip(centre + (b - 0.5) * half, LOW, HIGH)  # inside the failing box
    nominal = LOW + c * (HIGH - LOW)
    still_fails = box_failure(centre, half)
    assert still_fails(start)[0]
    calls = []
    counting = lambda x: calls.append(1) or still_fails(x)  # noqa: E731
    result = shrink(counting, start, still_fails(start)[1], nominal, LOW, HIGH, budget)
    assert len(calls) == result.tries <= budget
    assert np.all(result.x >= LOW) and np.all(result.x <= HIGH)
    assert still_fails(result.x)[0]
    assert np.all(np.abs(result.x - nominal) <= np.abs(start - nominal) + 1e-12)


def test_shrinking_reaches_nominal_where_a_parameter_does_not_matter_and_short_decimals_elsewhere():
    # Fails whenever x0 > 0.6137: x1 and x2 are irrelevant and go to nominal.
    still_fails = lambda x: (x[0] > 0.6137, {"m": 0.6137 - x[0]})  # noqa: E731
    start = np.array([0.93481, 7.3311, 0.1234])
    nominal = np.array([0.5, 5.0, 0.1])
    result = shrink(still_fails, start, {"m": -0.3}, nominal, LOW, HIGH, budget=100)
    assert result.x[1] == 5.0 and result.x[2] == 0.1
    assert 0.6137 < result.x[0] <= 0.62  # as close to the boundary as two decimals allow
    assert len(repr(float(result.x[0]))) <= 6


@settings(max_examples=100, deadline=None)
@given(unit3, unit3, st.floats(0.02, 0.5), st.integers(0, 80))
def test_no_candidate_is_rolled_out_twice(a, b, width, budget):
    centre = LOW + a * (HIGH - LOW)
    half = width * (HIGH - LOW)
    start = np.clip(centre + (b - 0.5) * half, LOW, HIGH)
    still_fails = box_failure(centre, half)
    seen = []
    recording = lambda x: seen.append(x.tobytes()) or still_fails(x)  # noqa: E731
    shrink(recording, start, still_fails(start)[1], np.zeros(3), LOW, HIGH, budget)
    assert len(seen) == len(set(seen))


def test_a_signal_whose_failure_needs_one_segment_shrinks_to_that_one():
    """25 control values of a push, of which only segment 7 matters: the others go to 0 and the
    budget left rounds the one that matters to a short decimal."""
    low, high = np.full(25, -8.0), np.full(25, 8.0)
    start = np.random.default_rng(0).uniform(-8.0, 8.0, 25)
    start[7] = 6.37
    still_fails = lambda x: (x[7] > 4.2, {"r": 4.2 - float(x[7])})  # noqa: E731
    result = shrink(still_fails, start, still_fails(start)[1], np.zeros(25), low, high, 100)
    assert result.x[7] == 4.3 and np.count_nonzero(result.x) == 1  # 4.3: the shortest decimal that fails
