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
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ..errors import SpecError
from ..space import ParameterSpace, Params
from .base import EnvAdapter, ParameterInfo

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

    The environment's wind and turbulence follow ``tanh(sin(0.02 k) + sin(0.01 pi k)) * power``
    with ``k`` an index that ``reset`` draws from the reset seed (uniform in [-9999, 9999)) and
    each windy step advances by one. ``wind_phase`` and ``turbulence_phase`` set that index at the
    episode's first step, so the gusts' timing is a searched parameter instead of a side effect
    of the reset seed; they switch the wind on as ``wind_power`` does. Not given: the reset
    seed's draw, as in the environment.

    Disturbances during the episode, in place of the environment's own wind model (which is
    switched off for an episode that has either): ``wind``, a horizontal force (Box2D newtons, the
    units of the environment's ``wind_power``) on the lander's centre before every step, and
    ``turbulence``, a torque (N m, the units of ``turbulence_power``). Unlike the environment's
    wind they also act once a leg touches the ground. A spec gives these or
    ``wind_power``/``turbulence_power``, not both.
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
                "wind_phase": ParameterInfo(0.0, (-1e4, 1e4), "index of the wind formula at the first step"),
                "turbulence_phase": ParameterInfo(
                    0.0, (-1e4, 1e4), "index of the turbulence formula at the first step"
                ),
                "wind": ParameterInfo(0.0, doc="horizontal force on the lander, every step (N)", varies=True),
                "turbulence": ParameterInfo(0.0, doc="torque on the lander, every step (N m)", varies=True),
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
    _GUSTS = ("wind", "turbulence")
    _MODEL = ("wind_power", "turbulence_power", "wind_phase", "turbulence_phase")

    def check(self, spec_name: str, space: ParameterSpace, *, has_setup: bool) -> None:
        super().check(spec_name, space, has_setup=has_setup)
        gusts = [n for n in self._GUSTS if n in space.names]
        model = [n for n in self._MODEL if n in space.names]
        if gusts and model:
            raise SpecError(
                spec_name,
                f"{gusts} replace the environment's wind model, which {model} configure: "
                "give one or the other",
            )

    def prepare(self, env: gym.Env, params: Params) -> None:
        """Gravity and wind are read by ``reset`` (it builds the Box2D world and draws the wind's
        phase), so they are set before it: the parameter's value, else the environment's own."""
        lander = env.unwrapped
        own = lander.__dict__.setdefault("_policysafety_own", {k: getattr(lander, k) for k in self._WORLD})
        lander.gravity = float(params.get("gravity", own["gravity"]))
        windy = any(n in params for n in self._MODEL)
        gusts = any(n in params for n in self._GUSTS)
        lander.enable_wind = (own["enable_wind"] or windy) and not gusts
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
        if "wind_phase" in params:  # reset drew the indices; the zero step below is the first step
            lander.wind_idx = float(params["wind_phase"])
        if "turbulence_phase" in params:
            lander.torque_idx = float(params["turbulence_phase"])
        return _zero_step(env)

    def disturb(self, env: gym.Env, schedules: Mapping[str, Sequence[float]]) -> Callable[[int, Any], Any]:
        body = env.unwrapped.lander
        wind, turbulence = schedules.get("wind"), schedules.get("turbulence")

        def before(t: int, action: Any) -> Any:
            # Box2D sums the forces applied before world.Step, so the environment's step keeps its own
            if wind is not None:
                body.ApplyForceToCenter((wind[t], 0.0), True)
            if turbulence is not None:
                body.ApplyTorque(turbulence[t], True)
            return action

        return before


class BipedalWalkerAdapter(EnvAdapter):
    """BipedalWalker-v3: the hull's initial angle and linear velocity (``hardcore`` is an
    ``env_kwargs`` entry, not a search parameter).

    ``hull_angle`` (rad) turns the whole walker rigidly about the hull's centre, legs included,
    so the joints stay consistent; ``hull_vx`` and ``hull_vy`` (Box2D m/s) are added to the
    velocity of every body. Large angles put legs into the ground, which Box2D resolves with an
    impulse: that is the disturbance the paper's bounds describe. Extras: ``hull_x`` and
    ``hull_y``, the hull's position in metres (not part of the observation). The disturbance
    ``hull_push`` is a horizontal force (Box2D newtons) on the hull's centre before every step.
    """

    def __init__(self) -> None:
        super().__init__(
            parameters={
                "hull_angle": ParameterInfo(0.0, doc="initial hull angle (rad)"),
                "hull_vx": ParameterInfo(0.0, doc="initial x velocity (m/s)"),
                "hull_vy": ParameterInfo(0.0, doc="initial y velocity (m/s)"),
                "hull_push": ParameterInfo(
                    0.0, doc="horizontal force on the hull, every step (N)", varies=True
                ),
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

    def disturb(self, env: gym.Env, schedules: Mapping[str, Sequence[float]]) -> Callable[[int, Any], Any]:
        hull, push = env.unwrapped.hull, schedules["hull_push"]

        def before(t: int, action: Any) -> Any:
            hull.ApplyForceToCenter((push[t], 0.0), True)
            return action

        return before

    def extras(self, env: gym.Env) -> dict[str, float]:
        position = env.unwrapped.hull.position
        return {"hull_x": float(position[0]), "hull_y": float(position[1])}
