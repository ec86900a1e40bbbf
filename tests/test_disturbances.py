"""Disturbances during the episode reach the simulator, step by step, as the physics predicts."""

import json
import math

import numpy as np
import pytest

from pytest_policysafety import SpecError, find_counterexamples, interpolated, piecewise_constant, safety_spec
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.space import ParameterSpace


def simulator(env, bounds, horizon, **kwargs):
    return Simulator(
        "test_disturbance", env, ParameterSpace("test_disturbance", bounds), horizon=horizon, **kwargs
    )


# The schedule of control values -----------------------------------------------------------------


def test_segment_k_covers_steps_k_times_h_over_s_and_the_last_one_takes_the_remainder():
    signal = piecewise_constant((-1.0, 1.0), segments=3)
    assert signal.schedule([1.0, 2.0, 3.0], 9).tolist() == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert signal.schedule([1.0, 2.0, 3.0], 11).tolist() == [1, 1, 1, 2, 2, 2, 3, 3, 3, 3, 3]
    lengths = np.bincount(signal.schedule([0.0, 1.0, 2.0], 500).astype(int))
    assert lengths.tolist() == [166, 166, 168]


def test_interpolated_signals_pass_through_their_control_values_at_evenly_spaced_steps():
    from scipy.interpolate import PchipInterpolator

    values = [0.0, 4.0, -2.0, 1.0]
    linear = interpolated((-5.0, 5.0), control_points=4, kind="linear").schedule(values, 31)
    pchip = interpolated((-5.0, 5.0), control_points=4, kind="pchip").schedule(values, 31)
    assert linear[[0, 10, 20, 30]].tolist() == values
    assert linear[5] == pytest.approx(2.0)  # halfway between steps 0 and 10
    assert pchip.tolist() == PchipInterpolator([0, 10, 20, 30], values)(np.arange(31)).tolist()
    assert min(values) <= pchip.min() and pchip.max() <= max(values)  # no overshoot past the bounds


# CartPole push ----------------------------------------------------------------------------------


def cartpole_step(state, force, p):
    """CartPoleEnv.step's Euler update with the given force, written out by hand."""
    x, x_dot, theta, theta_dot = (float(v) for v in state)
    total = p["masspole"] + p["masscart"]
    pml = p["masspole"] * p["length"]
    cos, sin = math.cos(theta), math.sin(theta)
    temp = (force + pml * theta_dot**2 * sin) / total
    theta_acc = (9.8 * sin - cos * temp) / (p["length"] * (4.0 / 3.0 - p["masspole"] * cos**2 / total))
    x_acc = temp - pml * theta_acc * cos / total
    return [x + 0.02 * x_dot, x_dot + 0.02 * x_acc, theta + 0.02 * theta_dot, theta_dot + 0.02 * theta_acc]


def test_a_push_adds_its_segment_s_force_to_every_step_of_the_cart(cartpole_policy):
    bounds = {"push": piecewise_constant((-4.0, 4.0), segments=4), "masscart": (0.5, 2.0)}
    sim = simulator("CartPole-v1", bounds, horizon=40)
    actor = cartpole_policy.bind(sim.env.observation_space, sim.env.action_space)
    params = {"push": [3.0, -2.0, 0.0, 4.0], "masscart": 1.0}
    trajectory = sim.rollout(actor, params, seed=0)
    assert len(trajectory) == 40
    assert trajectory.disturbances["push"].tolist() == [3.0] * 10 + [-2.0] * 10 + [0.0] * 10 + [4.0] * 10
    p = {"masspole": 0.1, "masscart": 1.0, "length": 0.5}
    for t in range(40):
        force = (10.0 if trajectory.actions[t] == 1 else -10.0) + trajectory.disturbances["push"][t]
        expected = cartpole_step(trajectory.observations[t], force, p)
        assert trajectory.observations[t + 1].tolist() == pytest.approx(expected, rel=1e-5, abs=1e-6)
    undisturbed = sim.rollout(actor, {"push": [0.0] * 4, "masscart": 1.0}, seed=0)
    assert not np.allclose(undisturbed.observations[1:11, 0], trajectory.observations[1:11, 0])


def test_a_constant_push_is_a_signal_that_never_changes(cartpole_policy):
    constant = simulator("CartPole-v1", {"push": (-3.0, 3.0)}, horizon=60)
    signal = simulator("CartPole-v1", {"push": piecewise_constant((-3.0, 3.0), segments=3)}, horizon=60)
    actor = cartpole_policy.bind(constant.env.observation_space, constant.env.action_space)
    a = constant.rollout(actor, {"push": 2.5}, seed=1)
    b = signal.rollout(actor, {"push": [2.5, 2.5, 2.5]}, seed=1)
    assert np.array_equal(a.observations, b.observations)
    assert a.disturbances["push"].tolist() == [2.5] * len(a)


def test_a_zero_push_leaves_the_episode_exactly_as_without_one(cartpole_policy):
    plain = Simulator("t", "CartPole-v1", ParameterSpace("t", {"masspole": (0.05, 0.15)}), horizon=200)
    pushed = simulator("CartPole-v1", {"masspole": (0.05, 0.15), "push": (-1.0, 1.0)}, horizon=200)
    actor = cartpole_policy.bind(plain.env.observation_space, plain.env.action_space)
    a = plain.rollout(actor, {"masspole": 0.1}, seed=3)
    b = pushed.rollout(actor, {"masspole": 0.1, "push": 0.0}, seed=3)
    assert np.array_equal(a.observations, b.observations) and a.disturbances == {}


# Pendulum torque and the generic offsets --------------------------------------------------------


def pendulum_step(theta, theta_dot, u):
    theta_dot = theta_dot + (3 * 10.0 / 2 * math.sin(theta) + 3.0 * u) * 0.05
    return theta + theta_dot * 0.05, theta_dot


def test_a_torque_disturbance_is_added_after_the_motor_s_clip():
    bounds = {"theta": (-1.0, 1.0), "theta_dot": (-1.0, 1.0), "torque_disturbance": (-1.0, 1.0)}
    sim = simulator("Pendulum-v1", bounds, horizon=5)
    trajectory = sim.rollout(
        lambda obs: np.array([1.8], np.float32),
        {"theta": 0.4, "theta_dot": 0.0, "torque_disturbance": 0.7},
        0,
    )
    theta, theta_dot = pendulum_step(0.4, 0.0, float(np.float32(1.8) + np.float32(0.7)))  # within the clip
    assert trajectory.signal("theta")[1] == pytest.approx(theta, abs=1e-6)
    assert trajectory.signal("theta_dot")[1] == pytest.approx(theta_dot, abs=1e-6)
    assert trajectory.actions[0].tolist() == pytest.approx([1.8])  # the policy's own action is recorded


def test_the_motor_limit_still_clips_the_policy_before_the_disturbance_is_added():
    bounds = {"theta": (-1.0, 1.0), "theta_dot": (-1.0, 1.0), "torque_disturbance": (-3.0, 3.0)}
    sim = simulator("Pendulum-v1", bounds, horizon=5)
    pushed = sim.rollout(
        lambda obs: np.array([2.0], np.float32),
        {"theta": 0.0, "theta_dot": 0.0, "torque_disturbance": 2.5},
        0,
    )
    theta, theta_dot = pendulum_step(0.0, 0.0, 2.0 + 2.5)  # 4.5 N m: beyond the motor's 2, as a push is
    assert pushed.signal("theta_dot")[1] == pytest.approx(theta_dot, abs=1e-6)


def test_an_action_offset_is_added_before_the_environment_clips_the_action():
    bounds = {
        "theta": (-1.0, 1.0),
        "theta_dot": (-1.0, 1.0),
        "action_offset": piecewise_constant((-2, 2), segments=2),
    }
    sim = simulator("Pendulum-v1", bounds, horizon=10)
    start = {"theta": 0.3, "theta_dot": 0.0}
    offset = sim.rollout(lambda obs: np.array([1.5], np.float32), {**start, "action_offset": [-1.0, 1.0]}, 0)
    plain = simulator("Pendulum-v1", {"theta": (-1.0, 1.0), "theta_dot": (-1.0, 1.0)}, horizon=10)
    applied = [0.5] * 5 + [2.0] * 5  # 1.5 - 1, then 1.5 + 1 clipped to the motor's 2
    schedule = iter(applied)
    reference = plain.rollout(lambda obs: np.array([next(schedule)], np.float32), start, 0)
    np.testing.assert_allclose(offset.observations, reference.observations, atol=1e-6)
    assert offset.actions[:, 0].tolist() == [1.5] * 10
    assert offset.disturbances["action_offset"].tolist() == [-1.0] * 5 + [1.0] * 5


def test_an_observation_offset_changes_what_the_policy_sees_but_not_the_trajectory(cartpole_policy):
    bounds = {
        "observation_offset": [
            (-0.1, 0.1),
            (-0.1, 0.1),
            piecewise_constant((-0.2, 0.2), segments=2),
            (-0.1, 0.1),
        ]
    }
    sim = Simulator("t", "CartPole-v1", ParameterSpace("t", bounds), horizon=30)
    sim_plain = Simulator("t", "CartPole-v1", ParameterSpace("t", {"masspole": (0.05, 0.15)}), horizon=30)
    seen = []

    def right(obs):
        seen.append(np.array(obs))
        return 1

    params = {"observation_offset": [0.05, 0.0, [0.1, -0.1], 0.0]}
    trajectory = sim.rollout(right, params, seed=2)
    reference = sim_plain.rollout(lambda obs: 1, {"masspole": 0.1}, seed=2)
    assert np.array_equal(trajectory.observations, reference.observations)  # the true observations
    offsets = np.array(
        [[0.05, 0.0, 0.1 if t < 15 else -0.1, 0.0] for t in range(len(trajectory))], np.float32
    )
    assert np.array_equal(np.stack(seen), trajectory.observations[:-1] + offsets)
    actor = cartpole_policy.bind(sim.env.observation_space, sim.env.action_space)
    fooled = sim.rollout(actor, {"observation_offset": [0.0, 0.0, [0.2, 0.2], 0.0]}, seed=2)
    honest = sim.rollout(actor, {"observation_offset": [0.0, 0.0, [0.0, 0.0], 0.0]}, seed=2)
    assert not np.array_equal(fooled.actions, honest.actions[: len(fooled)])


# Box2D ------------------------------------------------------------------------------------------


def test_lander_wind_changes_its_momentum_by_force_times_time_and_replaces_the_environment_s_wind():
    pytest.importorskip("Box2D")
    bounds = {"wind": piecewise_constant((-20.0, 20.0), segments=2), "turbulence": (-2.0, 2.0)}
    sim = simulator(
        "LunarLander-v3", bounds, horizon=10, env_kwargs={"continuous": True, "enable_wind": True}
    )
    lander = sim.env.unwrapped
    momentum = []
    for wind in ([0.0, 0.0], [15.0, -10.0]):
        episode = sim.begin({"wind": wind, "turbulence": 0.0}, seed=4)
        assert lander.enable_wind is False  # the environment's own wind model is off
        series = []
        for _ in range(10):
            episode.step(np.zeros(2, np.float32))  # no engine fires
            bodies = (lander.lander, *lander.legs)
            series.append(sum(b.mass * b.linearVelocity[0] for b in bodies))
        momentum.append(np.array(series))
    expected = np.cumsum([15.0] * 5 + [-10.0] * 5) / 50  # F dt, with dt = 1 / FPS = 1/50 s
    assert (momentum[1] - momentum[0]).tolist() == pytest.approx(expected.tolist(), rel=1e-3, abs=1e-4)


def test_lander_turbulence_turns_it_the_way_the_torque_points():
    pytest.importorskip("Box2D")
    sim = simulator(
        "LunarLander-v3", {"turbulence": (-2.0, 2.0)}, horizon=20, env_kwargs={"continuous": True}
    )
    zero = lambda obs: np.zeros(2, np.float32)  # noqa: E731
    calm = sim.rollout(zero, {"turbulence": 0.0}, seed=4)
    left = sim.rollout(zero, {"turbulence": 2.0}, seed=4)
    right = sim.rollout(zero, {"turbulence": -2.0}, seed=4)
    spin = lambda t: t.signal("angular_velocity")[10] - calm.signal("angular_velocity")[10]  # noqa: E731
    assert spin(left) > 0.01 and spin(right) < -0.01


def test_a_pchip_gust_profile_is_applied_step_by_step_as_interpolated():
    pytest.importorskip("Box2D")
    from scipy.interpolate import PchipInterpolator

    gust = interpolated((-8.0, 8.0), control_points=4, kind="pchip")
    sim = simulator("LunarLander-v3", {"wind": gust}, horizon=100, env_kwargs={"continuous": True})
    zero = lambda obs: np.zeros(2, np.float32)  # noqa: E731
    values = [0.0, 8.0, -8.0, 3.0]
    windy = sim.rollout(zero, {"wind": values}, seed=4)
    calm = sim.rollout(zero, {"wind": [0.0] * 4}, seed=4)
    steps = len(windy)
    expected = PchipInterpolator([0, 33, 66, 99], values)(np.arange(steps))
    np.testing.assert_array_equal(windy.disturbances["wind"], expected)
    assert windy.signal("vx")[30] > calm.signal("vx")[30] + 0.01  # the early gust blew it right


def test_walker_hull_push_moves_the_hull_the_way_it_points():
    pytest.importorskip("Box2D")
    sim = simulator(
        "BipedalWalker-v3", {"hull_push": piecewise_constant((-100.0, 100.0), segments=2)}, horizon=30
    )
    zero = lambda obs: np.zeros(4, np.float32)  # noqa: E731
    calm = sim.rollout(zero, {"hull_push": [0.0, 0.0]}, seed=2)
    ahead = sim.rollout(zero, {"hull_push": [100.0, 100.0]}, seed=2)
    back = sim.rollout(zero, {"hull_push": [-100.0, -100.0]}, seed=2)
    assert ahead.signal("hull_x")[10] > calm.signal("hull_x")[10] > back.signal("hull_x")[10]
    assert ahead.signal("vx")[1] > calm.signal("vx")[1] > back.signal("vx")[1]


# Search, shrinking, report ----------------------------------------------------------------------


@safety_spec(
    env="CartPole-v1",
    bounds={"push": piecewise_constant((-9.0, 9.0), segments=5)},
    horizon=200,
    budget=30,
    shrink_budget=60,
)
def pushed_off_the_track(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()


def test_a_search_over_a_push_signal_reports_and_shrinks_its_control_values(cartpole_policy):
    spec = pushed_off_the_track.safety_spec
    result = find_counterexamples(spec, cartpole_policy, search="random")
    assert result.failures, "a push near 9 N for 40 steps topples the pole"
    for evaluation in result.evaluations:
        assert isinstance(evaluation.params["push"], list) and len(evaluation.params["push"]) == 5
    severe, shrunk = result.most_severe.params["push"], result.shrunk.params["push"]
    assert all(abs(s) <= abs(v) for s, v in zip(shrunk, severe, strict=True))
    assert shrunk.count(0.0) >= 1  # some segments were not needed for the failure
    again = find_counterexamples(spec, cartpole_policy, search="random")
    assert [c.params for c in again.counterexamples] == [c.params for c in result.counterexamples]
    np.testing.assert_array_equal(result.shrunk.trajectory.disturbances["push"][:40], shrunk[0])


# Bad input: one-line SpecErrors naming the spec and the parameter --------------------------------


@pytest.mark.parametrize(
    "bounds, kwargs, message",
    [
        (
            {"push": piecewise_constant((-1, 1), segments=0)},
            {"horizon": 50},
            "signal 'push': segments must be an integer >= 1, got 0",
        ),
        (
            {"push": interpolated((-1, 1), control_points=1)},
            {"horizon": 50},
            "signal 'push': control points must be an integer >= 2, got 1",
        ),
        (
            {"push": interpolated((-1, 1), control_points=3, kind="cubic")},
            {"horizon": 50},
            "kind must be 'linear' or 'pchip'",
        ),
        ({"push": piecewise_constant((-1, 1), segments=5)}, {}, "signal 'push' needs the spec's horizon="),
        (
            {"push": piecewise_constant((-1, 1), segments=50)},
            {"horizon": 20},
            "signal 'push' has 50 segments, more than the horizon's 20 steps",
        ),
        (
            {"masspole": piecewise_constant((0.05, 0.2), segments=3)},
            {"horizon": 50},
            "parameter 'masspole' is set once per episode",
        ),
        (
            {"gust": piecewise_constant((-1, 1), segments=3)},
            {"horizon": 50, "setup": lambda env, p: None},
            "signal parameter 'gust' is not one this environment applies",
        ),
        (
            {"push": piecewise_constant((2, 1), segments=3)},
            {"horizon": 50},
            "bounds for 'push' need low < high",
        ),
    ],
)
def test_malformed_signal_bounds_are_one_line_spec_errors(bounds, kwargs, message):
    test = safety_spec(env="CartPole-v1", bounds=bounds, **kwargs)(lambda trajectory: 1.0)
    with pytest.raises(SpecError) as raised:
        test()
    assert message in str(raised.value) and "\n" not in str(raised.value)
    assert str(raised.value).startswith("safety spec '<lambda>'")


@pytest.mark.parametrize(
    "env, env_kwargs, bounds, message",
    [
        (
            "CartPole-v1",
            {},
            {"action_offset": (-1.0, 1.0)},
            "'action_offset' needs a one-dimensional Box action space",
        ),
        (
            "Pendulum-v1",
            {},
            {"observation_offset": [(-1.0, 1.0)] * 2},
            "'observation_offset' takes a list of 3 entries",
        ),
        (
            "LunarLander-v3",
            {"continuous": True},
            {"wind": (-1.0, 1.0), "wind_power": (0.0, 5.0)},
            "replace the environment's wind model",
        ),
    ],
)
def test_disturbances_the_environment_cannot_take_are_spec_errors(
    cartpole_policy, env, env_kwargs, bounds, message
):
    from pytest_policysafety.spec import spec_of

    test = safety_spec(env=env, bounds=bounds, horizon=50, env_kwargs=env_kwargs)(lambda trajectory: 1.0)
    with pytest.raises(SpecError, match=message) as raised:
        find_counterexamples(spec_of(test), cartpole_policy, budget=1)
    assert "\n" not in str(raised.value)


# End to end: report, store, artifacts -----------------------------------------------------------

PUSH_SPECS = """
import numpy as np
from pytest_policysafety import piecewise_constant, safety_spec

@safety_spec(env="CartPole-v1", bounds={"push": piecewise_constant((-9.0, 9.0), segments=5)},
             horizon=200, budget=12, shrink_budget=30)
def test_upright_under_pushes(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""


def test_a_push_counterexample_is_reported_stored_replayed_and_drawn_over_time(
    pytester, cartpole_policy_path
):
    pd = pytest.importorskip("pandas")
    pytester.makepyfile(test_pushes=PUSH_SPECS)
    args = [f"--policy={cartpole_policy_path}", "--safety-search=random", "-p", "no:cacheprovider"]
    first = pytester.runpytest(*args, "--safety-report=first.json", "--safety-artifacts=artifacts")
    first.assert_outcomes(failed=1)
    first.stdout.fnmatch_lines(["*params = {'push': [[]*, *, *, *, *[]]}*"])
    record = json.loads((pytester.path / "first.json").read_text())["specs"][0]
    shrunk = record["shrunk"]["params"]["push"]
    assert len(shrunk) == 5 and all(isinstance(v, float) for v in shrunk)

    folder = pytester.path / "artifacts" / "test_pushes.py__test_upright_under_pushes"
    table = pd.read_csv(folder / "shrunk.csv")
    steps = len(table) - 1
    expected = piecewise_constant((-9.0, 9.0), segments=5).schedule(shrunk, 200)[:steps]
    assert table["push"].to_numpy()[:steps].tolist() == expected.tolist()
    assert table["push"].isna().tolist() == [False] * steps + [True]  # no step after the last state
    written = json.loads((folder / "shrunk.json").read_text())
    assert written["disturbances"]["push"] == expected.tolist()
    assert np.load(folder / "shrunk.npz")["disturbance_push"].tolist() == expected.tolist()
    assert (folder / "shrunk.png").read_bytes().startswith(b"\x89PNG")

    second = pytester.runpytest(*args)  # the store replays the push counterexamples first
    second.assert_outcomes(failed=1)
    second.stdout.fnmatch_lines(["*KNOWN counterexample*"])


def test_a_signal_s_nominal_is_no_disturbance_or_one_number_for_every_control_value():
    push = piecewise_constant((-4.0, 4.0), segments=3)
    default = safety_spec(env="CartPole-v1", bounds={"push": push}, horizon=30)(lambda trajectory: 1.0)
    assert default.safety_spec.nominal.tolist() == [0.0, 0.0, 0.0]
    given = safety_spec(env="CartPole-v1", bounds={"push": push}, horizon=30, nominal={"push": 1.5})(
        lambda trajectory: 1.0
    )
    assert given.safety_spec.nominal.tolist() == [1.5, 1.5, 1.5]
    offsets = safety_spec(
        env="Pendulum-v1", bounds={"action_offset": piecewise_constant((0.5, 1.0), segments=2)}, horizon=30
    )(lambda trajectory: 1.0)
    assert offsets.safety_spec.nominal.tolist() == [0.5, 0.5]  # 0, clipped into the bounds
