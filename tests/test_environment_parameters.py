"""Pendulum, LunarLander and BipedalWalker parameters reach the simulator and move it as they should."""

import math

import numpy as np
import pytest

from pytest_policysafety import SpecError, safety_spec
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.space import ParameterSpace

pytest.importorskip("Box2D")


def simulator(env, bounds, **kwargs):
    return Simulator("test_env", env, ParameterSpace("test_env", bounds), **kwargs)


def zero_actor(sim):
    shape = sim.env.action_space.shape
    return lambda obs: np.zeros(shape, dtype=np.float32)


# Pendulum -------------------------------------------------------------------------------------

PENDULUM = {
    "theta": (-math.pi, math.pi),
    "theta_dot": (-1.0, 1.0),
    "m": (0.5, 2.0),
    "l": (0.5, 2.0),
    "g": (5.0, 15.0),
    "max_speed": (1.0, 9.0),
    "max_torque": (0.1, 2.0),
}
PENDULUM_NOMINAL = {
    "theta": 0.5,
    "theta_dot": 0.0,
    "m": 1.0,
    "l": 1.0,
    "g": 10.0,
    "max_speed": 8.0,
    "max_torque": 2.0,
}


def test_pendulum_initial_state_is_the_first_observation():
    sim = simulator("Pendulum-v1", PENDULUM)
    trajectory = sim.rollout(zero_actor(sim), {**PENDULUM_NOMINAL, "theta": 2.0, "theta_dot": -0.7}, seed=0)
    assert trajectory.observations[0].tolist() == pytest.approx(
        [math.cos(2.0), math.sin(2.0), -0.7], abs=1e-6
    )
    assert trajectory.signal("theta")[0] == pytest.approx(2.0, abs=1e-6)


def test_pendulum_first_step_follows_its_equation_of_motion():
    sim = simulator("Pendulum-v1", PENDULUM)
    p = {"theta": 0.8, "theta_dot": 0.3, "m": 1.7, "l": 0.6, "g": 12.0, "max_speed": 8.0, "max_torque": 1.0}
    torque = 1.5  # clipped to max_torque = 1.0 by the physics
    trajectory = sim.rollout(lambda obs: np.array([torque], dtype=np.float32), p, seed=0)
    u = min(torque, p["max_torque"])
    theta_dot = (
        p["theta_dot"]
        + (3 * p["g"] / (2 * p["l"]) * math.sin(p["theta"]) + 3.0 / (p["m"] * p["l"] ** 2) * u) * 0.05
    )
    theta = p["theta"] + theta_dot * 0.05
    assert trajectory.observations[1].tolist() == pytest.approx(
        [math.cos(theta), math.sin(theta), theta_dot], abs=1e-5
    )


@pytest.mark.parametrize(
    "name, value", [("m", 1.8), ("l", 1.6), ("g", 14.0), ("max_speed", 1.5), ("max_torque", 0.3)]
)
def test_each_pendulum_parameter_changes_how_it_swings(name, value):
    sim = simulator("Pendulum-v1", PENDULUM)
    push = lambda obs: np.array([1.0], dtype=np.float32)  # noqa: E731
    nominal = sim.rollout(push, PENDULUM_NOMINAL, seed=0)
    changed = sim.rollout(push, {**PENDULUM_NOMINAL, name: value}, seed=0)
    assert not np.allclose(nominal.signal("theta"), changed.signal("theta"))


def test_a_heavier_pendulum_is_pushed_less_by_the_same_torque():
    sim = simulator("Pendulum-v1", PENDULUM)
    push = lambda obs: np.array([2.0], dtype=np.float32)  # noqa: E731
    upright = {**PENDULUM_NOMINAL, "theta": 0.0}
    light = sim.rollout(push, {**upright, "m": 0.5}, seed=0)
    heavy = sim.rollout(push, {**upright, "m": 2.0}, seed=0)
    assert light.signal("theta_dot")[1] > heavy.signal("theta_dot")[1] > 0


def test_pendulum_max_speed_clips_the_angular_velocity():
    sim = simulator("Pendulum-v1", PENDULUM)
    trajectory = sim.rollout(
        lambda obs: np.array([2.0], dtype=np.float32),
        {**PENDULUM_NOMINAL, "theta": 3.0, "max_speed": 1.0},
        seed=0,
    )
    assert np.abs(trajectory.signal("theta_dot")).max() <= 1.0 + 1e-6


# LunarLander ----------------------------------------------------------------------------------

LANDER = {
    "x_delta": (0.0, 10.0),
    "y_delta": (0.0, 20.0),
    "vx_delta": (0.0, 3.0),
    "vy_delta": (0.0, 3.0),
    "gravity": (-11.0, -5.0),
    "wind_power": (0.0, 20.0),
    "turbulence_power": (0.0, 2.0),
}
LANDER_NOMINAL = {"x_delta": 0.0, "y_delta": 0.0, "vx_delta": 0.0, "vy_delta": 0.0, "gravity": -10.0}


def lander(bounds=None):
    bounds = bounds or {k: LANDER[k] for k in LANDER_NOMINAL}
    return simulator("LunarLander-v3", bounds, env_kwargs={"continuous": True})


def test_lander_position_disturbance_moves_the_first_observation_by_the_documented_amount():
    sim = lander()
    base = sim.rollout(zero_actor(sim), LANDER_NOMINAL, seed=4)
    moved = sim.rollout(zero_actor(sim), {**LANDER_NOMINAL, "y_delta": 20.0}, seed=4)
    # 20 viewport pixels = 20/30 m; y is normalised by half the viewport height (200/30 m): +0.1
    assert moved.signal("y")[0] - base.signal("y")[0] == pytest.approx(0.1, abs=1e-5)
    right = sim.rollout(zero_actor(sim), {**LANDER_NOMINAL, "x_delta": 10.0}, seed=4)
    # 10 px = 1/3 m; x is normalised by half the width (10 m)
    assert right.signal("x")[0] - base.signal("x")[0] == pytest.approx(1 / 30, abs=1e-5)


def test_lander_velocity_disturbance_reaches_the_physics():
    sim = lander()
    base = sim.rollout(zero_actor(sim), LANDER_NOMINAL, seed=4)
    pushed = sim.rollout(zero_actor(sim), {**LANDER_NOMINAL, "vx_delta": 3.0, "vy_delta": 2.0}, seed=4)
    assert pushed.signal("vx")[0] - base.signal("vx")[0] == pytest.approx(3.0 * 0.2, abs=1e-5)
    # the lander keeps the extra velocity and touches down farther right
    assert pushed.signal("x")[-1] > base.signal("x")[-1] + 0.1


def test_lander_gravity_changes_how_fast_it_falls():
    sim = lander()
    weak = sim.rollout(zero_actor(sim), {**LANDER_NOMINAL, "gravity": -5.0}, seed=4)
    strong = sim.rollout(zero_actor(sim), {**LANDER_NOMINAL, "gravity": -11.0}, seed=4)
    assert strong.signal("vy")[10] < weak.signal("vy")[10] - 0.1
    assert len(strong) < len(weak)  # it hits the ground sooner


def test_lander_wind_pushes_it_sideways():
    sim = lander({"wind_power": (0.0, 20.0), "turbulence_power": (0.0, 2.0)})
    calm = sim.rollout(zero_actor(sim), {"wind_power": 0.0, "turbulence_power": 0.0}, seed=4)
    windy = sim.rollout(zero_actor(sim), {"wind_power": 20.0, "turbulence_power": 2.0}, seed=4)
    steps = min(len(calm), len(windy))
    assert np.abs(calm.signal("vx")[:steps] - windy.signal("vx")[:steps]).max() > 0.05


def test_lander_wind_phase_replaces_the_reset_seed_s_draw():
    bounds = {
        "wind_power": (0.0, 20.0),
        "wind_phase": (-9999.0, 9999.0),
        "turbulence_phase": (-9999.0, 9999.0),
    }
    sim = lander(bounds)
    params = {"wind_power": 20.0, "wind_phase": 1234.0, "turbulence_phase": -50.0}
    # the same phase under two reset seeds: the same wind, so (from the same start) the same drift
    a, b = (sim.rollout(zero_actor(sim), params, seed=s) for s in (4, 5))
    unwrapped = sim.env.unwrapped
    # each windy step (until a leg touches down) advances both indices from the phases given
    windy = unwrapped.wind_idx - 1234.0
    assert 0 < windy <= len(b) + 1 and unwrapped.torque_idx == -50.0 + windy
    drift = lambda t: t.signal("vx") - t.signal("vx")[0]  # noqa: E731  the start differs by seed
    wind = min(len(a), len(b)) - 1
    assert np.allclose(drift(a)[:wind], drift(b)[:wind], atol=0.02)
    # another phase under the same seed: other gusts
    c = sim.rollout(zero_actor(sim), {**params, "wind_phase": 1234.0 + 150}, seed=4)
    steps = min(len(a), len(c))
    assert np.abs(drift(a)[:steps] - drift(c)[:steps]).max() > 0.05


def test_lander_wind_phase_with_gusts_is_an_error():
    @safety_spec(
        env="LunarLander-v3",
        bounds={"wind": (-1.0, 1.0), "wind_phase": (0.0, 100.0)},
        env_kwargs={"continuous": True},
    )
    def test_both(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="test_both.*wind_phase"):
        test_both()


def test_lander_gravity_outside_the_environment_range_is_an_error():
    @safety_spec(env="LunarLander-v3", bounds={"gravity": (-15.0, -5.0)}, env_kwargs={"continuous": True})
    def test_bad(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="valid range"):
        test_bad()


# BipedalWalker --------------------------------------------------------------------------------

WALKER = {"hull_angle": (-1.0, 1.0), "hull_vx": (-1.0, 1.0), "hull_vy": (-1.0, 1.0)}
WALKER_NOMINAL = {"hull_angle": 0.0, "hull_vx": 0.0, "hull_vy": 0.0}


def test_walker_hull_angle_turns_the_whole_body_not_only_the_observation():
    sim = simulator("BipedalWalker-v3", WALKER)
    base = sim.rollout(zero_actor(sim), WALKER_NOMINAL, seed=2)
    tilted = sim.rollout(zero_actor(sim), {**WALKER_NOMINAL, "hull_angle": 0.3}, seed=2)
    assert tilted.signal("hull_angle")[0] - base.signal("hull_angle")[0] == pytest.approx(0.3, abs=0.02)
    # the physics sees it: the tilted walker's hull stays tilted
    assert tilted.signal("hull_angle")[20] > base.signal("hull_angle")[20] + 0.2


def test_walker_legs_turn_with_the_hull_so_every_joint_stays_together():
    from pytest_policysafety.adapters.box2d import BipedalWalkerAdapter

    sim = simulator("BipedalWalker-v3", WALKER)
    sim.env.reset(seed=2)
    walker = sim.env.unwrapped
    gap = lambda joint: float(np.linalg.norm(np.subtract(joint.anchorA, joint.anchorB)))  # noqa: E731
    before = [(joint.angle, gap(joint)) for joint in walker.joints]
    BipedalWalkerAdapter.move_bodies(walker, {"hull_angle": 0.7, "hull_vx": 0.5, "hull_vy": -0.2})
    assert walker.hull.angle == pytest.approx(0.7, abs=0.05)
    for joint, (angle, separation) in zip(walker.joints, before, strict=True):
        assert gap(joint) == pytest.approx(separation, abs=1e-5)  # rigid: no joint pulled apart
        assert joint.angle == pytest.approx(angle, abs=1e-6)  # legs keep their pose
    for body in (walker.hull, *walker.legs):
        assert body.linearVelocity[0] == pytest.approx(walker.hull.linearVelocity[0], abs=0.2)


def test_walker_hull_velocity_moves_the_hull():
    sim = simulator("BipedalWalker-v3", WALKER)
    base = sim.rollout(zero_actor(sim), WALKER_NOMINAL, seed=2)
    pushed = sim.rollout(zero_actor(sim), {**WALKER_NOMINAL, "hull_vx": 1.0}, seed=2)
    assert pushed.signal("vx")[0] > base.signal("vx")[0] + 0.1
    assert pushed.signal("hull_x")[5] > base.signal("hull_x")[5]
    back = sim.rollout(zero_actor(sim), {**WALKER_NOMINAL, "hull_vy": 1.0}, seed=2)
    assert back.signal("hull_y")[3] > base.signal("hull_y")[3]


def test_walker_hardcore_is_an_env_kwarg():
    sim = simulator("BipedalWalker-v3", WALKER, env_kwargs={"hardcore": True})
    assert sim.env.unwrapped.hardcore is True


# Any environment ------------------------------------------------------------------------------


def test_names_no_adapter_knows_go_to_setup(cartpole_policy):
    seen = []

    def setup(env, params):
        seen.append(params["wind"])
        env.unwrapped.state[1] = params["wind"]  # a gust on the cart
        return np.array(env.unwrapped.state, dtype=np.float32)

    @safety_spec(
        env="CartPole-v1", bounds={"wind": (0.5, 1.0), "masspole": (0.05, 0.15)}, setup=setup, budget=3
    )
    def test_gust(trajectory):
        return 1.0

    from pytest_policysafety import find_counterexamples

    result = find_counterexamples(test_gust.safety_spec, cartpole_policy, search="random")
    assert seen == [e.params["wind"] for e in result.evaluations]


def test_an_environment_without_an_adapter_needs_setup():
    import gymnasium as gym

    spec = safety_spec(env=lambda: gym.make("Acrobot-v1"), bounds={"link_mass": (0.5, 2.0)})(
        lambda trajectory: 1.0
    )
    from pytest_policysafety.falsify import find_counterexamples

    with pytest.raises(SpecError, match="no parameter adapter is registered for environment 'Acrobot-v1'"):
        find_counterexamples(spec.safety_spec, None, budget=1)


def test_lander_episodes_do_not_inherit_the_previous_episodes_gravity_or_wind():
    sim = lander(LANDER)
    params = {**LANDER_NOMINAL, "wind_power": 5.0, "turbulence_power": 0.5}
    first = sim.rollout(zero_actor(sim), params, seed=9)
    sim.rollout(
        zero_actor(sim), {**params, "gravity": -5.0, "wind_power": 20.0, "turbulence_power": 2.0}, seed=9
    )
    again = sim.rollout(zero_actor(sim), params, seed=9)
    assert np.array_equal(first.observations, again.observations)
    fresh = lander(LANDER).rollout(zero_actor(sim), params, seed=9)  # a new environment agrees too
    assert np.array_equal(first.observations, fresh.observations)


def test_discrete_lander_takes_the_disturbances_too():
    sim = simulator("LunarLander-v3", {"y_delta": (0.0, 20.0)})
    base = sim.rollout(lambda obs: 0, {"y_delta": 0.0}, seed=4)
    moved = sim.rollout(lambda obs: 0, {"y_delta": 20.0}, seed=4)
    assert moved.signal("y")[0] - base.signal("y")[0] == pytest.approx(0.1, abs=1e-5)


def test_walker_episodes_do_not_depend_on_the_episodes_before_them(cartpole_policy):
    from pytest_policysafety import load_policy

    path = (
        __import__("pathlib").Path(__file__).parent.parent
        / "example_project"
        / "policies"
        / "bipedalwalker.zip"
    )
    if not path.exists():
        pytest.skip("bipedalwalker.zip not trained")
    sim = simulator("BipedalWalker-v3", WALKER)
    actor = load_policy(path).bind(sim.env.observation_space, sim.env.action_space)
    params = {"hull_angle": -0.22, "hull_vx": -0.12, "hull_vy": -0.73}
    first = sim.rollout(actor, params, seed=0)
    for other in (
        {"hull_angle": 0.3, "hull_vx": 0.5, "hull_vy": 0.2},
        {"hull_angle": -0.1, "hull_vx": 0.0, "hull_vy": 0.9},
    ):
        sim.rollout(actor, other, seed=0)
    again = sim.rollout(actor, params, seed=0)
    assert np.array_equal(first.observations, again.observations)
