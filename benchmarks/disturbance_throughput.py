"""CartPole rollout throughput with and without disturbances, and against an older package.

Configurations, each ``Simulator.rollout`` of the shipped policy at horizon 500:

* ``plain``: bounds ``masspole`` only: no disturbance, so no per-step work is added;
* ``constant push``: ``push`` as a constant bound (a signal that never changes);
* ``push, 25 segments``: ``push`` as ``piecewise_constant(..., segments=25)``.

``--baseline DIR`` also times ``plain`` with the package found in DIR (a checkout of the code
before disturbances, e.g. ``git archive <commit> pytest_policysafety | tar -x -C DIR``), in a
subprocess, alternating with this package's ``plain`` in another subprocess, so both see the
same load. Every figure is the median of ``--repeats`` runs, in steps per CPU second of the
process (``time.process_time``), which other processes on a shared machine disturb far less than
wall time.

    python benchmarks/disturbance_throughput.py --steps 20000 --repeats 7 --baseline /tmp/base

Writes ``benchmarks/results/disturbance_throughput/summary.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

from examples import machine, result_path

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "example_project" / "policies" / "cartpole.zip"
HORIZON = 500


def rate(config: str, steps: int) -> float:
    """Steps per CPU second of ``config``'s rollouts, over at least ``steps`` steps (CPU time of
    this process, not wall time: on a shared machine wall time mostly measures the others)."""
    import numpy as np

    from pytest_policysafety import load_policy
    from pytest_policysafety.rollout import Simulator
    from pytest_policysafety.space import ParameterSpace

    bounds: dict = {"masspole": (0.09, 0.11)}
    if config == "constant push":
        bounds["push"] = (-4.0, 4.0)
    elif config == "push, 25 segments":
        from pytest_policysafety import piecewise_constant

        bounds["push"] = piecewise_constant((-4.0, 4.0), segments=25)
    space = ParameterSpace("throughput", bounds)
    sim = Simulator("throughput", "CartPole-v1", space, horizon=HORIZON)
    actor = load_policy(POLICY).bind(sim.env.observation_space, sim.env.action_space)
    rng = np.random.default_rng(0)
    done = 0
    sim.rollout(actor, space.uniform(rng), 0)  # warm-up
    started = time.process_time()
    while done < steps:
        done += len(sim.rollout(actor, space.uniform(rng), 0))
    return done / (time.process_time() - started)


def in_subprocess(package_root: Path, steps: int) -> float:
    """``plain``'s rate with the package in ``package_root`` (first on the path), in a new process."""
    env = {**os.environ, "PYTHONPATH": str(package_root)}
    command = [sys.executable, __file__, "--plain-only", "--steps", str(steps)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    where, value = out.stdout.split()
    assert Path(where).resolve().is_relative_to(package_root.resolve()), where
    return float(value)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--baseline", type=Path, default=None)
    parser.add_argument("--plain-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.plain_only:
        import pytest_policysafety

        print(Path(pytest_policysafety.__file__).parent, rate("plain", args.steps))
        return
    configs = ["plain", "constant push", "push, 25 segments"]
    rates: dict[str, list[float]] = {c: [] for c in configs}
    if args.baseline is not None:
        rates["plain, baseline package (subprocess)"] = []
        rates["plain, this package (subprocess)"] = []
    for _ in range(args.repeats):
        for config in configs:
            rates[config].append(rate(config, args.steps))
        if args.baseline is not None:
            rates["plain, baseline package (subprocess)"].append(in_subprocess(args.baseline, args.steps))
            rates["plain, this package (subprocess)"].append(in_subprocess(ROOT, args.steps))
    medians = {c: statistics.median(r) for c, r in rates.items()}
    out = {
        "date": date.today().isoformat(),
        "command": "python benchmarks/disturbance_throughput.py "
        f"--steps {args.steps} --repeats {args.repeats}" + (" --baseline DIR" if args.baseline else ""),
        "machine": machine(),
        "note": "shared 2-core machine (other test runs alongside): compare rows, not absolutes",
        "median_steps_per_cpu_s": medians,
        "all_steps_per_cpu_s": rates,
    }
    path = result_path(__file__, "summary.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print("| configuration | steps per CPU s (median) | vs plain |")
    print("|---|---|---|")
    for config, value in medians.items():
        print(f"| {config} | {value:,.0f} | {value / medians['plain']:.2f} |")


if __name__ == "__main__":
    main()
