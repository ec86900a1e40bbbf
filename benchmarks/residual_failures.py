"""What a LunarLander refinement leaves failing: the spec's limit, or the policy's?

The refinement of ``benchmarks/refinement.py lunarlander --subpolicy box --steps 100000
--iterations 3`` is run for each ``--seeds`` refinement seed, keeping every candidate (each
round's pi_new and pi_c) and every failing rollout its searches found. On the shared set (pi_old's
first-search failures and every failure any seed's searches found, distinct (params, reset seed)):

- **satisfiable**: each point is tried with pi_old and each seed's best, then with each of them
  aiming at ``x = delta`` (its observation's x shifted by ``-delta``), until one passes;
- **sensitivity**: how many verdicts of pi_old and of the first seed's best flip when every weight
  gets Gaussian noise of ``scale`` times its layer's mean absolute weight (two draws per scale),
  on the shared set and on 300 uniform draws of the box;
- **blends**: weight averages of candidates (``soup_best``: the seeds' bests; ``soup_r1``: every
  round-1 candidate) and interpolations ``pi_old + a (best_s - pi_old)`` (``wise<s>_<a>``);
- **consolidation** (``--merge SEED:LR:RETENTION``): seed SEED's best corrected, by the
  refinement's clipped objective, towards a candidate of the same run that passes each known
  failure the best fails (that candidate's trajectory and means there), its retention term
  holding the best's outputs on its nominal states and its states in the known failures it
  passes;

each judged as ``refinement.py`` judges the best: failing of the shared set, of pi_old's own
first-search failures, three fresh searches (seeds 5000, 6000, 7000), 500 uniform draws, nominal
reward over 20 episodes.

    python benchmarks/residual_failures.py refine --seed 0    # one process per seed
    python benchmarks/residual_failures.py evaluate --seeds 0 1 2 --merge 1:1e-3:1 1:1e-4:1 1:1e-3:10 2:1e-3:1

The candidates' weights stay in ``--work`` (default /tmp/residual_failures); ``evaluate`` writes
``benchmarks/results/refinement/<--out>`` (default ``residual_failures.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from examples import example_policy_path, machine, result_path
from refinement import RECHECK_SEEDS, load_spec, uniform_failing

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine import rounds
from pytest_policysafety.refine.correction import CorrectionData, correct, reference_samples
from pytest_policysafety.refine.evidence import (
    known_of,
    merge_known,
    nominal_states_and_reward,
    replay_known,
    replay_robustness,
)
from pytest_policysafety.refine.network import export, to_network
from pytest_policysafety.refine.rounds import SpecRun, refine_until_safe
from pytest_policysafety.refine.settings import RefineSettings

ENV = "lunarlander"
AIMS = (0.0, 0.1, -0.1, 0.2, -0.2, 0.3, -0.3)
NOISE_SCALES = (1e-4, 1e-3, 1e-2)
PARTS = ("satisfiable", "sensitivity", "blends", "consolidation")


def refine(seed: int, work: Path) -> None:
    """One refinement seed, as ``refinement.py``'s box run; its candidates and found failures to ``work``."""
    spec, old = load_spec(ENV), load_policy(example_policy_path(ENV))
    before = find_counterexamples(spec, old)
    candidates, found = [], []
    refine_policy, search = rounds.refine_policy, rounds.find_counterexamples

    def keep_candidates(current, groups, settings):
        refined = refine_policy(current, groups, settings)
        pi_c = refined.subpolicy_policy
        candidates.append(
            {
                "pi_new": refined.policy.layers if refined.corrected_trajectories else None,
                "pi_c": pi_c.layers if pi_c is not None else None,
            }
        )
        return refined

    def keep_failures(*args, **kwargs):
        result = search(*args, **kwargs)
        found.extend(known_of(result.failures))
        return result

    rounds.refine_policy, rounds.find_counterexamples = keep_candidates, keep_failures
    try:
        settings = RefineSettings(subpolicy_steps=100_000, subpolicy="box", seed=seed)
        outcome = refine_until_safe(
            old, [SpecRun(ENV, spec, before, None, spec.budget, spec.seed)], settings, 3
        )
    finally:
        rounds.refine_policy, rounds.find_counterexamples = refine_policy, search
    work.mkdir(parents=True, exist_ok=True)
    record = {
        "seed": seed,
        "before_known": known_of(before.failures),
        "found": found,
        "candidates": candidates,
        "best_iteration": outcome.best_iteration,
        "best_kind": outcome.best_kind,
        "best_layers": outcome.policy.layers,
        "after": outcome.after,
    }
    (work / f"seed{seed}.pkl").write_bytes(pickle.dumps(record))
    print(
        json.dumps(
            {"seed": seed, "best": [outcome.best_iteration, outcome.best_kind], "after": outcome.after}
        )
    )


def _distinct(lists) -> list:
    """The known failures of ``lists`` in order, each (params, reset seed) once."""
    out: list = []
    for known in lists:
        merge_known(out, known)
    return out


class Aimed:
    """A policy that aims at ``x = delta``: it sees its observation's x shifted by ``-delta``."""

    def __init__(self, base, delta: float) -> None:
        self.base, self.delta = base, delta

    def bind(self, observation_space, action_space):
        actor = self.base.bind(observation_space, action_space)

        def act(observation):
            shifted = np.array(observation, dtype=np.float32)
            shifted[0] -= self.delta
            return actor(shifted)

        return act


def satisfiable(spec, bases: dict, shared: list) -> dict:
    """Try each point with each base, then aimed, until one passes; which passed how many."""
    best = np.full(len(shared), -np.inf)
    todo, passed_by = list(range(len(shared))), {}
    for delta in AIMS:
        for name, base in bases.items():
            if not todo:
                break
            robustness = replay_robustness(
                spec, Aimed(base, delta) if delta else base, [shared[i] for i in todo]
            )
            for i, r in zip(todo, robustness, strict=True):
                best[i] = max(best[i], r)
            left = [i for i in todo if best[i] < 0]
            passed_by[f"{name} aimed {delta:+g}" if delta else name] = len(todo) - len(left)
            todo = left
    return {"points": len(shared), "passed_by": passed_by, "unsatisfied": [shared[i][0] for i in todo]}


def _noisy(policy, scale: float, draw: int):
    rng = np.random.default_rng([draw, 7])
    layers = [
        (
            w + scale * np.abs(w).mean() * rng.standard_normal(w.shape).astype(np.float32),
            b + scale * np.abs(b).mean() * rng.standard_normal(b.shape).astype(np.float32),
        )
        for w, b in policy.layers
    ]
    return dataclasses.replace(policy, layers=layers)


def sensitivity(spec, policies: dict, shared: list) -> list[dict]:
    rng = np.random.default_rng(0)
    uniform = [(spec.space.uniform(rng), spec.seed) for _ in range(300)]
    rows = []
    for name, policy in policies.items():
        for label, points in (("shared", shared), ("uniform", uniform)):
            reference = np.array(replay_robustness(spec, policy, points)) < 0
            row = {"policy": name, "points": label, "n": len(points), "failing": int(reference.sum())}
            for scale in NOISE_SCALES:
                flipped = [
                    np.array(replay_robustness(spec, _noisy(policy, scale, draw), points)) < 0
                    for draw in (0, 1)
                ]
                row[f"flips_{scale:g}"] = [int((f != reference).sum()) for f in flipped]
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def judge(spec, name: str, policy, shared: list, inputs: int) -> dict:
    failed = replay_known(spec, policy, shared)
    fresh = [
        len(find_counterexamples(spec, policy, seed=s, episode_seed=spec.seed).failures)
        for s in RECHECK_SEEDS
    ]
    row = {
        "name": name,
        "shared_failing": int(sum(failed)),
        "input_failing": int(sum(failed[:inputs])),
        "fresh": fresh,
        "uniform": uniform_failing(spec, policy),
        "reward": round(nominal_states_and_reward(spec, policy, 20, 0)[1], 1),
    }
    print(json.dumps(row), flush=True)
    return row


def _mix(old, parts):
    """The weighted sum of ``parts`` [(weight, layers)] in ``old``'s format."""
    layers = [
        tuple(sum(w * layers[i][j] for w, layers in parts).astype(np.float32) for j in (0, 1))
        for i in range(len(old.layers))
    ]
    return dataclasses.replace(old, layers=layers)


def consolidate(spec, old, run: dict, learning_rate: float, retention: float):
    """Seed ``run``'s best corrected towards the passing candidate at each known failure it fails."""
    torch.manual_seed(0)  # the action draws: as the refinement's own, seeded
    known = _distinct([run["before_known"], run["found"]])
    best = dataclasses.replace(old, layers=run["best_layers"])
    teachers = [
        dataclasses.replace(old, layers=c[k])
        for c in run["candidates"]
        for k in ("pi_new", "pi_c")
        if c[k] is not None
    ] + [old]
    failed = replay_known(spec, best, known)
    simulator = spec.simulator()
    env = simulator.env
    network = to_network(best, env.action_space)
    states, actions, log_probs, covered = [], [], [], 0
    for i in (i for i, f in enumerate(failed) if f):
        for teacher in teachers:
            trajectory = simulator.rollout(teacher.bind(env.observation_space, env.action_space), *known[i])
            if min(spec.robustness(trajectory, None).values()) < 0:
                continue
            observations = np.asarray(trajectory.observations[:-1], dtype=np.float32)
            mean = torch.as_tensor(teacher.forward(observations))
            teacher_dist = torch.distributions.Independent(
                torch.distributions.Normal(mean, torch.ones_like(mean)), 1
            )
            for action, log_prob in reference_samples(teacher_dist, network, 4):  # pi_old's std
                states.append(observations)
                actions.append(action.numpy())
                log_probs.append(log_prob.numpy())
            covered += 1
            break
    held = [nominal_states_and_reward(spec, best, 10, 0)[0]]
    actor = best.bind(env.observation_space, env.action_space)
    held += [
        np.asarray(simulator.rollout(actor, *known[i]).observations[:-1], dtype=np.float32)
        for i, f in enumerate(failed)
        if not f
    ]
    simulator.close()
    data = CorrectionData(np.concatenate(states), np.concatenate(actions), np.concatenate(log_probs))
    stats = correct(
        network,
        data,
        np.concatenate(held),
        learning_rate=learning_rate,
        epochs=30,
        retention=retention,
        seed=0,
        failing=lambda net: sum(replay_known(spec, export(net, best), known)),
    )
    figures = {"own_known": len(known), "best_failing_own": int(sum(failed)), "covered": covered, **stats}
    merged = export(network, best)
    figures["merged_failing_own"] = int(sum(replay_known(spec, merged, known)))
    return merged, figures


def evaluate(seeds: list[int], merges: list[str], work: Path, out: str, parts: list[str]) -> None:
    started = time.perf_counter()
    spec, old = load_spec(ENV), load_policy(example_policy_path(ENV))
    runs = {s: pickle.loads((work / f"seed{s}.pkl").read_bytes()) for s in seeds}
    inputs = runs[seeds[0]]["before_known"]
    shared = _distinct([inputs] + [r["found"] for r in runs.values()])
    bests = {f"best{s}": dataclasses.replace(old, layers=r["best_layers"]) for s, r in runs.items()}
    report = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "seeds": seeds,
        "shared": len(shared),
        "inputs": len(inputs),
        "bests": {s: [r["best_iteration"], r["best_kind"]] for s, r in runs.items()},
        # where the failures are: each parameter's quartiles over the shared set, in the unit box
        "quartiles": {
            name: np.quantile(column, [0.0, 0.25, 0.5, 0.75, 1.0]).round(3).tolist()
            for name, column in zip(
                spec.space.names,
                spec.space.to_unit(np.array([spec.space.to_vector(params) for params, _ in shared])).T,
                strict=True,
            )
        },
    }
    if "satisfiable" in parts:
        report["satisfiable"] = satisfiable(spec, {"pi_old": old, **bests}, shared)
        print(json.dumps(report["satisfiable"]), flush=True)
    if "sensitivity" in parts:
        first = f"best{seeds[0]}"
        report["sensitivity"] = sensitivity(spec, {"pi_old": old, first: bests[first]}, shared)
    if "blends" in parts:
        report["judged"] = blends(spec, old, bests, runs, shared, len(inputs))
    if "consolidation" in parts:
        report["consolidation"] = []
        for merge in merges:
            seed, learning_rate, retention = merge.split(":")
            merged, figures = consolidate(spec, old, runs[int(seed)], float(learning_rate), float(retention))
            name = f"merged{seed}_lr{learning_rate}_retention{retention}"
            report["consolidation"].append({**judge(spec, name, merged, shared, len(inputs)), **figures})
    report["wall_s"] = round(time.perf_counter() - started)
    result_path("refinement", out).write_text(json.dumps(report, indent=1, default=str) + "\n")


def blends(spec, old, bests: dict, runs: dict, shared: list, inputs: int) -> list[dict]:
    """pi_old, each seed's best, their average, the round-1 candidates' average, halfway blends."""
    policies = {"pi_old": old, **bests}
    policies["soup_best"] = _mix(old, [(1 / len(runs), r["best_layers"]) for r in runs.values()])
    round1 = [
        c[k] for r in runs.values() for k in ("pi_new", "pi_c") if (c := r["candidates"][0])[k] is not None
    ]
    policies["soup_r1"] = _mix(old, [(1 / len(round1), layers) for layers in round1])
    for s, r in runs.items():
        policies[f"wise{s}_0.5"] = _mix(old, [(0.5, old.layers), (0.5, r["best_layers"])])
    return [judge(spec, name, policy, shared, inputs) for name, policy in policies.items()]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("stage", choices=["refine", "evaluate"])
    parser.add_argument("--seed", type=int, default=0, help="refine: the refinement's seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluate: the seeds refined")
    parser.add_argument("--merge", nargs="*", default=[], metavar="SEED:LR:RETENTION")
    parser.add_argument("--work", type=Path, default=Path("/tmp/residual_failures"))
    parser.add_argument(
        "--parts", nargs="+", default=list(PARTS), choices=PARTS, help="evaluate: what to measure"
    )
    parser.add_argument("--out", default="residual_failures.json")
    args = parser.parse_args()
    if args.stage == "refine":
        refine(args.seed, args.work)
    else:
        evaluate(args.seeds, args.merge, args.work, args.out, args.parts)


if __name__ == "__main__":
    main()
