"""Parameter adapters: how named parameters reach a simulator.

An adapter knows, for one environment family, which parameters exist, their nominal values and
valid ranges, and how to write them into a freshly reset environment so that the physics uses
them (not only the first observation). Register your own with :func:`register_adapter`; a spec's
``setup(env, params)`` hook handles any name no adapter knows.

A parameter with ``varies=True`` is a disturbance applied before every step (CartPole's
``push``): it may be a signal of control values (:mod:`..disturbances`) or a constant, and the
adapter applies it in :meth:`EnvAdapter.disturb`, not in :meth:`EnvAdapter.apply`.
"""

from __future__ import annotations

from .base import EnvAdapter, ParameterInfo

__all__ = ["EnvAdapter", "ParameterInfo", "adapter_for", "register_adapter"]

_ADAPTERS: dict[str, EnvAdapter] = {}


def register_adapter(env_id: str, adapter: EnvAdapter) -> None:
    """Use ``adapter`` for every spec whose environment has id ``env_id`` (replaces any other)."""
    _ADAPTERS[env_id] = adapter


def adapter_for(env_id: str | None) -> EnvAdapter | None:
    """The adapter registered for ``env_id``, or None."""
    return _ADAPTERS.get(env_id) if env_id else None


def _register_builtins() -> None:
    from .box2d import BipedalWalkerAdapter, LunarLanderAdapter
    from .classic_control import CartPoleAdapter, PendulumAdapter

    for env_id in ("CartPole-v0", "CartPole-v1"):
        register_adapter(env_id, CartPoleAdapter())
    register_adapter("Pendulum-v1", PendulumAdapter())
    register_adapter("LunarLander-v3", LunarLanderAdapter())
    register_adapter("BipedalWalker-v3", BipedalWalkerAdapter())


_register_builtins()
