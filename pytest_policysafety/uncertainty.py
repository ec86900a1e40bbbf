"""Uncertainty models: how likely each parameter value is, for certifying a failure rate.

The search treats the bounds as a box to explore; a certificate (``--safety-certify``) is a claim
about the failure rate under a *distribution* over that box. By default every dimension is
uniform over its bounds. A spec may give one parameter (or each component of a vector parameter)
its own distribution with ``uncertainty={"masspole": truncated_normal(0.1, 0.02)}``, or any
continuous ``scipy.stats`` frozen distribution (``scipy.stats.beta(2, 5, loc=0.05, scale=0.1)``);
it is truncated to the bounds. Dimensions are independent.

Sampling truncated to ``[low, high]`` by the inverse CDF: with ``U ~ Uniform(0, 1)``,
``x = F^-1(F(low) + U (F(high) - F(low)))`` (through the survival function in the upper tail, where
``F`` is close to 1), so every sample lies in the bounds and has the distribution's density
restricted to them, renormalised.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import SpecError
from .space import ParameterSpace


class Distribution:
    """A continuous distribution of one dimension, truncated to that dimension's bounds.

    ``frozen``: a ``scipy.stats`` frozen continuous distribution (``cdf``, ``sf``, ``ppf``, ``isf``);
    ``label``: how claims name it, e.g. ``"normal(mean=0.1, std=0.02)"``.
    """

    def __init__(self, frozen: Any, label: str) -> None:
        self.frozen = frozen
        self.label = label

    def __repr__(self) -> str:
        return self.label

    def mass(self, low: float, high: float) -> float:
        """Probability the untruncated distribution puts in ``[low, high]``."""
        if float(self.frozen.cdf(low)) > 0.5:
            return float(self.frozen.sf(low) - self.frozen.sf(high))
        return float(self.frozen.cdf(high) - self.frozen.cdf(low))

    def truncated_ppf(self, u: np.ndarray, low: float, high: float) -> np.ndarray:
        """Quantiles (n,) of the distribution truncated to ``[low, high]`` at levels ``u`` (n,)."""
        if float(self.frozen.cdf(low)) > 0.5:  # upper tail: survival function keeps the precision
            s_low, s_high = float(self.frozen.sf(low)), float(self.frozen.sf(high))
            x = self.frozen.isf(s_low - u * (s_low - s_high))
        else:
            f_low, f_high = float(self.frozen.cdf(low)), float(self.frozen.cdf(high))
            x = self.frozen.ppf(f_low + u * (f_high - f_low))
        return np.clip(np.asarray(x, dtype=float), low, high)


def truncated_normal(mean: float, std: float) -> Distribution:
    """A normal distribution ``N(mean, std^2)``, truncated to the bounds of the parameter it models.

    Example: ``uncertainty={"masspole": truncated_normal(0.1, 0.02)}``.
    """
    for label, value in (("mean", mean), ("std", std)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
            raise ValueError(f"truncated_normal: {label} must be a finite number, got {value!r}")
    if std <= 0:
        raise ValueError(f"truncated_normal: std must be positive, got {std!r}")
    from scipy.stats import norm

    return Distribution(norm(float(mean), float(std)), f"normal(mean={mean:g}, std={std:g})")


def _scipy_label(frozen: Any) -> str:
    args = [f"{a:g}" if isinstance(a, numbers.Real) else repr(a) for a in frozen.args]
    kwds = [f"{k}={v:g}" if isinstance(v, numbers.Real) else f"{k}={v!r}" for k, v in frozen.kwds.items()]
    return f"{frozen.dist.name}({', '.join(args + kwds)})"


def _as_distribution(spec_name: str, label: str, value: Any) -> Distribution:
    if isinstance(value, Distribution):
        return value
    if all(hasattr(value, a) for a in ("cdf", "sf", "ppf", "isf", "dist")):
        if not hasattr(value, "pdf"):
            raise SpecError(
                spec_name, f"uncertainty for {label!r} is a discrete distribution; give a continuous one"
            )
        return Distribution(value, _scipy_label(value))
    raise SpecError(
        spec_name,
        f"uncertainty for {label!r} must be truncated_normal(mean, std) or a scipy.stats frozen "
        f"continuous distribution, got {value!r}",
    )


class UncertaintyModel:
    """Independent distributions, one per dimension of ``space``; uniform where none is given.

    Guarantees: :meth:`sample` returns points inside the bounds, a function of the generator's
    state only; dimensions without a distribution are ``low + U (high - low)``.
    """

    def __init__(self, space: ParameterSpace, uncertainty: Mapping[str, Any] | None = None) -> None:
        self.space = space
        name = space.spec_name
        given = dict(uncertainty or {})
        unknown = [n for n in given if n not in space.names]
        if unknown:
            raise SpecError(name, f"uncertainty names {unknown} are not in bounds {list(space.names)}")
        self.dimensions: list[Distribution | None] = []
        self._parts: list[str] = []
        labels = iter(space.labels())
        for p in space.parameters:
            value = given.get(p.name)
            if p.vector and isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
                if len(value) != p.size:
                    raise SpecError(
                        name,
                        f"uncertainty for {p.name!r} lists {len(value)} distributions; its bounds have "
                        f"{p.size} components (give one per component, None for uniform, or one for all)",
                    )
                per = [
                    None if v is None else _as_distribution(name, f"{p.name}[{i}]", v)
                    for i, v in enumerate(value)
                ]
                self._parts += [f"{p.name}[{i}] ~ {d.label}" for i, d in enumerate(per) if d is not None]
            elif value is None:
                per = [None] * p.size
            else:
                one = _as_distribution(name, p.name, value)
                per = [one] * p.size
                self._parts.append(f"{p.name}{' (each component)' if p.vector else ''} ~ {one.label}")
            for i, d in enumerate(per):
                label = next(labels)
                if d is None:
                    continue
                low, high = float(p.low[i]), float(p.high[i])
                if not d.mass(low, high) > 0:
                    raise SpecError(
                        name,
                        f"uncertainty for {label!r}, {d.label}, puts no probability in its bounds "
                        f"({low:g}, {high:g})",
                    )
            self.dimensions += per

    @property
    def uniform(self) -> bool:
        return all(d is None for d in self.dimensions)

    def describe(self) -> str:
        """The model in words, as a certificate states it."""
        if self.uniform:
            return "uniform uncertainty over the bounds"
        others = any(d is None for d in self.dimensions)
        tail = ", other parameters uniform over the bounds" if others else ""
        return f"uncertainty {', '.join(self._parts)} truncated to the bounds{tail}"

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent points (n, dim) of the box, drawn from the model."""
        u = rng.random((n, self.space.dim))
        x = self.space.from_unit(u)
        for j, d in enumerate(self.dimensions):
            if d is not None:
                x[:, j] = d.truncated_ppf(u[:, j], float(self.space.low[j]), float(self.space.high[j]))
        return x
