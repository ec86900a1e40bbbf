"""The plugin's options, read from the command line or the ini file. Cheap to import."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from .search import SEARCH_NAMES


@dataclass(frozen=True)
class Options:
    """The plugin's settings for one session, from the command line or the ini file."""

    policy: str | None
    budget: int | None
    seed: int | None
    search: str
    report: str | None
    refine: bool = False
    #: Counterexample store directory; None when off (``--safety-store none``).
    store: str | None = None
    artifacts: str | None = None
    render: bool = False
    policy_trust: bool = False
    #: Rollout worker processes; 1 runs rollouts in the test's own process.
    workers: int = 1
    certify: float | None = None
    confidence: float = 0.95
    #: Seconds one rollout may take before it is stopped as a fault; None: no limit.
    rollout_timeout: float | None = 600.0
    refine_out: str | None = None
    refine_iterations: int = 3
    refine_checks: int = 2
    refine_steps: int = 20_000
    refine_beta: float = 10.0
    refine_clip: float = 0.2
    refine_lr: float = 1e-3
    refine_epochs: int = 30
    #: Key prefix of the actor's layers in a state_dict or .safetensors policy.
    policy_prefix: str = ""
    #: Activation (``policies.ACTIVATION_NAMES`` value) between a state_dict policy's layers.
    policy_activation: str = "Tanh"
    #: Observation statistics applied before the policy (docs/policies.md).
    policy_normalization: str | None = None
    policy_max_members: int = 10_000
    policy_max_member_mb: float = 512.0

    def policy_load_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``load_policy`` these options ask for (besides the path)."""
        from .archives import MIB, ArchiveLimits

        limits = ArchiveLimits(self.policy_max_members, round(self.policy_max_member_mb * MIB))
        return {
            "trust": self.policy_trust,
            "prefix": self.policy_prefix,
            "activation": self.policy_activation,
            "normalization": self.policy_normalization,
            "limits": limits,
        }


def _number(
    config: pytest.Config, name: str, ini: str, minimum: float, kind: type = int
) -> int | float | None:
    """The option ``--name`` (dest ``name``) or its ini key, as a ``kind`` >= ``minimum``."""
    option = "--" + name.replace("_", "-")
    value = config.getoption(name)
    if value is None:
        text = config.getini(ini)
        value = text.strip() if isinstance(text, str) and text.strip() else None
    if value is None:
        return None
    try:
        number = kind(value)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise pytest.UsageError(f"{option} takes {what}, got {value!r}") from None
    if not math.isfinite(number):
        raise pytest.UsageError(f"{option} takes a finite number, got {value!r}")
    if number < minimum:
        raise pytest.UsageError(f"{option} must be at least {minimum}, got {number}")
    return number


def _path(config: pytest.Config, name: str, ini: str) -> str | None:
    value = config.getoption(name)
    if value:
        return str(Path(config.invocation_params.dir, value))
    text = config.getini(ini)
    if text:
        base = config.inipath.parent if config.inipath else config.rootpath
        return str(Path(base, text))
    return None


def _flag(config: pytest.Config, name: str) -> bool:
    return bool(config.getoption(name) or config.getini(name))


def _store(config: pytest.Config) -> str | None:
    given = config.getoption("safety_store") or config.getini("safety_store") or ""
    if given.strip().lower() == "none":
        return None
    store = _path(config, "safety_store", "safety_store") or str(config.rootpath / ".policysafety")
    blocked = _file_on_the_way(Path(store))
    if blocked is not None:
        raise pytest.UsageError(
            f"--safety-store must be a directory (it is created if missing), but {blocked} is a file"
        )
    return store


def _report(config: pytest.Config) -> str | None:
    report = _path(config, "safety_report", "safety_report")
    if report is None:
        return None
    if Path(report).is_dir():
        raise pytest.UsageError(f"--safety-report must be a file path, but {report} is a directory")
    blocked = _file_on_the_way(Path(report).parent)
    if blocked is not None:
        raise pytest.UsageError(f"--safety-report {report} cannot be written: {blocked} is a file")
    return report


def _file_on_the_way(directory: Path) -> Path | None:
    """The first existing non-directory among ``directory`` and its ancestors, or None."""
    for path in (directory, *directory.parents):
        if path.exists():
            return None if path.is_dir() else path
    return None


def _timeout(config: pytest.Config) -> float | None:
    """``--safety-rollout-timeout`` in seconds (default 600); 0 turns the limit off (None)."""
    value = _number(config, "safety_rollout_timeout", "safety_rollout_timeout", 0.0, float)
    if value is None:
        return Options.rollout_timeout
    return None if value == 0 else float(value)


def _fraction(config: pytest.Config, name: str, default: float | None) -> float | None:
    value = _number(config, name, name, 0.0, float)
    if value is None:
        return default
    if not 0.0 < value < 1.0:
        option = "--" + name.replace("_", "-")
        raise pytest.UsageError(f"{option} must lie strictly between 0 and 1, got {value}")
    return value


def _workers(config: pytest.Config) -> int:
    given = _number(config, "safety_workers", "safety_workers", 1)
    if given is not None:
        return int(given)
    if hasattr(config, "workerinput"):  # an xdist worker: xdist already spreads the specs over cores
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


#: ``--policy-activation`` names -> the activation's name in ``load_policy`` (torch's class name).
ACTIVATIONS = {
    "tanh": "Tanh",
    "relu": "ReLU",
    "elu": "ELU",
    "leaky_relu": "LeakyReLU",
    "sigmoid": "Sigmoid",
    "identity": "Identity",
}


def _activation(config: pytest.Config) -> str:
    given = (config.getoption("policy_activation") or config.getini("policy_activation") or "tanh").strip()
    if given.lower() not in ACTIVATIONS:
        raise pytest.UsageError(f"--policy-activation must be one of {list(ACTIVATIONS)}, got {given!r}")
    return ACTIVATIONS[given.lower()]


def read_options(config: pytest.Config) -> Options:
    """Validated options; raises ``pytest.UsageError`` on a bad value."""
    search = config.getoption("safety_search") or config.getini("safety_search") or "bo"
    if search not in SEARCH_NAMES:
        raise pytest.UsageError(f"--safety-search must be one of {list(SEARCH_NAMES)}, got {search!r}")

    def given(name: str, minimum: float, default: float, kind: type = int) -> float:
        value = _number(config, name, name, minimum, kind)
        return default if value is None else value

    return Options(
        policy=_path(config, "policy", "safety_policy"),
        budget=_number(config, "safety_budget", "safety_budget", 1),
        seed=_number(config, "safety_seed", "safety_seed", 0),
        search=search,
        report=_report(config),
        refine=_flag(config, "refine"),
        store=_store(config),
        artifacts=_path(config, "safety_artifacts", "safety_artifacts"),
        render=_flag(config, "safety_render"),
        policy_trust=_flag(config, "policy_trust"),
        workers=_workers(config),
        certify=_fraction(config, "safety_certify", None),
        confidence=_fraction(config, "safety_confidence", 0.95),
        rollout_timeout=_timeout(config),
        refine_out=_path(config, "refine_out", "refine_out"),
        refine_iterations=given("refine_iterations", 1, 3),
        refine_checks=given("refine_checks", 1, 2),
        refine_steps=given("refine_steps", 1, 20_000),
        refine_beta=given("refine_beta", 0.0, 10.0, float),
        refine_clip=given("refine_clip", 1e-6, 0.2, float),
        refine_lr=given("refine_lr", 1e-9, 1e-3, float),
        refine_epochs=given("refine_epochs", 1, 30),
        policy_prefix=config.getoption("policy_prefix") or config.getini("policy_prefix") or "",
        policy_activation=_activation(config),
        policy_normalization=_path(config, "policy_normalization", "policy_normalization"),
        policy_max_members=given("policy_max_members", 1, 10_000),
        policy_max_member_mb=given("policy_max_member_mb", 1e-6, 512.0, float),
    )
