"""The failure map: a real PNG from real rollouts and GP fits, on the plane that matters."""

import sys

import numpy as np
import pytest
from PIL import Image

from pytest_policysafety import SpecError, find_counterexamples, safety_spec, write_failure_map
from pytest_policysafety.failure_map import fit_predicates, plane

SEVEN = {
    "masspole": (0.05, 0.15),
    "length": (0.4, 0.6),
    "force_mag": (8.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}


@safety_spec(env="CartPole-v1", bounds=SEVEN, horizon=5, budget=40, shrink_budget=10)
def disc(trajectory):
    """Fails outside a disc in (x, theta) of the initial state; the five other dimensions do not matter."""
    x0, theta0 = trajectory.observations[0, 0], trajectory.observations[0, 2]
    return {
        "disc": 1.0 - (x0 / 0.05) ** 2 - (theta0 / 0.05) ** 2,
        "track": 2.4 - np.abs(trajectory.signal("x")).max(),
    }


@pytest.fixture(scope="module")
def result(cartpole_policy):
    return find_counterexamples(disc.safety_spec, cartpole_policy, seed=0)


def test_the_plane_is_the_pair_of_parameters_the_failure_depends_on(result):
    spec = disc.safety_spec
    assert result.failures, "the corners of the (x, theta) square fail"
    _, _, gps, predicates = fit_predicates(spec, result)
    assert predicates[0] == "disc"  # the lowest predicate
    dims, _ = plane(spec, gps, predicates[0], None)
    assert {spec.space.labels()[d] for d in dims} == {"state[0]", "state[2]"}


def test_the_map_is_a_png_with_one_panel_per_predicate(result, tmp_path):
    spec = disc.safety_spec
    path = write_failure_map(spec, result, tmp_path / "maps" / "disc.png")
    assert path == tmp_path / "maps" / "disc.png"
    with Image.open(path) as image:
        assert image.format == "PNG"
        width, height = image.size
        pixels = np.asarray(image.convert("RGB")).astype(int)
    assert width > 1.8 * height  # two panels side by side
    red = (pixels[..., 0] > 150) & (pixels[..., 1] < 90) & (pixels[..., 2] < 90)
    assert red.sum() > 500  # the failing corners of the disc panel


def test_a_named_pair_is_plotted_and_a_bad_one_is_refused(result, tmp_path):
    spec = disc.safety_spec
    _, _, gps, predicates = fit_predicates(spec, result)
    assert plane(spec, gps, predicates[0], ("length", "state[3]"))[0] == (1, 6)
    assert write_failure_map(spec, result, tmp_path / "named.png", pair=("length", "state[3]")).exists()
    with pytest.raises(ValueError, match="two different parameters"):
        write_failure_map(spec, result, tmp_path / "bad.png", pair=("length", "state"))


def test_the_spec_can_name_its_pair_and_a_wrong_name_is_a_spec_error():
    @safety_spec(env="CartPole-v1", bounds=SEVEN, failure_map=("masspole", "state[1]"))
    def named(trajectory):
        return 1.0

    assert named.safety_spec.failure_map == ("masspole", "state[1]")

    @safety_spec(env="CartPole-v1", bounds=SEVEN, failure_map=("masspole", "mass"))
    def wrong(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="failure_map must be two different parameters"):
        wrong()  # a malformed spec is an error when its test runs, not at import


def test_a_one_parameter_spec_gets_a_curve(cartpole_policy, tmp_path):
    @safety_spec(env="CartPole-v1", bounds={"length": (0.4, 0.75)}, budget=12, shrink_budget=5)
    def tilt(trajectory):
        return 0.05 - np.abs(trajectory.signal("theta")).max()

    result = find_counterexamples(tilt.safety_spec, cartpole_policy)
    with Image.open(write_failure_map(tilt.safety_spec, result, tmp_path / "one.png")) as image:
        assert image.format == "PNG"


def test_without_matplotlib_the_message_says_what_to_install(result, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match=r"pip install 'pytest-policysafety\[plots\]'"):
        write_failure_map(disc.safety_spec, result, tmp_path / "none.png")
