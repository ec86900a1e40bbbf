"""Policy files are untrusted input: loading one runs no code from it unless --policy-trust says so.

Each crafted file carries a payload whose unpickling creates a marker file (``__reduce__`` calling
``pathlib.Path.touch``); the marker's absence proves no pickled code ran.
"""

import base64
import io
import json
import pathlib
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import stable_baselines3  # noqa: F401 - imported before pytester runs, which would drop it
import torch

from pytest_policysafety import PolicyError, load_policy
from pytest_policysafety.policies import TrustedSB3Policy


class Payload:
    """Unpickles into a call of ``pathlib.Path(marker).touch()``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def serialized(payload) -> dict:
    """A ``data`` entry as SB3 writes one: base64 cloudpickle, unpickled by SB3's own loader."""
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(payload)).decode()}


def rewrite(source, out, replace):
    """Copy the zip ``source`` to ``out`` with ``replace[name] -> bytes`` members replaced or added."""
    with zipfile.ZipFile(source) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    members.update(replace)
    with zipfile.ZipFile(out, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out


def with_payload_in_data(source, out, marker, *, in_policy_class=True):
    """``source`` with a payload added to ``data`` (and in place of its pickled policy class)."""
    with zipfile.ZipFile(source) as archive:
        data = json.loads(archive.read("data"))
    data["payload"] = serialized(Payload(marker))
    if in_policy_class:
        data["policy_class"] = {**data["policy_class"], ":serialized:": data["payload"][":serialized:"]}
    return rewrite(source, out, {"data": json.dumps(data).encode()})


@pytest.fixture(scope="module")
def sac_path(tmp_path_factory):
    """A SAC policy with gSDE (its actor is not a plain MLP: our unpickling-free loader cannot
    rebuild it, only SB3's own can)."""
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    model = SAC(
        "MlpPolicy", "Pendulum-v1", seed=0, device="cpu", use_sde=True, policy_kwargs={"net_arch": [16, 16]}
    )
    path = tmp_path_factory.mktemp("sac") / "sac.zip"
    model.save(path)
    return path


@pytest.fixture
def marker(tmp_path):
    path = tmp_path / "PAYLOAD_RAN"
    yield path


def test_a_payload_in_data_never_runs_and_the_policy_still_loads_from_the_readable_parts(
    cartpole_policy_path, cartpole_policy, tmp_path, marker
):
    crafted = with_payload_in_data(cartpole_policy_path, tmp_path / "crafted.zip", marker)
    for trust in (False, True):  # the unpickling-free loader reads it, so trust never reaches SB3
        policy = load_policy(crafted, trust=trust)
        assert not marker.exists()
        assert policy.format == "sb3"
        env = gym.make("CartPole-v1")
        a = policy.bind(env.observation_space, env.action_space)
        b = cartpole_policy.bind(env.observation_space, env.action_space)
        observations = np.random.default_rng(0).uniform(-0.5, 0.5, size=(200, 4)).astype(np.float32)
        assert [a(o) for o in observations] == [b(o) for o in observations]


def test_a_file_only_sb3_can_read_is_refused_without_trust_and_the_error_says_why(sac_path, tmp_path, marker):
    crafted = with_payload_in_data(sac_path, tmp_path / "sac-crafted.zip", marker)
    with pytest.raises(PolicyError) as info:
        load_policy(crafted)
    message = str(info.value)
    assert "cannot be read without unpickling" in message
    assert "runs code stored in it" in message and "--policy-trust" in message
    assert not marker.exists()


def test_with_trust_sb3_s_own_loader_reads_it_and_so_runs_its_code(sac_path, tmp_path, marker):
    crafted = with_payload_in_data(sac_path, tmp_path / "sac-crafted.zip", marker, in_policy_class=False)
    assert load_policy(crafted, trust=True).format == "sb3-trusted:SAC"
    assert marker.exists()  # what --policy-trust means: the file's code runs
    broken = with_payload_in_data(sac_path, tmp_path / "sac-broken.zip", marker)  # no policy class left
    with pytest.raises(PolicyError, match=r"Stable-Baselines3's SAC.load failed: TypeError"):
        load_policy(broken, trust=True)


def test_with_trust_a_sac_policy_acts_like_sb3_predicts(sac_path):
    from stable_baselines3 import SAC

    policy = load_policy(sac_path, trust=True)
    assert isinstance(policy, TrustedSB3Policy) and policy.format == "sb3-trusted:SAC"
    env = gym.make("Pendulum-v1")
    actor = policy.bind(env.observation_space, env.action_space)
    reference = SAC.load(sac_path, device="cpu")
    observations = np.random.default_rng(1).uniform(-1, 1, size=(100, 3)).astype(np.float32)
    expected, _ = reference.predict(observations, deterministic=True)
    # one observation at a time against a batch: equal up to float32 rounding of the matmuls
    np.testing.assert_allclose(np.stack([actor(o) for o in observations]), expected, rtol=0, atol=1e-6)
    with pytest.raises(PolicyError, match="observations of size 3"):
        policy.bind(gym.make("CartPole-v1").observation_space, gym.make("CartPole-v1").action_space)


def test_a_pickled_object_in_policy_pth_is_refused_with_or_without_trust(
    cartpole_policy_path, tmp_path, marker
):
    weights = io.BytesIO()
    torch.save({"action_net.weight": torch.zeros(2, 64), "payload": Payload(marker)}, weights)
    crafted = rewrite(cartpole_policy_path, tmp_path / "pth.zip", {"policy.pth": weights.getvalue()})
    for trust in (False, True):
        with pytest.raises(PolicyError, match="policy.pth: holds objects other than tensors"):
            load_policy(crafted, trust=trust)
    assert not marker.exists()


def test_a_pickled_torch_model_is_refused_with_a_clear_message(tmp_path, marker):
    model_path = tmp_path / "model.pt"
    torch.save(torch.nn.Linear(4, 2), model_path)
    payload_path = tmp_path / "payload.pt"
    torch.save({"policy": Payload(marker)}, payload_path)
    legacy_path = tmp_path / "legacy.pt"
    torch.save({"policy": Payload(marker)}, legacy_path, _use_new_zipfile_serialization=False)
    for path, unsupported in (
        (model_path, "torch.nn.modules.linear.Linear"),
        (payload_path, "getattr"),
        (legacy_path, "getattr"),
    ):
        with pytest.raises(PolicyError) as info:
            load_policy(path, trust=True)  # torch.save files are read weights-only, trusted or not
        message = str(info.value)
        assert message.startswith(f"{path}: holds objects other than tensors (")
        assert unsupported in message and "runs code" in message
        assert "torch.save(model.state_dict(), path)" in message and "\n" not in message
    assert not marker.exists()


def scripted(module, path):
    torch.jit.script(module).save(str(path))
    return path


class WritesAFile(torch.nn.Module):
    """A policy whose forward creates (or overwrites) a file of the attacker's choosing."""

    def __init__(self, target: str):
        super().__init__()
        self.target = target
        self.linear = torch.nn.Linear(4, 2)

    def forward(self, x):
        written = torch.from_file(self.target, True, 64, dtype=torch.uint8)  # shared=True: creates it
        return self.linear(x) + written[0].float() * 0.0  # used, so that the compiler keeps it


class LoopsForever(torch.nn.Module):
    """A policy whose forward never returns on bind's batch of zeros (and ignores Ctrl-C)."""

    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(4, 2)

    def forward(self, x):
        while bool(x.sum() == 0.0):
            x = x * 1.0
        return self.linear(x)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_torchscript_runs_only_with_trust_a_file_writing_payload_never_without(tmp_path, marker):
    path = scripted(WritesAFile(str(marker)), tmp_path / "writes.pt")
    env = gym.make("CartPole-v1")
    with pytest.raises(PolicyError) as info:
        load_policy(path).bind(env.observation_space, env.action_space)
    assert str(info.value) == (
        f"{path}: a TorchScript module, which is a program: its forward runs whatever the file holds "
        "(it can write files, or never return), so it is loaded only with --policy-trust. Or save the "
        "weights: torch.save(model.state_dict(), path)"
    )
    assert not marker.exists()
    load_policy(path, trust=True).bind(env.observation_space, env.action_space)
    assert marker.exists()  # the payload is real: what --policy-trust lets run


LOOP = """
import sys
from pytest_policysafety import load_policy
import gymnasium as gym
policy = load_policy(sys.argv[1], trust=True)
print("loaded", flush=True)
env = gym.make("CartPole-v1")
policy.bind(env.observation_space, env.action_space)
print("returned", flush=True)
"""


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_a_torchscript_module_that_never_returns_is_refused_without_trust(tmp_path):
    import subprocess
    import sys

    path = scripted(LoopsForever(), tmp_path / "loops.pt")
    with pytest.raises(PolicyError, match="loaded only with --policy-trust"):
        load_policy(path)  # returns at once: the module is never loaded, let alone run
    # the payload is real: with trust, bind runs forward on zeros and never returns
    child = subprocess.Popen([sys.executable, "-c", LOOP, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "loaded"
        with pytest.raises(subprocess.TimeoutExpired):
            child.wait(timeout=1.0)
    finally:
        child.kill()
        child.wait()
        child.stdout.close()


class MeanAndStd(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.mean = torch.nn.Linear(3, 1)
        self.log_std = torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        return self.mean(x), self.log_std.exp().expand(x.shape[0], 1)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_trusted_torchscript_returning_mean_and_std_acts_on_the_mean(tmp_path):
    torch.manual_seed(0)
    module = MeanAndStd()
    path = scripted(module, tmp_path / "gaussian.pt")
    env = gym.make("Pendulum-v1")
    actor = load_policy(path, trust=True).bind(env.observation_space, env.action_space)
    observations = np.random.default_rng(2).uniform(-1, 1, size=(100, 3)).astype(np.float32)
    with torch.no_grad():
        expected = np.clip(module(torch.from_numpy(observations))[0].numpy(), -2.0, 2.0)
    np.testing.assert_allclose(np.stack([actor(o) for o in observations]), expected, rtol=0, atol=1e-6)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_a_torchscript_file_with_a_pickled_payload_is_refused(tmp_path, marker):
    path = tmp_path / "scripted.pt"
    torch.jit.script(torch.nn.Linear(4, 2)).save(str(path))
    with zipfile.ZipFile(path) as archive:
        data_pkl = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
    crafted = rewrite(path, tmp_path / "crafted.pt", {data_pkl: pickle.dumps(Payload(marker), protocol=2)})
    with pytest.raises(PolicyError, match="loaded only with --policy-trust"):
        load_policy(crafted)
    with pytest.raises(PolicyError, match="not a loadable TorchScript module"):
        load_policy(crafted, trust=True)  # TorchScript's loader reads no pickled Python objects
    assert not marker.exists()


def test_through_the_plugin_the_error_says_to_pass_policy_trust_and_with_it_the_spec_runs(
    pytester, sac_path, tmp_path, marker
):
    pytester.makepyfile("""
        from pytest_policysafety import safety_spec

        @safety_spec(env="Pendulum-v1", bounds={"max_torque": (1.5, 2.0)}, budget=3, horizon=20, shrink_budget=2)
        def test_upright(trajectory):
            return 10.0 - abs(trajectory.signal("theta_dot")).max()
    """)
    crafted = with_payload_in_data(sac_path, tmp_path / "sac-crafted.zip", marker)
    result = pytester.runpytest(f"--policy={crafted}")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(
        ["*ERROR at setup of test_upright*", "*cannot be read without unpickling*--policy-trust*"]
    )
    assert not marker.exists()

    result = pytester.runpytest(f"--policy={sac_path}", "--policy-trust")
    assert result.parseoutcomes().keys() & {"passed", "failed"} and "errors" not in result.parseoutcomes()


def test_refine_says_it_cannot_rebuild_a_model_read_by_sb3_s_loader(pytester, sac_path, tmp_path):
    pytester.makepyfile("""
        from pytest_policysafety import safety_spec

        @safety_spec(env="Pendulum-v1", bounds={"max_torque": (1.5, 2.0)}, budget=2, horizon=10, shrink_budget=0)
        def test_always_violated(trajectory):
            return -1.0
    """)
    report = tmp_path / "report.json"
    result = pytester.runpytest(
        f"--policy={sac_path}", "--policy-trust", "--refine", f"--safety-report={report}"
    )
    result.assert_outcomes(failed=1)
    refinement = json.loads(report.read_text())["refinement"]
    assert refinement["passed"] is False and refinement["output"] is None
    assert refinement["message"].startswith(
        "refinement skipped: it rebuilds MlpPolicy (PPO, A2C) and TorchScript"
    )
    assert "sb3-trusted:SAC" in refinement["message"]
