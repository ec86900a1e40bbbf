"""How many nominal episodes the refinement's reward line needs: LunarLander's candidates judged
on the first n of 100 episodes against all 100.

The candidates are every round's pi_new and pi_c of ``residual_failures.py refine --seed S``
(box mode, 100,000 pi_c steps, 3 rounds; its pickles in ``--work``). Each policy, pi_old
included, runs nominal episodes with reset seeds 0-99 (the line's seeds: the same for pi_old and
every candidate). A candidate keeps the reward on n episodes when its mean over the first n is at
least 95% of pi_old's over the same n; the verdict on 100 is taken as the truth. Also counted:
the verdicts over every disjoint window of n seeds within the 100 that differ from the truth.

    python benchmarks/residual_failures.py refine --seed 0   # and 1, 2 (about 10 minutes each)
    python benchmarks/reward_line.py

Writes ``benchmarks/results/refinement/reward_line.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
from datetime import date
from pathlib import Path

import numpy as np
from examples import example_policy_path, machine, result_path
from refinement import load_spec

from pytest_policysafety import load_policy
from pytest_policysafety.refine.evidence import nominal_trajectories

ENV = "lunarlander"
EPISODES = 100
KEPT = 0.95
SIZES = (10, 20, 30, 50)


def returns(spec, policy) -> list[float]:
    """Returns of ``EPISODES`` nominal episodes, reset seeds 0, 1, ... (the reward line's)."""
    return [t.total_reward for t in nominal_trajectories(spec, policy, EPISODES, 0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, default=Path("/tmp/residual_failures"))
    parser.add_argument("--out", default="reward_line.json")
    args = parser.parse_args()
    spec, old = load_spec(ENV), load_policy(example_policy_path(ENV))
    old_returns = np.array(returns(spec, old))
    candidates: dict[str, np.ndarray] = {}
    for seed in args.seeds:
        run = pickle.loads((args.work / f"seed{seed}.pkl").read_bytes())
        for k, candidate in enumerate(run["candidates"], start=1):
            for kind in ("pi_new", "pi_c"):
                if candidate[kind] is not None:
                    policy = dataclasses.replace(old, layers=candidate[kind])
                    candidates[f"seed{seed} round {k} {kind}"] = np.array(returns(spec, policy))
    truth = {name: r.mean() >= KEPT * old_returns.mean() for name, r in candidates.items()}
    sizes = []
    for n in SIZES:
        wrong_first = [
            name
            for name, r in candidates.items()
            if (r[:n].mean() >= KEPT * old_returns[:n].mean()) != truth[name]
        ]
        windows = [
            (r[start : start + n].mean() >= KEPT * old_returns[start : start + n].mean()) != truth[name]
            for start in range(0, EPISODES - n + 1, n)
            for name, r in candidates.items()
        ]
        sizes.append(
            {
                "episodes": n,
                "wrong_on_the_first_n": wrong_first,
                "windows_wrong": int(sum(windows)),
                "windows": len(windows),
            }
        )
        print(json.dumps(sizes[-1]), flush=True)
    report = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "episodes": EPISODES,
        "kept": KEPT,
        "pi_old": {
            "mean": old_returns.mean(),
            "std": old_returns.std(ddof=1),
            "first_10": old_returns[:10].mean(),
        },
        "candidates": {
            name: {
                "mean": r.mean(),
                "share_of_pi_old": r.mean() / old_returns.mean(),
                **{f"first_{n}": r[:n].mean() for n in SIZES},
                "paired_difference_std": (r - old_returns).std(ddof=1),
                "lowest": r.min(),
            }
            for name, r in candidates.items()
        },
        "sizes": sizes,
        "returns": {"pi_old": old_returns.tolist(), **{name: r.tolist() for name, r in candidates.items()}},
    }
    result_path("refinement", args.out).write_text(json.dumps(report, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
