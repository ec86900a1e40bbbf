"""Reports for an environment without an adapter: signal labels, derived signals, one robustness
panel per scale, the parametrize id in titles and messages, a GIF status bar that fits."""

import numpy as np
import pytest

SPECS = """
import pytest
from pytest_policysafety import always, safety_spec, signal, total_reward


def cartpole_without_an_adapter():  # no registered id: no adapter names its channels
    from gymnasium.envs.classic_control import CartPoleEnv

    return CartPoleEnv(render_mode="rgb_array")


def pole_speed(trajectory):
    return trajectory.observations[:, 3]


@pytest.mark.parametrize("limit", [150, 300])
@safety_spec(env=cartpole_without_an_adapter, bounds={"gust": (0.0, 0.1)}, horizon=200, budget=2,
             shrink_budget=0, setup=lambda env, params: None)
def test_param(trajectory, limit):
    angle = signal(2, "pole angle")
    return {
        "upright": always(abs(angle) < 0.01),
        "spin": always(abs(signal(pole_speed)) < 3.0),
        "return": total_reward() > limit,
    }
"""


def test_a_parametrized_spec_without_an_adapter_is_named_with_its_id_and_plotted(
    pytester, cartpole_policy_path
):
    pytest.importorskip("matplotlib")
    pytester.makepyfile(test_specs=SPECS)
    result = pytester.runpytest(
        f"--policy={cartpole_policy_path}",
        "--safety-store=none",
        "--safety-artifacts=artifacts",
        "--safety-render",
    )
    result.assert_outcomes(failed=2)
    result.stdout.fnmatch_lines(
        [
            "*SafetySpecFailure: safety spec 'test_param[[]150[]]' violated: *",
            "*SafetySpecFailure: safety spec 'test_param[[]300[]]' violated: *",
            "*upright: |pole angle| < 0.01 first fails at step *: |pole angle| = * (needs |pole angle| < 0.01)",
        ]
    )
    for limit in (150, 300):
        folder = pytester.path / "artifacts" / f"test_specs.py__test_param_{limit}_"
        assert {"shrunk.png", "shrunk.gif", "failure-map.png"} <= {p.name for p in folder.iterdir()}


def test_plots_draw_the_signals_the_spec_compares_under_their_labels(cartpole_policy):
    from pytest_policysafety import always, find_counterexamples, safety_spec, signal
    from pytest_policysafety.plots import _signals

    def cart_speed(trajectory):
        return trajectory.observations[:, 1]

    @safety_spec(env="CartPole-v1", bounds={"length": (0.7, 0.75), "masspole": (0.2, 0.25)}, budget=2)
    def test_labels(trajectory):
        return {
            "upright": always(abs(signal(2, "pole angle")) < 0.2),
            "speed": always(signal(cart_speed) < 2.0),
        }

    spec = test_labels.safety_spec
    result = find_counterexamples(spec, cartpole_policy)
    worst = result.most_severe
    used = spec.signals(worst.trajectory)
    assert list(used) == ["|pole angle|", "cart_speed"]  # the derived |angle| too, in order
    np.testing.assert_array_equal(used["|pole angle|"], np.abs(worst.trajectory.observations[:, 2]))
    drawn = _signals(worst, used)
    assert list(drawn)[:2] == ["|pole angle|", "cart_speed"]
    assert "x" in drawn  # then the adapter's named channels


def test_predicates_of_different_scales_get_panels_of_their_own():
    from pytest_policysafety.plots import scale_groups

    steps = np.arange(201.0)
    series = {
        "return": 150 - steps,  # scale 150
        "speed": 3 - steps / 100,  # scale 3
        "angle": 0.2 - steps / 1000,  # scale 0.2
        "tilt": np.full(201, 1.0),  # scale 1: with the angle (within 10x) not the return
        "empty": np.full(201, np.inf),
    }
    assert scale_groups(series) == [["empty"], ["angle", "tilt"], ["speed"], ["return"]]


def test_the_gif_status_bar_wraps_to_the_frame_width_and_shows_every_predicate():
    from PIL import ImageFont

    from pytest_policysafety.gif import caption_lines

    font = ImageFont.load_default(size=15)
    series = {name: np.array([0.5, -0.25]) for name in ("upright", "on_track", "momentum", "return", "speed")}
    lines = caption_lines(1, 1, series, font, width=600)
    assert lines[0] == "step 1/1   VIOLATED" and len(lines) >= 3
    assert all(font.getlength(line) + 12 <= 600 for line in lines)
    text = " ".join(lines)
    assert all(f"{name} -0.2500" in text for name in series)
    assert caption_lines(0, 1, {"robustness": np.array([0.5, -0.25])}, font, 600) == [
        "step 0/1",
        "robustness so far: +0.5000",
    ]
