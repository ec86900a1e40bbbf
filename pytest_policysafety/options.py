"""The plugin's options, read from the command line or the ini file. Cheap to import."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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
    refine_out: str | None = None
    refine_iterations: int = 3
    refine_steps: int = 20_000
    refine_beta: float = 10.0
    refine_clip: float = 0.2
    refine_lr: float = 1e-3
    refine_epochs: int = 30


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

    def given(name: str, minimum: float, default: float, kind: type = int) -> float:
        value = _number(config, name, name, minimum, kind)
        return default if value is None else value

    return Options(
        policy=_path(config, "policy", "safety_policy"),
        budget=_number(config, "safety_budget", "safety_budget", 1),
        seed=_number(config, "safety_seed", "safety_seed", 0),
        search=search,
        report=_path(config, "safety_report", "safety_report"),
        refine=bool(config.getoption("refine") or config.getini("refine")),
        refine_out=_path(config, "refine_out", "refine_out"),
        refine_iterations=given("refine_iterations", 1, 3),
        refine_steps=given("refine_steps", 1, 20_000),
        refine_beta=given("refine_beta", 0.0, 10.0, float),
        refine_clip=given("refine_clip", 1e-6, 0.2, float),
        refine_lr=given("refine_lr", 1e-9, 1e-3, float),
        refine_epochs=given("refine_epochs", 1, 30),
    )
