"""Policy loading: SB3 zips without unpickling, TorchScript modules, and clear errors."""

import zipfile

import gymnasium as gym
import numpy as np
import pytest

from pytest_policysafety import PolicyError, load_policy


def random_observations(space, n, seed=0):
    rng = np.random.default_rng(seed)
    low = np.maximum(space.low, -3.0)
    high = np.minimum(space.high, 3.0)
    return rng.uniform(low, high, size=(n, *space.shape)).astype(np.float32)


def test_sb3_discrete_policy_acts_exactly_like_stable_baselines(cartpole_policy_path):
    from stable_baselines3 import PPO

    env = gym.make("CartPole-v1")
    reference = PPO.load(cartpole_policy_path, device="cpu")
    actor = load_policy(cartpole_policy_path).bind(env.observation_space, env.action_space)
    observations = random_observations(env.observation_space, 2000)
    expected, _ = reference.predict(observations, deterministic=True)
    assert [int(actor(o)) for o in observations] == expected.tolist()


def test_sb3_continuous_policy_matches_stable_baselines_and_respects_bounds(pendulum_sb3_path):
    from stable_baselines3 import PPO

    env = gym.make("Pendulum-v1")
    reference = PPO.load(pendulum_sb3_path, device="cpu")
    policy = load_policy(pendulum_sb3_path)
    assert policy.log_std is not None and policy.log_std.shape == (1,)
    actor = policy.bind(env.observation_space, env.action_space)
    observations = random_observations(env.observation_space, 500)
    expected, _ = reference.predict(observations, deterministic=True)
    actions = np.stack([actor(o) for o in observations])
    assert actions.shape == expected.shape
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-5)
    assert np.all(np.abs(actions) <= 2.0)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_torchscript_policy_gives_the_same_actions_as_the_sb3_weights(cartpole_policy, tmp_path):
    import torch

    layers = []
    for i, (w, b) in enumerate(cartpole_policy.layers):
        linear = torch.nn.Linear(w.shape[1], w.shape[0])
        linear.weight.data = torch.from_numpy(w)
        linear.bias.data = torch.from_numpy(b)
        layers.append(linear)
        if i < len(cartpole_policy.layers) - 1:
            layers.append(torch.nn.Tanh())
    module = torch.nn.Sequential(*layers)
    path = tmp_path / "cartpole.pt"
    torch.jit.trace(module, torch.zeros(1, 4)).save(str(path))

    env = gym.make("CartPole-v1")
    scripted = load_policy(path, trust=True)  # TorchScript is a program: only with trust
    assert scripted.format == "torchscript"
    a = scripted.bind(env.observation_space, env.action_space)
    b = cartpole_policy.bind(env.observation_space, env.action_space)
    observations = random_observations(env.observation_space, 300, seed=1)
    assert [int(a(o)) for o in observations] == [int(b(o)) for o in observations]


def test_missing_policy_file_is_a_clear_error(tmp_path):
    with pytest.raises(PolicyError, match="no such policy file"):
        load_policy(tmp_path / "nope.zip")


def test_unknown_format_is_a_clear_error(tmp_path):
    path = tmp_path / "policy.bin"
    path.write_bytes(b"not a policy")
    with pytest.raises(PolicyError, match="unknown policy format"):
        load_policy(path)


def test_truncated_zip_is_a_clear_error(cartpole_policy_path, tmp_path):
    path = tmp_path / "truncated.zip"
    path.write_bytes(cartpole_policy_path.read_bytes()[:5000])
    with pytest.raises(PolicyError):
        load_policy(path)


def test_zip_that_is_not_sb3_is_a_clear_error(tmp_path):
    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(PolicyError, match="not a Stable-Baselines3 archive"):
        load_policy(path)


def test_policy_for_another_environment_is_rejected_with_both_spaces_named(cartpole_policy):
    env = gym.make("Pendulum-v1")
    with pytest.raises(PolicyError, match="observations of size 4"):
        cartpole_policy.bind(env.observation_space, env.action_space)
    env = gym.make("Acrobot-v1")  # 6-d observations, 3 actions
    with pytest.raises(PolicyError, match="size 4"):
        cartpole_policy.bind(env.observation_space, env.action_space)


@pytest.mark.parametrize("name", ["Tanh", "ReLU", "ELU", "LeakyReLU", "Sigmoid"])
def test_numpy_activations_match_torch(name):
    import torch

    from pytest_policysafety.policies import _ACTIVATIONS

    x = np.linspace(-4, 4, 101, dtype=np.float32)
    reference = getattr(torch.nn, name)()(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(_ACTIVATIONS[name](x.copy()), reference, atol=1e-6)
