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


KINDS = """
from pytest_policysafety import always, and_, eventually, safety_spec, signal, total_reward, until

HEAVY = {"masspole": (0.2, 0.25), "length": (0.7, 0.75), "force_mag": (7.0, 7.5)}

@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=2, shrink_budget=0)
def test_kinds(trajectory):
    x, theta = signal("x"), signal("theta")
    return {
        "upright": always(abs(theta) < 0.2),
        "far": eventually(x >= 3.0, (0, 40)),
        "short": total_reward() < 5,  # robustness 5 - t on the first t steps: -1 at step 6
        "long": total_reward() > 600,
        "hold": until(abs(theta) < 0.0001, x > 5.0),
    }
"""


def test_failure_notes_say_what_the_step_means_for_each_kind_of_predicate(pytester, cartpole_policy_path):
    pytester.makepyfile(test_specs=KINDS)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "--safety-store=none")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*Shrunk counterexample (0 shrinking rollouts):",
            "*    params = *",
            "*    robustness: upright=* (violated), far=* (violated), short=* (violated), long=* (violated), hold=* (violated)",
            "*    upright: |theta| < 0.2 first fails at step *: |theta| = 0.2* (needs |theta| < 0.2)",
            "*    far: x >= 3 never holds within steps 0-18 (the window (0, 40) clipped to the episode); closest at step *: x = * (needs x >= 3)",
            "*    short: the running return crossed 5 at step 6: return = * after * steps (needs total_reward < 5)",
            "*    long: return = * after * steps (needs total_reward > 600); the running return satisfied it at no step 0-*",
            "*    hold: x > 5 never holds within steps 0-*; closest at step *: x = * (needs x > 5)",
            "*Most severe counterexample*",
        ]
    )
    # the goals' early prefixes are negative from step 0, so a saddle step would say nothing
    assert "saddle step:" not in result.stdout.str()


def test_a_spec_of_safety_properties_keeps_its_saddle_step_line(pytester, cartpole_policy_path):
    pytester.makepyfile(
        test_specs="""
from pytest_policysafety import always, and_, safety_spec, signal

HEAVY = {"masspole": (0.2, 0.25), "length": (0.7, 0.75), "force_mag": (7.0, 7.5)}

@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=2, shrink_budget=0)
def test_safe(trajectory):
    x, theta = signal("x"), signal("theta")
    return {"upright": always(abs(theta) < 0.2), "on_track": always(and_(x > -2.4, x < 2.4))}
"""
    )
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "--safety-store=none")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*    upright: |theta| < 0.2 first fails at step *: |theta| = * (needs |theta| < 0.2)",
            "*    saddle step: * of * steps (first step at which the spec is violated)",
        ]
    )


def test_a_spec_of_goals_only_gets_no_saddle_step_line(pytester, cartpole_policy_path):
    pytester.makepyfile(
        test_specs="""
from pytest_policysafety import eventually, safety_spec, signal

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.09, 0.11)}, budget=2, shrink_budget=0)
def test_goal(trajectory):
    return eventually(signal("x") >= 3.0)
"""
    )
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "--safety-store=none")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        ["*    x >= 3 never holds within steps 0-*; closest at step *: x = * (needs x >= 3)"]
    )
    assert "saddle step:" not in result.stdout.str()
