"""Speed-up of a spec's search against ``--safety-workers``: ``docs/benchmarks.md``.

For one example spec per environment: ``find_counterexamples`` at the spec's budget with 1, 2, ...
worker processes, interleaved, ``--repeats`` times; the median wall time of each, the speed-up
over one worker, and a check that every worker count found the same counterexamples.

    python benchmarks/workers.py cartpole lunarlander bipedalwalker --workers 1 2 --repeats 3

Writes ``benchmarks/results/workers/summary.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from datetime import date

from examples import example_policy_path, example_specs, machine, result_path

from pytest_policysafety import find_counterexamples, load_policy

SPECS = {
    "cartpole": "test_pole_upright_with_heavier_pole",
    "pendulum": "test_swing_up_costs_at_most_300",
    "lunarlander": "test_lands_between_the_flags_in_wind",
    "bipedalwalker": "test_recovers_from_a_small_tilt",
}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="+", choices=sorted(SPECS))
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--budget", type=int, default=None, help="override the spec's budget")
    args = parser.parse_args()
    rows = {}
    for env in args.envs:
        spec = next(s for s in example_specs(env) if s.name == SPECS[env])
        policy = load_policy(example_policy_path(env))
        times: dict[int, list[float]] = {w: [] for w in args.workers}
        found: dict[int, list] = {}
        for _ in range(args.repeats):
            for workers in args.workers:
                started = time.perf_counter()
                result = find_counterexamples(spec, policy, budget=args.budget, workers=workers)
                times[workers].append(time.perf_counter() - started)
                found[workers] = [e.robustness for e in result.evaluations]
                steps = sum(len(c.trajectory) for c in result.failures)
        same = all(found[w] == found[args.workers[0]] for w in args.workers)
        base = statistics.median(times[args.workers[0]])
        rows[env] = {
            "spec": spec.name,
            "budget": len(result.evaluations),
            "same_results": same,
            "failing": len(result.failures),
            "failing_steps": steps,
            "wall_s": {str(w): times[w] for w in args.workers},
            "median_s": {str(w): statistics.median(times[w]) for w in args.workers},
            "speedup": {str(w): base / statistics.median(times[w]) for w in args.workers},
        }
        print(env, rows[env]["median_s"], rows[env]["speedup"], "same" if same else "DIFFERENT", flush=True)
    out = result_path(__file__, "summary.json")
    payload = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": "python benchmarks/workers.py " + " ".join(args.envs),
        "cores": len(os.sched_getaffinity(0)),
        "results": rows,
    }
    out.write_text(json.dumps(payload, indent=1) + "\n")
    columns = " | ".join(f"{w} workers s (x)" for w in args.workers)
    print(f"| env | spec | rollouts | {columns} | same |")
    print("|" + "---|" * (4 + len(args.workers)))
    for env, row in rows.items():
        cells = " | ".join(
            f"{row['median_s'][str(w)]:.2f} ({row['speedup'][str(w)]:.2f}x)" for w in args.workers
        )
        print(f"| {env} | {row['spec']} | {row['budget']} | {cells} | {row['same_results']} |")


if __name__ == "__main__":
    main()
