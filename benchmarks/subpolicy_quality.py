"""How good is pi_c itself? Its deterministic actor on uniform draws of the spec's box.

pi_c (refinement round 1's settings, on pi_old's first-search failures, from pi_old's weights)
is trained only from states before the failures' saddle steps; the correction then pulls pi_old
towards it on its corrected rollouts. This counts how many of ``--draws`` uniform draws of the
box (the spec's world) pi_c fails, against pi_old on the same draws, and pi_c's nominal reward.
``--seeds``: pi_c's PPO seeds (``refine_until_safe``'s round 1 with seed s uses s + 1).

    python benchmarks/subpolicy_quality.py lunarlander --seeds 1 2

Writes ``benchmarks/results/subpolicy_quality/<--out>``.
"""

from __future__ import annotations

import argparse
import json
from datetime import date

import torch
from examples import example_policy_path, machine, result_path
from refinement import load_spec, uniform_failing

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.algorithm import (
    SpecFailures,
    global_state_kept,
    saddle_starts,
)
from pytest_policysafety.refine.evidence import nominal_states_and_reward
from pytest_policysafety.refine.network import to_network
from pytest_policysafety.refine.settings import RefineSettings
from pytest_policysafety.refine.subpolicy import (
    SUBPOLICY_ENVS,
    StartsBeforeSaddle,
    subpolicy_as_policy,
    train_subpolicy,
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("env", choices=["cartpole", "pendulum", "lunarlander", "bipedalwalker"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--out", default="pi_c.json")
    args = parser.parse_args()
    settings = RefineSettings()
    spec = load_spec(args.env)
    old = load_policy(example_policy_path(args.env))
    before = find_counterexamples(spec, old)
    starts = saddle_starts([SpecFailures(spec, before.failures)])
    rows = [
        {
            "policy": "pi_old",
            "uniform_failing": uniform_failing(spec, old, args.draws),
            "reward": nominal_states_and_reward(spec, old, 20, 0)[1],
        }
    ]
    print(json.dumps(rows[-1]), flush=True)
    for seed in args.seeds:
        with global_state_kept():
            torch.set_num_threads(1)
            envs = [StartsBeforeSaddle(starts, settings.beta, settings.window) for _ in range(SUBPOLICY_ENVS)]
            model = train_subpolicy(
                envs, settings.subpolicy_steps, seed, init=to_network(old, envs[0].action_space)
            )
        pi_c = subpolicy_as_policy(model)
        rows.append(
            {
                "policy": "pi_c",
                "seed": seed,
                "uniform_failing": uniform_failing(spec, pi_c, args.draws),
                "reward": nominal_states_and_reward(spec, pi_c, 20, 0)[1],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/subpolicy_quality.py {args.env} --seeds "
        f"{' '.join(map(str, args.seeds))} --draws {args.draws}",
        "first_search_failing": len(before.failures),
        "draws": args.draws,
        "rows": rows,
    }
    result_path(__file__, args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
