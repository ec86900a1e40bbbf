"""Refinement evidence: failures before and after, reward, variation distance, cost.

For each example spec that the shipped policy fails: falsify (BO, the spec's budget), refine as
``pytest --refine`` does (up to ``--iterations`` rounds of refine and re-check, pi_c from pi_old's
weights or fresh), then check the best policy again with two more fresh search seeds. Every
re-check searches the same world (reset seed) as the first run, so for environments whose reset
draws terrain or wind the comparison is like for like.

    python benchmarks/refinement.py cartpole pendulum --init old fresh --steps 20000 --iterations 3

Writes ``benchmarks/results/refinement/<--out>`` (default ``summary.json``) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
from examples import example_module, example_policy_path, machine, result_path

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.evidence import (
    known_of,
    nominal_states_and_reward,
    paired_distance,
    replay_known,
    replay_robustness,
)
from pytest_policysafety.refine.network import save
from pytest_policysafety.refine.rounds import SpecRun, refine_until_safe
from pytest_policysafety.refine.settings import RefineSettings

SPECS = {
    "cartpole": "test_pole_upright_with_heavier_pole",
    "pendulum": "test_stays_up_under_a_changing_torque",
    "lunarlander": "test_lands_between_the_flags_in_wind",
    "bipedalwalker": "test_recovers_from_a_small_tilt",
}
RECHECK_SEEDS = (5000, 6000, 7000)  # fresh seeds, none used by the refinement's own re-checks


def load_spec(env: str):
    return getattr(example_module(env), SPECS[env]).safety_spec


UNIFORM_DRAWS = 500


def uniform_failing(spec, policy, draws: int = UNIFORM_DRAWS, seed: int = 0) -> int:
    """How many of ``draws`` uniform parameter draws from the spec's box ``policy`` fails (the
    world of the spec's seed): the share of the box it fails, which a BO search's count is not."""
    rng = np.random.default_rng([seed, 0x0F])
    known = [(spec.space.uniform(rng), spec.seed) for _ in range(draws)]
    return sum(replay_known(spec, policy, known))


def run(
    env: str,
    init: str,
    steps: int,
    beta: float,
    iterations: int,
    window: int = 25,
    retention: float = 1.0,
    first_searches: int = 1,
    learning_rate: float | None = RefineSettings.learning_rate,
    clip: float = RefineSettings.clip,
    refine_seed: int = 0,
    subpolicy: str = RefineSettings.subpolicy,
    reward_kept: float = RefineSettings.reward_kept,
    tries: int = RefineSettings.tries,
    checkpoints: int = RefineSettings.subpolicy_checkpoints,
    save_to: Path | None = None,
) -> dict:
    """One refinement of ``env``'s example spec and its evidence; ``save_to``: where the best
    refined policy is written, as ``pytest --refine`` writes it (when none changed, nothing, and a
    file already there from an earlier run is removed)."""
    spec = load_spec(env)
    policy = load_policy(example_policy_path(env))
    before = find_counterexamples(spec, policy)
    for extra in range(1, first_searches):  # more of pi_old's failures to refine on, same world
        before.failures.extend(
            find_counterexamples(spec, policy, seed=spec.seed + extra, episode_seed=spec.seed).failures
        )
    settings = RefineSettings(
        subpolicy_steps=steps,
        init=init,
        beta=beta,
        window=window,
        retention=retention,
        learning_rate=learning_rate,
        clip=clip,
        seed=refine_seed,
        subpolicy=subpolicy,
        reward_kept=reward_kept,
        tries=tries,
        subpolicy_checkpoints=checkpoints,
    )
    started = time.monotonic()
    outcome = refine_until_safe(
        policy,
        [SpecRun(env, spec, before, None, spec.budget, spec.seed)],
        settings,
        iterations,
        progress=lambda text: print(
            f"{env}: {text} ({time.monotonic() - started:.0f} s)", file=sys.stderr, flush=True
        ),
    )
    refined = outcome.policy if outcome.policy is not None else policy  # unchanged: nothing written
    saved = None
    if save_to and outcome.policy is not None:
        saved = save(outcome.policy, example_policy_path(env), save_to)
    elif save_to:
        # a re-run that writes nothing must not leave an earlier run's policy beside its result
        save_to.unlink(missing_ok=True)
    final = [find_counterexamples(spec, refined, seed=s, episode_seed=spec.seed) for s in RECHECK_SEEDS]
    # the same searches of pi_old: BO leaves a found mode, so a search's failing count is not a
    # failure rate, and only the same search of both policies compares them
    original = [find_counterexamples(spec, policy, seed=s, episode_seed=spec.seed) for s in RECHECK_SEEDS]
    after = outcome.after.get(env, {})
    # which policy's failures are they: pi_new's further-search failures replayed on pi_old (how
    # many the correction created, pi_old passing them) and pi_old's replayed on pi_new (how many
    # it repaired)
    new_failures = [known_of(a.failures) for a in final]
    old_failures = [known_of(a.failures) for a in original]
    return {
        "env": env,
        "spec": spec.name,
        "init": init,
        "subpolicy_steps": steps,
        "beta": beta,
        "window": window,
        "learning_rate": settings.correction_learning_rate,
        "clip": clip,
        "refine_seed": refine_seed,
        "subpolicy": subpolicy,
        "reward_kept": reward_kept,
        "tries": tries,
        "checkpoints": checkpoints,
        "budget": spec.budget,
        "iterations_run": len(outcome.iterations),
        "best_iteration": outcome.best_iteration,
        "best_candidate": outcome.best_kind,
        "best_try": outcome.best_try,
        "passed": outcome.passed,
        # pytest --refine writes the best only if improved (fewer of the failures known at the
        # end than pi_old, the reward kept); the figures below are the best's either way
        "improved": outcome.improved,
        "reward_lost": outcome.reward_lost,  # why the best's reward is under the line, "" if not
        "first_searches": first_searches,
        "failing_before": len(before.failures),
        "modes_before": len(before.failure_modes),
        "distinct_before": len(before.counterexamples),
        "known_replayed": after.get("known_replayed"),
        "known_failing_after": after.get("known_failures"),
        # of them, those pi_old passes (when no round passed): what the refinement broke
        "known_failing_new": after.get("known_failures_new"),
        # of pi_old's own failing rollouts (its first searches'), those the best still fails
        "input_failing_after": after.get("input_failures_left"),
        # pi_old on the same known set (when no round passed)
        "known_failing_old_at_end": outcome.before.get(env, {}).get("known_failures_at_end"),
        "failing_per_iteration": [r.get("failing_evaluations", "-") for r in outcome.iterations],
        "failing_after": [len(a.failures) for a in final],
        "failing_old_same_seeds": [len(a.failures) for a in original],
        "modes_old_same_seeds": [len(a.failure_modes) for a in original],
        "modes_after": [len(a.failure_modes) for a in final],
        "after_failures_old_passes": [len(k) - sum(replay_known(spec, policy, k)) for k in new_failures],
        # pi_old's margin there: near 0, the change only tipped a borderline rollout
        "old_robustness_at_after_failures": [
            [round(r, 4) for r in replay_robustness(spec, policy, k)] for k in new_failures
        ],
        "old_failures_new_passes": [len(k) - sum(replay_known(spec, refined, k)) for k in old_failures],
        "evaluations_after": [len(a.evaluations) for a in final],
        "distinct_after": [len(a.counterexamples) for a in final],
        "uniform_draws": UNIFORM_DRAWS,
        "uniform_failing_before": uniform_failing(spec, policy),
        "uniform_failing_after": uniform_failing(spec, refined),
        "reward_before": nominal_states_and_reward(spec, policy, 20, 0)[1],
        "reward_after": nominal_states_and_reward(spec, refined, 20, 0)[1],
        "variation_distance": paired_distance(spec, policy, refined, before.failures, 100, 0),
        "corrected_states": [r["corrected_states"] for r in outcome.iterations],
        "refine_s": outcome.wall_s,
        "split_s": {  # pi_c's re-checks are under pi_c_recheck_s
            k: sum(t.get(k, 0.0) for t in _every_try(outcome.iterations))
            for k in ("subpolicy_s", "correction_s", "recheck_s")
        },
        "correction_epochs": [r.get("correction_epochs") for r in outcome.iterations],
        "correction_kept_epoch": [r.get("correction_kept_epoch") for r in outcome.iterations],
        "correction_failing": [r.get("correction_failing") for r in outcome.iterations],
        "known_failing_per_iteration": [r.get("known_failures", "-") for r in outcome.iterations],
        "known_failing_at_end_per_iteration": [r.get("known_failures_at_end") for r in outcome.iterations],
        # box mode: pi_c itself as the round's second candidate (known failing, fresh failing, reward)
        "pi_c_per_iteration": [_pi_c_figures(r.get("pi_c")) for r in outcome.iterations],
        "pi_c_recheck_s": sum(
            t.get("pi_c", {}).get("recheck_s", 0.0) for t in _every_try(outcome.iterations)
        ),
        # --tries: every try of every round, the first the figures above (pi_new's known failing
        # then fresh failing, and pi_c's figures)
        "tries_per_iteration": [[_try_figures(t) for t in _every_try([r])] for r in outcome.iterations],
        # what each round refined: None for pi_old, else {"iteration": k, "candidate": "pi_new"|"pi_c"}
        "refined_from_per_iteration": [r.get("refined_from") for r in outcome.iterations],
        # --save-policy: the best policy, to re-judge later (beside this file)
        "saved_policy": saved.name if saved else None,
    }


def _every_try(rounds: list[dict]) -> list[dict]:
    """The records of every try of ``rounds``: a round's record is its first try's, the others
    are under its ``tries`` (--tries)."""
    return [t for r in rounds for t in [r, *r.get("tries", [])]]


def _try_figures(figures: dict) -> dict:
    """A try's pi_new figures (its one spec's) and its pi_c's."""
    spec = next(iter(figures.get("specs", {}).values()), {})  # none: the try changed nothing
    return {
        "known_failures": figures.get("known_failures", "-"),
        "failing_evaluations": figures.get("failing_evaluations", "-"),
        "known_replayed": spec.get("known_replayed"),
        # every candidate of the round on the failures known at its end (no pass)
        "known_failures_at_round_end": figures.get("known_failures_at_round_end"),
        "known_failures_at_end": figures.get("known_failures_at_end"),
        "nominal_reward": spec.get("nominal_reward"),
        "pi_c": _pi_c_figures(figures.get("pi_c")),
        # --checkpoints: pi_c's judged checkpoints, the kept one marked
        "subpolicy_checkpoints": figures.get("subpolicy_checkpoints"),
    }


def _pi_c_figures(figures: dict | None) -> dict | None:
    if not figures or "skipped" in figures:
        return figures
    (spec,) = figures["specs"].values()
    return {
        "known_failures": figures["known_failures"],
        "failing_evaluations": figures["failing_evaluations"],
        "known_replayed": spec["known_replayed"],
        "known_failures_at_round_end": figures.get("known_failures_at_round_end"),
        "known_failures_at_end": figures.get("known_failures_at_end"),
        "nominal_reward": spec["nominal_reward"],
        "passed": figures["passed"],
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="+", choices=sorted(SPECS))
    parser.add_argument("--init", nargs="+", default=["old"], choices=["old", "fresh"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--beta", type=float, default=10.0)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--window", type=int, default=25, help="as --refine-window")
    parser.add_argument(
        "--first-searches",
        type=int,
        default=1,
        help="searches of pi_old whose failures round 1 refines on (seeds: the spec's, then +1, +2, ...)",
    )
    parser.add_argument(
        "--retention", type=float, default=1.0, help="the correction's KL weight on pi_old's states (lambda)"
    )
    parser.add_argument(
        "--lr",
        type=float,
        default=RefineSettings.learning_rate,
        help="the correction's learning rate (default: that of --subpolicy, as --refine-lr)",
    )
    parser.add_argument(
        "--clip", type=float, default=RefineSettings.clip, help="the correction's clip range (epsilon)"
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="as --refine-seed: the refinement's own seed (pi_c's PPO, the correction); default 0",
    )
    parser.add_argument(
        "--subpolicy",
        default=RefineSettings.subpolicy,
        choices=["windows", "box"],
        help="as --refine-subpolicy: where pi_c learns",
    )
    parser.add_argument(
        "--reward-kept",
        type=float,
        default=RefineSettings.reward_kept,
        help="as --refine-reward-kept: the share of pi_old's nominal reward a candidate keeps (0: no line)",
    )
    parser.add_argument(
        "--tries",
        type=int,
        default=RefineSettings.tries,
        help="as --refine-tries: refinements per round, each with its own seed",
    )
    parser.add_argument(
        "--checkpoints",
        type=int,
        default=RefineSettings.subpolicy_checkpoints,
        help="box mode: judge this many evenly spaced checkpoints of pi_c and keep the least failing",
    )
    parser.add_argument(
        "--save-policy",
        action="store_true",
        help="write each run's best policy beside --out, as <out stem>.<env>.<init>.refined.zip",
    )
    parser.add_argument("--out", default="summary.json", help="file name in benchmarks/results/refinement/")
    args = parser.parse_args()
    if Path(args.out).name != args.out:  # found before the hours of refinement, not when writing
        parser.error(f"--out {args.out!r}: give a file name; it is written in benchmarks/results/refinement/")
    if args.checkpoints > 1 and (args.subpolicy != "box" or "fresh" in args.init):
        parser.error(
            f"--checkpoints {args.checkpoints} judges pi_c's checkpoints with --subpolicy box --init old only"
        )
    rows = []
    for env in args.envs:
        for init in args.init:
            rows.append(
                run(
                    env,
                    init,
                    args.steps,
                    args.beta,
                    args.iterations,
                    args.window,
                    args.retention,
                    args.first_searches,
                    args.lr,
                    args.clip,
                    args.seed,
                    args.subpolicy,
                    args.reward_kept,
                    args.tries,
                    args.checkpoints,
                    result_path(__file__, f"{Path(args.out).stem}.{env}.{init}.refined.zip")
                    if args.save_policy
                    else None,
                )
            )
            print(json.dumps(rows[-1]), flush=True)
    out = {
        "date": date.today().isoformat(),
        "command": f"python benchmarks/refinement.py {' '.join(args.envs)} --init {' '.join(args.init)} "
        f"--steps {args.steps} --beta {args.beta:g} --iterations {args.iterations} --window {args.window}"
        + (f" --retention {args.retention:g}" if args.retention != 1.0 else "")
        + (f" --first-searches {args.first_searches}" if args.first_searches != 1 else "")
        + (f" --lr {args.lr:g}" if args.lr is not None else "")
        + (f" --clip {args.clip:g}" if args.clip != RefineSettings.clip else "")
        + (f" --seed {args.seed}" if args.seed else "")
        + (f" --subpolicy {args.subpolicy}" if args.subpolicy != RefineSettings.subpolicy else "")
        + (f" --reward-kept {args.reward_kept:g}" if args.reward_kept != RefineSettings.reward_kept else "")
        + (f" --tries {args.tries}" if args.tries != RefineSettings.tries else "")
        + (f" --checkpoints {args.checkpoints}" if args.checkpoints != 1 else "")
        + (" --save-policy" if args.save_policy else ""),
        "recheck_seeds": RECHECK_SEEDS,
        "machine": machine(),
        "results": rows,
    }
    result_path(__file__, args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| spec | pi_c init | failing before (modes) | known failures after | re-check failing per round "
        "| best policy failing, 3 more fresh seeds (pi_old's) | reward before -> after | D_v "
        "| pi_c steps per round | refine wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['env']}: {r['spec']} | {r['init']} | {r['failing_before']} ({r['modes_before']}) | "
            f"{r['known_failing_after']} of {r['known_replayed']} | "
            f"{', '.join(map(str, r['failing_per_iteration']))} | "
            f"{', '.join(map(str, r['failing_after']))} "
            f"({', '.join(map(str, r['failing_old_same_seeds']))}) | "
            f"{r['reward_before']:.1f} -> {r['reward_after']:.1f} | "
            f"{r['variation_distance']:.3g} | {r['subpolicy_steps']} | {r['refine_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
