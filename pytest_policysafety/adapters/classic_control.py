"""Adapters for gymnasium's classic-control environments: CartPole and Pendulum."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ..space import Params
from ..trajectory import Trajectory
from .base import EnvAdapter, ParameterInfo

POSITIVE = (0.0, math.inf)


class CartPoleAdapter(EnvAdapter):
    """CartPole-v0/v1: physical constants and the initial state ``[x, x_dot, theta, theta_dot]``;
    the disturbance ``push``.

    ``total_mass`` and ``polemass_length`` are derived in ``CartPoleEnv.__init__`` only, so they
    are recomputed here whenever a mass or the length changes. ``push`` (N) is added to the
    horizontal force on the cart at every step: force = ±force_mag + push(t). CartPole's step
    applies ``force_mag`` for action 1 and ``-force_mag`` for action 0, so before each step
    ``force_mag`` is set to ``force_mag + push(t)`` or ``force_mag - push(t)``.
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
                "push": ParameterInfo(0.0, doc="force added to the cart's at every step (N)", varies=True),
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

    def disturb(self, env: gym.Env, schedules: Mapping[str, Sequence[float]]) -> Callable[[int, Any], Any]:
        cartpole = env.unwrapped
        push, force_mag = schedules["push"], cartpole.force_mag

        def before(t: int, action: Any) -> Any:
            cartpole.force_mag = force_mag + push[t] if action == 1 else force_mag - push[t]
            return action

        return before


def _pendulum_angle(trajectory: Trajectory) -> np.ndarray:
    """The pendulum's angle (T + 1,) from its (cos, sin) observations."""
    return np.arctan2(trajectory.observations[:, 1], trajectory.observations[:, 0])


class PendulumAdapter(EnvAdapter):
    """Pendulum-v1: initial ``theta`` (rad, 0 = upright) and ``theta_dot``; physical ``m``, ``l``,
    ``g``; the speed clip ``max_speed`` and the motor's torque limit ``max_torque``; the
    disturbance ``torque_disturbance``.

    ``max_torque`` is the physics' clip of the applied torque; the policy's own output range stays
    the action space's [-2, 2], so values above 2 change nothing. A spec that gives only one of
    ``theta``, ``theta_dot`` keeps reset's random value for the other. ``torque_disturbance``
    (N m) is added to the torque after the motor's clip: the step gets ``clip(action,
    -max_torque, max_torque) + d(t)`` (in the action's dtype) with the environment's own clip
    lifted for the episode, so the reward's torque cost is charged on that sum.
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
                "torque_disturbance": ParameterInfo(
                    0.0, doc="torque added after the motor's clip, every step (N m)", varies=True
                ),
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

    def disturb(self, env: gym.Env, schedules: Mapping[str, Sequence[float]]) -> Callable[[int, Any], Any]:
        pendulum = env.unwrapped
        torque, limit = schedules["torque_disturbance"], pendulum.max_torque
        pendulum.max_torque = math.inf  # the motor's clip happens in before(), ahead of the disturbance

        def before(t: int, action: Any) -> Any:
            motor = np.clip(action, -limit, limit)
            return motor + motor.dtype.type(torque[t])

        return before
