"""The example project's specs and policies, for the benchmarks."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parent.parent


def example_module(env: str) -> ModuleType:
    """``example_project/test_<env>.py``, imported under a private name."""
    path = ROOT / "example_project" / f"test_{env}.py"
    module_spec = importlib.util.spec_from_file_location(f"example_{env}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


def example_specs(env: str) -> list:
    """Every ``SafetySpec`` of the example file, in file order."""
    module = example_module(env)
    return [
        v.safety_spec for k, v in vars(module).items() if k.startswith("test_") and hasattr(v, "safety_spec")
    ]


def example_policy_path(env: str) -> Path:
    return ROOT / "example_project" / "policies" / f"{env}.zip"
