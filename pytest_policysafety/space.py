"""The box of uncertain parameters a spec searches, and its map to the unit cube.

Search runs in the unit cube ``[0, 1]^d``; rollouts and reports use named parameters. A scalar
parameter takes one dimension, a vector parameter (``[(low, high), ...]``) one per component.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import SpecError

ParamValue = float | list[float]
Params = dict[str, ParamValue]


@dataclass(frozen=True)
class Parameter:
    """One named parameter: ``size`` dimensions, ``vector`` if given as a list of pairs."""

    name: str
    low: tuple[float, ...]
    high: tuple[float, ...]
    vector: bool

    @property
    def size(self) -> int:
        return len(self.low)


def _pair(spec_name: str, label: str, value: object) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise SpecError(spec_name, f"bounds for {label!r} must be a (low, high) pair, got {value!r}")
    try:
        low, high = float(value[0]), float(value[1])
    except (TypeError, ValueError):
        raise SpecError(spec_name, f"bounds for {label!r} must be numbers, got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise SpecError(spec_name, f"bounds for {label!r} must be finite, got ({low}, {high})")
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
                and all(isinstance(v, Sequence) and not isinstance(v, (str, bytes)) for v in value)
            )
            if is_vector:
                pairs = [_pair(spec_name, f"{name}[{i}]", v) for i, v in enumerate(value)]
            else:
                pairs = [_pair(spec_name, name, value)]
            params.append(Parameter(name, tuple(p[0] for p in pairs), tuple(p[1] for p in pairs), is_vector))
        self.parameters: tuple[Parameter, ...] = tuple(params)
        self.low = np.array([v for p in params for v in p.low], dtype=float)
        self.high = np.array([v for p in params for v in p.high], dtype=float)

    @property
    def dim(self) -> int:
        return self.low.shape[0]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def labels(self) -> list[str]:
        """One label per dimension: ``name`` or ``name[i]`` for vector components."""
        return [f"{p.name}[{i}]" if p.vector else p.name for p in self.parameters for i in range(p.size)]

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map points of the unit cube to the box: ``u`` (..., dim) -> (..., dim)."""
        return self.low + np.clip(u, 0.0, 1.0) * (self.high - self.low)

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`from_unit`: ``x`` (..., dim) -> (..., dim)."""
        return (np.asarray(x, dtype=float) - self.low) / (self.high - self.low)

    def contains(self, x: np.ndarray) -> bool:
        x = np.asarray(x, dtype=float)
        return bool(np.all(x >= self.low) and np.all(x <= self.high))

    def to_params(self, x: np.ndarray) -> Params:
        """Named parameters for a point ``x`` (dim,): floats, or lists for vector parameters."""
        out: Params = {}
        i = 0
        for p in self.parameters:
            values = [float(v) for v in x[i : i + p.size]]
            out[p.name] = values if p.vector else values[0]
            i += p.size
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
                if not isinstance(value, Sequence) or len(value) != p.size:
                    raise SpecError(self.spec_name, f"{what}[{p.name!r}] must be a list of {p.size} numbers")
            try:
                floats = [float(v) for v in value] if p.vector else [float(value)]  # type: ignore[arg-type, union-attr]
            except (TypeError, ValueError):
                kind = f"a list of {p.size} numbers" if p.vector else "a number"
                raise SpecError(self.spec_name, f"{what}[{p.name!r}] must be {kind}, got {value!r}") from None
            values.extend(floats)
        return np.array(values, dtype=float)
