"""Every CartPole parameter reaches the physics: checked against the equations of motion."""

import math

import numpy as np
import pytest

from pytest_policysafety.rollout import Simulator
from pytest_policysafety.space import ParameterSpace

BOUNDS = {
    "masspole": (0.01, 2.0),
    "masscart": (0.1, 5.0),
    "length": (0.1, 2.0),
    "force_mag": (1.0, 30.0),
    "gravity": (1.0, 25.0),
    "state": [(-1.0, 1.0), (-1.0, 1.0), (-0.2, 0.2), (-1.0, 1.0)],
}


def expected_first_step(p, action):
    """CartPoleEnv.step's Euler update (Barto, Sutton & Anderson 1983), written out by hand."""
    x, x_dot, theta, theta_dot = p["state"]
    force = p["force_mag"] if action == 1 else -p["force_mag"]
    total = p["masspole"] + p["masscart"]
    pml = p["masspole"] * p["length"]
    cos, sin = math.cos(theta), math.sin(theta)
    temp = (force + pml * theta_dot**2 * sin) / total
    theta_acc = (p["gravity"] * sin - cos * temp) / (
        p["length"] * (4.0 / 3.0 - p["masspole"] * cos**2 / total)
    )
    x_acc = temp - pml * theta_acc * cos / total
    tau = 0.02
    return [x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot, theta_dot + tau * theta_acc]


def simulator(bounds=BOUNDS):
    return Simulator("test_physics", "CartPole-v1", ParameterSpace("test_physics", bounds))


@pytest.mark.parametrize("seed", range(5))
def test_first_step_matches_the_equations_of_motion_for_random_parameters(seed):
    rng = np.random.default_rng(seed)
    space = ParameterSpace("s", BOUNDS)
    params = space.uniform(rng)
    action = int(rng.integers(2))
    trajectory = simulator().rollout(lambda obs: action, params, seed=seed)
    assert trajectory.observations[0].tolist() == pytest.approx(params["state"], abs=1e-7)
    assert trajectory.observations[1].tolist() == pytest.approx(
        expected_first_step(params, action), rel=1e-5, abs=1e-6
    )


NOMINAL = {
    "masspole": 0.1,
    "masscart": 1.0,
    "length": 0.5,
    "force_mag": 10.0,
    "gravity": 9.8,
    "state": [0.0, 0.0, 0.05, 0.0],
}


@pytest.mark.parametrize(
    "name, value",
    [("masspole", 0.5), ("masscart", 3.0), ("length", 1.5), ("force_mag", 20.0), ("gravity", 20.0)],
)
def test_each_physical_constant_changes_the_trajectory(name, value):
    sim = simulator()
    push_right = lambda obs: 1  # noqa: E731
    nominal = sim.rollout(push_right, NOMINAL, seed=0)
    changed = sim.rollout(push_right, {**NOMINAL, name: value}, seed=0)
    steps = min(len(nominal), len(changed))
    assert not np.allclose(nominal.observations[:steps], changed.observations[:steps])
    assert changed.observations[1].tolist() == pytest.approx(
        expected_first_step({**NOMINAL, name: value}, 1), rel=1e-5, abs=1e-6
    )


def test_derived_constants_are_recomputed():
    sim = simulator()
    sim.rollout(lambda obs: 0, {**NOMINAL, "masspole": 0.7, "length": 1.2, "masscart": 2.0}, seed=0)
    cartpole = sim.env.unwrapped
    assert cartpole.total_mass == pytest.approx(2.7)
    assert cartpole.polemass_length == pytest.approx(0.84)


def test_a_stronger_push_accelerates_the_cart_more():
    sim = simulator()
    weak = sim.rollout(lambda obs: 1, {**NOMINAL, "force_mag": 5.0}, seed=0)
    strong = sim.rollout(lambda obs: 1, {**NOMINAL, "force_mag": 25.0}, seed=0)
    assert strong.observations[1, 1] > weak.observations[1, 1] > 0


def test_parameters_do_not_leak_from_one_episode_into_the_next():
    sim = simulator()
    act = lambda obs: int(obs[2] > 0)  # noqa: E731
    first = sim.rollout(act, NOMINAL, seed=3)
    sim.rollout(act, {**NOMINAL, "masspole": 1.9, "gravity": 24.0, "length": 1.9}, seed=3)
    again = sim.rollout(act, NOMINAL, seed=3)
    assert np.array_equal(first.observations, again.observations)
    assert np.array_equal(first.actions, again.actions)
