"""The adapter base class: what an adapter knows of its parameters, and the hooks a rollout calls."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ..disturbances import GENERIC
from ..errors import SpecError
from ..space import ParameterSpace, Params


@dataclass(frozen=True)
class ParameterInfo:
    """What an adapter knows of one parameter.

    ``nominal`` is the environment's own value (a list for vector parameters); values must lie in
    the open interval ``valid``. ``varies``: a disturbance applied before every step, which may
    be a signal (its nominal value, no disturbance, applies to every control value).
    """

    nominal: float | tuple[float, ...]
    valid: tuple[float, float] = (-math.inf, math.inf)
    doc: str = ""
    varies: bool = False

    @property
    def size(self) -> int:
        return len(self.nominal) if isinstance(self.nominal, tuple) else 1


@dataclass
class EnvAdapter:
    """Base adapter: subclasses fill ``parameters`` and implement :meth:`apply`.

    ``channels`` names observation components for ``Trajectory.signal``.
    """

    parameters: dict[str, ParameterInfo] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)

    def check(self, spec_name: str, space: ParameterSpace, *, has_setup: bool) -> None:
        """Raise :class:`SpecError` for unknown names (without ``setup``), wrong vector sizes,
        signals for parameters set once per episode, or bounds outside a parameter's valid range.
        The generic disturbances (``action_offset``, ``observation_offset``) are checked against
        the environment's spaces when it is made."""
        varying = sorted([n for n, i in self.parameters.items() if i.varies] + list(GENERIC))
        for p in space.parameters:
            if p.name in GENERIC:
                continue
            info = self.parameters.get(p.name)
            if info is not None and p.is_signal and not info.varies:
                raise SpecError(
                    spec_name,
                    f"parameter {p.name!r} is set once per episode, at reset, so it cannot be a signal; "
                    f"the parameters that can vary during the episode are {varying}",
                )
            if info is None:
                if p.is_signal:
                    raise SpecError(
                        spec_name,
                        f"signal parameter {p.name!r} is not one this environment applies during the "
                        f"episode (setup= runs only at reset); the ones it does are {varying}",
                    )
                if not has_setup:
                    once = sorted(n for n, i in self.parameters.items() if not i.varies)
                    raise SpecError(
                        spec_name,
                        f"unknown parameter {p.name!r} for this environment; valid names are {once} "
                        f"(or pass setup=... to apply others yourself), and disturbances during the "
                        f"episode {varying}",
                    )
                continue
            one_signal = info.varies and info.size == 1 and not p.vector  # a constant, or one signal
            if not one_signal and (info.size != p.size or (info.size > 1) != p.vector):
                shape = f"a list of {info.size} (low, high) pairs" if info.size > 1 else "(low, high)"
                raise SpecError(spec_name, f"parameter {p.name!r} takes {shape}")
            lo, hi = info.valid
            if min(p.low) <= lo or max(p.high) >= hi:
                raise SpecError(
                    spec_name,
                    f"bounds of {p.name!r} ({min(p.low)}, {max(p.high)}) leave its valid range ({lo}, {hi})",
                )

    def nominal(self, space: ParameterSpace) -> dict[str, float | list[float]]:
        """Nominal values for the names this adapter knows, shaped like the bounds."""
        out: dict[str, float | list[float]] = {}
        for p in space.parameters:
            info = self.parameters.get(p.name)
            if info is not None:
                nominal = info.nominal
                if p.is_signal and not isinstance(nominal, tuple):
                    out[p.name] = space.broadcast(p.name, nominal)  # type: ignore[assignment]
                else:
                    out[p.name] = list(nominal) if isinstance(nominal, tuple) else float(nominal)
        return out

    def prepare(self, env: gym.Env, params: Params) -> None:
        """Write the parameters that ``reset`` itself reads (a Box2D world's gravity, say) before
        it runs; like :meth:`apply`, every such parameter is written every time."""

    def apply(self, env: gym.Env, params: Params) -> np.ndarray | None:
        """Write the known ``params`` into ``env`` right after ``reset``.

        Every parameter this adapter knows is written on every reset (its nominal value when
        ``params`` lacks it), so nothing carries over between episodes of a reused environment.
        Returns the new initial observation when the state changed, else None.
        """
        raise NotImplementedError

    def disturb(
        self, env: gym.Env, schedules: Mapping[str, Sequence[float]]
    ) -> Callable[[int, Any], Any] | None:
        """Prepare this episode's disturbances, right after reset and :meth:`apply`.

        ``schedules``: each ``varies`` parameter the spec names -> its value before step t, for
        t = 0 .. H - 1. Returns ``before(t, action) -> action``, which the rollout calls before
        step t (after any ``action_offset``) to apply the disturbances to the physics and give
        the action ``env.step`` takes; or None. Only called when the spec names such a parameter.
        """
        return None

    def extras(self, env: gym.Env) -> dict[str, float]:
        """Values recorded after reset and after every step besides the observation (for
        ``Trajectory.extras``); none by default."""
        return {}
