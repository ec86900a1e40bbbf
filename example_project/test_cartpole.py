"""CartPole-v1 safety specs: the paper's Table 1, and one the shipped policy really fails.

Run: pytest --policy=example_project/policies/cartpole.zip example_project/test_cartpole.py

The paper's bounds (pole mass, pole length, push force, initial state) are too narrow to break
a converged policy: ours reaches 500 and, over 3000 uniform rollouts in that box, moves the cart
at most 0.15 m, at most 0.94 m/s, and tilts the pole at most 0.075 rad. Those three specs
pass. Widening the physical uncertainty (a pole up to five times heavier and three times
longer, a weaker push) does break it: ``test_pole_upright_with_heavier_pole`` fails.

Pushes during the episode: a force added to the cart's at every step, held constant over each
segment of the horizon. The policy keeps the pole upright under pushes of up to 5 N that change
every 100 steps (``test_pole_upright_under_pushes`` passes) but not under pushes of up to 8 N
that change every 20 steps (``test_pole_upright_under_changing_pushes``, 25 control values,
fails).
"""

import numpy as np

from pytest_policysafety import piecewise_constant, safety_spec

PAPER_BOUNDS = {
    "masspole": (0.05, 0.15),
    "length": (0.4, 0.6),
    "force_mag": (8.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}


@safety_spec(env="CartPole-v1", bounds=PAPER_BOUNDS, budget=200)
def test_cart_stays_on_track(trajectory):
    """Table 1, criteria 1 and 2: -2.4 < position < 2.4 and -2.0 < momentum < 2.0."""
    x, v = trajectory.signal("x"), trajectory.signal("x_dot")
    return {"position": 2.4 - np.abs(x).max(), "momentum": 2.0 - np.abs(v).max()}


@safety_spec(env="CartPole-v1", bounds=PAPER_BOUNDS, budget=200)
def test_pole_stays_upright(trajectory):
    """Table 1, criterion 3: the pole's angle stays within 0.2 rad of upright."""
    return 0.2 - np.abs(trajectory.signal("theta")).max()


@safety_spec(
    env="CartPole-v1",
    bounds={
        "masspole": (0.05, 0.25),
        "length": (0.4, 0.75),
        "force_mag": (7.0, 12.0),
        "state": [(-0.05, 0.05)] * 4,
    },
    budget=200,
)
def test_pole_upright_with_heavier_pole(trajectory):
    """The same angle criterion when the pole may be heavier and longer and the push weaker."""
    return 0.2 - np.abs(trajectory.signal("theta")).max()


@safety_spec(
    env="CartPole-v1",
    bounds={"push": piecewise_constant((-5.0, 5.0), segments=5)},
    horizon=500,
    budget=60,
)
def test_pole_upright_under_pushes(trajectory):
    """The angle criterion while the cart is pushed with up to 5 N, a new push every 100 steps."""
    return 0.2 - np.abs(trajectory.signal("theta")).max()


@safety_spec(
    env="CartPole-v1",
    bounds={"push": piecewise_constant((-8.0, 8.0), segments=25)},
    horizon=500,
    budget=60,
)
def test_pole_upright_under_changing_pushes(trajectory):
    """The angle criterion under pushes of up to 8 N that change every 20 steps."""
    return 0.2 - np.abs(trajectory.signal("theta")).max()
