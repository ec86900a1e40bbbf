"""Running a ``@safety_spec`` as a pytest test: options, the result on the item, the failure."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from .falsify import SafetySpecFailure, find_counterexamples
from .policies import Policy
from .result import SpecResult, failure_message, failure_notes
from .search import SEARCH_NAMES
from .spec import SafetySpec

RESULT_KEY = pytest.StashKey[SpecResult]()
#: The spec and the fixture values it ran with, for ``--refine``.
RUN_KEY = pytest.StashKey[tuple]()


@dataclass(frozen=True)
class Options:
    """The plugin's settings for one session, from the command line or the ini file."""

    policy: str | None
    budget: int | None
    seed: int | None
    search: str
    report: str | None
    refine: bool = False
    refine_out: str | None = None
    refine_iterations: int = 3
    refine_steps: int = 20_000
    refine_beta: float = 10.0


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


def read_options(config: pytest.Config) -> Options:
    """Validated options; raises ``pytest.UsageError`` on a bad value."""
    search = config.getoption("safety_search") or config.getini("safety_search") or "bo"
    if search not in SEARCH_NAMES:
        raise pytest.UsageError(f"--safety-search must be one of {list(SEARCH_NAMES)}, got {search!r}")
    iterations = _number(config, "refine_iterations", "refine_iterations", 1)
    steps = _number(config, "refine_steps", "refine_steps", 1)
    beta = _number(config, "refine_beta", "refine_beta", 0.0, float)
    return Options(
        policy=_path(config, "policy", "safety_policy"),
        budget=_number(config, "safety_budget", "safety_budget", 1),
        seed=_number(config, "safety_seed", "safety_seed", 0),
        search=search,
        report=_path(config, "safety_report", "safety_report"),
        refine=bool(config.getoption("refine") or config.getini("refine")),
        refine_out=_path(config, "refine_out", "refine_out"),
        refine_iterations=3 if iterations is None else iterations,
        refine_steps=20_000 if steps is None else steps,
        refine_beta=10.0 if beta is None else beta,
    )


def run_spec_test(spec: SafetySpec, policy: Policy, request: Any, fixtures: Mapping[str, Any]) -> None:
    """The body of a ``@safety_spec`` test: search, keep the result on the item, fail with notes."""
    __tracebackhide__ = True
    options = read_options(request.config)
    budget = options.budget if options.budget is not None else spec.budget
    seed = options.seed if options.seed is not None else spec.seed
    result = find_counterexamples(
        spec, policy, budget=budget, seed=seed, search=options.search, fixtures=fixtures
    )
    request.node.stash[RESULT_KEY] = result
    request.node.stash[RUN_KEY] = (spec, dict(fixtures), budget, seed)
    if result.passed:
        return
    invocation_dir = request.config.invocation_params.dir
    policy_arg = options.policy
    if policy_arg and Path(policy_arg).is_relative_to(invocation_dir):
        policy_arg = str(Path(policy_arg).relative_to(invocation_dir))
    parts = ["pytest", f"--policy={policy_arg}", f"--safety-seed={seed}"]
    if options.search != "bo":
        parts.append(f"--safety-search={options.search}")
    if options.budget is not None:
        parts.append(f"--safety-budget={options.budget}")
    parts.append(f"'{request.node.nodeid}'")
    error = SafetySpecFailure(failure_message(result), result)
    for note in failure_notes(result, " ".join(parts)):
        error.add_note(note)
    raise error
