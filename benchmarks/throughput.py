"""Rollout throughput against the raw environment step rate, per example environment.

Raw: ``env.step(action_space.sample())`` on one reused environment (what gymnasium itself can
do on one core). Ours: ``Simulator.rollout`` with the shipped policy's deterministic actor, the
same loop the falsifier runs (parameters applied on reset, trajectory recorded).

    python benchmarks/throughput.py --steps 20000

Writes ``benchmarks/results/throughput/summary.json`` and prints a Markdown table. Each figure is the
median of ``--repeats`` runs, raw and ours interleaved.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from datetime import date
from pathlib import Path

import gymnasium as gym
import numpy as np
from examples import machine, result_path

from pytest_policysafety import load_policy
from pytest_policysafety.adapters import adapter_for
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.space import ParameterSpace

ROOT = Path(__file__).resolve().parent.parent
ENVIRONMENTS = {
    "cartpole": ("CartPole-v1", {}, {"masspole": (0.05, 0.15)}),
    "pendulum": ("Pendulum-v1", {}, {"theta": (-3.0, 3.0)}),
    "lunarlander": ("LunarLander-v3", {"continuous": True}, {"x_delta": (0.0, 10.0)}),
    "bipedalwalker": ("BipedalWalker-v3", {}, {"hull_vx": (-1.0, 1.0)}),
}


def raw_rate(env_id: str, kwargs: dict, steps: int) -> float:
    env = gym.make(env_id, **kwargs)
    env.action_space.seed(0)
    env.reset(seed=0)
    started = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - started)


def our_rate(env_id: str, kwargs: dict, bounds: dict, policy, steps: int) -> float:
    space = ParameterSpace("throughput", bounds)
    sim = Simulator("throughput", env_id, space, env_kwargs=kwargs)
    actor = policy.bind(sim.env.observation_space, sim.env.action_space)
    rng = np.random.default_rng(0)
    done = 0
    started = time.perf_counter()
    while done < steps:
        done += len(sim.rollout(actor, space.uniform(rng), 0))
    return done / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rows = {}
    for name, (env_id, kwargs, bounds) in ENVIRONMENTS.items():
        path = ROOT / "example_project" / "policies" / f"{name}.zip"
        if not path.exists() or adapter_for(env_id) is None:
            continue
        policy = load_policy(path)
        raw, ours = [], []
        for _ in range(args.repeats):
            raw.append(raw_rate(env_id, kwargs, args.steps))
            ours.append(our_rate(env_id, kwargs, bounds, policy, args.steps))
        rows[name] = {
            "env": env_id,
            "raw_steps_per_s": statistics.median(raw),
            "rollout_steps_per_s": statistics.median(ours),
        }
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/throughput.py --steps {args.steps}",
        "results": rows,
    }
    result_path(__file__, "summary.json").write_text(json.dumps(out, indent=1) + "\n")
    print("| environment | raw steps/s (random actions) | rollout steps/s (policy) | ratio |")
    print("|---|---|---|---|")
    for r in rows.values():
        ratio = r["rollout_steps_per_s"] / r["raw_steps_per_s"]
        print(f"| {r['env']} | {r['raw_steps_per_s']:,.0f} | {r['rollout_steps_per_s']:,.0f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
