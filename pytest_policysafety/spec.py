"""A safety specification as the engine sees it: environment, parameter box, search settings and
the scoring function (``@safety_spec`` in :mod:`.decorator` makes one from a test function).

The scoring function takes ``trajectory`` (and any pytest fixtures) and returns robustness: a
float (one predicate, named ``"robustness"``), or a mapping name -> float with one entry per
predicate. Negative means violated.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from .adapters import adapter_for
from .disturbances import check_signals
from .disturbances import nominal as disturbance_nominal
from .errors import SpecError
from .logic import Formula, empty_window, explain, safety_property
from .rollout import EnvSettings, EnvSource, Setup, Simulator
from .space import ParameterSpace, Params
from .trajectory import Trajectory, UnknownSignal
from .uncertainty import UncertaintyModel

Robustness = dict[str, float]


class SafetySpec:
    """A safety specification: environment, parameter box, search settings and scoring function.

    ``robustness(trajectory)`` returns ``{predicate: value}`` with finite values and the same
    predicate names, in the order of its first call, on every call (a mapping of the same names in
    another order is the same predicates), or raises :class:`SpecError`.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        env: EnvSource,
        bounds: Mapping[str, Any],
        *,
        budget: int = 200,
        nominal: Mapping[str, Any] | None = None,
        setup: Setup | None = None,
        horizon: int | None = None,
        seed: int = 0,
        env_kwargs: Mapping[str, Any] | None = None,
        shrink_budget: int = 100,
        distinct_radius: float = 0.1,
        uncertainty: Mapping[str, Any] | None = None,
        failure_map: tuple[str, str] | None = None,
    ) -> None:
        self.fn = fn
        self.name = fn.__name__
        if not (isinstance(env, str) or callable(env)):
            raise SpecError(
                self.name, f"env must be a gymnasium id or a callable returning an Env, got {env!r}"
            )
        self.env = env
        self.space = ParameterSpace(self.name, bounds)
        for label, value in (("budget", budget), ("shrink_budget", shrink_budget)):
            if (
                isinstance(value, bool)
                or not isinstance(value, numbers.Integral)
                or value < (1 if label == "budget" else 0)
            ):
                kind = "a positive" if label == "budget" else "a non-negative"
                raise SpecError(self.name, f"{label} must be {kind} integer, got {value!r}")
        self.budget = int(budget)
        self.shrink_budget = int(shrink_budget)
        if horizon is not None and (not isinstance(horizon, numbers.Integral) or horizon < 1):
            raise SpecError(self.name, f"horizon must be a positive integer, got {horizon!r}")
        self.horizon = horizon
        check_signals(self.name, self.space, horizon)
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise SpecError(self.name, f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        if setup is not None and not callable(setup):
            raise SpecError(self.name, f"setup must be a callable setup(env, params), got {setup!r}")
        self.setup = setup
        for label, value in (("env_kwargs", env_kwargs), ("nominal", nominal)):
            if value is not None and not isinstance(value, Mapping):
                raise SpecError(self.name, f"{label} must be a mapping, got {value!r}")
        self.env_kwargs = dict(env_kwargs or {})
        if not isinstance(distinct_radius, numbers.Real) or not 0 < distinct_radius <= 1:
            raise SpecError(self.name, f"distinct_radius must be in (0, 1], got {distinct_radius!r}")
        self.distinct_radius = float(distinct_radius)
        self.predicates: tuple[str, ...] | None = None
        adapter = adapter_for(env) if isinstance(env, str) else None
        if adapter is not None:
            adapter.check(self.name, self.space, has_setup=setup is not None)
        known = {**disturbance_nominal(self.space), **(adapter.nominal(self.space) if adapter else {})}
        self.nominal = self._nominal(nominal, known)
        self.uncertainty = UncertaintyModel(self.space, uncertainty)
        self.failure_map = self._pair(failure_map)

    def _pair(self, pair: Any) -> tuple[str, str] | None:
        """The two dimension labels a failure map plots, checked against the bounds."""
        if pair is None:
            return None
        labels = self.space.labels()
        if (
            isinstance(pair, (str, bytes))
            or not isinstance(pair, (tuple, list))
            or len(pair) != 2
            or pair[0] == pair[1]
            or any(p not in labels for p in pair)
        ):
            raise SpecError(
                self.name, f"failure_map must be two different parameters of {labels}, got {pair!r}"
            )
        return (pair[0], pair[1])

    def _nominal(self, given: Mapping[str, Any] | None, known: Params) -> np.ndarray:
        """Nominal point (dim,): given values, else the adapter's, else the middle; clipped to bounds.
        A number given for a signal parameter is every control value's (``{"push": 0.0}``)."""
        given = dict(given or {})
        unknown = [n for n in given if n not in self.space.names]
        if unknown:
            raise SpecError(self.name, f"nominal names {unknown} are not in bounds {list(self.space.names)}")
        for p in self.space.parameters:
            if p.is_signal and isinstance(given.get(p.name), numbers.Real):
                given[p.name] = self.space.broadcast(p.name, float(given[p.name]))
        middle = self.space.to_params((self.space.low + self.space.high) / 2)
        merged = {n: given.get(n, known.get(n, middle[n])) for n in self.space.names}
        point = self.space.to_vector(merged, what="nominal")
        bad = [
            f"{label}={v}"
            for label, v in zip(self.space.labels(), point, strict=True)
            if not math.isfinite(v)
        ]
        if bad:  # np.clip keeps NaN, and shrinking towards NaN never ends
            raise SpecError(self.name, f"nominal values must be finite, got {', '.join(bad)}")
        return np.clip(point, self.space.low, self.space.high)

    def robustness(self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None) -> Robustness:
        """Score ``trajectory``; values are finite floats keyed by predicate name.

        An exception from the spec function propagates with a note naming the spec and the
        rollout's params and seed (an error of the spec, not a counterexample); an unknown signal
        name is a :class:`SpecError`.
        """
        try:
            value = self.fn(trajectory=trajectory, **(fixtures or {}))
        except UnknownSignal as exc:
            raise self._unknown_signal(exc) from None
        except Exception as exc:
            exc.add_note(
                f"raised by safety spec {self.name!r} scoring the rollout with params "
                f"{trajectory.params} (seed {trajectory.seed})"
            )
            raise
        scores = self._normalise(value, trajectory)
        names = tuple(scores)
        if self.predicates is None:
            self.predicates = names
        elif names != self.predicates:
            if sorted(names) != sorted(self.predicates):
                raise SpecError(
                    self.name,
                    f"returned predicates {list(names)}, but earlier calls returned {list(self.predicates)}",
                )
            scores = {name: scores[name] for name in self.predicates}  # same names, the first call's order
        return scores

    def _unknown_signal(self, exc: UnknownSignal) -> SpecError:
        env = f" of {self.env!r}" if isinstance(self.env, str) else ""
        known = f"the known names{env} are {exc.known}" if exc.known else f"no names are known{env}"
        index = f"signal(i) for observation component i (0-{exc.width - 1})" if exc.width else "signal(f)"
        return SpecError(
            self.name,
            f"unknown signal {exc.name!r}: {known}; use {index}, or register an adapter that names "
            "the channels (docs/writing-specs.md)",
        )

    def _normalise(self, value: Any, trajectory: Trajectory, *, finite: bool = True) -> Robustness:
        if isinstance(value, Mapping):
            if not value:
                raise SpecError(self.name, "returned an empty mapping; return name -> robustness")
            items = list(value.items())
        else:
            items = [("robustness", value)]
        scores: Robustness = {}
        for key, v in items:
            label = f"predicate {key!r}" if isinstance(value, Mapping) else "the spec"
            formula = v if isinstance(v, Formula) else None
            if formula is not None:
                try:
                    v = formula.robustness(trajectory)
                except UnknownSignal as exc:
                    raise self._unknown_signal(exc) from None
            if isinstance(v, np.ndarray) and v.size == 1:
                v = v.reshape(())[()]
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise SpecError(
                    self.name,
                    f"{label} returned {v!r} ({type(v).__name__}); return a float robustness "
                    "(negative = violated), a formula, or a mapping name -> float or formula",
                )
            f = float(v)
            if math.isnan(f) or (finite and math.isinf(f)):
                why = empty_window(formula, len(trajectory)) if formula is not None else None
                detail = (
                    f": {why} (the episode has {len(trajectory)} steps; a window past its end is empty: "
                    "always over it is +inf, eventually and until -inf; keep windows within the episode)"
                    if why and math.isinf(f)
                    else ""
                )
                raise SpecError(self.name, f"{label} returned {f}; robustness must be finite{detail}")
            scores[str(key)] = f
        return scores

    def prefix_scores(self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None) -> Robustness:
        """Every predicate's robustness of ``trajectory`` (often a prefix of an episode).

        Unlike :meth:`robustness`, infinite values are allowed: a prefix may leave a window of a
        temporal formula empty.
        """
        value = self.fn(trajectory=trajectory, **(fixtures or {}))
        return self._normalise(value, trajectory, finite=False)

    def prefix_robustness(self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None) -> float:
        """The lowest of :meth:`prefix_scores`."""
        return min(self.prefix_scores(trajectory, fixtures).values())

    def _prefixes(
        self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None
    ) -> Iterator[tuple[int, Robustness | None]]:
        """``(t, scores of trajectory.prefix(t))`` for t = 0 .. T, scores None where the spec
        raises on that prefix (too short for it: a max of no actions). The one prefix loop of
        :meth:`robustness_over_time` and :meth:`saddle_step`; the whole episode (t = T) must score."""
        for t in range(len(trajectory) + 1):
            try:
                yield t, self.prefix_scores(trajectory.prefix(t), fixtures)
            except Exception:
                if t == len(trajectory):
                    raise
                yield t, None

    def robustness_over_time(
        self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None
    ) -> dict[str, np.ndarray]:
        """predicate -> (T + 1,): entry ``t`` is the robustness of ``trajectory.prefix(t)``.

        Entry ``T`` equals :meth:`robustness` of ``trajectory``; entries may be infinite (an empty
        window of a temporal formula) and are NaN where the spec raises on that prefix. The
        :meth:`saddle_step` is the first index at which some predicate is negative.
        """
        names = list(self.robustness(trajectory, fixtures))
        series = {name: np.full(len(trajectory) + 1, np.nan) for name in names}
        for t, scores in self._prefixes(trajectory, fixtures):
            for name in names:
                if scores is not None and name in scores:
                    series[name][t] = scores[name]
        return series

    def saddle_step(self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None) -> int | None:
        """The first step ``t`` at which the robustness of ``trajectory.prefix(t)`` is negative:
        the first negative index of :meth:`robustness_over_time` (computed only up to it).

        ``observations[t]`` is then the first state at which the spec is violated and
        ``observations[:t]`` the states before it. None if no prefix is violated. Meaningful for
        safety properties (``always``, running maxima); a spec that needs the whole episode
        (``eventually``, a return threshold) may be negative on early prefixes.
        """
        for t, scores in self._prefixes(trajectory, fixtures):
            if scores is not None and min(scores.values()) < 0:
                return t
        return None

    def explain(
        self,
        trajectory: Trajectory,
        robustness: Mapping[str, float],
        fixtures: Mapping[str, Any] | None = None,
    ) -> tuple[list[str], bool]:
        """Lines saying how each violated predicate that the spec returned as a formula fails on
        ``trajectory`` (``robustness``: its scores), with its signals' values; and whether the
        saddle step means something: False when any formula the spec returned is a goal or an
        episode value (:func:`~.logic.safety_property`), since its early prefixes are negative
        and decide the saddle step. Predicates returned as floats get no line."""
        try:
            value = self.fn(trajectory=trajectory, **(fixtures or {}))
        except Exception:  # it scored this trajectory before; a note is not worth a new error
            return [], True
        items = list(value.items()) if isinstance(value, Mapping) else [("robustness", value)]
        lines, saddle = [], True
        for name, v in items:
            if not isinstance(v, Formula):
                continue
            saddle = saddle and safety_property(v, trajectory)
            if robustness.get(str(name), 0.0) < 0:
                text = explain(v, trajectory)[0]
                lines.append(f"{name}: {text}" if isinstance(value, Mapping) else text)
        return lines, saddle

    def signals(
        self, trajectory: Trajectory, fixtures: Mapping[str, Any] | None = None
    ) -> dict[str, np.ndarray]:
        """label -> (T + 1,) values of every signal the spec's formulas compare on ``trajectory``
        (a ``Signal``'s label, a named function, derived ones such as ``|theta|``), in order of
        appearance; empty for a spec that returns floats."""
        try:
            value = self.fn(trajectory=trajectory, **(fixtures or {}))
        except Exception:  # it scored this trajectory before; a plot is not worth a new error
            return {}
        formulas = [
            v for v in (value.values() if isinstance(value, Mapping) else [value]) if isinstance(v, Formula)
        ]
        out: dict[str, np.ndarray] = {}
        for formula in formulas:
            for s in formula.signals():
                try:
                    out.setdefault(str(s), s.values(trajectory))
                except Exception:  # a signal this episode does not have: not drawn
                    continue
        return out

    @property
    def settings(self) -> EnvSettings:
        """How this spec's environment is made (picklable when ``env`` and ``setup`` are)."""
        return EnvSettings(self.name, self.env, self.space, self.env_kwargs, self.setup, self.horizon)

    def simulator(self, render_mode: str | None = None) -> Simulator:
        """A fresh :class:`Simulator` for this spec's environment and parameters."""
        return self.settings.simulator(render_mode)


def spec_of(test_or_spec: Any) -> SafetySpec:
    """The :class:`SafetySpec` of a decorated test (or ``test_or_spec`` itself if it is one);
    raises the :class:`SpecError` of a test whose ``@safety_spec`` arguments were malformed."""
    error = getattr(test_or_spec, "spec_error", None)
    if error is not None:
        raise error.with_traceback(None)
    return getattr(test_or_spec, "safety_spec", test_or_spec)
