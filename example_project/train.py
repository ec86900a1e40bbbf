"""Train the example policies with Stable-Baselines3 PPO.

Each run is seeded and its step count fixed, so the committed policies can be re-made:

    python example_project/train.py cartpole

The mean reward over 20 deterministic evaluation episodes is printed and should be copied to
``example_project/POLICIES.md`` with the command.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

HERE = Path(__file__).parent

# Hyperparameters follow the rl-baselines3-zoo settings for each environment.
RECIPES = {
    "cartpole": {
        "env_id": "CartPole-v1",
        "env_kwargs": {},
        "steps": 100_000,
        "n_envs": 8,
        "ppo": dict(
            n_steps=32,
            batch_size=256,
            gae_lambda=0.8,
            gamma=0.98,
            n_epochs=20,
            ent_coef=0.0,
            learning_rate=lambda f: 1e-3 * f,
            clip_range=lambda f: 0.2 * f,
        ),
    },
}


def evaluate(model: PPO, env_id: str, env_kwargs: dict, episodes: int = 20) -> tuple[float, float]:
    """Mean and standard deviation of the deterministic return over ``episodes`` seeded episodes."""
    env = gym.make(env_id, **env_kwargs)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns))


def train(name: str, seed: int) -> None:
    recipe = RECIPES[name]
    torch.set_num_threads(1)
    env = make_vec_env(recipe["env_id"], n_envs=recipe["n_envs"], seed=seed, env_kwargs=recipe["env_kwargs"])
    model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **recipe["ppo"])
    start = time.perf_counter()
    model.learn(total_timesteps=recipe["steps"])
    elapsed = time.perf_counter() - start
    out = HERE / "policies" / f"{name}.zip"
    model.save(out)
    mean, std = evaluate(model, recipe["env_id"], recipe["env_kwargs"])
    print(
        f"{name}: {recipe['env_id']} seed={seed} steps={recipe['steps']} "
        f"train_s={elapsed:.0f} mean_reward={mean:.1f} +- {std:.1f} (20 episodes) -> {out}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="+", choices=sorted(RECIPES))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for name in args.names:
        train(name, args.seed)


if __name__ == "__main__":
    main()
