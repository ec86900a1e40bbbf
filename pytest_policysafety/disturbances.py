"""Disturbance signals: parameters that change during the episode, given by a few control values.

``bounds={"push": piecewise_constant((-5.0, 5.0), segments=S)}`` makes ``push`` S search
dimensions, each in ``[-5, 5]``; ``params["push"]`` is a list of S floats, and the value applied
before step ``t`` (0-based: the step from ``observations[t]`` to ``observations[t + 1]``) of an
episode of horizon ``H`` is:

* piecewise constant: ``values[min(t // (H // S), S - 1)]``: segment k covers steps
  ``[k * (H // S), (k + 1) * (H // S))``; when S does not divide H the last segment also takes
  the remaining ``H % S`` steps (H = 500, S = 3: segments of 166, 166 and 168 steps);
* :func:`interpolated`: K control values at the evenly spaced steps ``t_k = k (H - 1) / (K - 1)``,
  ``k = 0 .. K - 1``, interpolated between them, linearly or by PCHIP (SciPy's
  ``PchipInterpolator``: piecewise cubic, monotone between control values, no overshoot).

Either way every value applied lies in ``[min(values), max(values)]``, so inside the bounds.
Signals need the spec's ``horizon`` (their time axis), at least S steps (K for interpolation).

Besides the disturbances an adapter applies to its physics (CartPole's ``push``, ...), every
environment accepts :data:`GENERIC`: ``action_offset``, added to the policy's action before
``env.step`` (which clips it), and ``observation_offset``, added to the observation the policy
sees (the trajectory and the spec keep the true one). A constant bound ``(low, high)`` for any of
these names is a signal that never changes.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import SpecError

if TYPE_CHECKING:
    import gymnasium as gym

    from .adapters import EnvAdapter
    from .space import ParameterSpace, Params

#: Disturbances every environment accepts, with their nominal value (no disturbance).
GENERIC = {"action_offset": 0.0, "observation_offset": 0.0}
KINDS = ("piecewise_constant", "linear", "pchip")


@dataclass(frozen=True)
class SignalBounds:
    """Bounds of a disturbance signal: ``count`` control values, each in ``bounds``; ``kind`` is
    ``"piecewise_constant"``, ``"linear"`` or ``"pchip"``. Made by :func:`piecewise_constant`
    and :func:`interpolated`; checked (with the spec's and parameter's names) when the spec is."""

    bounds: Any
    count: Any
    kind: str

    def __repr__(self) -> str:
        if self.kind == "piecewise_constant":
            return f"piecewise_constant({self.bounds!r}, segments={self.count!r})"
        return f"interpolated({self.bounds!r}, control_points={self.count!r}, kind={self.kind!r})"

    @property
    def what(self) -> str:
        return "segments" if self.kind == "piecewise_constant" else "control points"

    def check(self, spec_name: str, label: str) -> None:
        """Raise :class:`SpecError` naming ``label`` for a kind or count this signal cannot have."""
        if self.kind not in KINDS:
            raise SpecError(
                spec_name, f"signal {label!r}: kind must be 'linear' or 'pchip', got {self.kind!r}"
            )
        least = 1 if self.kind == "piecewise_constant" else 2
        count = self.count
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < least:
            raise SpecError(
                spec_name, f"signal {label!r}: {self.what} must be an integer >= {least}, got {count!r}"
            )

    def check_horizon(self, spec_name: str, label: str, horizon: int | None) -> None:
        """Raise :class:`SpecError` unless ``horizon`` is given and has a step per control value."""
        if horizon is None:
            raise SpecError(
                spec_name, f"signal {label!r} needs the spec's horizon= (its time axis), which is not given"
            )
        if horizon < self.count:
            raise SpecError(
                spec_name,
                f"signal {label!r} has {self.count} {self.what}, more than the horizon's {horizon} steps",
            )

    def schedule(self, values: Sequence[float], horizon: int) -> np.ndarray:
        """The value before each step, (horizon,), from the ``count`` control ``values``."""
        values = np.asarray(values, dtype=float)
        steps = np.arange(horizon)
        if self.kind == "piecewise_constant":
            return values[np.minimum(steps // (horizon // self.count), self.count - 1)]
        knots = np.linspace(0.0, horizon - 1, self.count)
        if self.kind == "linear":
            return np.interp(steps, knots, values)
        from scipy.interpolate import PchipInterpolator

        return PchipInterpolator(knots, values)(steps)


def piecewise_constant(bounds: tuple[float, float], *, segments: int) -> SignalBounds:
    """A disturbance held constant over each of ``segments`` equal stretches of the horizon.

    ``bounds``: ``(low, high)`` for every segment's value. Example:
    ``bounds={"push": piecewise_constant((-5.0, 5.0), segments=10)}``.
    """
    return SignalBounds(bounds, segments, "piecewise_constant")


def interpolated(bounds: tuple[float, float], *, control_points: int, kind: str = "linear") -> SignalBounds:
    """A disturbance through ``control_points`` values at evenly spaced steps from 0 to H - 1,
    interpolated in between (``kind``: ``"linear"`` or ``"pchip"``).

    ``bounds``: ``(low, high)`` for every control value. Example:
    ``bounds={"wind": interpolated((-10.0, 10.0), control_points=6, kind="pchip")}``.
    """
    return SignalBounds(bounds, control_points, kind)


def _box_size(spec_name: str, name: str, space: gym.Space, what: str) -> int:
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise SpecError(
            spec_name, f"{name!r} needs a one-dimensional Box {what} space; this environment's is {space}"
        )
    return int(space.shape[0])


class DisturbancePlan:
    """The time-varying parameters of a spec in one environment, checked against it.

    :meth:`bind` turns one rollout's params into the actor and step function of that episode;
    a spec without time-varying parameters has no plan, so its rollouts pay nothing per step.
    """

    def __init__(
        self,
        spec_name: str,
        space: ParameterSpace,
        env: gym.Env,
        adapter: EnvAdapter | None,
        horizon: int,
    ) -> None:
        self.horizon = horizon
        varying = {n for n, info in (adapter.parameters.items() if adapter else ()) if info.varies}
        self.parameters = [p for p in space.parameters if p.name in varying or p.name in GENERIC]
        self.physics = [p.name for p in self.parameters if p.name not in GENERIC]
        self.adapter = adapter
        for p in self.parameters:
            if p.name in GENERIC:
                what = "action" if p.name == "action_offset" else "observation"
                size = _box_size(spec_name, p.name, getattr(env, f"{what}_space"), what)
                if len(p.signals) != size or (size > 1) != p.vector:
                    shape = f"a list of {size} entries" if size > 1 else "one (low, high) pair or signal"
                    raise SpecError(
                        spec_name,
                        f"{p.name!r} takes {shape} (one per {what} component; each a (low, high) pair "
                        "or a signal)",
                    )
        self._obs_dtype = getattr(env.observation_space, "dtype", None) or np.float32

    @staticmethod
    def needed(space: ParameterSpace, adapter: EnvAdapter | None) -> bool:
        """Whether ``space`` names a time-varying parameter (a disturbance, signal or constant)."""
        varying = {n for n, info in (adapter.parameters.items() if adapter else ()) if info.varies}
        return any(p.name in varying or p.name in GENERIC for p in space.parameters)

    def schedules(self, params: Params) -> dict[str, np.ndarray]:
        """name -> (H, components) values before each step, one column per component."""
        out = {}
        for p in self.parameters:
            value = params[p.name]
            parts = value if p.vector else [value]
            columns = [
                np.full(self.horizon, float(v)) if s is None else s.schedule(v, self.horizon)  # type: ignore[arg-type]
                for s, v in zip(p.signals, parts, strict=True)
            ]
            out[p.name] = np.stack(columns, axis=1)
        return out

    def bind(
        self, env: gym.Env, step: Callable[[Any], tuple], params: Params
    ) -> tuple[Callable[[np.ndarray], np.ndarray] | None, Callable[[Any], tuple], dict[str, np.ndarray]]:
        """``(view, step, recorded)`` for one episode that has just been reset under ``params``.

        ``step(action)`` applies the disturbances of the next step (``action_offset`` added to
        ``action``, then the adapter's physics) and steps the environment; ``view(obs)`` is what
        the policy sees of ``obs`` before the next step, ``obs + observation_offset`` (after the
        last step, the last offset), None without an observation offset. ``recorded``: label ->
        (H,) value before each step, by component (``push``, ``action_offset[1]``), for the
        trajectory.
        """
        schedules = self.schedules(params)
        recorded = {}
        for p in self.parameters:
            values = schedules[p.name]
            if p.vector:
                recorded.update({f"{p.name}[{i}]": values[:, i] for i in range(values.shape[1])})
            else:
                recorded[p.name] = values[:, 0]
        before = None
        if self.physics and self.adapter is not None:
            before = self.adapter.disturb(env, {n: schedules[n][:, 0].tolist() for n in self.physics})
        action_offset = schedules.get("action_offset")
        observation_offset = schedules.get("observation_offset")
        t = 0

        def disturbed_step(action: Any) -> tuple:
            nonlocal t
            if action_offset is not None:
                action = np.asarray(action) + action_offset[t]
            if before is not None:
                action = before(t, action)
            t += 1
            return step(action)

        view = None
        if observation_offset is not None:
            offsets = observation_offset.astype(self._obs_dtype)
            last = len(offsets) - 1

            def view(obs: np.ndarray) -> np.ndarray:
                return obs + offsets[min(t, last)]

        return view, disturbed_step, recorded


def check_signals(spec_name: str, space: ParameterSpace, horizon: int | None) -> None:
    """Raise :class:`SpecError` when a signal of ``space`` has no ``horizon`` or a shorter one."""
    for p in space.parameters:
        for i, s in enumerate(p.signals):
            if s is not None:
                s.check_horizon(spec_name, f"{p.name}[{i}]" if p.vector else p.name, horizon)


def nominal(space: ParameterSpace) -> Mapping[str, Any]:
    """Nominal values (no disturbance) of the generic disturbances ``space`` names, shaped like it."""
    return {p.name: space.broadcast(p.name, GENERIC[p.name]) for p in space.parameters if p.name in GENERIC}
