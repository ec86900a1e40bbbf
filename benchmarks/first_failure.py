"""Rollouts and wall time to the first counterexample: BO against random search.

The spec is a rare failure of the committed CartPole policy under the paper's bounds: the cart's
speed must stay below 0.71 m/s. Its failing volume is estimated by uniform sampling and printed.

    python benchmarks/first_failure.py --seeds 10 --budget 400

Writes ``benchmarks/results/first_failure.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from datetime import date
from pathlib import Path

import numpy as np

from pytest_policysafety import load_policy, safety_spec
from pytest_policysafety.falsify import SEARCHES
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.search.regions import FailureRegions

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "example_project" / "policies" / "cartpole.zip"
PAPER_BOUNDS = {
    "masspole": (0.05, 0.15),
    "length": (0.4, 0.6),
    "force_mag": (8.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}
SPEED_LIMIT = 0.71


@safety_spec(env="CartPole-v1", bounds=PAPER_BOUNDS)
def rare_speeding(trajectory):
    return SPEED_LIMIT - np.abs(trajectory.signal("x_dot")).max()


class Found(Exception):
    pass


def first_failure(search: str, seed: int, budget: int, actor, simulator) -> dict:
    spec = rare_speeding.safety_spec
    count = 0
    started = time.perf_counter()
    rollout_s = 0.0

    def evaluate(u):
        nonlocal count, rollout_s
        count += 1
        t = time.perf_counter()
        trajectory = simulator.rollout(actor, spec.space.to_params(spec.space.from_unit(u)), seed)
        rollout_s += time.perf_counter() - t
        robustness = spec.robustness(trajectory)
        if min(robustness.values()) < 0:
            raise Found
        return robustness

    try:
        SEARCHES[search]().run(evaluate, FailureRegions(spec.space.dim, spec.distinct_radius), budget, seed)
        hit = None
    except Found:
        hit = count
    return {"rollouts": hit, "wall_s": time.perf_counter() - started, "rollout_s": rollout_s}


def failing_volume(actor, simulator, samples: int) -> float:
    spec = rare_speeding.safety_spec
    rng = np.random.default_rng(12345)
    fails = 0
    for _ in range(samples):
        params = spec.space.to_params(spec.space.from_unit(rng.random(spec.space.dim)))
        fails += min(spec.robustness(simulator.rollout(actor, params, 0)).values()) < 0
    return fails / samples


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument("--volume-samples", type=int, default=5000)
    args = parser.parse_args()
    spec = rare_speeding.safety_spec
    simulator = Simulator(spec.name, spec.env, spec.space)
    policy = load_policy(POLICY)
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
    volume = failing_volume(actor, simulator, args.volume_samples)
    runs: dict[str, list[dict]] = {"bo": [], "random": []}
    for seed in range(args.seeds):  # interleaved, so both searches see the same machine load
        for search in runs:
            runs[search].append(first_failure(search, seed, args.budget, actor, simulator))
    out = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
        "command": f"python benchmarks/first_failure.py --seeds {args.seeds} --budget {args.budget}",
        "failing_volume": volume,
        "volume_samples": args.volume_samples,
        "budget": args.budget,
        "runs": runs,
    }
    path = ROOT / "benchmarks" / "results" / "first_failure.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"failing volume {volume:.4f} ({args.volume_samples} uniform rollouts); budget {args.budget}")
    print(
        "| search | found (of seeds) | median rollouts to first failure | min-max | median wall s "
        "| median search overhead s |"
    )
    print("|---|---|---|---|---|---|")
    for name, rs in runs.items():
        counts = [r["rollouts"] if r["rollouts"] is not None else args.budget + 1 for r in rs]
        found = sum(r["rollouts"] is not None for r in rs)
        print(
            f"| {name} | {found}/{len(rs)} | {statistics.median(counts):g} | {min(counts)}-{max(counts)} | "
            f"{statistics.median(r['wall_s'] for r in rs):.2f} | "
            f"{statistics.median(r['wall_s'] - r['rollout_s'] for r in rs):.2f} |"
        )


if __name__ == "__main__":
    main()
