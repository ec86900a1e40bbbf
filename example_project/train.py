"""Train the example policies with Stable-Baselines3 PPO.

Each run is seeded and its step count fixed, so the committed policies can be re-made:

    python example_project/train.py cartpole

The mean reward over 20 deterministic evaluation episodes is printed and should be copied to
``example_project/POLICIES.md`` with the command.

Long runs (the walker's: hours on two cores) can save checkpoints and go on from one:

    python example_project/train.py bipedalwalker --checkpoint-every 500000 --out /tmp/walker
    python example_project/train.py bipedalwalker --resume /tmp/walker/bipedalwalker_2031616.zip \
        --steps 2000000

A checkpoint is the SB3 model (``<name>_<steps>.zip``) and, for recipes behind ``VecNormalize``,
its statistics (``.pkl`` beside it); ``--resume`` trains ``--steps`` more steps from it, with
fresh environments seeded by ``--seed``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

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
    "pendulum": {
        "env_id": "Pendulum-v1",
        "env_kwargs": {},
        "steps": 300_000,
        "n_envs": 4,
        "ppo": dict(
            n_steps=1024,
            gae_lambda=0.95,
            gamma=0.9,
            n_epochs=10,
            ent_coef=0.0,
            learning_rate=1e-3,
            clip_range=0.2,
        ),
    },
    "lunarlander": {
        "env_id": "LunarLander-v3",
        "env_kwargs": {"continuous": True},
        "steps": 1_000_000,
        "n_envs": 16,
        "ppo": dict(
            n_steps=1024,
            batch_size=64,
            gae_lambda=0.98,
            gamma=0.999,
            n_epochs=4,
            ent_coef=0.01,
        ),
    },
    "bipedalwalker": {
        "env_id": "BipedalWalker-v3",
        "env_kwargs": {},
        "steps": 3_000_000,
        "n_envs": 32,
        "normalize": True,
        "ppo": dict(
            n_steps=2048,
            batch_size=64,
            gae_lambda=0.95,
            gamma=0.999,
            n_epochs=10,
            ent_coef=0.0,
            learning_rate=2.5e-4,
            clip_range=0.2,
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


def fold_observation_normalisation(model: PPO, normaliser: VecNormalize) -> None:
    """Fold VecNormalize's observation scaling into the first layer of each network.

    ``W (obs - mean) / std + b == (W / std) obs + (b - (W / std) mean)``, so the saved policy
    takes raw observations and needs no normalisation file. Exact except where a normalised
    observation would have been clipped (beyond ``clip_obs`` standard deviations).
    """
    mean = torch.as_tensor(normaliser.obs_rms.mean, dtype=torch.float32)
    std = torch.sqrt(torch.as_tensor(normaliser.obs_rms.var, dtype=torch.float32) + normaliser.epsilon)
    with torch.no_grad():
        for net in (model.policy.mlp_extractor.policy_net, model.policy.mlp_extractor.value_net):
            first = net[0]
            first.weight.div_(std)
            first.bias.sub_(first.weight @ mean)


class Checkpoints(BaseCallback):
    """Saves the model (and its ``VecNormalize`` statistics) into ``folder`` at the first rollout
    boundary after every ``every`` steps: after the update of the steps so far, so going on from
    a checkpoint loses nothing but the optimiser's state."""

    def __init__(self, name: str, every: int, folder: Path) -> None:
        super().__init__()
        self.name, self.every, self.folder, self.next = name, every, folder, every
        self.started = time.perf_counter()

    def _on_training_start(self) -> None:
        self.next = self.num_timesteps + self.every  # a resumed run counts on from its checkpoint

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self.next:
            self.next += self.every
            path = self.folder / f"{self.name}_{self.num_timesteps}.zip"
            self.model.save(path)
            if isinstance(self.training_env, VecNormalize):
                self.training_env.save(str(path.with_suffix(".pkl")))
            print(f"checkpoint {path} after {time.perf_counter() - self.started:.0f} s", flush=True)


def train(
    name: str,
    seed: int,
    steps: int | None = None,
    folder: Path | None = None,
    checkpoint_every: int | None = None,
    resume: Path | None = None,
) -> None:
    recipe = dict(RECIPES[name])
    if steps is not None:
        recipe["steps"] = steps
    folder = folder or HERE / "policies"
    folder.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    env = make_vec_env(recipe["env_id"], n_envs=recipe["n_envs"], seed=seed, env_kwargs=recipe["env_kwargs"])
    if resume is not None:
        if recipe.get("normalize"):
            env = VecNormalize.load(str(resume.with_suffix(".pkl")), env)
        model = PPO.load(resume, env=env, device="cpu")
    else:
        if recipe.get("normalize"):
            env = VecNormalize(env, norm_obs=True, norm_reward=True, clip_obs=10.0)
        model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **recipe["ppo"])
    callback = Checkpoints(name, checkpoint_every, folder) if checkpoint_every else None
    start = time.perf_counter()
    model.learn(total_timesteps=recipe["steps"], callback=callback, reset_num_timesteps=resume is None)
    elapsed = time.perf_counter() - start
    if recipe.get("normalize"):
        fold_observation_normalisation(model, env)
    out = folder / f"{name}.zip"
    model.save(out)
    mean, std = evaluate(model, recipe["env_id"], recipe["env_kwargs"])
    print(
        f"{name}: {recipe['env_id']} seed={seed} steps={model.num_timesteps} "
        f"train_s={elapsed:.0f} mean_reward={mean:.1f} +- {std:.1f} (20 episodes) -> {out}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="+", choices=sorted(RECIPES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="override the recipe's step count")
    parser.add_argument(
        "--out", type=Path, default=None, help="folder for <name>.zip (default: example_project/policies)"
    )
    parser.add_argument("--checkpoint-every", type=int, default=None, help="save a checkpoint every N steps")
    parser.add_argument("--resume", type=Path, default=None, help="a checkpoint to go on from")
    args = parser.parse_args()
    if args.resume is not None:
        if len(args.names) != 1:
            parser.error("--resume takes one name")
        if not args.resume.is_file():
            parser.error(f"--resume: no checkpoint at {args.resume}")
        statistics = args.resume.with_suffix(".pkl")
        if RECIPES[args.names[0]].get("normalize") and not statistics.is_file():
            parser.error(f"--resume: {statistics} (the VecNormalize statistics) is missing")
    for name in args.names:
        train(name, args.seed, args.steps, args.out, args.checkpoint_every, args.resume)


if __name__ == "__main__":
    main()
