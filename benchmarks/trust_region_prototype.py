"""Prototype, not the package's search: a trust-region BO (after TuRBO-1, Eriksson et al. 2019)
for 20-40 parameters, on the problems of ``high_dim_search.py``, beside today's BO and random.

What differs from ``search/bo.py``'s ``BayesianSearch`` (which this does not change):

* initial design: ``--design`` Sobol points (default 10) instead of ``max(8, 2 d)`` (80 at d = 40,
  more than the 70-rollout target by itself);
* candidates: 1024 points in a box around the lowest robustness seen (the trust region), side
  ``L * l_j / geomean(l)`` per dimension from the GP's ARD length scales ``l_j``, each candidate
  changing each coordinate of the centre with probability ``min(1, 20 / d)``; ``L`` starts at 0.8,
  doubles after 3 batches that improve on the best, halves after ``ceil(d / q)`` that do not,
  and the region restarts from a fresh design below ``2^-7``;
* a batch is the ``q`` candidates of highest EI (no Kriging believer), so each iteration costs one
  GP fit and one prediction over the candidates;
* the GP is the package's ``PredicateGP`` (ARD Matern-5/2), refitted every 10 points.

    python benchmarks/trust_region_prototype.py --seeds 5

Writes ``benchmarks/results/trust_region_prototype.json`` and prints a Markdown table per problem.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from datetime import date
from pathlib import Path

import numpy as np
from first_failure import first_failure
from high_dim_search import cartpole_problem, synthetic_problem
from threadpoolctl import threadpool_limits

from pytest_policysafety.falsify import SEARCHES
from pytest_policysafety.search.acquisition import expected_improvement
from pytest_policysafety.search.bo import sobol_points
from pytest_policysafety.search.gp import PredicateGP

ROOT = Path(__file__).resolve().parent.parent


class TrustRegionSearch:
    name = "trust-region"

    def __init__(self, batch: int = 4, design: int = 10, candidates: int = 1024, refit_every: int = 10):
        self.batch, self.design, self.candidates, self.refit_every = batch, design, candidates, refit_every

    def run(self, evaluate, regions, budget: int, seed: int) -> None:
        dim = regions.dim
        rng = np.random.default_rng([seed, 0x7E])
        xs = list(sobol_points(dim, min(budget, self.design), rng))
        ys = [min(r.values()) for r in evaluate(np.array(xs))]
        gp = PredicateGP(dim, seed)
        length, successes, failures = 0.8, 0, 0
        fail_tolerance = math.ceil(max(4 / self.batch, dim / self.batch))
        last_refit = -self.refit_every
        best = min(ys)
        while len(xs) < budget:
            x, y = np.array(xs), np.array(ys)
            optimise = len(xs) - last_refit >= self.refit_every
            if optimise:
                last_refit = len(xs)
            gp.fit(x, y, optimise=optimise)
            centre = x[int(np.argmin(y))]
            weights = gp.length_scales / np.exp(np.mean(np.log(gp.length_scales)))
            low = np.clip(centre - weights * length / 2, 0, 1)
            high = np.clip(centre + weights * length / 2, 0, 1)
            raw = low + sobol_points(dim, self.candidates, rng) * (high - low)
            mask = rng.random((self.candidates, dim)) < min(1.0, 20.0 / dim)
            mask[np.arange(self.candidates), rng.integers(dim, size=self.candidates)] = True
            candidates = np.where(mask, raw, centre)
            allowed = regions.allowed(candidates)
            if allowed.any():
                candidates = candidates[allowed]
            mean, std = gp.predict(candidates)
            scores = expected_improvement(mean, std, float(y.min()))
            q = min(self.batch, budget - len(xs), len(candidates))
            picks = candidates[np.argsort(-scores)[:q]]
            new = [min(r.values()) for r in evaluate(picks)]
            xs.extend(picks)
            ys.extend(new)
            if min(new) < best - 1e-3 * abs(best):
                successes, failures = successes + 1, 0
            else:
                successes, failures = 0, failures + 1
            best = min(best, min(new))
            if successes >= 3:
                length, successes = min(2 * length, 1.6), 0
            elif failures >= fail_tolerance:
                length, failures = length / 2, 0
            if length < 2**-7:  # restart: a fresh design, the data kept
                length = 0.8
                fresh = list(sobol_points(dim, min(self.design, budget - len(xs)), rng))
                if fresh:
                    ys.extend(min(r.values()) for r in evaluate(np.array(fresh)))
                    xs.extend(fresh)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budget", type=int, default=200)
    parser.add_argument("--design", type=int, default=10)
    parser.add_argument("--problems", nargs="+", default=["synthetic-40d", "cartpole-push-25"])
    parser.add_argument("--volume-samples", type=int, default=200, help="cartpole: only reported")
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")
    SEARCHES["trust-region"] = lambda batch: TrustRegionSearch(batch=batch, design=args.design)
    problems = {}
    for name in args.problems:
        if name == "synthetic-40d":
            robustness, volume, dim = synthetic_problem()
        else:
            robustness, volume, dim = cartpole_problem(args.volume_samples)
        runs: dict[str, list[dict]] = {"trust-region": [], "bo": []}
        for seed in range(args.seeds):
            for search in runs:
                run = first_failure(search, seed, args.budget, 4, robustness, dim)
                spent = run["rollouts"] or args.budget
                run["overhead_ms_per_rollout"] = 1000 * (run["wall_s"] - run["rollout_s"]) / spent
                runs[search].append(run)
                print(name, search, seed, run, flush=True)
        problems[name] = {"dim": dim, "runs": runs}
        print(f"\n{name}: d = {dim}; budget {args.budget}; batch 4; trust-region design {args.design}")
        print("| search | found (of seeds) | median rollouts | min-max | overhead ms/rollout |")
        print("|---|---|---|---|---|")
        for search, rs in runs.items():
            counts = [r["rollouts"] if r["rollouts"] is not None else args.budget + 1 for r in rs]
            found = sum(r["rollouts"] is not None for r in rs)
            overhead = statistics.median(r["overhead_ms_per_rollout"] for r in rs)
            print(
                f"| {search} | {found}/{len(rs)} | {statistics.median(counts):g} | "
                f"{min(counts)}-{max(counts)} | {overhead:.1f} |",
                flush=True,
            )
    out = {
        "date": date.today().isoformat(),
        "machine": "2 cores, shared with other engineers' test runs: overhead times are inflated",
        "command": f"python benchmarks/trust_region_prototype.py --seeds {args.seeds} --budget {args.budget} "
        f"--design {args.design} --problems {' '.join(args.problems)} --volume-samples {args.volume_samples}",
        "problems": problems,
    }
    (ROOT / "benchmarks" / "results" / "trust_region_prototype.json").write_text(
        json.dumps(out, indent=1) + "\n"
    )


if __name__ == "__main__":
    main()
