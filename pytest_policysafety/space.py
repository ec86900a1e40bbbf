"""The box of uncertain parameters a spec searches, and its map to the unit cube.

Search runs in the unit cube ``[0, 1]^d``; rollouts and reports use named parameters. A scalar
parameter takes one dimension, a vector parameter (``[(low, high), ...]``) one per component. A
disturbance signal (:func:`~pytest_policysafety.disturbances.piecewise_constant`,
:func:`~pytest_policysafety.disturbances.interpolated`) takes one dimension per control value
and its value is a list of them; a vector parameter's components may be signals too
(``"action_offset": [piecewise_constant((-0.1, 0.1), segments=4), (-0.2, 0.2)]``, value
``[[a0, a1, a2, a3], b]``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .disturbances import SignalBounds
from .errors import SpecError

ParamValue = float | list[float] | list[float | list[float]]
Params = dict[str, ParamValue]


@dataclass(frozen=True)
class Parameter:
    """One named parameter: ``size`` dimensions, ``vector`` if given as a list of components.

    ``signals`` has one entry per component (one for a non-vector parameter): its
    :class:`SignalBounds` when it is a disturbance signal (one dimension per control value,
    valued as a list), else None (one dimension, valued as a float).
    """

    name: str
    low: tuple[float, ...]
    high: tuple[float, ...]
    vector: bool
    signals: tuple[SignalBounds | None, ...] = (None,)

    @property
    def size(self) -> int:
        return len(self.low)

    @property
    def is_signal(self) -> bool:
        """Whether some component varies over the episode by control values."""
        return any(s is not None for s in self.signals)

    def component_sizes(self) -> list[int]:
        return [1 if s is None else int(s.count) for s in self.signals]


def _pair(spec_name: str, label: str, value: object) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise SpecError(spec_name, f"bounds for {label!r} must be a (low, high) pair, got {value!r}")
    try:
        low, high = float(value[0]), float(value[1])
    except (TypeError, ValueError):
        raise SpecError(spec_name, f"bounds for {label!r} must be numbers, got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise SpecError(spec_name, f"bounds for {label!r} must be finite, got ({low}, {high})")
    if low == high:  # a value held fixed: no dimension to search
        raise SpecError(
            spec_name,
            f"bounds for {label!r} need low < high, got ({low}, {high}): a value held fixed is not "
            "searched; set it in setup= instead (it runs after reset and the adapter)",
        )
    if not low < high:
        raise SpecError(spec_name, f"bounds for {label!r} need low < high, got ({low}, {high})")
    return low, high


class ParameterSpace:
    """Validated bounds of a spec.

    Guarantees: at least one dimension; every dimension has finite ``low < high``.
    ``low`` and ``high`` have shape ``(dim,)``, in declaration order of ``bounds``.
    """

    def __init__(self, spec_name: str, bounds: Mapping[str, object]) -> None:
        if not isinstance(bounds, Mapping) or not bounds:
            raise SpecError(spec_name, "bounds must be a non-empty mapping of name -> (low, high)")
        self.spec_name = spec_name
        params = []
        for name, value in bounds.items():
            if not isinstance(name, str) or not name.isidentifier():
                raise SpecError(spec_name, f"parameter name {name!r} must be an identifier")
            is_vector = (
                isinstance(value, Sequence)
                and not isinstance(value, (str, bytes))
                and len(value) > 0
                and all(
                    isinstance(v, SignalBounds)
                    or (isinstance(v, Sequence) and not isinstance(v, (str, bytes)))
                    for v in value
                )
            )
            components = list(value) if is_vector else [value]
            labels = [f"{name}[{i}]" for i in range(len(components))] if is_vector else [name]
            pairs, signals = [], []
            for label, component in zip(labels, components, strict=True):
                if isinstance(component, SignalBounds):
                    component.check(spec_name, label)
                    pairs += [_pair(spec_name, label, component.bounds)] * int(component.count)
                    signals.append(component)
                else:
                    pairs.append(_pair(spec_name, label, component))
                    signals.append(None)
            params.append(
                Parameter(
                    name, tuple(p[0] for p in pairs), tuple(p[1] for p in pairs), is_vector, tuple(signals)
                )
            )
        self.parameters: tuple[Parameter, ...] = tuple(params)
        self.low = np.array([v for p in params for v in p.low], dtype=float)
        self.high = np.array([v for p in params for v in p.high], dtype=float)

    @property
    def dim(self) -> int:
        return self.low.shape[0]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def has_signals(self) -> bool:
        return any(p.is_signal for p in self.parameters)

    def labels(self) -> list[str]:
        """One label per dimension: ``name``; ``name[i]`` for vector components and a signal's
        control values; ``name[i][k]`` for control value k of a vector's signal component i."""
        out = []
        for p in self.parameters:
            for i, s in enumerate(p.signals):
                base = f"{p.name}[{i}]" if p.vector else p.name
                out += [base] if s is None else [f"{base}[{k}]" for k in range(int(s.count))]
        return out

    def broadcast(self, name: str, value: float) -> ParamValue:
        """``value`` in the shape of parameter ``name`` (every component, every control value)."""
        p = next(q for q in self.parameters if q.name == name)
        parts: list[float | list[float]] = [
            float(value) if s is None else [float(value)] * int(s.count) for s in p.signals
        ]
        return parts if p.vector else parts[0]

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map points of the unit cube to the box: ``u`` (..., dim) -> (..., dim).

        The result lies in ``[low, high]`` exactly, rounding included: ``low + 1.0 * (high - low)``
        can exceed ``high`` by one ulp, so the sum is clipped to the box as well.
        """
        x = self.low + np.clip(u, 0.0, 1.0) * (self.high - self.low)
        return np.clip(x, self.low, self.high)

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`from_unit`: ``x`` (..., dim) -> (..., dim)."""
        return (np.asarray(x, dtype=float) - self.low) / (self.high - self.low)

    def contains(self, x: np.ndarray) -> bool:
        x = np.asarray(x, dtype=float)
        return bool(np.all(x >= self.low) and np.all(x <= self.high))

    def uniform(self, rng: np.random.Generator) -> Params:
        """Named parameters of one uniform draw of the box, ``dim`` numbers from ``rng``."""
        return self.to_params(self.from_unit(rng.random(self.dim)))

    def to_params(self, x: np.ndarray) -> Params:
        """Named parameters for a point ``x`` (dim,): floats, or lists for vector parameters."""
        out: Params = {}
        i = 0
        for p in self.parameters:
            parts: list[float | list[float]] = []
            for s, size in zip(p.signals, p.component_sizes(), strict=True):
                values = [float(v) for v in x[i : i + size]]
                parts.append(values[0] if s is None else values)
                i += size
            out[p.name] = parts if p.vector else parts[0]
        return out

    def to_vector(self, params: Mapping[str, object], *, what: str = "params") -> np.ndarray:
        """The point (dim,) for named ``params``; every bounds name must be present, no others."""
        missing = [n for n in self.names if n not in params]
        extra = [n for n in params if n not in self.names]
        if missing or extra:
            raise SpecError(
                self.spec_name,
                f"{what} must name exactly the bounds parameters {list(self.names)}; "
                f"missing {missing}, unknown {extra}",
            )
        values: list[float] = []
        for p in self.parameters:
            value = params[p.name]
            if p.vector:
                if not _is_list(value) or len(value) != len(p.signals):  # type: ignore[arg-type]
                    entries = "entries" if p.is_signal else "numbers"
                    raise SpecError(
                        self.spec_name, f"{what}[{p.name!r}] must be a list of {len(p.signals)} {entries}"
                    )
                parts = list(value)  # type: ignore[call-overload]
            else:
                parts = [value]
            for s, part in zip(p.signals, parts, strict=True):
                size = 1 if s is None else int(s.count)
                kind = "a number" if s is None else f"a list of {size} numbers"
                if p.vector and not p.is_signal:
                    kind = f"a list of {p.size} numbers"
                try:
                    if s is None:
                        floats = [float(part)]
                    elif _is_list(part) and len(part) == size:
                        floats = [float(v) for v in part]
                    else:
                        raise ValueError
                except (TypeError, ValueError):
                    raise SpecError(
                        self.spec_name, f"{what}[{p.name!r}] must be {kind}, got {value!r}"
                    ) from None
                values.extend(floats)
        return np.array(values, dtype=float)


def _is_list(value: object) -> bool:
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes))
