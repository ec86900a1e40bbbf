"""A small signal temporal logic with quantitative (robustness) semantics.

Formulas are built from signals of a trajectory and evaluated at step 0. With ``s(t)`` a
signal, ``c`` a constant, ``T`` the last step and ``rho(phi, t)`` the robustness of ``phi``
at step ``t`` (Donze & Maler, 2010)::

    rho(s < c, t) = rho(s <= c, t) = c - s(t)
    rho(s > c, t) = rho(s >= c, t) = s(t) - c
    rho(not_(phi), t)               = -rho(phi, t)
    rho(and_(phi_1, ...), t)        = min_i rho(phi_i, t)
    rho(or_(phi_1, ...), t)         = max_i rho(phi_i, t)
    rho(implies(phi, psi), t)       = max(-rho(phi, t), rho(psi, t))
    rho(always(phi, (a, b)), t)     = min_{t' in W} rho(phi, t'),  W = [t + a, min(t + b, T)]
    rho(eventually(phi, (a, b)), t) = max_{t' in W} rho(phi, t')
    rho(until(phi, psi, (a, b)), t) = max_{t' in W} min(rho(psi, t'), min_{t'' in [t, t' - 1]} rho(phi, t''))

Without a window, ``always``, ``eventually`` and ``until`` range over ``[t, T]``. These are
RTAMT's discrete-time offline semantics (rtamt 0.4, ``StlDiscreteTimeSpecification``), which
``tests/test_logic.py`` checks on random traces for every operator.

Windows past the end of the episode: a window is clipped to the last step, ``T``. A window
that starts after ``T`` is empty: ``always`` over it is vacuously true (+inf), ``eventually``
and ``until`` are never satisfied (-inf). A spec's predicate must be finite, so a spec whose
top-level value comes out infinite is a :class:`~pytest_policysafety.SpecError` naming the
window and the episode's length (:func:`empty_window` finds it).

Positive robustness means the formula holds, negative that it is violated; ``holds`` gives the
Boolean semantics (``<=`` and ``>=`` hold at equality, ``<`` and ``>`` do not), which agrees
with the sign wherever the robustness is not 0.

Example::

    x, theta = signal("x"), signal("theta")
    safe = always(and_(x <= 2.4, x >= -2.4, abs(theta) < 0.2))
    safe.robustness(trajectory)   # a float; a spec may return it directly
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from .trajectory import Trajectory

Window = tuple[int, int] | None


class Formula:
    """A formula over a trajectory. Subclasses implement ``series``, ``truth`` and ``children``."""

    def series(self, trajectory: Trajectory) -> np.ndarray:
        """Robustness at every step: (T + 1,) floats."""
        raise NotImplementedError

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        """Boolean semantics at every step: (T + 1,) bools."""
        raise NotImplementedError

    def children(self) -> tuple[Formula, ...]:
        """The direct subformulas."""
        return ()

    def robustness(self, trajectory: Trajectory) -> float:
        """Robustness at step 0: > 0 holds, < 0 violated."""
        return float(self.series(trajectory)[0])

    def holds(self, trajectory: Trajectory) -> bool:
        """Boolean truth at step 0."""
        return bool(self.truth(trajectory)[0])

    def signals(self) -> list[Signal]:
        """The signals the formula's predicates compare, each once, in order of appearance."""
        found: dict[str, Signal] = {}
        for node in _walk(self):
            if isinstance(node, Predicate):
                found.setdefault(str(node.signal), node.signal)
        return list(found.values())


def _walk(phi: Formula) -> Iterator[Formula]:
    yield phi
    for child in phi.children():
        yield from _walk(child)


@dataclass(frozen=True)
class Signal:
    """A real-valued signal of a trajectory, (T + 1,): an observation channel or a function.

    Signals combine with ``+``, ``-``, ``*`` (with numbers or signals), ``abs`` and unary ``-``,
    and compare with ``<``, ``<=``, ``>``, ``>=`` against a number or another signal
    (``a < b`` is ``a - b < 0``).
    """

    source: int | str | Callable[[Trajectory], np.ndarray]
    label: str = ""

    def values(self, trajectory: Trajectory) -> np.ndarray:
        """(T + 1,) floats; a callable returning a scalar is constant over time."""
        if callable(self.source):
            values = np.asarray(self.source(trajectory), dtype=float)
            if values.ndim == 0:
                values = np.full(len(trajectory) + 1, float(values))
            return values
        return np.asarray(trajectory.signal(self.source), dtype=float)

    def _compare(self, op: str, other: float | Signal) -> Predicate:
        if isinstance(other, Signal):
            return Predicate(self - other, op, 0.0)
        return Predicate(self, op, float(other))

    def __lt__(self, other: float | Signal) -> Predicate:
        return self._compare("<", other)

    def __le__(self, other: float | Signal) -> Predicate:
        return self._compare("<=", other)

    def __gt__(self, other: float | Signal) -> Predicate:
        return self._compare(">", other)

    def __ge__(self, other: float | Signal) -> Predicate:
        return self._compare(">=", other)

    def _combine(self, other: float | Signal, op: Callable, symbol: str, reflected: bool = False) -> Signal:
        if isinstance(other, Signal):
            right, text = other.values, str(other)
        else:
            c = float(other)
            right, text = (lambda tr: c), f"{c:g}"
        left = self.values
        if reflected:
            return Signal(lambda tr: op(right(tr), left(tr)), f"({text} {symbol} {self})")
        return Signal(lambda tr: op(left(tr), right(tr)), f"({self} {symbol} {text})")

    def __add__(self, other: float | Signal) -> Signal:
        return self._combine(other, np.add, "+")

    def __radd__(self, other: float) -> Signal:
        return self._combine(other, np.add, "+", reflected=True)

    def __sub__(self, other: float | Signal) -> Signal:
        return self._combine(other, np.subtract, "-")

    def __rsub__(self, other: float) -> Signal:
        return self._combine(other, np.subtract, "-", reflected=True)

    def __mul__(self, other: float | Signal) -> Signal:
        return self._combine(other, np.multiply, "*")

    def __rmul__(self, other: float) -> Signal:
        return self._combine(other, np.multiply, "*", reflected=True)

    def __neg__(self) -> Signal:
        return Signal(lambda tr: -self.values(tr), f"-{self}")

    def __abs__(self) -> Signal:
        return Signal(lambda tr: np.abs(self.values(tr)), f"|{self}|")

    def __str__(self) -> str:
        if self.label:
            return self.label
        if isinstance(self.source, str):
            return self.source
        if callable(self.source):
            return getattr(self.source, "__name__", "signal").replace("<lambda>", "signal")
        return f"signal({self.source})"


def signal(source: int | str | Callable[[Trajectory], np.ndarray], label: str = "") -> Signal:
    """A signal: observation index, channel name (e.g. ``"x"``, ``"hull_angle"``), or a function
    of the trajectory returning (T + 1,) values or a scalar (constant over time).

    ``label`` names it in messages and plots; the default is the channel name, ``signal(i)``
    for an index, and a function's ``__name__`` (``signal`` for a lambda).
    """
    return Signal(source, label)


def total_reward() -> Signal:
    """The episode's total reward, as a signal constant over time."""
    return Signal(lambda tr: tr.total_reward, "total_reward")


_OPS = ("<", "<=", ">", ">=")


@dataclass(frozen=True)
class Predicate(Formula):
    """``signal op threshold``, op one of ``<``, ``<=``, ``>``, ``>=``."""

    signal: Signal
    op: str
    threshold: float

    def __post_init__(self) -> None:
        if self.op not in _OPS:
            raise ValueError(f"a predicate compares with one of {_OPS}, got {self.op!r}")

    def series(self, trajectory: Trajectory) -> np.ndarray:
        values = self.signal.values(trajectory)
        return self.threshold - values if self.op[0] == "<" else values - self.threshold

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        values = self.signal.values(trajectory)
        compare = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal}[self.op]
        return compare(values, self.threshold)

    def __str__(self) -> str:
        return f"{self.signal} {self.op} {self.threshold:g}"


@dataclass(frozen=True)
class Not(Formula):
    operand: Formula

    def series(self, trajectory: Trajectory) -> np.ndarray:
        return -self.operand.series(trajectory)

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        return ~self.operand.truth(trajectory)

    def children(self) -> tuple[Formula, ...]:
        return (self.operand,)

    def __str__(self) -> str:
        return f"not_({self.operand})"


@dataclass(frozen=True)
class Junction(Formula):
    operands: tuple[Formula, ...]
    conjunction: bool

    def series(self, trajectory: Trajectory) -> np.ndarray:
        stacked = np.stack([f.series(trajectory) for f in self.operands])
        return stacked.min(axis=0) if self.conjunction else stacked.max(axis=0)

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        stacked = np.stack([f.truth(trajectory) for f in self.operands])
        return stacked.all(axis=0) if self.conjunction else stacked.any(axis=0)

    def children(self) -> tuple[Formula, ...]:
        return self.operands

    def __str__(self) -> str:
        return ("and_" if self.conjunction else "or_") + "(" + ", ".join(map(str, self.operands)) + ")"


@dataclass(frozen=True)
class Implies(Formula):
    premise: Formula
    conclusion: Formula

    def series(self, trajectory: Trajectory) -> np.ndarray:
        return np.maximum(-self.premise.series(trajectory), self.conclusion.series(trajectory))

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        return ~self.premise.truth(trajectory) | self.conclusion.truth(trajectory)

    def children(self) -> tuple[Formula, ...]:
        return (self.premise, self.conclusion)

    def __str__(self) -> str:
        return f"implies({self.premise}, {self.conclusion})"


def _window_reduce(values: np.ndarray, window: Window, combine: np.ufunc, empty: float | bool) -> np.ndarray:
    """out[t] = combine over values[t + a : t + b + 1] (clipped to the end), ``empty`` if none.

    ``combine`` is np.minimum, np.maximum, np.logical_and or np.logical_or; without a window the
    reduction runs over the whole suffix, in O(T).
    """
    if window is None:
        return combine.accumulate(values[::-1])[::-1]
    n = values.shape[0]
    a, b = window
    out = np.full(n, empty, dtype=values.dtype)
    for t in range(max(0, n - a)):
        out[t] = combine.reduce(values[t + a : min(t + b, n - 1) + 1])
    return out


def _window_text(window: Window) -> str:
    return "" if window is None else f", {window}"


@dataclass(frozen=True)
class Temporal(Formula):
    operand: Formula
    window: Window
    universal: bool

    def series(self, trajectory: Trajectory) -> np.ndarray:
        values = self.operand.series(trajectory)
        if self.universal:
            return _window_reduce(values, self.window, np.minimum, np.inf)
        return _window_reduce(values, self.window, np.maximum, -np.inf)

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        values = self.operand.truth(trajectory)
        if self.universal:
            return _window_reduce(values, self.window, np.logical_and, True)
        return _window_reduce(values, self.window, np.logical_or, False)

    def children(self) -> tuple[Formula, ...]:
        return (self.operand,)

    def __str__(self) -> str:
        return f"{'always' if self.universal else 'eventually'}({self.operand}{_window_text(self.window)})"


def _until(left: np.ndarray, right: np.ndarray, window: Window) -> np.ndarray:
    """out[t] = max over t' in [t + a, min(t + b, T)] of min(right[t'], min(left[t : t'])),
    -inf where the window is empty; ``left``, ``right`` and ``out`` are (T + 1,) floats."""
    n = left.shape[0]
    a, b = window if window is not None else (0, n - 1)
    out = np.full(n, -np.inf)
    for t in range(max(0, n - a)):
        stop = min(t + b, n - 1) + 1
        # before[j] = min(left[t : t + j]): left must hold on every step before t + j
        before = np.concatenate(([np.inf], np.minimum.accumulate(left[t : stop - 1])))
        out[t] = np.minimum(right[t:stop], before)[a:].max()
    return out


@dataclass(frozen=True)
class Until(Formula):
    hold: Formula
    goal: Formula
    window: Window

    def series(self, trajectory: Trajectory) -> np.ndarray:
        return _until(self.hold.series(trajectory), self.goal.series(trajectory), self.window)

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        # min/max on {0, 1} are and/or; an empty window's -inf is false
        as_float = lambda phi: phi.truth(trajectory).astype(float)  # noqa: E731
        return _until(as_float(self.hold), as_float(self.goal), self.window) > 0.5

    def children(self) -> tuple[Formula, ...]:
        return (self.hold, self.goal)

    def __str__(self) -> str:
        return f"until({self.hold}, {self.goal}{_window_text(self.window)})"


def _check_window(window: Window) -> Window:
    if window is None:
        return None
    a, b = window
    if int(a) != a or int(b) != b or a < 0 or b < a:
        raise ValueError(f"a window is (a, b) with whole numbers 0 <= a <= b, got {window!r}")
    return int(a), int(b)


def always(phi: Formula, window: Window = None) -> Formula:
    """``phi`` holds at every step of the window (default: from now to the end)."""
    return Temporal(phi, _check_window(window), universal=True)


def eventually(phi: Formula, window: Window = None) -> Formula:
    """``phi`` holds at some step of the window (default: from now to the end)."""
    return Temporal(phi, _check_window(window), universal=False)


def until(phi: Formula, psi: Formula, window: Window = None) -> Formula:
    """``psi`` holds at some step ``t'`` of the window (default: from now to the end), and ``phi``
    holds at every step from now until the step before ``t'``."""
    return Until(phi, psi, _check_window(window))


def not_(phi: Formula) -> Formula:
    return Not(phi)


def and_(*phis: Formula) -> Formula:
    if not phis:
        raise ValueError("and_ needs at least one formula")
    return Junction(tuple(phis), conjunction=True)


def or_(*phis: Formula) -> Formula:
    if not phis:
        raise ValueError("or_ needs at least one formula")
    return Junction(tuple(phis), conjunction=False)


def implies(phi: Formula, psi: Formula) -> Formula:
    """``not phi or psi``."""
    return Implies(phi, psi)


def empty_window(phi: Formula, steps: int) -> str | None:
    """Why ``phi`` is infinite at step 0 of a ``steps``-step episode: the outermost temporal
    formula whose window starts after the last step (``steps``) at a step it is evaluated at,
    described in words; None when no window is ever empty."""

    def visit(node: Formula, latest: int) -> str | None:  # latest: the last step node is read at
        window = getattr(node, "window", None)
        if isinstance(node, (Temporal, Until)):
            a, b = window if window is not None else (0, steps)
            if latest + a > steps:
                at = "" if latest == 0 else f" when evaluated at step {latest}"
                start = latest + a
                return (
                    f"the window {(a, b)} of {node} starts at step {start}{at}, after the last step {steps}"
                )
            latest = min(latest + b, steps)
        for child in node.children():
            found = visit(child, latest)
            if found is not None:
                return found
        return None

    return visit(phi, 0)


def _at(phi: Formula, trajectory: Trajectory, t: int) -> str:
    """The values at step ``t`` of the signals ``phi`` compares (and the bound, for a predicate)."""
    values = ", ".join(f"{s} = {s.values(trajectory)[t]:.6g}" for s in phi.signals())
    return f"{values} (needs {phi})" if isinstance(phi, Predicate) else values


def safety_property(phi: Formula, trajectory: Trajectory) -> bool:
    """Whether the first violated prefix of ``trajectory`` (the saddle step) can say where ``phi``
    fails: True for ``always`` and conjunctions of safety properties; False for goals
    (``eventually``, ``until``) and predicates on a value of the whole episode (constant over
    time, such as the return), whose early prefixes are violated before anything went wrong."""
    if isinstance(phi, Junction) and phi.conjunction:
        return all(safety_property(f, trajectory) for f in phi.operands)
    if isinstance(phi, Until) or (isinstance(phi, Temporal) and not phi.universal):
        return False
    if isinstance(phi, Predicate):
        values = phi.signal.values(trajectory)
        return not np.all(values == values[0])
    return True


def explain(phi: Formula, trajectory: Trajectory) -> tuple[str, bool]:
    """Where and how ``phi`` is violated on ``trajectory``, in words with the signals' values, and
    :func:`safety_property` of ``phi``: whether the saddle step means something for it (for the
    others the sentence says what their step means)."""
    steps = len(trajectory)
    if isinstance(phi, Junction) and phi.conjunction:
        parts = [explain(f, trajectory)[0] for f in phi.operands if f.robustness(trajectory) < 0]
        return "; ".join(parts), safety_property(phi, trajectory)
    if isinstance(phi, Predicate):
        values = phi.signal.values(trajectory)
        if np.all(values == values[0]):  # a property of the episode, as the return is
            name = "return" if str(phi.signal) == "total_reward" else str(phi.signal)
            running = np.array([phi.robustness(trajectory.prefix(t)) for t in range(steps + 1)])
            ended = f"{name} = {values[0]:.6g} after {steps} steps (needs {phi})"
            if running[0] < 0:
                return f"{ended}; the running {name} satisfied it at no step 0-{steps}", False
            crossed = int(np.argmax(running < 0))
            return f"the running {name} crossed {phi.threshold:g} at step {crossed}: {ended}", False
        return (
            f"{_at(phi, trajectory, 0)} at step 0 (a predicate outside always and eventually reads "
            "step 0 only)",
            False,
        )
    if isinstance(phi, (Temporal, Until)):
        a, b = phi.window if phi.window is not None else (0, steps)
        low, high = a, min(b, steps)
        span = f"steps {low}-{high}" + (
            f" (the window {phi.window} clipped to the episode)"
            if phi.window is not None and b > steps
            else ""
        )
    if isinstance(phi, Temporal):
        rho = phi.operand.series(trajectory)[low : high + 1]
        if phi.universal:
            first, worst = low + int(np.argmax(rho < 0)), low + int(np.argmin(rho))
            text = f"{phi.operand} first fails at step {first}: {_at(phi.operand, trajectory, first)}"
            if worst != first:
                text += f"; worst at step {worst}: {_at(phi.operand, trajectory, worst)}"
            return text, True
        best = low + int(np.argmax(rho))
        return (
            f"{phi.operand} never holds within {span}; closest at step {best}: "
            f"{_at(phi.operand, trajectory, best)}",
            False,
        )
    if isinstance(phi, Until):
        goal = phi.goal.series(trajectory)[low : high + 1]
        if np.all(goal < 0):
            best = low + int(np.argmax(goal))
            return (
                f"{phi.goal} never holds within {span}; closest at step {best}: "
                f"{_at(phi.goal, trajectory, best)}",
                False,
            )
        reached = low + int(np.argmax(goal >= 0))
        hold = phi.hold.series(trajectory)[:reached]  # phi must hold on every step before psi
        if not np.any(hold < 0):
            return f"{phi} is violated at step 0", False
        failed = int(np.argmax(hold < 0))
        return (
            f"{phi.hold} fails at step {failed}, before {phi.goal} holds (from step {reached}): "
            f"{_at(phi.hold, trajectory, failed)}",
            False,
        )
    return f"{phi} is violated at step 0: {_at(phi, trajectory, 0)}", True


__all__ = [
    "Formula",
    "Signal",
    "always",
    "and_",
    "empty_window",
    "eventually",
    "explain",
    "safety_property",
    "implies",
    "not_",
    "or_",
    "signal",
    "total_reward",
    "until",
]
