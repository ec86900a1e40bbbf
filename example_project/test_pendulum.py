"""Pendulum-v1 safety spec from the paper's Table 1: the swing-up costs no more than -300.

Run: pytest --policy=example_project/policies/pendulum.zip example_project/test_pendulum.py

A return below -300 means the pendulum went round its pivot a second time before settling.
Bounds, from the paper: initial angle theta in (-pi, pi) (0 is upright), initial angular
velocity theta_dot in (0, 1), and "speed" in (-1, 1). The paper's code never applied its speed
parameter; we read it as a perturbation of the angular-speed clip ``max_speed`` (nominal 8), so
``max_speed`` in (7, 9). The shipped policy fails this spec: starting near the bottom it
sometimes swings the long way round.

``test_stays_up_under_a_changing_torque`` is a safety spec in the other sense, the one
refinement can repair (``pytest --refine``): started near upright, with a torque disturbance of
up to 1.1 N m (55% of the motor's 2 N m) that changes every 40 steps, the pendulum must never
lean more than 0.2 rad. It is satisfiable over its whole box: the saturated PD controller
``u = clip(-(20 theta + 4 theta_dot), -2, 2)`` passes it (tests/test_examples.py runs the
search against it), and the shipped policy, which holds the pendulum more loosely, fails it.
"""

import math

from pytest_policysafety import always, piecewise_constant, safety_spec, signal, total_reward


@safety_spec(
    env="Pendulum-v1",
    bounds={"theta": (-math.pi, math.pi), "theta_dot": (0.0, 1.0), "max_speed": (7.0, 9.0)},
    budget=200,
)
def test_swing_up_costs_at_most_300(trajectory):
    return total_reward() > -300


@safety_spec(
    env="Pendulum-v1",
    bounds={
        "theta": (-0.1, 0.1),
        "theta_dot": (-0.2, 0.2),
        "torque_disturbance": piecewise_constant((-1.1, 1.1), segments=5),
    },
    horizon=200,
    budget=200,
)
def test_stays_up_under_a_changing_torque(trajectory):
    """Never leans more than 0.2 rad from upright while a torque of up to 1.1 N m pushes it."""
    return always(abs(signal("theta")) < 0.2)
