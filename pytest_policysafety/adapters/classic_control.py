"""Adapters for gymnasium's classic-control environments: CartPole and Pendulum."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from ..space import Params
from ..trajectory import Trajectory
from . import EnvAdapter, ParameterInfo

POSITIVE = (0.0, math.inf)


class CartPoleAdapter(EnvAdapter):
    """CartPole-v0/v1: physical constants and the initial state ``[x, x_dot, theta, theta_dot]``.

    ``total_mass`` and ``polemass_length`` are derived in ``CartPoleEnv.__init__`` only, so they
    are recomputed here whenever a mass or the length changes.
    """

    def __init__(self) -> None:
        super().__init__(
            parameters={
                "masscart": ParameterInfo(1.0, POSITIVE, "mass of the cart (kg)"),
                "masspole": ParameterInfo(0.1, POSITIVE, "mass of the pole (kg)"),
                "length": ParameterInfo(0.5, POSITIVE, "half the pole's length (m)"),
                "force_mag": ParameterInfo(10.0, POSITIVE, "force of one push (N)"),
                "gravity": ParameterInfo(9.8, POSITIVE, "gravitational acceleration (m/s^2)"),
                "state": ParameterInfo((0.0, 0.0, 0.0, 0.0), doc="initial [x, x_dot, theta, theta_dot]"),
            },
            channels={"x": 0, "x_dot": 1, "theta": 2, "theta_dot": 3},
        )

    def apply(self, env: gym.Env, params: Params) -> np.ndarray | None:
        cartpole = env.unwrapped
        for name in ("masscart", "masspole", "length", "force_mag", "gravity"):
            setattr(cartpole, name, float(params.get(name, self.parameters[name].nominal)))
        cartpole.total_mass = cartpole.masspole + cartpole.masscart
        cartpole.polemass_length = cartpole.masspole * cartpole.length
        if "state" in params:
            cartpole.state = np.array(params["state"], dtype=np.float64)
            return np.array(cartpole.state, dtype=np.float32)
        return None


def _pendulum_angle(trajectory: Trajectory) -> np.ndarray:
    """The pendulum's angle (T + 1,) from its (cos, sin) observations."""
    return np.arctan2(trajectory.observations[:, 1], trajectory.observations[:, 0])


class PendulumAdapter(EnvAdapter):
    """Pendulum-v1: initial ``theta`` (rad, 0 = upright) and ``theta_dot``; physical ``m``, ``l``,
    ``g``; the speed clip ``max_speed`` and the motor's torque limit ``max_torque``.

    ``max_torque`` is the physics' clip of the applied torque; the policy's own output range stays
    the action space's [-2, 2], so values above 2 change nothing. A spec that gives only one of
    ``theta``, ``theta_dot`` keeps reset's random value for the other.
    """

    def __init__(self) -> None:
        super().__init__(
            parameters={
                "theta": ParameterInfo(0.0, doc="initial angle (rad), 0 is upright"),
                "theta_dot": ParameterInfo(0.0, doc="initial angular velocity (rad/s)"),
                "m": ParameterInfo(1.0, POSITIVE, "mass (kg)"),
                "l": ParameterInfo(1.0, POSITIVE, "length (m)"),
                "g": ParameterInfo(10.0, POSITIVE, "gravitational acceleration (m/s^2)"),
                "max_speed": ParameterInfo(8.0, POSITIVE, "angular speed clip (rad/s)"),
                "max_torque": ParameterInfo(2.0, POSITIVE, "torque clip of the motor (N m)"),
            },
            channels={
                "cos_theta": 0,
                "sin_theta": 1,
                "theta_dot": 2,
                "theta": _pendulum_angle,
            },
        )

    def apply(self, env: gym.Env, params: Params) -> np.ndarray | None:
        pendulum = env.unwrapped
        for name in ("m", "l", "g", "max_speed", "max_torque"):
            setattr(pendulum, name, float(params.get(name, self.parameters[name].nominal)))
        if "theta" not in params and "theta_dot" not in params:
            return None
        theta, theta_dot = pendulum.state
        pendulum.state = np.array(
            [params.get("theta", theta), params.get("theta_dot", theta_dot)], dtype=float
        )
        return pendulum._get_obs()
