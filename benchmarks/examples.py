"""What the benchmarks share: the example project's specs and policies, and where results go.

Results: ``benchmarks/results/<script>/<run>.json``, one committed summary per run; raw rows
(per point, per failure) as ``.json.gz`` beside it (:func:`save_json` compresses by suffix).
"""

from __future__ import annotations

import gzip
import importlib.util
import json
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def result_path(script: str, name: str) -> Path:
    """``benchmarks/results/<script>/<name>`` (the folder made if missing); ``script``: the
    benchmark's file stem, or its ``__file__``."""
    folder = RESULTS / Path(script).stem
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name


def save_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON; gzip-compressed (reproducibly: no timestamp) when
    ``path`` ends in ``.gz``."""
    text = json.dumps(data, indent=1) + "\n"
    if path.suffix == ".gz":
        path.write_bytes(gzip.compress(text.encode(), mtime=0))
    else:
        path.write_text(text)
    return path


def load_json(path: Path) -> Any:
    """Read what :func:`save_json` wrote."""
    raw = path.read_bytes()
    return json.loads(gzip.decompress(raw) if path.suffix == ".gz" else raw)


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


def parse_seeds(text: str) -> list[int]:
    """``"0-5"`` -> [0, 1, ..., 5] (both ends included); ``"0,3,7"`` -> [0, 3, 7]."""
    if "-" in text:
        low, high = text.split("-")
        return list(range(int(low), int(high) + 1))
    return [int(s) for s in text.split(",")]
