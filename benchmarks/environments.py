"""Which example specs the shipped policies fail, and how often: ``docs/environments.md``.

For every ``@safety_spec`` in ``example_project/test_<env>.py``: BO and random search at the
spec's budget over ``--seeds`` seeds; median failing rollouts and failure modes, and the
shrunk counterexample of seed 0.

    python benchmarks/environments.py cartpole pendulum lunarlander bipedalwalker --seeds 3

Writes ``benchmarks/results/environments.json`` and prints Markdown.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from datetime import date

from examples import ROOT, example_policy_path, example_specs

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.result import format_params


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="+")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", default="environments.json")
    args = parser.parse_args()
    rows = []
    for env in args.envs:
        policy = load_policy(example_policy_path(env))
        for spec in example_specs(env):
            row = {"env": env, "spec": spec.name, "budget": spec.budget}
            for search in ("bo", "random"):
                runs = []
                for seed in range(args.seeds):
                    started = time.perf_counter()
                    result = find_counterexamples(spec, policy, search=search, seed=seed)
                    runs.append((result, time.perf_counter() - started))
                row[search] = {
                    "failing": [len(r.failures) for r, _ in runs],
                    "modes": [len(r.failure_modes) for r, _ in runs],
                    "first_failure_at": [r.first_failure_at for r, _ in runs],
                    "wall_s": [s for _, s in runs],
                    "rollout_s": [r.timing["rollout_s"] for r, _ in runs],
                    "search_overhead_s": [r.timing["search_s"] for r, _ in runs],
                }
                if search == "bo":
                    first = runs[0][0]
                    row["shrunk"] = (
                        None
                        if first.shrunk is None
                        else {
                            "params": format_params(first.shrunk.params),
                            "robustness": first.shrunk.robustness,
                            "saddle_step": first.shrunk.saddle_step,
                            "steps": len(first.shrunk.trajectory),
                        }
                    )
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = {
        "date": date.today().isoformat(),
        "command": f"python benchmarks/environments.py {' '.join(args.envs)} --seeds {args.seeds}",
        "results": rows,
    }
    (ROOT / "benchmarks" / "results" / args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| spec | budget | BO failing (median) | BO modes (median) | random failing | random modes "
        "| BO wall s (median) | BO overhead / rollout time (median) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        bo, rnd = r["bo"], r["random"]
        overhead = [o / t for o, t in zip(bo["search_overhead_s"], bo["rollout_s"], strict=True)]
        print(
            f"| {r['env']}: {r['spec']} | {r['budget']} | {statistics.median(bo['failing']):g} | "
            f"{statistics.median(bo['modes']):g} | {statistics.median(rnd['failing']):g} | "
            f"{statistics.median(rnd['modes']):g} | {statistics.median(bo['wall_s']):.1f} | "
            f"{statistics.median(overhead):.0%} |"
        )


if __name__ == "__main__":
    main()
