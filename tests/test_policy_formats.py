"""The formats people save, read without running code from the file, against the framework's own
``predict``/forward on the same observations; and the one-line errors of malformed files."""

import io
import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import stable_baselines3  # noqa: F401 - imported before pytester runs, which would drop it
import torch

from pytest_policysafety import PolicyError, load_policy, save_normalization
from pytest_policysafety.archives import MIB, ArchiveLimits


def observations_of(space, n, seed=0):
    rng = np.random.default_rng(seed)
    low, high = np.maximum(space.low, -3.0), np.minimum(space.high, 3.0)
    return rng.uniform(low, high, size=(n, *space.shape)).astype(np.float32)


def rescaled_pendulum():
    """Pendulum with an asymmetric action space [0, 4] (mapped onto the pendulum's [-2, 2]), so
    that scaling tanh to the bounds is checked, not just multiplied by 2."""
    return gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), min_action=0.0, max_action=4.0)


def trained(algorithm, env, tmp_path_factory, name, steps=300, **kwargs):
    """A real SB3 model of ``algorithm`` trained briefly (its weights moved off initialisation)."""
    torch.set_num_threads(1)
    model = getattr(stable_baselines3, algorithm)("MlpPolicy", env, seed=0, device="cpu", **kwargs)
    model.learn(total_timesteps=steps)
    path = tmp_path_factory.mktemp("sb3") / f"{name}.zip"
    model.save(path)
    return path


@pytest.fixture(scope="session")
def sac_zip(tmp_path_factory):
    return trained(
        "SAC",
        rescaled_pendulum(),
        tmp_path_factory,
        "sac",
        steps=200,
        learning_starts=100,
        policy_kwargs={"net_arch": [32, 32]},
    )


@pytest.fixture(scope="session")
def td3_zip(tmp_path_factory):
    return trained(
        "TD3",
        rescaled_pendulum(),
        tmp_path_factory,
        "td3",
        steps=200,
        learning_starts=100,
        policy_kwargs={"net_arch": [32, 32]},
    )


@pytest.fixture(scope="session")
def dqn_zip(tmp_path_factory):
    return trained(
        "DQN",
        "CartPole-v1",
        tmp_path_factory,
        "dqn",
        learning_starts=50,
        learning_rate=1e-2,  # so that 300 steps move the Q-values' argmax off one action
        train_freq=1,
        policy_kwargs={"net_arch": [32, 32]},
    )


@pytest.fixture(scope="session")
def a2c_zip(tmp_path_factory):
    return trained(
        "A2C",
        "CartPole-v1",
        tmp_path_factory,
        "a2c",
        policy_kwargs={"net_arch": [32, 32], "activation_fn": torch.nn.ReLU},
    )


@pytest.mark.parametrize(
    "fixture, algorithm, env_of",
    [
        ("sac_zip", "SAC", rescaled_pendulum),
        ("td3_zip", "TD3", rescaled_pendulum),
        ("dqn_zip", "DQN", lambda: gym.make("CartPole-v1")),
        ("a2c_zip", "A2C", lambda: gym.make("CartPole-v1")),
    ],
)
def test_sb3_zips_load_without_trust_and_act_as_sb3_predicts(request, fixture, algorithm, env_of):
    path = request.getfixturevalue(fixture)
    reference = getattr(stable_baselines3, algorithm).load(path, device="cpu")
    policy = load_policy(path)  # no trust: nothing unpickled
    assert policy.format == ("sb3" if algorithm == "A2C" else f"sb3:{algorithm}")
    env = env_of()
    actor = policy.bind(env.observation_space, env.action_space)
    observations = observations_of(env.observation_space, 500)
    expected, _ = reference.predict(observations, deterministic=True)
    actions = np.stack([actor(o) for o in observations])
    if isinstance(env.action_space, gym.spaces.Discrete):
        assert actions.tolist() == expected.tolist()
        assert len(set(expected.tolist())) > 1  # a policy that acts on its input, not a constant
    else:
        np.testing.assert_allclose(actions, expected, rtol=0, atol=2e-5)
        assert np.all((actions >= 0.0) & (actions <= 4.0)) and np.ptp(actions) > 0.1


def test_a2c_relu_activation_is_read_from_the_readable_json(a2c_zip):
    assert load_policy(a2c_zip).activation == "ReLU"


def test_a_ppo_archive_s_training_settings_are_read_from_its_json_and_a_crafted_value_is_left_out(
    cartpole_policy_path, a2c_zip, tmp_path
):
    settings = load_policy(cartpole_policy_path).trained_with  # what train.py's recipe gave PPO
    assert settings["gamma"] == 0.98 and settings["n_steps"] == 32 and settings["n_epochs"] == 20
    assert "learning_rate" not in settings  # a schedule (pickled), not a readable constant
    assert load_policy(a2c_zip).trained_with == {}  # only PPO's settings are PPO's
    with zipfile.ZipFile(cartpole_policy_path) as archive:
        data = json.loads(archive.read("data"))
    data.update(n_steps=10**12, batch_size=True, gamma="0.9", ent_coef=float("nan"), n_epochs=2.5)
    data.update(learning_rate=1e-3)
    crafted = rewrite(cartpole_policy_path, tmp_path / "crafted.zip", {"data": json.dumps(data).encode()})
    settings = load_policy(crafted).trained_with
    assert settings["learning_rate"] == 1e-3 and settings["gae_lambda"] == 0.8
    assert not {"n_steps", "batch_size", "gamma", "ent_coef", "n_epochs"} & set(settings)


def test_every_activation_option_names_an_activation_the_loader_has():
    from pytest_policysafety.options import ACTIVATIONS
    from pytest_policysafety.policies import _ACTIVATIONS

    assert set(ACTIVATIONS.values()) == set(_ACTIVATIONS)


class CleanRLAgent(torch.nn.Module):
    """CleanRL's ppo.py agent: a critic and an actor, no forward."""

    def __init__(self):
        super().__init__()
        self.critic = torch.nn.Sequential(
            torch.nn.Linear(4, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, 1),
        )
        self.actor = torch.nn.Sequential(
            torch.nn.Linear(4, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, 2),
        )


def cartpole_actions(module, actor, n=500, seed=3):
    env = gym.make("CartPole-v1")
    observations = observations_of(env.observation_space, n, seed)
    with torch.no_grad():
        expected = module(torch.from_numpy(observations)).argmax(dim=1).tolist()
    return [actor(o) for o in observations], expected


def test_a_cleanrl_state_dict_loads_with_a_prefix_and_acts_as_its_actor(tmp_path):
    torch.manual_seed(0)
    agent = CleanRLAgent()
    path = tmp_path / "agent.pt"
    torch.save(agent.state_dict(), path)
    with pytest.raises(PolicyError, match=r"--policy-prefix.*actor\., critic\."):
        load_policy(path)  # the critic's layers do not chain into the actor's
    policy = load_policy(path, prefix="actor.")
    assert policy.format == "state_dict" and len(policy.layers) == 3
    env = gym.make("CartPole-v1")
    actions, expected = cartpole_actions(agent.actor, policy.bind(env.observation_space, env.action_space))
    assert actions == expected and len(set(expected)) == 2


def test_a_sequential_state_dict_with_relu_matches_the_module_clipped_to_the_bounds(tmp_path):
    torch.manual_seed(1)
    module = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    path = tmp_path / "pendulum.pth"
    torch.save(module.state_dict(), path)
    env = gym.make("Pendulum-v1")
    actor = load_policy(path, activation="ReLU").bind(env.observation_space, env.action_space)
    observations = observations_of(env.observation_space, 300)
    with torch.no_grad():
        expected = np.clip(module(torch.from_numpy(observations)).numpy(), -2.0, 2.0)
    np.testing.assert_allclose(np.stack([actor(o) for o in observations]), expected, rtol=0, atol=1e-6)
    tanh = load_policy(path).bind(env.observation_space, env.action_space)  # the default: tanh
    assert not np.allclose(np.stack([tanh(o) for o in observations]), expected, atol=1e-3)


def test_a_checkpoint_dict_and_the_legacy_format_load_too(tmp_path):
    torch.manual_seed(2)
    agent = CleanRLAgent()
    checkpoint = tmp_path / "checkpoint.pt"
    torch.save({"model": agent.state_dict(), "step": 100}, checkpoint)
    legacy = tmp_path / "legacy.pt"
    torch.save(agent.actor.state_dict(), legacy, _use_new_zipfile_serialization=False)
    env = gym.make("CartPole-v1")
    for path, prefix in ((checkpoint, "model.actor."), (legacy, "")):
        actor = load_policy(path, prefix=prefix).bind(env.observation_space, env.action_space)
        actions, expected = cartpole_actions(agent.actor, actor)
        assert actions == expected


def test_safetensors_layers_come_in_numeric_order_and_match_the_module(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(3)
    parts = [torch.nn.Linear(4, 8), torch.nn.Tanh()]
    for _ in range(5):  # keys 0.weight ... 12.weight: text order would put 10 before 2
        parts += [torch.nn.Linear(8, 8), torch.nn.Tanh()]
    module = torch.nn.Sequential(*parts, torch.nn.Linear(8, 2))
    path = tmp_path / "policy.safetensors"
    save_file(module.state_dict(), str(path))
    policy = load_policy(path)
    assert policy.format == "safetensors" and len(policy.layers) == 7
    env = gym.make("CartPole-v1")
    actions, expected = cartpole_actions(module, policy.bind(env.observation_space, env.action_space))
    assert actions == expected


def test_state_dict_problems_are_one_line_errors_naming_the_tensor(tmp_path):
    no_bias = tmp_path / "no_bias.pt"
    torch.save(torch.nn.Sequential(torch.nn.Linear(4, 2, bias=False)).state_dict(), no_bias)
    with pytest.raises(PolicyError, match=r"no_bias.pt: layer '0' has no 0.bias"):
        load_policy(no_bias)
    module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    with torch.no_grad():
        module[2].weight[1, 3] = float("nan")
    nan = tmp_path / "nan.pt"
    torch.save(module.state_dict(), nan)
    with pytest.raises(PolicyError, match=r"nan.pt: tensor '2.weight' holds NaN or infinite values"):
        load_policy(nan)
    norm = tmp_path / "layernorm.pt"
    torch.save(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.LayerNorm(8)).state_dict(), norm)
    with pytest.raises(PolicyError, match=r"'1' is not a Linear layer"):
        load_policy(norm)
    with pytest.raises(PolicyError, match=r"no Linear layers .* under prefix 'pi\.'"):
        load_policy(no_bias, prefix="pi.")


def rewrite(source, out, replace):
    with zipfile.ZipFile(source) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    members.update(replace)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out


def with_weights(source, out, change):
    with zipfile.ZipFile(source) as archive:
        state = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    change(state)
    weights = io.BytesIO()
    torch.save(state, weights)
    return rewrite(source, out, {"policy.pth": weights.getvalue()})


def test_sb3_weights_with_nan_or_a_missing_bias_are_one_line_errors(cartpole_policy_path, tmp_path):
    def poison(state):
        state["action_net.weight"][0, 0] = float("nan")

    nan = with_weights(cartpole_policy_path, tmp_path / "nan.zip", poison)
    with pytest.raises(PolicyError, match=r"policy.pth: tensor 'action_net.weight' holds NaN"):
        load_policy(nan)
    no_bias = with_weights(cartpole_policy_path, tmp_path / "no_bias.zip", lambda s: s.pop("action_net.bias"))
    with pytest.raises(PolicyError, match=r"layer 'action_net' has no action_net.bias"):
        load_policy(no_bias)


def test_deeply_nested_data_json_is_a_one_line_error(cartpole_policy_path, tmp_path):
    deep = rewrite(cartpole_policy_path, tmp_path / "deep.zip", {"data": b"[" * 100_000 + b"]" * 100_000})
    with pytest.raises(PolicyError, match=r"deep.zip: .*'data' is nested too deeply"):
        load_policy(deep)


def test_a_zip_cut_short_is_truncated_never_a_pickled_torch_file(cartpole_policy_path, tmp_path):
    whole = cartpole_policy_path.read_bytes()
    with zipfile.ZipFile(cartpole_policy_path) as archive:
        inner = archive.getinfo("policy.pth")
        inner_end = inner.header_offset + 100 + inner.compress_size  # just past the stored policy.pth
    path = tmp_path / "cut.zip"
    for end in (inner_end, inner_end + 1000, len(whole) // 2, len(whole) - 100):
        path.write_bytes(whole[:end])
        with pytest.raises(PolicyError) as info:
            load_policy(path)
        assert "truncated or corrupt zip archive" in str(info.value)


def test_a_directory_is_not_a_policy_file(tmp_path):
    with pytest.raises(PolicyError, match=r"a directory, not a policy file"):
        load_policy(tmp_path)


def test_zip_limits_are_checked_from_the_directory_and_name_the_member_and_the_cap(
    cartpole_policy_path, tmp_path
):
    # 8 MiB of data that deflates to a few KiB: an inflating member, as a zip bomb has
    bomb = rewrite(cartpole_policy_path, tmp_path / "bomb.zip", {"data": b" " * (8 * MIB)})
    assert bomb.stat().st_size < 200_000
    with pytest.raises(PolicyError) as info:
        load_policy(bomb, limits=ArchiveLimits(max_member_bytes=4 * MIB))
    assert str(info.value) == (
        f"{bomb}: member 'data' inflates to 8 MiB, more than the cap of 4 MiB (--policy-max-member-mb)"
    )
    with pytest.raises(
        PolicyError, match=r"it has 6 members, more than the cap of 5 \(--policy-max-members\)"
    ):
        load_policy(cartpole_policy_path, limits=ArchiveLimits(max_members=5))
    # policy.pth is a zip of its own: its members are capped too
    with zipfile.ZipFile(cartpole_policy_path) as archive:
        weights = archive.read("policy.pth")
    inner = tmp_path / "policy.pth"
    inner.write_bytes(weights)
    rewrite(inner, inner, {"archive/data/0": b" " * (8 * MIB)})
    nested = rewrite(cartpole_policy_path, tmp_path / "nested.zip", {"policy.pth": inner.read_bytes()})
    with pytest.raises(
        PolicyError, match=r"nested.zip: policy.pth: member 'archive/data/0' inflates to 8 MiB"
    ):
        load_policy(nested, limits=ArchiveLimits(max_member_bytes=4 * MIB))


@pytest.fixture(scope="session")
def normalized_ppo(tmp_path_factory):
    """PPO trained briefly behind VecNormalize on CartPole: the model, its VecNormalize and files."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    venv = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0), clip_obs=1.5)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=512)
    folder = tmp_path_factory.mktemp("normalized")
    model.save(folder / "ppo.zip")
    venv.save(folder / "vecnormalize.pkl")
    return model, venv, folder


def test_observation_normalisation_matches_vec_normalize_then_predict(normalized_ppo):
    model, venv, folder = normalized_ppo
    env = gym.make("CartPole-v1")
    observations = observations_of(env.observation_space, 500, seed=4)
    expected, _ = model.predict(venv.normalize_obs(observations), deterministic=True)
    assert np.abs(venv.normalize_obs(observations)).max() == 1.5  # the clip is exercised
    raw = load_policy(folder / "ppo.zip").bind(env.observation_space, env.action_space)
    assert [raw(o) for o in observations] != expected.tolist()  # without the statistics it acts otherwise
    npz = save_normalization(venv, folder / "obs.npz")
    as_json = save_normalization(venv, folder / "obs.json")
    assert json.loads(as_json.read_text()).keys() == {"mean", "var", "epsilon", "clip"}
    for stats, trust in ((npz, False), (as_json, False), (folder / "vecnormalize.pkl", True)):
        policy = load_policy(folder / "ppo.zip", normalization=stats, trust=trust)
        actor = policy.bind(env.observation_space, env.action_space)
        assert [actor(o) for o in observations] == expected.tolist(), stats.name


def test_a_pickled_vecnormalize_needs_trust_and_bad_statistics_are_one_line_errors(normalized_ppo, tmp_path):
    _, _, folder = normalized_ppo
    with pytest.raises(PolicyError, match=r"vecnormalize.pkl: a pickle .* only with --policy-trust"):
        load_policy(folder / "ppo.zip", normalization=folder / "vecnormalize.pkl")
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"mean": [0.0] * 3, "var": [1.0] * 3, "epsilon": 1e-8, "clip": 10.0}))
    env = gym.make("CartPole-v1")
    with pytest.raises(PolicyError, match=r"short.json: observation statistics of size 3"):
        load_policy(folder / "ppo.zip", normalization=short).bind(env.observation_space, env.action_space)
    negative = tmp_path / "negative.json"
    negative.write_text(json.dumps({"mean": [0.0] * 4, "var": [-1.0] * 4, "epsilon": 1e-8, "clip": 10.0}))
    with pytest.raises(PolicyError, match=r"negative.json: observation normalisation: 'var' must be"):
        load_policy(folder / "ppo.zip", normalization=negative)
