"""The spec language's robustness equals RTAMT's discrete-time offline monitor, on every operator.

RTAMT (rtamt 0.4, a ``dev`` dependency) is an independent implementation of STL's quantitative
semantics. Each example draws a formula with its RTAMT text and a random trace, and checks that
our robustness at every step equals RTAMT's, including windows that reach past the end of the
trace (clipped) and ones that start after it (+inf for always, -inf for eventually and until).
"""

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_policysafety.logic import always, and_, eventually, implies, not_, or_, signal, until
from pytest_policysafety.trajectory import Trajectory

rtamt = pytest.importorskip("rtamt")


def trace(values_a, values_b):
    observations = np.stack([values_a, values_b], axis=1)
    steps = len(values_a) - 1
    return Trajectory(
        observations, np.zeros(steps), np.ones(steps), {}, False, True, channels={"a": 0, "b": 1}
    )


values = st.floats(-10, 10, allow_nan=False, width=32)
traces = st.integers(2, 16).flatmap(
    lambda n: st.tuples(st.lists(values, min_size=n, max_size=n), st.lists(values, min_size=n, max_size=n))
)
thresholds = st.integers(-40, 40).map(lambda k: k / 4)
windows = st.one_of(
    st.none(), st.tuples(st.integers(0, 18), st.integers(0, 6)).map(lambda w: (w[0], w[0] + w[1]))
)


def _window(window):
    return "" if window is None else f"[{window[0]}:{window[1]}]"


@st.composite
def atoms(draw):
    """(our signal, its RTAMT expression)."""
    a, b = signal("a"), signal("b")
    return draw(
        st.sampled_from(
            [
                (a, "a"),
                (b, "b"),
                (abs(a), "abs(a)"),
                (-b, "(0 - b)"),
                (a + b, "(a + b)"),
                (a - b, "(a - b)"),
                (2.0 * a, "(2.0 * a)"),
            ]
        )
    )


@st.composite
def formulas(draw, depth=3):
    """(our formula, the same formula in RTAMT's syntax)."""
    if depth == 0 or draw(st.integers(0, 3)) == 0:
        (s, text), c = draw(atoms()), draw(thresholds)
        op = draw(st.sampled_from(["<", "<=", ">", ">="]))
        if draw(st.booleans()):  # a comparison of two signals
            other, other_text = draw(atoms())
            phi = {"<": s < other, "<=": s <= other, ">": s > other, ">=": s >= other}[op]
            return phi, f"({text} - {other_text}) {op} 0.0"
        phi = {"<": s < c, "<=": s <= c, ">": s > c, ">=": s >= c}[op]
        return phi, f"{text} {op} {c!r}"
    kind = draw(st.sampled_from(["not", "and", "or", "implies", "always", "eventually", "until"]))
    (phi, p), (psi, q) = draw(formulas(depth=depth - 1)), draw(formulas(depth=depth - 1))
    window = draw(windows)
    return {
        "not": lambda: (not_(phi), f"not({p})"),
        "and": lambda: (and_(phi, psi), f"({p}) and ({q})"),
        "or": lambda: (or_(phi, psi), f"({p}) or ({q})"),
        "implies": lambda: (implies(phi, psi), f"({p}) implies ({q})"),
        "always": lambda: (always(phi, window), f"always{_window(window)}({p})"),
        "eventually": lambda: (eventually(phi, window), f"eventually{_window(window)}({p})"),
        "until": lambda: (until(phi, psi, window), f"({p}) until{_window(window)} ({q})"),
    }[kind]()


def rtamt_robustness(text, a, b):
    """RTAMT's robustness of ``text`` at every step of the trace (a, b)."""
    spec = rtamt.StlDiscreteTimeSpecification()
    spec.declare_var("a", "float")
    spec.declare_var("b", "float")
    spec.declare_var("out", "float")
    spec.spec = f"out = {text}"
    spec.parse()
    steps = list(range(len(a)))
    out = spec.evaluate({"time": steps, "a": [float(v) for v in a], "b": [float(v) for v in b]})
    assert [t for t, _ in out] == steps
    return np.array([v for _, v in out])


@settings(max_examples=400, deadline=None)
@given(formulas(), traces)
def test_robustness_equals_rtamt_at_every_step(drawn, ab):
    phi, text = drawn
    ours = phi.series(trace(np.array(ab[0]), np.array(ab[1])))
    np.testing.assert_array_equal(ours, rtamt_robustness(text, *ab), err_msg=f"{phi}\n{text}")


def test_every_operator_and_a_window_past_the_end_is_drawn():
    """The strategy reaches each operator and windows starting after a trace's end (traces have
    at most 16 steps), so the comparison above covers them."""
    texts = []
    settings(max_examples=300, deadline=None, database=None)(
        given(formulas())(lambda d: texts.append(d[1]))
    )()
    words = set(re.findall(r"[a-z]+|<=|>=", " ".join(texts)))
    assert words >= {"not", "and", "or", "implies", "always", "eventually", "until", "<=", ">="}
    starts = [int(m) for m in re.findall(r"\[(\d+):", " ".join(texts))]
    assert max(starts) >= 16
