"""Refinement evidence: failures before and after, reward, variation distance, cost.

For each example spec that the shipped policy fails: falsify (BO, the spec's budget), refine with
``--init`` (pi_c from pi_old's weights, or fresh), then re-check the refined policy with two
fresh falsifier seeds (not only the old counterexamples).

    python benchmarks/refinement.py cartpole pendulum --init old fresh --steps 20000

Writes ``benchmarks/results/refinement.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from datetime import date
from pathlib import Path

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.algorithm import (
    RefineSettings,
    SpecFailures,
    nominal_states_and_reward,
    paired_distance,
    refine_policy,
)

ROOT = Path(__file__).resolve().parent.parent
SPECS = {
    "cartpole": "test_pole_upright_with_heavier_pole",
    "pendulum": "test_swing_up_costs_at_most_300",
    "lunarlander": "test_lands_between_the_flags",
    "bipedalwalker": "test_hull_angle_stays_in_range",
}
RECHECK_SEEDS = (1000, 2000)


def load_spec(env: str):
    path = ROOT / "example_project" / f"test_{env}.py"
    module_spec = importlib.util.spec_from_file_location(f"example_{env}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return getattr(module, SPECS[env]).safety_spec


def run(env: str, init: str, steps: int, beta: float) -> dict:
    spec = load_spec(env)
    policy = load_policy(ROOT / "example_project" / "policies" / f"{env}.zip")
    before = find_counterexamples(spec, policy)
    started = time.perf_counter()
    refined = refine_policy(
        policy,
        [SpecFailures(spec, before.failures)],
        RefineSettings(subpolicy_steps=steps, init=init, beta=beta, seed=1),
    )
    refine_s = time.perf_counter() - started
    after = [find_counterexamples(spec, refined.policy, seed=s) for s in RECHECK_SEEDS]
    return {
        "env": env,
        "spec": spec.name,
        "init": init,
        "subpolicy_steps": steps,
        "beta": beta,
        "budget": spec.budget,
        "failing_before": len(before.failures),
        "distinct_before": len(before.counterexamples),
        "failing_after": [len(a.failures) for a in after],
        "distinct_after": [len(a.counterexamples) for a in after],
        "reward_before": nominal_states_and_reward(spec, policy, 20, 0)[1],
        "reward_after": nominal_states_and_reward(spec, refined.policy, 20, 0)[1],
        "variation_distance": paired_distance(spec, policy, refined.policy, before.failures, 100, 0),
        "corrected_trajectories": refined.corrected_trajectories,
        "corrected_states": refined.corrected_states,
        "refine_s": refine_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="+", choices=sorted(SPECS))
    parser.add_argument("--init", nargs="+", default=["old"], choices=["old", "fresh"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--beta", type=float, default=10.0)
    parser.add_argument("--out", default="refinement.json")
    args = parser.parse_args()
    rows = []
    for env in args.envs:
        for init in args.init:
            rows.append(run(env, init, args.steps, args.beta))
            print(json.dumps(rows[-1]), flush=True)
    out = {
        "date": date.today().isoformat(),
        "command": f"python benchmarks/refinement.py {' '.join(args.envs)} --init {' '.join(args.init)} "
        f"--steps {args.steps} --beta {args.beta:g}",
        "recheck_seeds": RECHECK_SEEDS,
        "results": rows,
    }
    (ROOT / "benchmarks" / "results" / args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| spec | pi_c init | failing before (distinct) | failing after, 2 fresh seeds "
        "| reward before -> after | D_v | pi_c steps | refine wall s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['env']}: {r['spec']} | {r['init']} | {r['failing_before']} ({r['distinct_before']}) | "
            f"{', '.join(map(str, r['failing_after']))} | "
            f"{r['reward_before']:.1f} -> {r['reward_after']:.1f} | "
            f"{r['variation_distance']:.3g} | {r['subpolicy_steps']} | {r['refine_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
