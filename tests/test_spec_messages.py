"""What a user reads when a spec names a signal that does not exist, or a window past the episode."""

SPECS = """
import gymnasium
from pytest_policysafety import always, eventually, safety_spec, signal

OK = {"masspole": (0.05, 0.15)}

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_typo_in_a_channel(trajectory):
    return always(signal("thetta") < 0.2)

def cartpole_without_an_adapter():  # no registered id, so no adapter names its channels
    from gymnasium.envs.classic_control import CartPoleEnv

    return CartPoleEnv()

@safety_spec(env=cartpole_without_an_adapter, bounds={"gust": (0.0, 1.0)},
             setup=lambda env, params: None, budget=3, horizon=100)
def test_no_adapter(trajectory):
    return 0.2 - abs(trajectory.signal("cos_theta1")).max()

@safety_spec(env="CartPole-v1", bounds=OK, budget=3, horizon=50)
def test_goal_window_after_the_horizon(trajectory):
    return eventually(signal("x") > 0.0, (60, 80))
"""


def test_an_unknown_signal_is_a_one_line_error_naming_the_spec_the_name_and_the_alternatives(
    pytester, cartpole_policy_path
):
    pytester.makepyfile(test_specs=SPECS)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-k", "typo or adapter")
    result.assert_outcomes(errors=2)
    result.stdout.fnmatch_lines(
        [
            "E   pytest_policysafety.SpecError: safety spec 'test_typo_in_a_channel': unknown signal 'thetta': "
            "the known names of 'CartPole-v1' are [[]'theta', 'theta_dot', 'x', 'x_dot'[]]; use signal(i) for "
            "observation component i (0-3), or register an adapter that names the channels (docs/writing-specs.md)",
            "E   pytest_policysafety.SpecError: safety spec 'test_no_adapter': unknown signal 'cos_theta1': "
            "no names are known; use signal(i) for observation component i (0-3), *",
        ]
    )
    out = result.stdout.str()
    assert "KeyError" not in out and "falsify.py" not in out and "logic.py" not in out
    # one line per error: the E line and pytest's location line, no engine frames
    assert len([line for line in out.splitlines() if line.startswith("E ")]) == 2


def test_a_window_after_the_episode_s_end_names_the_window_and_the_episode_length(
    pytester, cartpole_policy_path
):
    pytester.makepyfile(test_specs=SPECS)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-k", "window")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(
        [
            "E   pytest_policysafety.SpecError: safety spec 'test_goal_window_after_the_horizon': the spec returned "
            "-inf; robustness must be finite: the window (60, 80) of eventually(x > 0, (60, 80)) starts at step 60, "
            "after the last step 50 (the episode has 50 steps; a window past its end is empty: always over it is "
            "+inf, eventually and until -inf; keep windows within the episode)",
        ]
    )
