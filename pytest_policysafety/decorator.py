"""``@safety_spec``: a pytest test function that falsifies a :class:`~.spec.SafetySpec`.

The decorator belongs to the pytest layer: it checks the arguments into a ``SafetySpec`` (the
engine's view of the spec) and returns a test whose body, :func:`.spec_item.run_spec_item`,
runs it with the plugin's fixtures. The engine never imports this module.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from .errors import SpecError
from .policy_fixture import EXECUTOR_FIXTURE, POLICY_FIXTURE
from .rollout import EnvSource, Setup
from .spec import SafetySpec


def safety_spec(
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
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Turn a function ``f(trajectory, **fixtures) -> robustness`` into a pytest safety test.

    Args:
        env: a gymnasium id, or a zero-argument callable returning a ``gymnasium.Env``.
        bounds: name -> ``(low, high)``, or a list of ``(low, high)`` for a vector parameter, or a
            disturbance signal (:func:`piecewise_constant`, :func:`interpolated`; needs ``horizon``).
        budget: rollouts the falsifier may spend (``--safety-budget`` overrides it).
        nominal: values shrinking moves toward; default the environment's own values where the
            adapter knows them, else the middle of the bounds.
        setup: ``setup(env, params)`` applies parameters no adapter knows, after reset; returns
            the initial observation or None to keep reset's.
        horizon: step limit; default the environment's time limit. Required with signal bounds
            (their time axis).
        seed: seeds the search and every episode's ``reset`` (``--safety-seed`` overrides it).
        env_kwargs: keyword arguments for ``gymnasium.make``.
        shrink_budget: rollouts (0 or more) the shrinker may spend on the most severe failure.
        distinct_radius: BO's region removal skips every point within this distance of a
            failure in the unit cube, scaled by ``sqrt(dim)`` (a fraction of the cube's
            diagonal), besides the found failure modes themselves (docs/falsification.md).
        uncertainty: name -> distribution of that parameter for ``--safety-certify``: a
            :func:`truncated_normal`, or a ``scipy.stats`` frozen continuous distribution, truncated
            to the bounds (for a vector parameter one for every component, or a list of one per
            component with None for uniform). Parameters not named are uniform over their bounds.
        failure_map: the two parameters (``"name"`` or ``"name[i]"`` for a vector component) the
            failure map plots; default the two the robustness is most sensitive to.

    The returned test takes the original function's fixtures plus the plugin's policy fixture;
    the :class:`SafetySpec` is available as its ``.safety_spec`` attribute. Malformed arguments
    do not raise here: the returned test raises their :class:`SpecError` when it runs (kept as
    ``.spec_error``), so one bad spec does not stop the other specs of its module.
    """

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        signature = inspect.signature(fn)
        try:
            if "trajectory" not in signature.parameters:
                raise SpecError(fn.__name__, "the spec function must take a 'trajectory' argument")
            spec = SafetySpec(
                fn,
                env,
                bounds,
                budget=budget,
                nominal=nominal,
                setup=setup,
                horizon=horizon,
                seed=seed,
                env_kwargs=env_kwargs,
                shrink_budget=shrink_budget,
                distinct_radius=distinct_radius,
                uncertainty=uncertainty,
                failure_map=failure_map,
            )
        except SpecError as exc:  # raised when this test runs, so the module's other specs still run
            return _malformed(fn, exc)
        except Exception as exc:
            error = SpecError(fn.__name__, f"bad @safety_spec arguments: {type(exc).__name__}: {exc}")
            error.__cause__ = exc
            return _malformed(fn, error)
        fixture_names = [n for n in signature.parameters if n != "trajectory"]
        wrapper_params = [signature.parameters[n] for n in fixture_names]
        extra = [n for n in ("request", POLICY_FIXTURE, EXECUTOR_FIXTURE) if n not in fixture_names]
        wrapper_params += [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY) for n in extra]

        @functools.wraps(fn)
        def test(**kwargs: Any) -> None:
            from .spec_item import run_spec_item

            __tracebackhide__ = True
            fixtures = {n: kwargs[n] for n in fixture_names}
            run_spec_item(spec, kwargs[POLICY_FIXTURE], kwargs["request"], fixtures, kwargs[EXECUTOR_FIXTURE])

        test.__signature__ = inspect.Signature(wrapper_params)  # type: ignore[attr-defined]
        del test.__wrapped__  # pytest must see the wrapper's signature, not fn's
        test.safety_spec = spec  # type: ignore[attr-defined]
        return test

    return decorate


def _malformed(fn: Callable[..., Any], error: SpecError) -> Callable[..., Any]:
    """A test without fixtures that raises ``error``; ``.spec_error`` is ``error``."""

    @functools.wraps(fn)
    def test() -> None:
        __tracebackhide__ = True
        raise error.with_traceback(None)

    test.__signature__ = inspect.Signature([])  # type: ignore[attr-defined]
    del test.__wrapped__
    test.spec_error = error  # type: ignore[attr-defined]
    return test
