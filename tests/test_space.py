import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pytest_policysafety import SpecError, safety_spec
from pytest_policysafety.space import ParameterSpace


def test_vector_and_scalar_parameters_map_to_and_from_the_unit_cube():
    space = ParameterSpace("s", {"a": (0.0, 2.0), "state": [(-1.0, 1.0), (10.0, 20.0)]})
    assert space.dim == 3
    assert space.labels() == ["a", "state[0]", "state[1]"]
    x = space.from_unit(np.array([0.5, 0.0, 1.0]))
    assert x.tolist() == [1.0, -1.0, 20.0]
    assert space.to_params(x) == {"a": 1.0, "state": [-1.0, 20.0]}
    assert np.allclose(space.to_unit(space.to_vector({"a": 1.0, "state": [-1.0, 20.0]})), [0.5, 0, 1])


def test_the_unit_cube_corners_map_inside_the_box_despite_rounding():
    # 0.0898 + 1.0 * (0.3572 - 0.0898) rounds one ulp above 0.3572: CI found this bound.
    space = ParameterSpace("s", {"masspole": (0.08976406298742831, 0.3571675459826161)})
    assert space.from_unit(np.array([1.0])).tolist() == [0.3571675459826161]


@given(
    low=st.floats(-1e3, 0.0),
    high=st.floats(1e-3, 1e3),
    u=st.sampled_from([0.0, 1.0, 0.5, 1e-17, 1 - 1e-16]),
)
def test_every_point_of_the_unit_cube_maps_inside_the_box(low, high, u):
    space = ParameterSpace("s", {"a": (low, high)})
    assert space.contains(space.from_unit(np.array([u])))


@pytest.mark.parametrize(
    "bounds, problem",
    [
        ({}, "non-empty mapping"),
        ({"a": (1.0, 1.0)}, "low < high"),
        ({"a": (2.0, 1.0)}, "low < high"),
        ({"a": (0.0, math.nan)}, "finite"),
        ({"a": (0.0, math.inf)}, "finite"),
        ({"a": (0.0,)}, "(low, high) pair"),
        ({"a": "wide"}, "(low, high) pair"),
        ({"a": ("x", 1.0)}, "must be numbers"),
        ({"state": [(0.0, 1.0), (1.0, 0.5)]}, "state[1]"),
    ],
)
def test_bad_bounds_name_the_spec_and_the_problem(bounds, problem):
    with pytest.raises(SpecError) as info:
        ParameterSpace("test_my_spec", bounds)
    assert "test_my_spec" in str(info.value)
    assert problem in str(info.value)


def test_unknown_cartpole_parameter_lists_the_valid_names():
    @safety_spec(env="CartPole-v1", bounds={"pole_mass": (0.05, 0.15)})
    def test_typo(trajectory):
        return 1.0

    with pytest.raises(SpecError) as info:
        test_typo()
    message = str(info.value)
    assert "test_typo" in message and "'pole_mass'" in message
    for valid in ("masspole", "masscart", "length", "force_mag", "gravity", "state"):
        assert valid in message


@pytest.mark.parametrize(
    "bounds, problem",
    [
        ({"state": [(-0.05, 0.05)] * 3}, "list of 4"),
        ({"masspole": (-0.1, 0.15)}, "valid range"),
        ({"state": (-0.05, 0.05)}, "list of 4"),
    ],
)
def test_cartpole_bounds_outside_the_parameters_shape_or_range_are_errors(bounds, problem):
    @safety_spec(env="CartPole-v1", bounds=bounds)
    def test_bad(trajectory):
        return 1.0

    with pytest.raises(SpecError, match=problem):
        test_bad()


@pytest.mark.parametrize("budget", [0, -5, 2.5, True])
def test_budget_must_be_a_positive_integer(budget):
    @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=budget)
    def test_bad(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="budget must be a positive integer"):
        test_bad()


def test_env_must_be_an_id_or_a_callable():
    @safety_spec(env=42, bounds={"a": (0.0, 1.0)})
    def test_bad(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="gymnasium id or a callable"):
        test_bad()


def test_nominal_defaults_to_the_environment_value_clipped_to_bounds_else_the_middle():
    def setup(env, params):
        return None

    @safety_spec(
        env="CartPole-v1",
        bounds={"masspole": (0.05, 0.15), "force_mag": (11.0, 12.0), "wind": (0.0, 4.0)},
        setup=setup,
    )
    def test_spec(trajectory):
        return 1.0

    assert test_spec.safety_spec.nominal.tolist() == [0.1, 11.0, 2.0]
