"""Adapters for gymnasium's Box2D environments: LunarLander (continuous) and BipedalWalker.

Box2D state cannot be set through the observation, so these adapters move the bodies
themselves after ``reset`` and then take one zero-action step of the unwrapped environment,
exactly as ``reset`` does, so that the initial observation (contacts, lidar, reward shaping) is
computed by the environment from the disturbed bodies. They do this on every reset, zero
disturbances included, so every episode of a spec has the same extra physics step before its
first observation; that step's reward is not counted (as reset's is not).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from ..space import Params
from . import EnvAdapter, ParameterInfo

# LunarLander lays its world out in viewport pixels: SCALE pixels per Box2D metre.
LUNAR_SCALE = 30.0


def _zero_step(env: gym.Env) -> np.ndarray:
    """One step of the unwrapped environment with the null action, as its ``reset`` ends."""
    unwrapped = env.unwrapped
    space = unwrapped.action_space
    action = 0 if isinstance(space, gym.spaces.Discrete) else np.zeros(space.shape, dtype=np.float32)
    return np.asarray(unwrapped.step(action)[0])


class LunarLanderAdapter(EnvAdapter):
    """LunarLander-v3 with ``continuous=True``: disturbances of the lander's initial position and
    velocity, and the world's gravity, wind and turbulence.

    Units: ``x_delta`` and ``y_delta`` are in the paper's units, viewport pixels; the lander moves
    by ``x_delta / 30`` and ``y_delta / 30`` Box2D metres (the environment's ``SCALE``), so
    ``y_delta = 20`` raises it by 0.667 m, which is ``+0.1`` in the observation's ``y`` (normalised
    by half the viewport height, 6.67 m). ``vx_delta`` and ``vy_delta`` are added to the linear
    velocity in Box2D metres per second (``+1`` m/s is ``+0.2`` in the observation's ``vx``).
    The legs move with the body, so the joints stay consistent. ``gravity``, ``wind_power`` and
    ``turbulence_power`` are set before ``reset`` (which builds the world from them); giving
    either wind parameter switches the environment's wind on for the episode. Works for the
    discrete lander too, but the paper's specs use ``continuous=True``.
    """

    def __init__(self) -> None:
        super().__init__(
            parameters={
                "x_delta": ParameterInfo(0.0, doc="initial x disturbance (viewport pixels)"),
                "y_delta": ParameterInfo(0.0, doc="initial y disturbance (viewport pixels)"),
                "vx_delta": ParameterInfo(0.0, doc="initial x-velocity disturbance (m/s)"),
                "vy_delta": ParameterInfo(0.0, doc="initial y-velocity disturbance (m/s)"),
                "gravity": ParameterInfo(-10.0, (-12.0, 0.0), "gravity (m/s^2), negative"),
                "wind_power": ParameterInfo(0.0, (-1e-9, 20.0 + 1e-9), "wind strength, 0-20"),
                "turbulence_power": ParameterInfo(0.0, (-1e-9, 2.0 + 1e-9), "rotational turbulence, 0-2"),
            },
            channels={
                "x": 0,
                "y": 1,
                "vx": 2,
                "vy": 3,
                "angle": 4,
                "angular_velocity": 5,
                "left_contact": 6,
                "right_contact": 7,
            },
        )

    _WORLD = ("gravity", "enable_wind", "wind_power", "turbulence_power")

    def prepare(self, env: gym.Env, params: Params) -> None:
        """Gravity and wind are read by ``reset`` (it builds the Box2D world and draws the wind's
        phase), so they are set before it: the parameter's value, else the environment's own."""
        lander = env.unwrapped
        own = lander.__dict__.setdefault("_policysafety_own", {k: getattr(lander, k) for k in self._WORLD})
        lander.gravity = float(params.get("gravity", own["gravity"]))
        windy = "wind_power" in params or "turbulence_power" in params
        lander.enable_wind = own["enable_wind"] or windy
        lander.wind_power = float(params.get("wind_power", own["wind_power"]))
        lander.turbulence_power = float(params.get("turbulence_power", own["turbulence_power"]))

    def apply(self, env: gym.Env, params: Params) -> np.ndarray | None:
        lander = env.unwrapped
        dx = float(params.get("x_delta", 0.0)) / LUNAR_SCALE
        dy = float(params.get("y_delta", 0.0)) / LUNAR_SCALE
        dvx, dvy = float(params.get("vx_delta", 0.0)), float(params.get("vy_delta", 0.0))
        for body in (lander.lander, *lander.legs):
            body.position = (body.position[0] + dx, body.position[1] + dy)
            velocity = body.linearVelocity
            body.linearVelocity = (velocity[0] + dvx, velocity[1] + dvy)
            body.awake = True
        return _zero_step(env)


class BipedalWalkerAdapter(EnvAdapter):
    """BipedalWalker-v3: the hull's initial angle and linear velocity (``hardcore`` is an
    ``env_kwargs`` entry, not a search parameter).

    ``hull_angle`` (rad) turns the whole walker rigidly about the hull's centre, legs included,
    so the joints stay consistent; ``hull_vx`` and ``hull_vy`` (Box2D m/s) are added to the
    velocity of every body. Large angles put legs into the ground, which Box2D resolves with an
    impulse: that is the disturbance the paper's bounds describe. Extras: ``hull_x`` and
    ``hull_y``, the hull's position in metres (not part of the observation).
    """

    def __init__(self) -> None:
        super().__init__(
            parameters={
                "hull_angle": ParameterInfo(0.0, doc="initial hull angle (rad)"),
                "hull_vx": ParameterInfo(0.0, doc="initial x velocity (m/s)"),
                "hull_vy": ParameterInfo(0.0, doc="initial y velocity (m/s)"),
            },
            channels={"hull_angle": 0, "hull_angular_velocity": 1, "vx": 2, "vy": 3},
        )

    def prepare(self, env: gym.Env, params: Params) -> None:
        """A new Box2D world for every episode. BipedalWalker's ``reset`` reuses the world it made in
        ``__init__``, whose contact and island bookkeeping carry over and change the floating
        point of later episodes (seen: a replay differing at 1e-7 after 45 steps), so a rollout
        would depend on the episodes before it."""
        import Box2D

        walker = env.unwrapped
        if getattr(walker, "terrain", None):
            walker._destroy()
        walker.world = Box2D.b2World()

    def apply(self, env: gym.Env, params: Params) -> np.ndarray | None:
        self.move_bodies(env.unwrapped, params)
        return _zero_step(env)

    @staticmethod
    def move_bodies(walker: gym.Env, params: Params) -> None:
        """Turn the walker rigidly about the hull's centre and add the hull velocity to every body."""
        angle = float(params.get("hull_angle", 0.0))
        dvx, dvy = float(params.get("hull_vx", 0.0)), float(params.get("hull_vy", 0.0))
        cx, cy = walker.hull.position[0], walker.hull.position[1]
        cos, sin = math.cos(angle), math.sin(angle)
        for body in (walker.hull, *walker.legs):
            rx, ry = body.position[0] - cx, body.position[1] - cy
            body.position = (cx + cos * rx - sin * ry, cy + sin * rx + cos * ry)
            body.angle = body.angle + angle
            velocity = body.linearVelocity
            body.linearVelocity = (velocity[0] + dvx, velocity[1] + dvy)
            body.awake = True

    def extras(self, env: gym.Env) -> dict[str, float]:
        position = env.unwrapped.hull.position
        return {"hull_x": float(position[0]), "hull_y": float(position[1])}
