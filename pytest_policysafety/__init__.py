"""pytest-policysafety: safety specs for trained RL policies, falsified by Bayesian optimisation.

Write a spec::

    from pytest_policysafety import safety_spec

    @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)})
    def test_cart_stays_on_track(trajectory):
        return 2.4 - abs(trajectory.observations[:, 0]).max()

and run ``pytest --policy=policy.zip``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Imported on first use, so that loading the pytest plugin does not import gymnasium, SciPy or
# torch in sessions that run no safety spec.
_EXPORTS = {
    "always": "logic",
    "and_": "logic",
    "Certificate": "certify",
    "certify": "certify",
    "Counterexample": "result",
    "Distribution": "uncertainty",
    "EnvAdapter": "adapters",
    "EnvironmentFault": "errors",
    "Evaluation": "result",
    "eventually": "logic",
    "failure_rate_bound": "certify",
    "find_counterexamples": "falsify",
    "Formula": "logic",
    "implies": "logic",
    "interpolated": "disturbances",
    "load_policy": "policies",
    "not_": "logic",
    "or_": "logic",
    "ParameterInfo": "adapters",
    "piecewise_constant": "disturbances",
    "PolicyError": "errors",
    "register_adapter": "adapters",
    "replay": "falsify",
    "rollouts_needed": "certify",
    "safety_spec": "decorator",
    "save_normalization": "normalization",
    "SafetySpec": "spec",
    "SafetySpecFailure": "falsify",
    "SearchInterrupted": "falsify",
    "signal": "logic",
    "Signal": "logic",
    "SignalBounds": "disturbances",
    "SpecError": "errors",
    "SpecResult": "result",
    "StoreWarning": "store",
    "total_reward": "logic",
    "Trajectory": "trajectory",
    "truncated_normal": "uncertainty",
    "UncertaintyModel": "uncertainty",
    "until": "logic",
    "write_failure_map": "failure_map",
}

__all__ = [
    "always",
    "and_",
    "Certificate",
    "certify",
    "Counterexample",
    "Distribution",
    "EnvAdapter",
    "EnvironmentFault",
    "Evaluation",
    "eventually",
    "failure_rate_bound",
    "find_counterexamples",
    "Formula",
    "implies",
    "interpolated",
    "load_policy",
    "not_",
    "or_",
    "ParameterInfo",
    "piecewise_constant",
    "PolicyError",
    "register_adapter",
    "replay",
    "rollouts_needed",
    "safety_spec",
    "save_normalization",
    "SafetySpec",
    "SafetySpecFailure",
    "SearchInterrupted",
    "signal",
    "Signal",
    "SignalBounds",
    "SpecError",
    "SpecResult",
    "StoreWarning",
    "total_reward",
    "Trajectory",
    "truncated_normal",
    "UncertaintyModel",
    "until",
    "write_failure_map",
]


def __getattr__(name: str) -> Any:
    """Import the export's module on first use and keep every export of that module.

    Keeping them all matters for ``certify``: importing the submodule ``certify`` binds the
    package attribute ``certify`` to the module, which would otherwise hide the function.
    """
    if name not in _EXPORTS:
        raise AttributeError(f"module 'pytest_policysafety' has no attribute {name!r}")
    module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
    globals().update({n: getattr(module, n) for n, m in _EXPORTS.items() if m == _EXPORTS[name]})
    return globals()[name]


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:
    from .adapters import EnvAdapter, ParameterInfo, register_adapter
    from .certify import Certificate, certify, failure_rate_bound, rollouts_needed
    from .decorator import safety_spec
    from .disturbances import SignalBounds, interpolated, piecewise_constant
    from .errors import EnvironmentFault, PolicyError, SpecError
    from .failure_map import write_failure_map
    from .falsify import SafetySpecFailure, SearchInterrupted, find_counterexamples, replay
    from .logic import (
        Formula,
        Signal,
        always,
        and_,
        eventually,
        implies,
        not_,
        or_,
        signal,
        total_reward,
        until,
    )
    from .normalization import save_normalization
    from .policies import load_policy
    from .result import Counterexample, Evaluation, SpecResult
    from .spec import SafetySpec
    from .store import StoreWarning
    from .trajectory import Trajectory
    from .uncertainty import Distribution, UncertaintyModel, truncated_normal
