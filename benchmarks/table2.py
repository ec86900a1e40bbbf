"""The paper's Table 2: baseline PPO policies against the refined policy, failures and training steps.

For each environment's refinement spec (``refinement.SPECS``), the shipped policy is falsified
(BO, the spec's budget, seed = the spec's seed); its failures are the counterexamples every row
may use. Then the rows of the paper's section 5:

- A: PPO from scratch (train.py's recipe and hyperparameters) at the environment's nominal
  parameters, reward ``R + beta * phi`` (the spec's penalty, as pi_c's environment shapes it):
  the parameter variations are not known in training.
- B: PPO from scratch on the counterexample starts only, with the penalty: the library's pi_c
  (``train_subpolicy`` on ``StartsBeforeSaddle``, ``init="fresh"``, pi_c's step count).
- C: PPO from scratch (train.py's recipe) on nominal starts and counterexample starts, about
  half each, with the penalty.
- D: pi_new of ``refine_until_safe`` (as ``pytest --refine`` and ``benchmarks/refinement.py``),
  from the shipped policy; its wall time is split by phase. ``--epochs`` adds D rows with fewer
  correction epochs (the library's default is 30).
- plain (only with ``--rows plain``): train.py's training itself, no penalty; a control for A
  (is a robust A the penalty's doing or the training seed's?).

Every policy is checked by fresh BO searches (the spec's budget, ``--check-seeds``) in the same
world (reset seed = the spec's seed); also the shipped policy's own counterexamples are re-run
against it (how many still fail), and its mean return over 20 nominal episodes.

    python benchmarks/table2.py cartpole --train-seeds 0 1 2 --epochs 10 3
    python benchmarks/table2.py pendulum --train-seeds 0 1 2
    python benchmarks/table2.py cartpole --rows plain --train-seeds 0 1 2 --out plain.json
    python benchmarks/table2.py bipedalwalker --rows A --train-seeds 0 --work /work/table2_walker \
        --out bipedalwalker_A.json

A and C train for train.py's steps (the walker's: 3M, about an hour each on a free core), behind
train.py's ``VecNormalize`` where its recipe has one (folded into the policy at the end). With
``--work`` they save checkpoints there and a re-run goes on from the newest, so a training can
span sessions; the first search and the shipped row are re-run (the same figures: deterministic).

Writes (merges per environment into) ``benchmarks/results/table2/<--out>`` (default ``summary.json``),
the failing parameters of every check search into ``<stem>_failures.json.gz``, and prints a
Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.util
import json
import statistics
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch
from examples import ROOT, example_policy_path, load_json, machine, result_path, save_json
from refinement import SPECS, load_spec
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from pytest_policysafety import SafetySpec, find_counterexamples, load_policy
from pytest_policysafety.policies import Policy
from pytest_policysafety.refine import algorithm, rounds
from pytest_policysafety.refine.algorithm import SpecFailures
from pytest_policysafety.refine.evidence import nominal_params, nominal_states_and_reward
from pytest_policysafety.refine.rounds import SpecRun, refine_until_safe
from pytest_policysafety.refine.settings import RefineSettings
from pytest_policysafety.refine.subpolicy import (
    SUBPOLICY_ENVS,
    Start,
    StartsBeforeSaddle,
    episode_starts,
    half_and_half,
    train_subpolicy,
)

NOMINAL_SEED = 100_000  # reset seeds of the nominal starts: NOMINAL_SEED + i
NOMINAL_STARTS = 10_000


def train_module() -> Any:
    """``example_project/train.py`` as a module: its ``RECIPES`` (env id, steps, n_envs and PPO
    hyperparameters) and ``fold_observation_normalisation``."""
    path = ROOT / "example_project" / "train.py"
    module_spec = importlib.util.spec_from_file_location("example_train", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


def nominal_starts(spec: SafetySpec, count: int, scale: float) -> list[Start]:
    """``count`` starts at step 0 of nominal episodes (reset seeds ``NOMINAL_SEED + i``): the
    environment's own physics and reset distribution (the parameters nominal rollouts use)."""

    simulator = spec.simulator()
    params = nominal_params(spec, simulator)
    simulator.close()
    return episode_starts(spec, scale, ((params, NOMINAL_SEED + i) for i in range(count)))


def latest_checkpoint(folder: Path, name: str) -> Path | None:
    """The complete checkpoint ``<name>_<steps>.zip`` in ``folder`` with the most steps, if any
    (complete: its ``.json``, written last, is there)."""
    found = [
        (int(p.stem.rsplit("_", 1)[1]), p)
        for p in folder.glob(f"{name}_*.zip")
        if p.with_suffix(".json").exists()
    ]
    return max(found)[1] if found else None


def train_recipe_ppo(
    recipe: dict[str, Any],
    starts: Sequence[Start],
    settings: RefineSettings,
    seed: int,
    work: Path | None = None,
    name: str = "",
    checkpoint_every: int = 262_144,
) -> tuple[Any, float]:
    """SB3 PPO with train.py's hyperparameters, n_envs and step count (and, for recipes behind
    ``VecNormalize``, its normalisation, folded into the first layer at the end as train.py does),
    on ``StartsBeforeSaddle`` environments over ``starts``.

    With ``work``, checkpoints ``<name>_<steps>.zip`` (and ``.pkl``, the normalisation) are saved
    there at the first rollout boundary after every ``checkpoint_every`` steps, and training goes
    on from the newest one found: a resumed run re-seeds its environments with ``seed + steps
    done`` and restarts the optimiser, so it is not bit for bit the run an unbroken one would be.
    Returns the model and the training wall seconds, summed over the runs (``<name>_<steps>.json``
    beside each checkpoint)."""
    torch.set_num_threads(1)
    fold = train_module().fold_observation_normalisation
    normalise = recipe.get("normalize", False)
    resume = latest_checkpoint(work, name) if work is not None else None
    done = {"steps": 0, "wall_s": 0.0}
    if resume is not None:
        done = json.loads(resume.with_suffix(".json").read_text())
    env = make_vec_env(
        lambda: StartsBeforeSaddle(starts, settings.beta, settings.window),
        n_envs=recipe["n_envs"],
        seed=seed + done["steps"],
    )
    if resume is not None:
        if normalise:
            env = VecNormalize.load(str(resume.with_suffix(".pkl")), env)
        model = PPO.load(resume, env=env, device="cpu")
        print(f"{name}: going on from {resume} ({done['steps']:,} steps, {done['wall_s']:.0f} s)", flush=True)
    else:
        if normalise:
            env = VecNormalize(env, norm_obs=True, norm_reward=True, clip_obs=10.0)
        model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **recipe["ppo"])
    started = time.perf_counter()

    def keep() -> None:  # the model, its normalisation and, written last, steps and wall time
        path = work / f"{name}_{model.num_timesteps}.zip"
        model.save(path)
        if normalise:
            env.save(str(path.with_suffix(".pkl")))
        wall = done["wall_s"] + time.perf_counter() - started
        path.with_suffix(".json").write_text(json.dumps({"steps": model.num_timesteps, "wall_s": wall}))
        print(f"checkpoint {path} after {wall:.0f} s of training", flush=True)

    class Checkpoints(BaseCallback):
        next = done["steps"] + checkpoint_every

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # after the update of the steps so far
            if self.num_timesteps >= self.next:
                self.next += checkpoint_every
                keep()

    remaining = recipe["steps"] - done["steps"]
    if remaining > 0:
        if work is not None:
            work.mkdir(parents=True, exist_ok=True)
        callback = Checkpoints() if work is not None else None
        model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=resume is None)
        if work is not None:
            keep()
    if normalise:
        fold(model, env)
    return model, done["wall_s"] + time.perf_counter() - started


def train_plain_ppo(recipe: dict[str, Any], seed: int):
    """train.py's training itself (no penalty, the environment's own episodes). Returns the model."""
    torch.set_num_threads(1)
    env = make_vec_env(recipe["env_id"], n_envs=recipe["n_envs"], seed=seed, env_kwargs=recipe["env_kwargs"])
    model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **recipe["ppo"])
    model.learn(total_timesteps=recipe["steps"])
    return model


def as_policy(model: Any) -> Policy:
    """An SB3 model as the library's policy, through a saved archive (the ``--policy`` path)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.zip"
        model.save(path)
        return load_policy(path)


def check(spec: SafetySpec, policy: Policy, seeds: Sequence[int], shipped_failures: Sequence[Any]) -> dict:
    """Fresh BO searches at ``seeds`` (world of the spec's seed), the shipped policy's
    counterexamples re-run, and the nominal return."""
    searches = []
    for s in seeds:
        started = time.perf_counter()
        result = find_counterexamples(spec, policy, seed=s, episode_seed=spec.seed)
        searches.append(
            {
                "seed": s,
                "failing": len(result.failures),
                "distinct": len(result.counterexamples),
                "wall_s": time.perf_counter() - started,
                "failing_params": [c.params for c in result.failures],
            }
        )
    simulator = spec.simulator()
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
    still = sum(
        min(spec.robustness(simulator.rollout(actor, c.params, c.trajectory.seed)).values()) < 0
        for c in shipped_failures
    )
    simulator.close()
    return {
        "searches": searches,
        "failing_median": statistics.median(r["failing"] for r in searches),
        "distinct_median": statistics.median(r["distinct"] for r in searches),
        "shipped_counterexamples_still_failing": int(still),
        "shipped_counterexamples": len(shipped_failures),
        "nominal_reward": nominal_states_and_reward(spec, policy, 20, 0)[1],
    }


@contextlib.contextmanager
def phase_timer() -> Iterator[dict[str, float]]:
    """Seconds spent in each phase of ``refine_until_safe``, by timing the functions of
    ``pytest_policysafety.refine.algorithm`` and ``.rounds`` it calls (restored on exit)."""
    spent: dict[str, float] = {}
    names = {
        (algorithm, "train_subpolicy"): "pi_c PPO",
        (algorithm, "_corrected_data"): "pi_c corrected rollouts",
        (algorithm, "correct"): "correction (PPO clip + retention)",
        (rounds, "find_counterexamples"): "re-check searches",
        (rounds, "paired_distance"): "variation distance",
        (algorithm, "nominal_states_and_reward"): "nominal rollouts",
        (rounds, "nominal_states_and_reward"): "nominal rollouts",
    }
    originals = {key: getattr(*key) for key in names}

    def timed(key: tuple[Any, str]):
        def call(*args: Any, **kwargs: Any) -> Any:
            started = time.perf_counter()
            try:
                return originals[key](*args, **kwargs)
            finally:
                spent[names[key]] = spent.get(names[key], 0.0) + time.perf_counter() - started

        return call

    for key in names:
        setattr(*key, timed(key))
    try:
        yield spent
    finally:
        for (module, name), original in originals.items():
            setattr(module, name, original)


def row_d(spec, env, shipped, before, settings, iterations, shipped_steps, seeds) -> dict:
    """D: ``refine_until_safe`` from the shipped policy, timed by phase, then checked."""
    started = time.perf_counter()
    with phase_timer() as phases:
        outcome = refine_until_safe(
            shipped, [SpecRun(env, spec, before, None, spec.budget, spec.seed)], settings, iterations
        )
    wall = time.perf_counter() - started
    # the correction stops early once its failures pass: count the epochs it ran
    update = sum(r["corrected_states"] * r["correction_epochs"] for r in outcome.iterations)
    return {
        "row": "D",
        "epochs": settings.epochs,
        "train_seed": settings.seed,
        "iterations_run": len(outcome.iterations),
        "best_iteration": outcome.best_iteration,
        "passed": outcome.passed,
        # pytest --refine writes the best only if it passed or is better than pi_old on the
        # failures known at the end and keeps the reward; the row measures it either way
        "improved": outcome.improved,
        "recheck_failing_per_iteration": [r["failing_evaluations"] for r in outcome.iterations],
        "corrected_states_per_iteration": [r["corrected_states"] for r in outcome.iterations],
        "correction_epochs_per_iteration": [r["correction_epochs"] for r in outcome.iterations],
        "training_steps": {
            "shipped_policy": shipped_steps,
            "pi_c": sum(r["subpolicy_steps"] for r in outcome.iterations),
            "update_samples_x_epochs": update,
        },
        "train_wall_s": wall,
        "phases_s": phases,
        **check(spec, outcome.policy, seeds, before.failures),
    }


def run(env: str, args: argparse.Namespace, save: Callable[[dict], None]) -> dict:
    """Every row for ``env``; ``save(entry)`` is called after each row with the entry so far."""
    torch.set_num_threads(1)
    spec = load_spec(env)
    recipe = dict(train_module().RECIPES[env])
    with zipfile.ZipFile(example_policy_path(env)) as archive:  # the steps it was trained for
        shipped_steps = json.loads(archive.read("data"))["num_timesteps"]
    if args.steps is not None:
        recipe["steps"] = args.steps
    settings = RefineSettings(subpolicy_steps=args.pi_c_steps, beta=args.beta)
    shipped = load_policy(example_policy_path(env))
    started = time.perf_counter()
    before = find_counterexamples(spec, shipped)
    first_search_s = time.perf_counter() - started
    failure_starts = algorithm.saddle_starts([SpecFailures(spec, before.failures)])
    scale = failure_starts[0].scale
    nominal = nominal_starts(spec, NOMINAL_STARTS, scale)
    mixed = half_and_half(nominal, failure_starts)
    rows: list[dict] = []
    entry = {
        "spec": spec.name,
        "budget": spec.budget,
        "first_search": {
            "seed": spec.seed,
            "failing": len(before.failures),
            "distinct": len(before.counterexamples),
            "wall_s": first_search_s,
        },
        "penalty_scale": scale,
        "failure_starts": len(failure_starts),
        "nominal_starts": len(nominal),
        "C_counterexample_fraction": (len(mixed) - len(nominal)) / len(mixed),
        "rows": rows,
    }

    def add(row: dict) -> None:
        rows.append(row)
        save(entry)
        print(json.dumps({k: v for k, v in row.items() if k != "searches"}), flush=True)

    add(
        {
            "row": "shipped",
            "training_steps": {"ppo": shipped_steps},
            **check(spec, shipped, args.check_seeds, before.failures),
        }
    )
    for epochs in [settings.epochs, *args.epochs] if "D" in args.rows else []:
        add(
            row_d(
                spec,
                env,
                shipped,
                before,
                dataclasses.replace(settings, epochs=epochs),
                args.iterations,
                shipped_steps,
                args.check_seeds,
            )
        )
    starts_of = {"A": nominal, "B": failure_starts, "C": mixed}
    for seed in args.train_seeds:
        for name in [r for r in ("plain", "A", "B", "C") if r in args.rows]:
            started = time.perf_counter()
            wall = None
            if name == "B":
                envs_b = [
                    StartsBeforeSaddle(failure_starts, settings.beta, settings.window)
                    for _ in range(SUBPOLICY_ENVS)
                ]
                model, steps = train_subpolicy(envs_b, args.pi_c_steps, seed), args.pi_c_steps
            elif name == "plain":
                model, steps = train_plain_ppo(recipe, seed), recipe["steps"]
            else:
                work = args.work / f"{env}_{name}_seed{seed}" if args.work is not None else None
                model, wall = train_recipe_ppo(
                    recipe, starts_of[name], settings, seed, work, f"{env}_{name}", args.checkpoint_every
                )
                steps = model.num_timesteps
            if wall is None:
                wall = time.perf_counter() - started
            add(
                {
                    "row": name,
                    "train_seed": seed,
                    "training_steps": {"ppo": steps},
                    "train_wall_s": wall,
                    **check(spec, as_policy(model), args.check_seeds, before.failures),
                }
            )
    return entry


def steps_text(steps: dict[str, int]) -> str:
    if "ppo" in steps:
        return f"{steps['ppo']:,}"
    return (
        f"{steps['shipped_policy']:,} + {steps['pi_c']:,} (pi_c) + "
        f"{steps['update_samples_x_epochs']:,} (update samples x epochs)"
    )


def table(env: str, entry: dict) -> str:
    lines = [
        f"| {env} row | train seed | failing, median (per check seed) | failure modes, median "
        "| shipped policy's counterexamples still failing | nominal return | training steps | train wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in entry["rows"]:
        label = r["row"] if r["row"] != "D" else f"D (at most {r['epochs']} correction epochs)"
        per_seed = ", ".join(str(s["failing"]) for s in r["searches"])
        wall = f"{r['train_wall_s']:.0f}" if "train_wall_s" in r else "-"
        lines.append(
            f"| {label} | {r.get('train_seed', '-')} | {r['failing_median']:g} ({per_seed}) | "
            f"{r['distinct_median']:g} | {r['shipped_counterexamples_still_failing']} of "
            f"{r['shipped_counterexamples']} | {r['nominal_reward']:.1f} | "
            f"{steps_text(r['training_steps'])} | {wall} |"
        )
    return "\n".join(lines)


def save(files: tuple, env: str, command: str, started: float, entry: dict, complete: bool = False) -> None:
    """Write ``entry`` (rows so far) into the results and failures files ``files``: (results path,
    failures path, results dict, failures dict); failing parameters go to the failures file only."""
    results, failures_path, out, failures = files
    rows = [{**r, "searches": [dict(x) for x in r["searches"]]} for r in entry["rows"]]
    failures[env] = [
        {
            "row": r["row"],
            "train_seed": r.get("train_seed"),
            "epochs": r.get("epochs"),
            "seed": search["seed"],
            "failing_params": search.pop("failing_params"),
        }
        for r in rows
        for search in r["searches"]
    ]
    out[env] = {
        **entry,
        "rows": rows,
        "command": command,
        "saved": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "wall_s": time.perf_counter() - started,
        "complete": complete,
    }
    save_json(results, out)
    save_json(failures_path, failures)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("envs", nargs="+", choices=sorted(SPECS))
    parser.add_argument(
        "--rows", nargs="+", default=["A", "B", "C", "D"], choices=["plain", "A", "B", "C", "D"]
    )
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--check-seeds", type=int, nargs="+", default=[5000, 6000, 7000])
    parser.add_argument("--steps", type=int, default=None, help="A and C steps (default: train.py's)")
    parser.add_argument("--pi-c-steps", type=int, default=RefineSettings.subpolicy_steps)
    parser.add_argument("--beta", type=float, default=RefineSettings.beta)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--epochs", type=int, nargs="*", default=[], help="extra D rows with these epochs")
    parser.add_argument("--out", default="summary.json", help="results file in benchmarks/results/table2/")
    parser.add_argument(
        "--work",
        type=Path,
        default=None,
        help="A and C save checkpoints under this folder and go on from the newest one there",
    )
    parser.add_argument(
        "--checkpoint-every", type=int, default=262_144, help="with --work (4 walker rollouts)"
    )
    args = parser.parse_args()
    command = "python benchmarks/table2.py " + " ".join(
        [
            *args.envs,
            f"--rows {' '.join(args.rows)}",
            f"--train-seeds {' '.join(map(str, args.train_seeds))}",
            f"--check-seeds {' '.join(map(str, args.check_seeds))}",
            *([f"--steps {args.steps}"] if args.steps is not None else []),
            f"--pi-c-steps {args.pi_c_steps}",
            f"--beta {args.beta:g}",
            f"--iterations {args.iterations}",
            *([f"--epochs {' '.join(map(str, args.epochs))}"] if args.epochs else []),
            f"--out {args.out}",
            *(
                [f"--work {args.work} --checkpoint-every {args.checkpoint_every}"]
                if args.work is not None
                else []
            ),
        ]
    )
    results = result_path(__file__, args.out)
    failures_path = results.with_name(results.stem + "_failures.json.gz")  # failing parameters per search
    out = load_json(results) if results.exists() else {}
    failures = load_json(failures_path) if failures_path.exists() else {}
    for env in args.envs:
        started = time.perf_counter()
        files = (results, failures_path, out, failures)
        keep = functools.partial(save, files, env, command, started)
        entry = run(env, args, keep)
        keep(entry, complete=True)
        print(table(env, out[env]), flush=True)


if __name__ == "__main__":
    main()
