"""Sample efficiency against two search settings: the EI polish budget and the refit start.

1. Rollouts to the first counterexample on the rare CartPole failure of ``first_failure.py``
   (7 dimensions, about 0.7% failing volume), BO only, seeds 0 to ``--seeds - 1``, with each EI
   maximiser in turn: the polish capped at each of ``--caps`` L-BFGS-B iterations; the default
   cap with each of ``--ftols`` as the stopping tolerance instead of ``POLISH_FTOL``; and
   ``local rounds``, the maximiser it replaced (three rounds of 128 local random points, kept in
   ``overhead.py``).
2. Distinct counterexamples in 40 rollouts of the example spec
   ``test_pole_upright_with_heavier_pole`` (7 dimensions, most of the box fails), seeds 0 to
   ``--seeds - 1``, and the rare failure's rollouts, with the hyperparameter refit started cold
   (from the defaults, as ``PredicateGP`` does) and warm (from the previous optimum, as the
   replaced implementation did; kept here only).

Rollout and failure counts are exact (the search is deterministic); CPU seconds are noisy.

    python benchmarks/search_settings.py --seeds 40

Writes ``benchmarks/results/search_settings.json`` and prints two Markdown tables.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import time
from datetime import date

import first_failure
from examples import example_module, example_policy_path
from overhead import local_rounds_maximise
from threadpoolctl import threadpool_limits

from pytest_policysafety import load_policy
from pytest_policysafety.falsify import find_counterexamples
from pytest_policysafety.search import acquisition, bo
from pytest_policysafety.search.acquisition import POLISH_FTOL, maximise
from pytest_policysafety.search.gp import PredicateGP


class WarmStartGP(PredicateGP):
    """The replaced refit start: L-BFGS-B from the previous optimum instead of the defaults."""

    def _refit(self, x, z):
        self._initial = self.theta.copy()
        super()._refit(x, z)


def rare_failure_rollouts(seeds: int, budget: int) -> tuple[list[int], float]:
    """Rollouts to the first failure (``budget + 1`` when none) per seed, and the CPU seconds, of
    the sequential search (``batch=1``), which is what the settings compared here were tuned on."""
    robustness, _, dim = first_failure.cartpole_problem(1)
    started = time.process_time()
    runs = [first_failure.first_failure("bo", s, budget, 1, robustness, dim) for s in range(seeds)]
    counts = [r["rollouts"] if r["rollouts"] is not None else budget + 1 for r in runs]
    return counts, time.process_time() - started


def heavy_pole_distinct(seeds: int, budget: int) -> list[int]:
    """Distinct counterexamples in ``budget`` rollouts of the heavier-pole example spec, per seed."""
    spec = example_module("cartpole").test_pole_upright_with_heavier_pole.safety_spec
    policy = load_policy(example_policy_path("cartpole"))
    return [
        len(find_counterexamples(spec, policy, budget=budget, seed=s, search="bo").counterexamples)
        for s in range(seeds)
    ]


def summary(counts: list[int]) -> str:
    return f"{statistics.median(counts):g} | {statistics.mean(counts):.1f} | {min(counts)}-{max(counts)}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=40)
    parser.add_argument("--caps", type=int, nargs="+", default=[10, 20, 40, 100])
    parser.add_argument("--ftols", type=float, nargs="+", default=[2.2e-9, 1e-4])
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument("--heavy-budget", type=int, default=40)
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search

    settings = {"local rounds": (local_rounds_maximise, POLISH_FTOL)}
    for cap in args.caps:
        settings[f"polish, at most {cap}"] = (functools.partial(maximise, polish_iterations=cap), POLISH_FTOL)
    default_cap = maximise.__kwdefaults__["polish_iterations"]
    for ftol in args.ftols:
        settings[f"polish, at most {default_cap}, ftol {ftol:g}"] = (maximise, ftol)
    maximisers = {}
    for name, (maximiser, ftol) in settings.items():
        bo.maximise, acquisition.POLISH_FTOL = maximiser, ftol
        counts, cpu_s = rare_failure_rollouts(args.seeds, args.budget)
        maximisers[name] = {"rollouts": counts, "cpu_s": cpu_s}
    bo.maximise, acquisition.POLISH_FTOL = maximise, POLISH_FTOL

    starts = {}
    for name, model in {"cold (defaults)": PredicateGP, "warm (previous optimum)": WarmStartGP}.items():
        bo.PredicateGP = model
        counts, cpu_s = rare_failure_rollouts(args.seeds, args.budget)
        starts[name] = {"heavy_pole_distinct": heavy_pole_distinct(args.seeds, args.heavy_budget)}
        starts[name].update({"rollouts": counts, "cpu_s": cpu_s})
    bo.PredicateGP = PredicateGP

    caps = " ".join(map(str, args.caps))
    ftols = " ".join(f"{f:g}" for f in args.ftols)
    out = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "command": f"python benchmarks/search_settings.py --seeds {args.seeds} --caps {caps} --ftols {ftols}",
        "budget": args.budget,
        "heavy_budget": args.heavy_budget,
        "maximisers": maximisers,
        "refit_starts": starts,
    }
    path = first_failure.ROOT / "benchmarks" / "results" / "search_settings.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"| EI maximiser | rollouts to first failure: median | mean | min-max | CPU s ({args.seeds} seeds) |"
    )
    print("|---|---|---|---|---|")
    for name, row in maximisers.items():
        print(f"| {name} | {summary(row['rollouts'])} | {row['cpu_s']:.1f} |")
    print()
    print(
        f"| refit start | distinct failures in {args.heavy_budget} rollouts (heavier pole): median | mean "
        "| min-max | rollouts to first failure (rare): median | mean | min-max |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, row in starts.items():
        print(f"| {name} | {summary(row['heavy_pole_distinct'])} | {summary(row['rollouts'])} |")


if __name__ == "__main__":
    main()
