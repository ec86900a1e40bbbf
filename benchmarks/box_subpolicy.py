"""Is the spec satisfiable near pi_old? pi_c trained over the whole box, judged on its own.

Refinement trains pi_c only from the states before each failure's saddle step. This benchmark
asks what a pi_c can reach when it is trained on the spec's whole box: PPO from pi_old's actor
weights (as ``--refine`` starts pi_c), reward ``R + beta * phi``, on episodes that start half at
step 0 of uniform draws of the box (the world of the spec's seed) and half in the windows before
pi_old's failures (the first search's). The trained pi_c itself is then judged as
``refine_replicates.py`` judges pi_new: the failing share of ``--draws`` other uniform draws,
pi_old's known failures replayed, and the nominal reward.

    python benchmarks/box_subpolicy.py bipedalwalker --steps 200000 400000 --out bipedalwalker.json

Several ``--steps`` checkpoints of one training run are judged (each the model after that many
steps in all). Writes ``benchmarks/results/box_subpolicy/<--out>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from datetime import date

import numpy as np
from examples import example_policy_path, machine, result_path
from refinement import RECHECK_SEEDS, load_spec, uniform_failing

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.policies import MlpPolicy
from pytest_policysafety.refine import algorithm
from pytest_policysafety.refine.algorithm import SpecFailures, refine_policy
from pytest_policysafety.refine.evidence import (
    known_of,
    nominal_states_and_reward,
    replay_known,
)
from pytest_policysafety.refine.network import save as save_policy
from pytest_policysafety.refine.network import to_network
from pytest_policysafety.refine.settings import RefineSettings
from pytest_policysafety.refine.subpolicy import (
    SUBPOLICY_ENVS,
    Start,
    StartsBeforeSaddle,
    box_starts,
    half_and_half,
    subpolicy_as_policy,
    train_subpolicy,
)

TRAIN_DRAWS = 2000  # box starts pi_c trains from (draw seed 1; the judge's draws use seed 0)


def train_draws(spec, count: int, scale: float) -> list[Start]:
    """pi_c's ``count`` box starts: uniform draws (draw seed 1; the judge's use seed 0), reset
    with the spec's seed."""
    return box_starts(spec, count, scale, spec.seed, np.random.default_rng([1, 0x0F]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("env", choices=["cartpole", "pendulum", "lunarlander", "bipedalwalker"])
    parser.add_argument("--steps", type=int, nargs="+", default=[200_000])
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=3e-4, help="pi_c's PPO learning rate")
    parser.add_argument("--rollout", type=int, default=512, help="pi_c's PPO steps between updates")
    parser.add_argument("--gamma", type=float, default=0.99, help="pi_c's PPO discount")
    parser.add_argument("--warmup", type=int, default=0, help="pi_c's critic warm-up steps")
    parser.add_argument(
        "--correct",
        type=int,
        default=None,
        metavar="N",
        help="also correct pi_old towards each checkpoint's pi_c as refine_policy does with "
        "subpolicy='box' (pi_c's safe rollouts from the failures' windows and from N box draws; its "
        "stop rule counts both)",
    )
    parser.add_argument(
        "--correct-lr",
        type=float,
        nargs="+",
        default=[RefineSettings.learning_rate],
        help="the correction's learning rates, one correction each (default: subpolicy='box''s)",
    )
    parser.add_argument(
        "--searches",
        action="store_true",
        help="also run the further BO searches of refinement.py (seeds 5000, 6000, 7000, the spec's "
        "budget, the world of the spec's seed) on the last checkpoint's pi_c",
    )
    parser.add_argument("--save", default=None, metavar="PATH", help="write the last checkpoint's pi_c there")
    parser.add_argument("--out", default="box_subpolicy.json")
    args = parser.parse_args()
    spec = load_spec(args.env)
    policy = load_policy(example_policy_path(args.env))
    assert isinstance(policy, MlpPolicy)
    before = find_counterexamples(spec, policy)
    known = known_of(before.failures)
    settings = RefineSettings()
    failure_starts = algorithm.saddle_starts([SpecFailures(spec, before.failures)])
    scale = failure_starts[0].scale
    box = train_draws(spec, TRAIN_DRAWS, scale)
    mixed = half_and_half(box, failure_starts)
    old = {
        "first_search_failing": len(before.failures),
        "uniform_failing": uniform_failing(spec, policy, args.draws),
        "reward": nominal_states_and_reward(spec, policy, 20, 0)[1],
    }
    print(json.dumps({"pi_old": old}), flush=True)
    rows: list[dict] = []
    started = time.perf_counter()

    def save() -> None:
        out = {
            "date": date.today().isoformat(),
            "machine": machine(),
            "command": f"python benchmarks/box_subpolicy.py {args.env} --steps "
            f"{' '.join(map(str, args.steps))} --draws {args.draws} --seed {args.seed} --lr {args.lr} "
            f"--rollout {args.rollout} --gamma {args.gamma} --warmup {args.warmup}"
            + (
                f" --correct {args.correct}"
                + (
                    f" --correct-lr {' '.join(map(str, args.correct_lr))}"
                    if args.correct_lr != [None]
                    else ""
                )
                if args.correct is not None
                else ""
            )
            + (" --searches" if args.searches else ""),
            "box_starts": len(box),
            "failure_starts": len(failure_starts),
            "pi_old": old,
            "rows": rows,
        }
        result_path(__file__, args.out).write_text(json.dumps(out, indent=1) + "\n")

    def judged(candidate) -> dict:
        """What the replicates judge: failing uniform draws, known failures failing, reward."""
        return {
            "uniform_failing": uniform_failing(spec, candidate, args.draws),
            "known_failing": sum(replay_known(spec, candidate, known)),
            "reward": nominal_states_and_reward(spec, candidate, 20, 0)[1],
        }

    def judge(steps: int, model) -> None:
        row = {"steps": steps, "train_s": time.perf_counter() - started, "known": len(known)}
        row |= judged(subpolicy_as_policy(model))
        if args.correct is not None:
            row["corrected"] = [corrected(model, lr) for lr in args.correct_lr]
        rows.append(row)
        print(json.dumps(row), flush=True)
        save()

    def corrected(model, learning_rate: float) -> dict:
        """pi_old corrected towards ``model`` by ``refine_policy`` with ``subpolicy="box"``
        (pi_c's safe rollouts from the failures' windows and from ``--correct`` box draws, the
        stop rule counting both), judged alike."""
        clock = time.perf_counter()
        box_settings = dataclasses.replace(
            settings, subpolicy="box", box_corrected=args.correct, learning_rate=learning_rate
        )
        refined = refine_policy(policy, [SpecFailures(spec, before.failures)], box_settings, subpolicy=model)
        stats = refined.stats
        return {
            "learning_rate": box_settings.correction_learning_rate,
            "kept_rollouts": refined.corrected_trajectories,
            "of_rollouts": len(failure_starts) * settings.starts_per_failure + args.correct,
            "samples": refined.corrected_states,
            "epochs": stats.get("epochs"),
            "kept_epoch": stats.get("best_epoch"),
            "failing_per_epoch": stats.get("failing"),
            "correct_s": time.perf_counter() - clock,
            **judged(refined.policy),
        }

    envs = [StartsBeforeSaddle(mixed, settings.beta, settings.window) for _ in range(SUBPOLICY_ENVS)]
    init = to_network(policy, envs[0].action_space)
    steps = sorted(args.steps)
    model = train_subpolicy(
        envs,
        steps[0],
        args.seed,
        init=init,
        learning_rate=args.lr,
        gamma=args.gamma,
        rollout=args.rollout,
        critic_warmup=args.warmup,
    )
    judge(steps[0], model)
    for done, more in zip(steps, steps[1:], strict=False):  # the same run, trained on to the next checkpoint
        model.learn(total_timesteps=more - done, reset_num_timesteps=False)
        judge(more, model)
    last = subpolicy_as_policy(model)
    if args.searches:
        rows[-1]["searches"] = [
            len(find_counterexamples(spec, last, seed=seed, episode_seed=spec.seed).failures)
            for seed in RECHECK_SEEDS
        ]
        rows[-1]["searches_of_budget"] = spec.budget
        print(json.dumps({"searches": rows[-1]["searches"]}), flush=True)
        save()
    if args.save:
        kept = MlpPolicy(policy.path, policy.format, last.layers, policy.activation, policy.log_std)
        save_policy(kept, example_policy_path(args.env), args.save)


if __name__ == "__main__":
    main()
