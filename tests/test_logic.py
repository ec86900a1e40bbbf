"""The spec language: quantitative semantics checked against Boolean truth on random traces."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pytest_policysafety.logic import (
    always,
    and_,
    empty_window,
    eventually,
    implies,
    not_,
    or_,
    signal,
    total_reward,
    until,
)
from pytest_policysafety.trajectory import Trajectory


def trace(values_a, values_b):
    observations = np.stack([values_a, values_b], axis=1)
    steps = len(values_a) - 1
    return Trajectory(
        observations, np.zeros(steps), np.ones(steps), {}, False, True, channels={"a": 0, "b": 1}
    )


floats = st.floats(-10, 10, allow_nan=False, width=32)
traces = (
    st.integers(1, 30)
    .flatmap(
        lambda n: st.tuples(
            st.lists(floats, min_size=n, max_size=n), st.lists(floats, min_size=n, max_size=n)
        )
    )
    .map(lambda ab: trace(np.array(ab[0]), np.array(ab[1])))
)
thresholds = st.floats(-10, 10, allow_nan=False)
windows = st.one_of(
    st.none(), st.tuples(st.integers(0, 5), st.integers(0, 10)).map(lambda w: (w[0], w[0] + w[1]))
)


@st.composite
def formulas(draw, depth=3):
    a, b = signal("a"), signal("b")
    atom = draw(st.sampled_from([a, b, abs(a), -b, a + b, 2 * b - a]))
    op = draw(st.sampled_from(["<", "<=", ">", ">="]))
    c = draw(thresholds)
    predicate = {"<": atom < c, "<=": atom <= c, ">": atom > c, ">=": atom >= c}[op]
    if depth == 0 or draw(st.integers(0, 3)) == 0:
        return predicate
    kind = draw(st.sampled_from(["not", "and", "or", "implies", "always", "eventually", "until"]))
    sub = lambda: draw(formulas(depth=depth - 1))  # noqa: E731
    if kind == "not":
        return not_(sub())
    if kind == "and":
        return and_(sub(), sub())
    if kind == "or":
        return or_(sub(), sub())
    if kind == "implies":
        return implies(sub(), sub())
    window = draw(windows)
    if kind == "until":
        return until(sub(), sub(), window)
    return always(sub(), window) if kind == "always" else eventually(sub(), window)


@settings(max_examples=500, deadline=None)
@given(formulas(), traces)
def test_the_sign_of_the_robustness_agrees_with_the_boolean_truth(phi, trajectory):
    rho = phi.series(trajectory)
    truth = phi.truth(trajectory)
    assert rho.shape == truth.shape == (len(trajectory) + 1,)
    assert np.all(truth[rho > 0]) and not np.any(truth[rho < 0])


@settings(max_examples=200, deadline=None)
@given(formulas(), formulas(), traces)
def test_not_negates_and_is_min_or_is_max(phi, psi, trajectory):
    assume(np.all(np.isfinite(phi.series(trajectory))) and np.all(np.isfinite(psi.series(trajectory))))
    assert not_(phi).robustness(trajectory) == -phi.robustness(trajectory)
    assert and_(phi, psi).robustness(trajectory) == min(
        phi.robustness(trajectory), psi.robustness(trajectory)
    )
    assert or_(phi, psi).robustness(trajectory) == max(phi.robustness(trajectory), psi.robustness(trajectory))
    assert implies(phi, psi).robustness(trajectory) == max(
        -phi.robustness(trajectory), psi.robustness(trajectory)
    )


@settings(max_examples=200, deadline=None)
@given(traces, thresholds, windows)
def test_always_and_eventually_are_min_and_max_over_the_window(trajectory, c, window):
    a = trajectory.signal("a").astype(float)
    n = len(a)
    lo, hi = window if window is not None else (0, n)
    view = a[lo : min(hi, n - 1) + 1]
    expected_always = (c - view).min() if view.size else np.inf
    expected_eventually = (view - c).max() if view.size else -np.inf
    assert always(signal("a") < c, window).robustness(trajectory) == pytest.approx(expected_always)
    assert eventually(signal("a") > c, window).robustness(trajectory) == pytest.approx(expected_eventually)


def test_a_known_trace():
    trajectory = trace(np.array([0.0, 1.0, 3.0, 1.0]), np.array([5.0, 5.0, 0.5, 5.0]))
    a, b = signal("a"), signal("b")
    assert always(a < 2).robustness(trajectory) == -1.0  # a reaches 3
    assert eventually(a > 2).robustness(trajectory) == 1.0
    assert always(a < 2, (0, 1)).robustness(trajectory) == 1.0  # only steps 0-1
    # when a is high, b must be high: at step 2, max(-(3 - 2), 0.5 - 2) = -1
    assert always(implies(a > 2, b > 2)).robustness(trajectory) == -1.0
    assert (total_reward() > 2).robustness(trajectory) == 1.0  # three rewards of 1


def test_a_spec_may_return_formulas_and_each_is_one_predicate(cartpole_policy):
    from pytest_policysafety import find_counterexamples, safety_spec

    @safety_spec(env="CartPole-v1", bounds={"length": (0.4, 0.75)}, budget=6)
    def test_formulas(trajectory):
        x, theta = signal("x"), signal("theta")
        return {"on_track": always(and_(x < 2.4, x > -2.4)), "upright": always(abs(theta) < 0.2)}

    result = find_counterexamples(test_formulas.safety_spec, cartpole_policy)
    assert set(result.evaluations[0].robustness) == {"on_track", "upright"}


def test_bad_windows_are_errors():
    with pytest.raises(ValueError, match="window"):
        always(signal("a") < 1, (3, 1))
    with pytest.raises(ValueError, match="window"):
        eventually(signal("a") < 1, (-1, 2))


def test_non_strict_comparisons_hold_at_equality_and_strict_ones_do_not():
    trajectory = trace(np.array([0.45, 0.5]), np.array([1.0, 1.0]))
    a = signal("a")
    assert (a >= 0.45).holds(trajectory) and (a <= 0.45).holds(trajectory)
    assert not (a > 0.45).holds(trajectory) and not (a < 0.45).holds(trajectory)
    assert (a >= 0.45).robustness(trajectory) == (a > 0.45).robustness(trajectory) == 0.0
    assert (signal(0) >= 0.4).robustness(trajectory) == pytest.approx(0.05)  # by index
    assert (0.4 <= a).robustness(trajectory) == pytest.approx(0.05)  # reflected: a >= 0.4
    assert (a < signal("b")).robustness(trajectory) == pytest.approx(0.55)  # b - a


def test_until_needs_the_goal_in_the_window_and_the_hold_on_every_step_before_it():
    # stay in the corridor (|a| < 1) until the pad (b > 2) is reached, at step 2
    trajectory = trace(np.array([0.0, 0.8, 0.5, 3.0]), np.array([0.0, 0.0, 2.5, 0.0]))
    a, b = signal("a"), signal("b")
    # min(b(2) - 2, 1 - |a(0)|, 1 - |a(1)|): the corridor at steps 0-1, the pad at step 2
    assert until(abs(a) < 1, b > 2).robustness(trajectory) == pytest.approx(0.2)
    assert until(abs(a) < 1, b > 2, (0, 1)).robustness(trajectory) == pytest.approx(-2.0)  # pad too late
    assert until(abs(a) < 0.6, b > 2).robustness(trajectory) == pytest.approx(-0.2)  # leaves at step 1
    assert until(abs(a) < 1, b > 2, (5, 9)).robustness(trajectory) == -np.inf  # an empty window


def test_a_window_past_the_end_is_clipped_and_one_that_starts_after_it_is_empty():
    trajectory = trace(np.array([0.0, 1.0, 3.0]), np.array([0.0, 0.0, 0.0]))  # steps 0-2
    a = signal("a")
    assert always(a < 2, (1, 100)).robustness(trajectory) == -1.0  # clipped to steps 1-2
    assert eventually(a > 2, (2, 100)).robustness(trajectory) == 1.0  # just step 2
    assert always(a < 2, (3, 100)).robustness(trajectory) == np.inf  # vacuously true
    assert eventually(a > 2, (3, 100)).robustness(trajectory) == -np.inf  # never satisfied
    assert empty_window(eventually(a > 2, (3, 100)), 2) == (
        "the window (3, 100) of eventually(a > 2, (3, 100)) starts at step 3, after the last step 2"
    )
    # an inner window that starts after the end at a later step of the outer one
    nested = always(eventually(a > 0, (1, 1)))
    assert nested.robustness(trajectory) == -np.inf
    assert empty_window(nested, 2) == (
        "the window (1, 1) of eventually(a > 0, (1, 1)) starts at step 3 when evaluated at step 2, "
        "after the last step 2"
    )
    assert empty_window(always(eventually(a > 0, (1, 1)), (0, 1)), 2) is None  # read only up to step 1


def test_explain_says_where_each_kind_of_formula_fails_with_the_signal_values():
    from pytest_policysafety.logic import explain

    trajectory = trace(np.array([0.0, 0.8, 0.5, 3.0]), np.array([0.0, 0.0, 2.5, 0.0]))
    a, b = signal("a"), signal("b")
    assert explain(always(a < 2), trajectory) == ("a < 2 first fails at step 3: a = 3 (needs a < 2)", True)
    assert explain(and_(always(a < 2), always(b < 9)), trajectory)[1] is True
    assert explain(and_(always(a < 2), eventually(b > 9)), trajectory)[1] is False
    assert explain(eventually(b > 3, (1, 9)), trajectory) == (
        "b > 3 never holds within steps 1-3 (the window (1, 9) clipped to the episode); closest at step 2: "
        "b = 2.5 (needs b > 3)",
        False,
    )
    assert explain(until(abs(a) < 0.6, b > 2), trajectory) == (
        "|a| < 0.6 fails at step 1, before b > 2 holds (from step 2): |a| = 0.8 (needs |a| < 0.6)",
        False,
    )
    assert explain(total_reward() < 2, trajectory) == (
        "the running return crossed 2 at step 3: return = 3 after 3 steps (needs total_reward < 2)",
        False,
    )
