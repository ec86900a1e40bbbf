"""Rollouts and wall time to the first counterexample: BO against random search.

Problems:

* ``cartpole``: a rare failure of the committed CartPole policy under the paper's bounds: the
  cart's speed must stay below 0.71 m/s. Its failing volume is estimated by uniform sampling.
* ``styblinski-1%`` and ``styblinski-0.1%``: the 4-D Styblinski-Tang function (16 local minima)
  on the unit cube, failing below the level whose sub-level set fills 1% (0.1%) of the cube
  (the level is estimated from a million uniform points). No simulator: the search alone.

A search's count is every rollout of every batch up to and including the batch with the first
failure (BO proposes ``--batch`` points at a time; all of a batch is paid for).

    python benchmarks/first_failure.py --seeds 10 --budget 400

Writes ``benchmarks/results/first_failure/<--out>.json`` and prints a Markdown table per problem.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from datetime import date
from pathlib import Path

import numpy as np
from examples import machine, result_path, save_json
from threadpoolctl import threadpool_limits

from pytest_policysafety import load_policy, safety_spec
from pytest_policysafety.falsify import SEARCHES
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


def styblinski_tang(u: np.ndarray) -> np.ndarray:
    """The 4-D Styblinski-Tang function of points ``u`` (m, 4) of the unit cube, mapped to [-5, 5]."""
    x = 10.0 * u - 5.0
    return 0.5 * (x**4 - 16 * x**2 + 5 * x).sum(axis=1)


def analytic_problem(fraction: float) -> tuple[Callable[[np.ndarray], np.ndarray], float, float]:
    """(robustness of points (m, 4) -> (m,), failing volume, level) for a sub-level set of ``fraction``."""
    values = styblinski_tang(np.random.default_rng(12345).random((1_000_000, 4)))
    level = float(np.quantile(values, fraction))
    return (lambda u: styblinski_tang(u) - level), float(np.mean(values < level)), level


def spec_problem(spec, samples: int) -> tuple[Callable[[np.ndarray], np.ndarray], float, int]:
    """``(robustness, volume, dim)`` of a spec run with the committed CartPole policy: robustness
    maps unit-cube points (n, dim) to each rollout's lowest robustness (n,), reset seed 0; volume
    is the failing fraction of ``samples`` uniform points."""
    simulator = spec.simulator()
    actor = load_policy(POLICY).bind(simulator.env.observation_space, simulator.env.action_space)

    def robustness(us: np.ndarray) -> np.ndarray:
        out = []
        for u in us:
            trajectory = simulator.rollout(actor, spec.space.to_params(spec.space.from_unit(u)), 0)
            out.append(min(spec.robustness(trajectory).values()))
        return np.array(out)

    rng = np.random.default_rng(12345)
    volume = float(np.mean(robustness(rng.random((samples, spec.space.dim))) < 0))
    return robustness, volume, spec.space.dim


def cartpole_problem(samples: int) -> tuple[Callable[[np.ndarray], np.ndarray], float, int]:
    """The rare CartPole failure (:func:`spec_problem` of ``rare_speeding``)."""
    return spec_problem(rare_speeding.safety_spec, samples)


def first_failure(search: str, seed: int, budget: int, batch: int, robustness, dim: int) -> dict:
    count = 0
    started = time.perf_counter()
    rollout_s = 0.0

    def evaluate(us: np.ndarray) -> list[dict[str, float]]:
        nonlocal count, rollout_s
        count += len(us)
        t = time.perf_counter()
        values = robustness(us)
        rollout_s += time.perf_counter() - t
        if (values < 0).any():
            raise Found
        return [{"robustness": float(v)} for v in values]

    try:
        SEARCHES[search](batch=batch).run(evaluate, FailureRegions(dim, 0.1), budget, seed)
        hit = None
    except Found:
        hit = count
    return {"rollouts": hit, "wall_s": time.perf_counter() - started, "rollout_s": rollout_s}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument(
        "--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1"
    )
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument("--batch", type=int, default=4, help="BO's batch size (the random search uses 1)")
    parser.add_argument("--volume-samples", type=int, default=5000)
    parser.add_argument(
        "--searches", nargs="+", default=["bo", "random"], help="random search is unchanged by BO's settings"
    )
    parser.add_argument("--problems", nargs="+", default=["cartpole", "styblinski-1%", "styblinski-0.1%"])
    parser.add_argument(
        "--out", default="batches-of-4", help="run name: benchmarks/results/first_failure/<out>.json"
    )
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    problems = {}
    for name in args.problems:
        if name == "cartpole":
            robustness, volume, dim = cartpole_problem(args.volume_samples)
        else:
            robustness, volume, _ = analytic_problem(float(name.split("-")[1].rstrip("%")) / 100)
            dim = 4
        runs: dict[str, list[dict]] = {s: [] for s in args.searches}
        for seed in range(
            args.first_seed, args.first_seed + args.seeds
        ):  # interleaved, so both searches see the same machine load
            for search in runs:
                batch = args.batch if search == "bo" else 1
                runs[search].append(first_failure(search, seed, args.budget, batch, robustness, dim))
        problems[name] = {"failing_volume": volume, "dim": dim, "runs": runs}
        print(f"\n{name}: failing volume {volume:.4f}; budget {args.budget}; BO batch {args.batch}")
        print(
            "| search | found (of seeds) | median rollouts to first failure | min-max | median wall s "
            "| mean | median search overhead s |"
        )
        print("|---|---|---|---|---|---|---|")
        for search, rs in runs.items():
            counts = [r["rollouts"] if r["rollouts"] is not None else args.budget + 1 for r in rs]
            found = sum(r["rollouts"] is not None for r in rs)
            print(
                f"| {search} | {found}/{len(rs)} | {statistics.median(counts):g} | "
                f"{min(counts)}-{max(counts)} | {statistics.median(r['wall_s'] for r in rs):.2f} | "
                f"{statistics.mean(counts):.1f} | "
                f"{statistics.median(r['wall_s'] - r['rollout_s'] for r in rs):.2f} |",
                flush=True,
            )
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/first_failure.py --seeds {args.seeds} --first-seed {args.first_seed} "
        f"--budget {args.budget} "
        f"--searches {' '.join(args.searches)} --batch {args.batch} --out {args.out}",
        "volume_samples": args.volume_samples,
        "budget": args.budget,
        "batch": args.batch,
        "problems": problems,
    }
    save_json(result_path(__file__, f"{args.out}.json"), out)


if __name__ == "__main__":
    main()
