"""One refinement round, many seeds: how much of a setting's effect is pi_c's luck.

A refinement round's result hangs on its pi_c (PPO from a seed) more than on most settings: on
LunarLander two seeds of the same round gave 11 and 32 failing rollouts in the same three
further searches. So a setting is compared here over several refinement seeds, each round
judged by a measure with less spread than a BO search's count: the number of ``--draws``
uniform draws of the spec's box (the world of the spec's seed) that pi_new fails, against
pi_old's on the same draws, with the known failures replayed and the nominal reward.

    python benchmarks/refine_replicates.py lunarlander --seeds 0-5 --variants learning_rate=1e-3 default

Each variant is ``name`` or ``field=value[,field=value]`` over :class:`RefineSettings` fields
(``default``: the library's defaults). pi_old's first search (the spec's seed and budget) is
run once and shared. Writes ``benchmarks/results/refine_replicates/<--out>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from datetime import date

from examples import example_policy_path, machine, parse_seeds, result_path
from refinement import load_spec, uniform_failing

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.algorithm import SpecFailures, refine_policy
from pytest_policysafety.refine.evidence import (
    known_of,
    nominal_states_and_reward,
    replay_known,
)
from pytest_policysafety.refine.settings import RefineSettings


def parse_variant(text: str) -> dict:
    if text == "default":
        return {}
    defaults = RefineSettings()
    out: dict = {}
    for part in text.split(","):
        name, value = part.split("=")
        if not hasattr(defaults, name):
            raise SystemExit(f"unknown RefineSettings field {name!r}")
        default = getattr(defaults, name)
        if isinstance(default, str):
            out[name] = value
        else:  # a number; None stands for one (the correction's learning rate)
            out[name] = float(value) if default is None else type(default)(float(value))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("env", choices=["cartpole", "pendulum", "lunarlander", "bipedalwalker"])
    parser.add_argument("--seeds", default="0-5", help="refinement seeds, e.g. 0-5 or 0,3,7")
    parser.add_argument("--variants", nargs="+", default=["default"])
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--out", default="replicates.json")
    args = parser.parse_args()
    spec = load_spec(args.env)
    policy = load_policy(example_policy_path(args.env))
    before = find_counterexamples(spec, policy)
    known = known_of(before.failures)
    old_failing = uniform_failing(spec, policy, args.draws)
    old_reward = nominal_states_and_reward(spec, policy, 20, 0)[1]
    print(
        f"pi_old: {len(before.failures)} failing in its first search, "
        f"{old_failing} of {args.draws} uniform draws, reward {old_reward:.1f}",
        flush=True,
    )
    rows = []
    for variant in args.variants:
        overrides = parse_variant(variant)
        for seed in parse_seeds(args.seeds):
            settings = dataclasses.replace(RefineSettings(), seed=seed, **overrides)
            started = time.perf_counter()
            refined = refine_policy(policy, [SpecFailures(spec, before.failures)], settings)
            row = {
                "variant": variant,
                "seed": seed,
                "corrected_trajectories": refined.corrected_trajectories,
                "corrected_states": refined.corrected_states,
                "correction_epochs": refined.stats.get("epochs"),
                "correction_kept_epoch": refined.stats.get("best_epoch"),
                "refine_s": time.perf_counter() - started,
                "known_failing": sum(replay_known(spec, refined.policy, known)),
                "uniform_failing": uniform_failing(spec, refined.policy, args.draws),
                "reward": nominal_states_and_reward(spec, refined.policy, 20, 0)[1],
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for variant in args.variants:
        mine = [r for r in rows if r["variant"] == variant]
        summary[variant] = {
            "uniform_failing_median": statistics.median(r["uniform_failing"] for r in mine),
            "uniform_failing": [r["uniform_failing"] for r in mine],
            "known_failing": [r["known_failing"] for r in mine],
            "reward_median": statistics.median(r["reward"] for r in mine),
        }
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/refine_replicates.py {args.env} --seeds {args.seeds} "
        f"--variants {' '.join(args.variants)} --draws {args.draws}",
        "pi_old": {
            "first_search_failing": len(before.failures),
            "uniform_failing": old_failing,
            "reward": old_reward,
        },
        "summary": summary,
        "rows": rows,
    }
    result_path(__file__, args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"| variant | pi_new fails of {args.draws} uniform draws (pi_old {old_failing}), median (per seed) "
        f"| known failing (of {len(known)}) | reward, median (pi_old {old_reward:.1f}) |"
    )
    print("|---|---|---|---|")
    for variant, s in summary.items():
        print(
            f"| {variant} | {s['uniform_failing_median']:g} ({', '.join(map(str, s['uniform_failing']))}) | "
            f"{', '.join(map(str, s['known_failing']))} | {s['reward_median']:.1f} |"
        )


if __name__ == "__main__":
    main()
