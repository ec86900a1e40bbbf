"""LunarLanderContinuous safety specs from the paper's Table 1, in the spec language.

Run: pytest --policy=example_project/policies/lunarlander.zip example_project/test_lunarlander.py

Disturbances, with the paper's bounds: the lander's initial position moves by ``x_delta`` in
(0, 10) and ``y_delta`` in (0, 20) viewport pixels (30 pixels per Box2D metre: up to 0.33 m right
and 0.67 m up), and its initial velocity by ``vx_delta``, ``vy_delta`` in (0, 3) m/s. The paper's
second criterion reads "y < 0.1 -> (angle > -1 or angle < 1)", which always holds; we check the
conjunction it means: close to the ground, the tilt stays within 1 rad.

The shipped policy passes all three under those bounds (the disturbances are small: 0.33 m and
0.67 m). It does not pass the first one in wind: ``test_lands_between_the_flags_in_wind`` adds
the environment's wind (``wind_power`` 0-20) and turbulence (``turbulence_power`` 0-2), and fails.
The wind's timing is searched too (``wind_phase``, ``turbulence_phase``: where the environment's
gust formula starts, which it would otherwise draw from the reset seed), so whether the spec
fails does not hang on the reset seed.

``test_lands_between_the_flags_in_a_gust`` searches the wind itself: a horizontal force on the
lander whose profile over the episode passes smoothly (PCHIP) through six control values of up
to 8 N either way, one every 200 steps. The shipped policy fails it too.
"""

from pytest_policysafety import always, and_, implies, interpolated, safety_spec, signal, total_reward

DISTURBANCES = {
    "x_delta": (0.0, 10.0),
    "y_delta": (0.0, 20.0),
    "vx_delta": (0.0, 3.0),
    "vy_delta": (0.0, 3.0),
}
CONTINUOUS = {"continuous": True}


def landing_x(trajectory):
    """Where the episode ended: x of the last observation."""
    return trajectory.signal("x")[-1]


@safety_spec(env="LunarLander-v3", env_kwargs=CONTINUOUS, bounds=DISTURBANCES, budget=200)
def test_lands_between_the_flags(trajectory):
    """Table 1, criterion 1: -0.4 < landing position x < 0.4."""
    x = signal(landing_x)
    return and_(x > -0.4, x < 0.4)


@safety_spec(env="LunarLander-v3", env_kwargs=CONTINUOUS, bounds=DISTURBANCES, budget=200)
def test_upright_near_the_ground(trajectory):
    """Table 1, criterion 2: y < 0.1 implies -1 < angle < 1, at every step."""
    y, angle = signal("y"), signal("angle")
    return always(implies(y < 0.1, and_(angle > -1.0, angle < 1.0)))


@safety_spec(env="LunarLander-v3", env_kwargs=CONTINUOUS, bounds=DISTURBANCES, budget=200)
def test_positive_return(trajectory):
    """Table 1, criterion 3: the episode's reward is positive."""
    return total_reward() > 0


@safety_spec(
    env="LunarLander-v3",
    env_kwargs=CONTINUOUS,
    bounds={
        **DISTURBANCES,
        "wind_power": (0.0, 20.0),
        "turbulence_power": (0.0, 2.0),
        "wind_phase": (-9999.0, 9999.0),
        "turbulence_phase": (-9999.0, 9999.0),
    },
    budget=200,
)
def test_lands_between_the_flags_in_wind(trajectory):
    """Criterion 1 again, with a gust on the lander."""
    x = signal(landing_x)
    return and_(x > -0.4, x < 0.4)


@safety_spec(
    env="LunarLander-v3",
    env_kwargs=CONTINUOUS,
    bounds={"wind": interpolated((-8.0, 8.0), control_points=6, kind="pchip")},
    horizon=1000,
    budget=60,
)
def test_lands_between_the_flags_in_a_gust(trajectory):
    """Criterion 1 under a gust profile: wind that rises and falls over the episode."""
    x = signal(landing_x)
    return and_(x > -0.4, x < 0.4)
