"""Search at 20-40 parameters (disturbance signals): rollouts to the first failure, BO against random.

Problems:

* ``synthetic-40d``: 40 parameters of which 4 matter: the 4-D Styblinski-Tang function (as in
  ``first_failure.py``) of dimensions 0, 13, 26 and 39 of the unit cube, failing below the level
  whose sub-level set fills 0.1% of the cube (estimated from a million uniform points). The
  other 36 dimensions change nothing. No simulator: the search alone.
* ``cartpole-push-25``: the committed CartPole policy under ``push =
  piecewise_constant((-AMPLITUDE, AMPLITUDE), segments=25)`` over 500 steps, failing when the
  pole tilts past 0.2 rad. Real rollouts; its failing volume is estimated by uniform sampling.

For each seed both searches run (interleaved, so they see the same machine load) until the
first failure or the budget. A search's count is every rollout of every batch up to and
including the batch with the first failure (BO proposes ``--batch`` points at a time). Search
overhead per rollout: (wall time - time in rollouts) / rollouts, over the same run.

    python benchmarks/high_dim_search.py --seeds 5

Writes ``benchmarks/results/high_dim_search/<--out>.json`` and prints a Markdown table per problem.
"""

from __future__ import annotations

import argparse
import statistics
from datetime import date
from pathlib import Path

import numpy as np
from examples import machine, result_path, save_json
from first_failure import first_failure, spec_problem, styblinski_tang
from threadpoolctl import threadpool_limits

from pytest_policysafety import piecewise_constant, safety_spec

ROOT = Path(__file__).resolve().parent.parent
RELEVANT = [0, 13, 26, 39]
AMPLITUDE = 7.5
SEGMENTS = 25


def synthetic_problem(dim: int = 40, fraction: float = 0.001):
    """(robustness of points (m, dim) -> (m,), failing volume, dim)."""
    values = styblinski_tang(np.random.default_rng(12345).random((1_000_000, 4)))
    level = float(np.quantile(values, fraction))
    return (lambda u: styblinski_tang(u[:, RELEVANT]) - level), float(np.mean(values < level)), dim


@safety_spec(
    env="CartPole-v1",
    bounds={"push": piecewise_constant((-AMPLITUDE, AMPLITUDE), segments=SEGMENTS)},
    horizon=500,
)
def upright_under_pushes(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--bo-budget", type=int, default=200)
    parser.add_argument("--random-budget", type=int, default=3000, help="synthetic problem")
    parser.add_argument("--cartpole-random-budget", type=int, default=600, help="real rollouts cost more")
    parser.add_argument("--batch", type=int, default=4, help="BO's batch size (the random search uses 1)")
    parser.add_argument("--volume-samples", type=int, default=1000)
    parser.add_argument(
        "--searches", nargs="+", default=["bo", "random"], help="random search is unchanged by BO's settings"
    )
    parser.add_argument("--problems", nargs="+", default=["synthetic-40d", "cartpole-push-25"])
    parser.add_argument(
        "--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1"
    )
    parser.add_argument(
        "--out", default="trust-region", help="run name: benchmarks/results/high_dim_search/<out>.json"
    )
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    problems = {}
    for name in args.problems:
        random_budget = args.random_budget if name == "synthetic-40d" else args.cartpole_random_budget
        budgets = {"bo": args.bo_budget, "random": random_budget}
        if name == "synthetic-40d":
            robustness, volume, dim = synthetic_problem()
        else:
            robustness, volume, dim = spec_problem(upright_under_pushes.safety_spec, args.volume_samples)
        runs: dict[str, list[dict]] = {s: [] for s in args.searches}
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            for search in runs:
                batch = args.batch if search == "bo" else 1
                run = first_failure(search, seed, budgets[search], batch, robustness, dim)
                spent = run["rollouts"] or budgets[search]
                run["overhead_ms_per_rollout"] = 1000 * (run["wall_s"] - run["rollout_s"]) / spent
                runs[search].append(run)
                print(name, search, seed, run, flush=True)
        problems[name] = {"failing_volume": volume, "dim": dim, "budgets": budgets, "runs": runs}
        print(f"\n{name}: d = {dim}, failing volume {volume:.4f}; budgets {budgets}; BO batch {args.batch}")
        print(
            "| search | found (of seeds) | median rollouts to first failure | min-max | overhead ms/rollout |"
        )
        print("|---|---|---|---|---|")
        for search, rs in runs.items():
            counts = [r["rollouts"] if r["rollouts"] is not None else budgets[search] + 1 for r in rs]
            found = sum(r["rollouts"] is not None for r in rs)
            overhead = statistics.median(r["overhead_ms_per_rollout"] for r in rs)
            print(
                f"| {search} | {found}/{len(rs)} | {statistics.median(counts):g} | "
                f"{min(counts)}-{max(counts)} | {overhead:.1f} |",
                flush=True,
            )
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/high_dim_search.py --seeds {args.seeds} "
        f"--first-seed {args.first_seed} "
        f"--bo-budget {args.bo_budget} "
        f"--random-budget {args.random_budget} --cartpole-random-budget {args.cartpole_random_budget} "
        f"--searches {' '.join(args.searches)} --batch {args.batch} --volume-samples {args.volume_samples} "
        f"--problems {' '.join(args.problems)} --out {args.out}",
        "push_amplitude_n": AMPLITUDE,
        "batch": args.batch,
        "problems": problems,
    }
    save_json(result_path(__file__, f"{args.out}.json"), out)


if __name__ == "__main__":
    main()
