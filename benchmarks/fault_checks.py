"""What the environment-fault checks cost: CartPole rollouts with and without the NaN check.

``Simulator.rollout`` checks the stacked observations and rewards for NaN and inf once per
episode (the try around ``env.step`` costs nothing until it raises), and with a rollout timeout
(``--safety-rollout-timeout``, default 600 s) reads ``time.monotonic()`` after every step. This
times rollouts of the shipped CartPole policy with the episode check, with it switched off, and
with the timeout check on top, interleaved, and a per-step NaN check (``np.isnan(obs).any()``
on one observation) and the per-step deadline check (``time.monotonic() > deadline``) on their
own, to compare with the time of one step.

    python benchmarks/fault_checks.py --rollouts 200 --repeats 7

Writes ``benchmarks/results/fault_checks/summary.json`` and prints the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import timeit
from datetime import date
from pathlib import Path

import numpy as np
from examples import machine, result_path

from pytest_policysafety import load_policy
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.space import ParameterSpace

ROOT = Path(__file__).resolve().parent.parent


def steps_per_second(simulator: Simulator, actor, rollouts: int, timeout: float | None = None) -> float:
    steps = 0
    started = time.perf_counter()
    for i in range(rollouts):
        steps += len(simulator.rollout(actor, {"masspole": 0.1}, seed=i, timeout=timeout))
    return steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rollouts", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    policy = load_policy(ROOT / "example_project" / "policies" / "cartpole.zip")
    simulator = Simulator("bench", "CartPole-v1", ParameterSpace("bench", {"masspole": (0.05, 0.15)}))
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)
    checked, unchecked, timed = [], [], []
    for _ in range(args.repeats):
        checked.append(steps_per_second(simulator, actor, args.rollouts))
        timed.append(steps_per_second(simulator, actor, args.rollouts, timeout=600.0))
        simulator._check_nan = lambda *a: None  # the check switched off, for this instance only
        unchecked.append(steps_per_second(simulator, actor, args.rollouts))
        del simulator._check_nan
    observation = np.zeros(4, dtype=np.float32)
    per_step_check_us = (
        1e6 * min(timeit.repeat(lambda: np.isnan(observation).any(), number=100_000, repeat=5)) / 1e5
    )
    deadline = time.monotonic() + 600.0
    deadline_check_us = (
        1e6 * min(timeit.repeat(lambda: time.monotonic() > deadline, number=100_000, repeat=5)) / 1e5
    )

    with_check, without_check = statistics.median(checked), statistics.median(unchecked)
    with_timeout = statistics.median(timed)
    step_us = 1e6 / without_check
    result = {
        "date": str(date.today()),
        "machine": machine(),
        "rollouts": args.rollouts,
        "repeats": args.repeats,
        "steps_per_s_with_episode_check": round(with_check),
        "steps_per_s_without_check": round(without_check),
        "episode_check_slowdown": round(without_check / with_check - 1, 4),
        "steps_per_s_with_episode_check_and_timeout": round(with_timeout),
        "timeout_check_slowdown": round(with_check / with_timeout - 1, 4),
        "step_us": round(step_us, 2),
        "per_step_check_us": round(per_step_check_us, 2),
        "per_step_check_share_of_a_step": round(per_step_check_us / step_us, 3),
        "deadline_check_us": round(deadline_check_us, 3),
        "deadline_check_share_of_a_step": round(deadline_check_us / step_us, 5),
    }
    out = result_path(__file__, "summary.json")
    out.write_text(json.dumps(result, indent=1) + "\n")
    for key, value in result.items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
