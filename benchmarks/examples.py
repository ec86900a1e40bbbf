"""What the benchmarks share: the example project's specs and policies, and where results go.

Results: ``benchmarks/results/<script>/<run>.json``, one committed summary per run; raw rows
(per point, per failure) as ``.json.gz`` beside it (:func:`save_json` compresses by suffix).
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import os
import platform
from importlib import metadata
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


#: The libraries whose floating point a rollout, a GP fit or a PPO update runs through.
LIBRARIES = ("numpy", "scipy", "torch", "gymnasium", "box2d", "stable-baselines3")


def machine() -> dict[str, Any]:
    """What a result's figures hold for: the processor (model name, family and model, which
    tell processor generations apart where the name does not), its core count, Python and the
    installed versions of ``LIBRARIES`` (None for one not installed). A search is bit for bit
    the same only on the same processor type with the same versions."""
    cpu: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model") and key not in cpu:
                    cpu[key] = value.strip()
                if not line.strip() and cpu:  # the first processor's block is enough
                    break
    except OSError:
        pass
    versions: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "processor": cpu.get("model name") or platform.processor() or platform.machine(),
        "cpu_family": cpu.get("cpu family"),
        "cpu_model": cpu.get("model"),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "versions": versions,
    }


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
