"""BipedalWalker-v3 safety specs from the paper's Table 1, in the spec language.

Run: pytest --policy=example_project/policies/bipedalwalker.zip example_project/test_bipedalwalker.py

Disturbances: the hull's initial angle (the whole walker turns about the hull, legs included)
and its initial velocity. The paper's bounds for the angle, (0, 2 pi), make the angle spec fail
at step 0 for every start above 2 rad: 68% of the box. ``test_hull_angle_stays_in_range`` keeps
those bounds; ``test_recovers_from_a_small_tilt`` asks the honest question for starts within
0.4 rad of upright.
"""

import math

from pytest_policysafety import always, and_, safety_spec, signal

VELOCITY = {"hull_vx": (-1.0, 1.0), "hull_vy": (-1.0, 1.0)}


@safety_spec(env="BipedalWalker-v3", bounds={"hull_angle": (0.0, 2 * math.pi), **VELOCITY}, budget=100)
def test_hull_angle_stays_in_range(trajectory):
    """Table 1, criterion 2: -0.8 < hull angle < 2 at every step."""
    angle = signal("hull_angle")
    return always(and_(angle > -0.8, angle < 2.0))


@safety_spec(env="BipedalWalker-v3", bounds={"hull_angle": (-0.4, 0.4), **VELOCITY}, budget=100)
def test_recovers_from_a_small_tilt(trajectory):
    """Table 1, criteria 1 and 2 for small initial tilts: the hull stays right of the start
    line's left edge (x > 0) and -0.8 < hull angle < 2."""
    angle = signal("hull_angle")
    return {
        "position": always(signal("hull_x") > 0.0),
        "angle": always(and_(angle > -0.8, angle < 2.0)),
    }
