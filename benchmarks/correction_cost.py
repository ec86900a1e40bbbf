"""What one minibatch of refinement's correction step costs, with and without its retention term.

The retention states are pi_old's states from 10 nominal rollouts: 5,000 for a CartPole policy
that balances for 500 steps. Until 2026-12-16 ``correct`` evaluated the retention KL on all of
them in every minibatch of 256 samples; it now draws 256 of them per minibatch. This times one
epoch of 200 minibatches on CartPole-shaped data (the shipped policy's network, random states and
actions), retention weight 1 and 0, alternating, three times each.

    python benchmarks/correction_cost.py

Prints milliseconds per minibatch; the first repeat includes warm-up.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch
from examples import example_policy_path

from pytest_policysafety import load_policy
from pytest_policysafety.refine.correction import CorrectionData, correct
from pytest_policysafety.refine.network import to_network

BATCHES, RETENTION_STATES = 200, 5_000


def main() -> None:
    torch.set_num_threads(1)
    policy = load_policy(example_policy_path("cartpole"))
    rng = np.random.default_rng(0)
    n = 256 * BATCHES
    data = CorrectionData(
        (0.1 * rng.normal(size=(n, 4))).astype(np.float32),
        rng.integers(0, 2, n),
        np.full(n, np.log(0.5), dtype=np.float32),
    )
    kept = (0.1 * rng.normal(size=(RETENTION_STATES, 4))).astype(np.float32)
    for repeat in range(3):
        for retention in (1.0, 0.0):
            network = to_network(policy, gym.spaces.Discrete(2))
            started = time.perf_counter()
            correct(network, data, kept, epochs=1, retention=retention)
            ms = (time.perf_counter() - started) / BATCHES * 1000
            print(f"repeat {repeat}, retention {retention:g}: {ms:.2f} ms per minibatch", flush=True)


if __name__ == "__main__":
    main()
