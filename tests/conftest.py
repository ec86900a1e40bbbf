from __future__ import annotations

import signal
from pathlib import Path

# The interrupt tests send real SIGINTs to pytest subprocesses. A suite started in the background
# of a non-interactive shell (``pytest &`` in a script) has SIGINT ignored, and the subprocesses
# would inherit that; with Python's own handler here they start with the default, as from a terminal.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# pytester's in-process runs drop modules first imported inside them; torch cannot be imported
# twice in one process, so the heavy dependencies are imported once here, up front.
import contourpy  # noqa: F401 - a pybind11 module (matplotlib's contours) cannot be imported twice
import gymnasium  # noqa: F401
import hypothesis  # noqa: F401 - its pytest plugin imports it in every run's terminal summary
import matplotlib.figure  # noqa: F401 - classes of a second import fail the first's isinstance checks
import pytest
import sklearn.gaussian_process  # noqa: F401
import torch  # noqa: F401
import torch._dynamo  # noqa: F401 - imported by the first optimizer (SB3's load, refinement); twice fails

import pytest_policysafety

# The package resolves its exports lazily and keeps them: an export first resolved inside one
# pytester run would keep pointing at that run's copy of its module, while the next run imports a
# fresh copy (a spec returning total_reward(...) > 0 then failed isinstance(..., Formula)).
# Resolving every export here, before any pytester run, keeps one copy of each module.
for _name in pytest_policysafety.__all__:
    getattr(pytest_policysafety, _name)

ROOT = Path(__file__).resolve().parent.parent
CARTPOLE_POLICY = ROOT / "example_project" / "policies" / "cartpole.zip"


@pytest.fixture(scope="session")
def cartpole_policy_path() -> Path:
    """The committed PPO CartPole policy (trained by example_project/train.py)."""
    return CARTPOLE_POLICY


@pytest.fixture(scope="session")
def cartpole_policy(cartpole_policy_path):
    from pytest_policysafety import load_policy

    return load_policy(cartpole_policy_path)


@pytest.fixture(scope="session")
def pendulum_sb3_path(tmp_path_factory) -> Path:
    """A small continuous-action PPO policy, really trained (briefly) on Pendulum-v1."""
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    model = PPO(
        "MlpPolicy",
        "Pendulum-v1",
        n_steps=256,
        batch_size=64,
        n_epochs=2,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [32, 32]},
    )
    model.learn(total_timesteps=512)
    path = tmp_path_factory.mktemp("policies") / "pendulum.zip"
    model.save(path)
    return path
