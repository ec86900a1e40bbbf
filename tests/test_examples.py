"""The example project: every spec file runs against its own shipped policy.

Each file runs at its specs' full budgets (46 s for the four on 2 cores) and gives the outcomes
the docs report; CartPole's failure line is the README's, word for word.
"""

import importlib.util
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.policies import CallablePolicy

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "example_project"
# environment -> (passed, failed) at the specs' own budgets, seed 0
EXPECTED = {"cartpole": (3, 2), "pendulum": (0, 2), "lunarlander": (3, 2), "bipedalwalker": (0, 2)}


def run_example(pytester, env, *args):
    policy = EXAMPLES / "policies" / f"{env}.zip"
    if not policy.exists():
        pytest.skip(f"{policy.name} is not trained yet")
    shutil.copy(EXAMPLES / f"test_{env}.py", pytester.path / f"test_{env}.py")
    return pytester.runpytest(f"--policy={policy}", "-p", "no:cacheprovider", *args)


@pytest.mark.parametrize("env", sorted(EXPECTED))
def test_examples_at_full_budget_give_the_documented_outcomes(pytester, env):
    result = run_example(pytester, env, "--safety-store=none")
    passed, failed = EXPECTED[env]
    result.assert_outcomes(passed=passed, failed=failed)
    if env == "cartpole":
        readme = (ROOT / "README.md").read_text()
        documented = next(line for line in readme.splitlines() if "SafetySpecFailure" in line)
        assert documented in result.stdout.lines


def example_spec(env, name):
    spec = importlib.util.spec_from_file_location(f"example_{env}", EXAMPLES / f"test_{env}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return getattr(module, name).safety_spec


def saturated_pd(observation):
    """u = clip(-(20 theta + 4 theta_dot), -2, 2): holds the pendulum up as hard as the motor can."""
    theta = math.atan2(observation[1], observation[0])
    return np.clip([-(20.0 * theta + 4.0 * observation[2])], -2.0, 2.0)


def test_the_pendulum_refinement_spec_is_satisfiable_a_pd_controller_passes_the_search_the_policy_fails():
    """The spec refinement repairs on Pendulum asks for something possible: the same search
    (BO, the spec's budget and seed) that fails the shipped policy finds nothing against a
    saturated PD controller, nor does a random search of the same size."""
    spec = example_spec("pendulum", "test_stays_up_under_a_changing_torque")
    controller = CallablePolicy("saturated PD", saturated_pd)
    for search in ("bo", "random"):
        result = find_counterexamples(spec, controller, search=search)
        assert not result.failures, search
        assert min(min(e.robustness.values()) for e in result.evaluations) > 0.05  # rad to spare
    shipped = find_counterexamples(spec, load_policy(EXAMPLES / "policies" / "pendulum.zip"))
    assert len(shipped.failures) >= 10


@pytest.mark.slow
def test_refine_repairs_the_pendulum_under_a_changing_torque(pytester):
    """``pytest --refine`` on the Pendulum refinement spec, as docs/refinement.md runs it: the
    refined policy passes every known failure and two fresh searches, and keeps its reward
    (about 5 minutes on 2 cores: ``pytest -m slow``)."""
    result = run_example(
        pytester,
        "pendulum",
        "-k",
        "stays_up",
        "--safety-store=none",
        "--refine",
        "--refine-steps=60000",
        "--refine-out=refined.zip",
        "--safety-report=r.json",
    )
    result.stdout.fnmatch_lines(["*test_stays_up_under_a_changing_torque* -> 0 of *  0, 0 *"])
    assert result.ret == pytest.ExitCode.OK
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    before, after = section["specs"][0]["before"], section["specs"][0]["after"]
    assert before["known_failures"] > 0 and after["known_failures"] == 0
    # Pendulum's rewards are negative: kept means at most 5% lower
    assert after["nominal_reward"] >= before["nominal_reward"] - 0.05 * abs(before["nominal_reward"])


def test_train_py_saves_checkpoints_and_goes_on_from_one_with_its_normalisation(tmp_path, monkeypatch):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    module_spec = importlib.util.spec_from_file_location("example_train", EXAMPLES / "train.py")
    train = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(train)
    tiny = {"env_id": "CartPole-v1", "env_kwargs": {}, "steps": 256, "n_envs": 2, "normalize": True}
    monkeypatch.setitem(train.RECIPES, "tiny", {**tiny, "ppo": dict(n_steps=64, batch_size=64, n_epochs=1)})
    train.train("tiny", 0, folder=tmp_path, checkpoint_every=128)  # rollouts of 128 steps
    # the model and VecNormalize's statistics
    assert sorted(p.name for p in tmp_path.glob("tiny_*")) == ["tiny_128.pkl", "tiny_128.zip"]
    train.train(
        "tiny", 1, folder=tmp_path / "resumed", resume=tmp_path / "tiny_128.zip", checkpoint_every=128
    )
    assert PPO.load(tmp_path / "resumed" / "tiny.zip").num_timesteps == 128 + 256
    # train.py's saved policy takes raw observations: folded, a checkpoint acts on them as it did
    # on normalised ones
    checkpoint = tmp_path / "resumed" / "tiny_256.zip"
    env = gym.make("CartPole-v1")
    normaliser = VecNormalize.load(str(checkpoint.with_suffix(".pkl")), DummyVecEnv([lambda: env]))
    spread = np.random.default_rng(0).uniform(-3, 3, size=(200, 4))  # well inside clip_obs's 10
    raw = (normaliser.obs_rms.mean + np.sqrt(normaliser.obs_rms.var) * spread).astype(np.float32)
    expected = PPO.load(checkpoint).predict(normaliser.normalize_obs(raw), deterministic=True)[0]
    folded = PPO.load(checkpoint)
    train.fold_observation_normalisation(folded, normaliser)
    folded.save(tmp_path / "folded.zip")
    actor = load_policy(tmp_path / "folded.zip").bind(env.observation_space, env.action_space)
    assert [int(actor(o)) for o in raw] == expected.tolist()
