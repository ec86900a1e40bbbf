"""Pendulum-v1 safety spec from the paper's Table 1: the swing-up costs no more than -300.

Run: pytest --policy=example_project/policies/pendulum.zip example_project/test_pendulum.py

A return below -300 means the pendulum went round its pivot a second time before settling.
Bounds, from the paper: initial angle theta in (-pi, pi) (0 is upright), initial angular
velocity theta_dot in (0, 1), and "speed" in (-1, 1). The paper's code never applied its speed
parameter; we read it as a perturbation of the angular-speed clip ``max_speed`` (nominal 8), so
``max_speed`` in (7, 9). The shipped policy fails this spec: starting near the bottom it
sometimes swings the long way round.
"""

import math

from pytest_policysafety import safety_spec, total_reward


@safety_spec(
    env="Pendulum-v1",
    bounds={"theta": (-math.pi, math.pi), "theta_dot": (0.0, 1.0), "max_speed": (7.0, 9.0)},
    budget=200,
)
def test_swing_up_costs_at_most_300(trajectory):
    return total_reward() > -300
