"""A small signal temporal logic with quantitative (robustness) semantics.

Formulas are built from signals of a trajectory and evaluated at step 0. With ``s(t)`` a
signal, ``c`` a constant, ``T`` the last step and ``rho(phi, t)`` the robustness of ``phi``
at step ``t`` (Donze & Maler, 2010)::

    rho(s < c, t)                = c - s(t)
    rho(s > c, t)                = s(t) - c
    rho(not_(phi), t)            = -rho(phi, t)
    rho(and_(phi_1, ...), t)     = min_i rho(phi_i, t)
    rho(or_(phi_1, ...), t)      = max_i rho(phi_i, t)
    rho(implies(phi, psi), t)    = max(-rho(phi, t), rho(psi, t))
    rho(always(phi, (a, b)), t)     = min_{t' in [t + a, min(t + b, T)]} rho(phi, t')
    rho(eventually(phi, (a, b)), t) = max_{t' in [t + a, min(t + b, T)]} rho(phi, t')

Without a window, ``always`` and ``eventually`` range over ``[t, T]``. A window that starts
after the end of the trajectory is empty: ``always`` is then vacuously true (+inf) and
``eventually`` false (-inf), which the spec reports as infinite robustness, so give windows
that fit the horizon. Positive robustness means the formula holds, negative that it is
violated; ``holds`` gives the Boolean semantics, which agrees with the sign wherever the
robustness is not 0.

Example::

    x, theta = signal("x"), signal("theta")
    safe = always(and_(x < 2.4, x > -2.4, theta < 0.2, theta > -0.2))
    safe.robustness(trajectory)   # a float; a spec may return it directly
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .trajectory import Trajectory

Window = tuple[int, int] | None


class Formula:
    """A formula over a trajectory. Subclasses implement ``series`` and ``truth``."""

    def series(self, trajectory: Trajectory) -> np.ndarray:
        """Robustness at every step: (T + 1,) floats."""
        raise NotImplementedError

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        """Boolean semantics at every step: (T + 1,) bools."""
        raise NotImplementedError

    def robustness(self, trajectory: Trajectory) -> float:
        """Robustness at step 0: > 0 holds, < 0 violated."""
        return float(self.series(trajectory)[0])

    def holds(self, trajectory: Trajectory) -> bool:
        """Boolean truth at step 0."""
        return bool(self.truth(trajectory)[0])


@dataclass(frozen=True)
class Signal:
    """A real-valued signal of a trajectory, (T + 1,): an observation channel or a function."""

    source: int | str | Callable[[Trajectory], np.ndarray]
    label: str = ""

    def values(self, trajectory: Trajectory) -> np.ndarray:
        if callable(self.source):
            values = np.asarray(self.source(trajectory), dtype=float)
            if values.ndim == 0:
                values = np.full(len(trajectory) + 1, float(values))
            return values
        return np.asarray(trajectory.signal(self.source), dtype=float)

    def __lt__(self, c: float) -> Predicate:  # type: ignore[override]
        return Predicate(self, "<", float(c))

    def __gt__(self, c: float) -> Predicate:  # type: ignore[override]
        return Predicate(self, ">", float(c))

    def __neg__(self) -> Signal:
        return Signal(lambda tr: -self.values(tr), f"-{self}")

    def __abs__(self) -> Signal:
        return Signal(lambda tr: np.abs(self.values(tr)), f"|{self}|")

    def __str__(self) -> str:
        return self.label or (str(self.source) if not callable(self.source) else "signal")


def signal(source: int | str | Callable[[Trajectory], np.ndarray]) -> Signal:
    """A signal: observation index, channel name (e.g. ``"x"``, ``"hull_angle"``), or a function
    of the trajectory returning (T + 1,) values or a scalar (constant over time)."""
    return Signal(source, source if isinstance(source, str) else "")


def total_reward() -> Signal:
    """The episode's total reward, as a signal constant over time."""
    return Signal(lambda tr: tr.total_reward, "total_reward")


@dataclass(frozen=True)
class Predicate(Formula):
    signal: Signal
    op: str
    threshold: float

    def series(self, trajectory: Trajectory) -> np.ndarray:
        values = self.signal.values(trajectory)
        return self.threshold - values if self.op == "<" else values - self.threshold

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        values = self.signal.values(trajectory)
        return values < self.threshold if self.op == "<" else values > self.threshold

    def __str__(self) -> str:
        return f"{self.signal} {self.op} {self.threshold:g}"


@dataclass(frozen=True)
class Not(Formula):
    operand: Formula

    def series(self, trajectory: Trajectory) -> np.ndarray:
        return -self.operand.series(trajectory)

    def truth(self, trajectory: Trajectory) -> np.ndarray:
        return ~self.operand.truth(trajectory)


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
    return or_(not_(phi), psi)


__all__ = [
    "Formula",
    "Signal",
    "always",
    "and_",
    "eventually",
    "implies",
    "not_",
    "or_",
    "signal",
    "total_reward",
]
