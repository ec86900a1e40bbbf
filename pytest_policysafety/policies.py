"""Load trained policies and run them deterministically; without ``trust``, no code from the file runs.

Formats read without running code from the file (docs/policies.md has the command that writes each):

* Stable-Baselines3 ``.zip`` of PPO, A2C, SAC, TD3 and DQN (``MlpPolicy`` on vector
  observations): the weights come from ``policy.pth`` via ``torch.load(weights_only=True)`` and the
  activation from the readable JSON of ``data``; nothing is unpickled. The actor runs as a numpy
  forward pass, which costs less per step than the simulators: PPO/A2C ``mlp_extractor.policy_net``
  then ``action_net`` (argmax, or the means clipped to the action space); SAC ``actor.latent_pi``
  then ``actor.mu``, TD3 ``actor.mu``, both squashed by tanh and scaled to the action space's bounds
  as SB3 does; DQN ``q_net.q_net``, argmax of the Q-values.
* ``torch.save(model.state_dict())`` (zip or legacy format, read with ``weights_only=True``) and
  ``.safetensors``: a plain MLP, its ``Linear`` layers in key order (``nn.Sequential`` keys such
  as ``0.weight``, optionally under a ``prefix`` such as ``actor.``), ``activation`` between them.
  Discrete actions are the argmax of the logits, Box actions the means clipped to the bounds.

Every zip is opened only after its directory passes :class:`~.archives.ArchiveLimits`, and every
weight must be finite. Only with ``trust=True`` (``--policy-trust``): TorchScript ``.pt`` (a
program: its ``forward`` may write files or never return), and SB3 files the readers above cannot
rebuild (gSDE, custom or non-MLP policies), through SB3's own loader, which unpickles.

Observation statistics (:mod:`.normalization`) wrap any of them in :class:`NormalizedPolicy`; a
policy given in code (the ``safety_policy`` fixture) becomes a :class:`CallablePolicy`.
"""

from __future__ import annotations

import inspect
import io
import json
import math
import pickle
import re
import warnings
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .archives import ArchiveLimits, open_archive, read_member
from .errors import PolicyError
from .files import kind_of, why_missing
from .normalization import ObservationNormalization, load_normalization

Actor = Callable[[np.ndarray], Any]


def _elu(h: np.ndarray) -> np.ndarray:
    negative = h < 0
    h[negative] = np.expm1(h[negative])
    return h


def _leaky_relu(h: np.ndarray) -> np.ndarray:
    h[h < 0] *= np.float32(0.01)
    return h


# Activations applied in place (the argument is overwritten and returned).
_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "Tanh": lambda h: np.tanh(h, h),
    "ReLU": lambda h: np.maximum(h, 0.0, out=h),
    "ELU": _elu,
    "LeakyReLU": _leaky_relu,
    "Sigmoid": lambda h: np.divide(1.0, np.add(1.0, np.exp(np.negative(h, out=h), out=h), out=h), out=h),
    "Identity": lambda h: h,
}


def _flat_dim(space: gym.Space) -> int:
    return int(np.prod(space.shape)) if space.shape else 1


def _action_decoder(space: gym.Space, squash: bool = False) -> Callable[[np.ndarray], Any]:
    """Network output (out_dim,) -> deterministic action: argmax (an ``int``) for Discrete
    spaces; for Box spaces the means clipped to the bounds, or with ``squash``
    ``low + (tanh(out) + 1) / 2 * (high - low)`` (SB3's ``unscale_action``); a new array."""
    if isinstance(space, gym.spaces.Discrete):
        start = int(space.start)
        return lambda out: int(out.argmax()) + start
    low, high, shape, dtype = space.low, space.high, space.shape, space.dtype
    if squash:
        return lambda out: (low + (0.5 * (np.tanh(out.reshape(shape)) + 1.0) * (high - low))).astype(dtype)
    return lambda out: np.clip(out.reshape(shape), low, high).astype(dtype)


def sb3_actor_layers(state: Mapping[str, Any]) -> list[str]:
    """Names of the actor's linear layers in an SB3 ``ActorCriticPolicy`` state dict, input first:
    ``mlp_extractor.policy_net.<i>`` for each hidden layer, then ``action_net``."""
    return _numbered(state, "mlp_extractor.policy_net") + ["action_net"]


def _numbered(state: Mapping[str, Any], module: str) -> list[str]:
    """``<module>.<i>`` for each ``<module>.<i>.weight`` in ``state``, by ``i``."""
    pattern = re.compile(re.escape(module) + r"\.(\d+)\.weight")
    indices = sorted(int(m.group(1)) for k in state if (m := pattern.fullmatch(k)))
    return [f"{module}.{i}" for i in indices]


def _check_spaces(
    policy: Any, obs_dim: int, out_dim: int, observation_space: gym.Space, action_space: gym.Space
) -> None:
    if not isinstance(observation_space, gym.spaces.Box):
        raise PolicyError(
            f"{policy.path}: only Box observation spaces are supported, "
            f"the environment has {observation_space}"
        )
    if _flat_dim(observation_space) != obs_dim:
        raise PolicyError(
            f"{policy.path}: the policy takes observations of size {obs_dim}, the environment's "
            f"observation space is {observation_space}"
        )
    if isinstance(action_space, gym.spaces.Discrete):
        expected = int(action_space.n)
    elif isinstance(action_space, gym.spaces.Box):
        expected = _flat_dim(action_space)
    else:
        raise PolicyError(
            f"{policy.path}: action space {action_space} is not supported (Discrete or Box only)"
        )
    if expected != out_dim:
        raise PolicyError(
            f"{policy.path}: the policy outputs {out_dim} values, the environment's action space "
            f"{action_space} needs {expected}"
        )


@dataclass(eq=False)
class MlpPolicy:
    """A multilayer perceptron policy evaluated in numpy (float32, like the torch original).

    ``layers``: [(W (out, in), b (out,)), ...], the activation after every layer but the last.
    ``log_std``: (act_dim,) for Gaussian policies, None for categorical ones.
    ``squash``: Box actions are ``tanh`` of the output scaled to the action space's bounds (SAC,
    TD3), instead of the output clipped to them.
    ``trained_with``: the PPO settings an SB3 PPO archive records in its readable ``data``
    (:data:`PPO_SETTINGS`, those within their bounds), which ``--refine-subpolicy box`` trains
    pi_c with; empty for every other file.
    """

    path: str
    format: str
    layers: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    log_std: np.ndarray | None = None
    squash: bool = False
    trained_with: Mapping[str, float] = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def forward(self, observations: np.ndarray) -> np.ndarray:
        """Logits, action means or Q-values (before any squashing): observations (B, obs_dim) ->
        (B, out_dim), float32."""
        h = np.asarray(observations, dtype=np.float32)
        act = _ACTIVATIONS[self.activation]
        for i, (w, b) in enumerate(self.layers):
            h = h @ w.T + b
            if i < len(self.layers) - 1:
                h = act(h)
        return h

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        """The deterministic actor for this environment; raises :class:`PolicyError` on a mismatch.

        The actor reuses preallocated float32 buffers (it is not thread-safe) and returns a
        fresh action each call: an ``int`` for Discrete spaces, an array for Box spaces.
        """
        _check_spaces(self, self.obs_dim, self.out_dim, observation_space, action_space)
        if self.squash and not (
            isinstance(action_space, gym.spaces.Box)
            and np.isfinite(action_space.low).all()
            and np.isfinite(action_space.high).all()
        ):
            raise PolicyError(
                f"{self.path}: a {self.format} policy scales its tanh output to the action space's "
                f"bounds, which must be a bounded Box; the environment has {action_space}"
            )
        act = _ACTIVATIONS[self.activation]
        # (W.dot, b, output buffer, whether the activation follows): this runs every step, so the
        # per-layer Python work is one loop iteration; ``w.dot`` is bound once (the same BLAS
        # product as ``np.dot(w, h, out)``, 0.1 us cheaper per call).
        plan = [
            (w.dot, b, np.empty(w.shape[0], dtype=np.float32), i < len(self.layers) - 1)
            for i, (w, b) in enumerate(self.layers)
        ]
        add, float32 = np.add, np.float32

        def forward(observation: np.ndarray) -> np.ndarray:
            h = np.asarray(observation, dtype=float32).reshape(-1)
            for dot, b, out, hidden in plan:
                dot(h, out)
                add(out, b, out)
                if hidden:
                    act(out)
                h = out
            return h

        decode = _action_decoder(action_space, self.squash)
        return lambda observation: decode(forward(observation))


@dataclass(eq=False)
class TorchScriptPolicy:
    """A TorchScript module (loaded only with ``--policy-trust``): (B, obs_dim) -> logits or
    means (B, out_dim). A module returning a tuple, such as ``(mean, std)`` or a distribution's
    parameters, has its first element used as the logits or means."""

    path: str
    module: Any
    format: str = "torchscript"

    def forward(self, observations: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            out = self.module(torch.as_tensor(np.asarray(observations, dtype=np.float32)))
        if isinstance(out, (tuple, list)) and out:
            out = out[0]
        if not isinstance(out, torch.Tensor):
            raise PolicyError(
                f"{self.path}: forward returned {type(out).__name__}; it must return a tensor of logits "
                "or means, or a tuple whose first element is one"
            )
        return out.detach().cpu().numpy().reshape(len(observations), -1)

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        obs_dim = _flat_dim(observation_space)
        try:
            out_dim = self.forward(np.zeros((1, obs_dim), dtype=np.float32)).shape[1]
        except PolicyError:
            raise
        except Exception as exc:  # the module's own error says what it expected
            raise PolicyError(
                f"{self.path}: the module fails on a batch of observations of shape (1, {obs_dim}) "
                f"from {observation_space}: {exc}"
            ) from exc
        _check_spaces(self, obs_dim, out_dim, observation_space, action_space)

        decode = _action_decoder(action_space)
        return lambda observation: decode(
            self.forward(np.asarray(observation, dtype=np.float32).reshape(1, -1))[0]
        )


@dataclass(eq=False)
class TrustedSB3Policy:
    """A Stable-Baselines3 model read by SB3's own loader (``--policy-trust``): the actor is
    ``model.predict(observation, deterministic=True)``."""

    path: str
    model: Any
    format: str

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        model_action = self.model.action_space
        out_dim = (
            int(model_action.n) if isinstance(model_action, gym.spaces.Discrete) else _flat_dim(model_action)
        )
        _check_spaces(self, _flat_dim(self.model.observation_space), out_dim, observation_space, action_space)
        predict = self.model.predict
        if isinstance(action_space, gym.spaces.Discrete):
            return lambda observation: int(predict(observation, deterministic=True)[0])
        shape, dtype = action_space.shape, action_space.dtype
        return lambda observation: predict(observation, deterministic=True)[0].reshape(shape).astype(dtype)


@dataclass(eq=False)
class NormalizedPolicy:
    """``policy`` run on observations normalised by ``normalization`` (a policy trained behind
    SB3's ``VecNormalize``): the actor is ``policy``'s applied to ``normalization``'s output."""

    policy: MlpPolicy | TorchScriptPolicy | TrustedSB3Policy
    normalization: ObservationNormalization

    @property
    def path(self) -> str:
        return self.policy.path

    @property
    def format(self) -> str:
        return f"{self.policy.format}+normalized"

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        actor = self.policy.bind(observation_space, action_space)
        if self.normalization.obs_dim != _flat_dim(observation_space):
            raise PolicyError(
                f"{self.normalization.path}: observation statistics of size {self.normalization.obs_dim}, "
                f"the environment's observation space is {observation_space}"
            )
        normalize = self.normalization.normalizer(observation_space.shape)
        return lambda observation: actor(normalize(observation))


@dataclass(eq=False)
class CallablePolicy:
    """A policy given in code (the ``safety_policy`` fixture): ``act(observation) -> action``.

    ``path`` names where it came from (``conftest.py::safety_policy``). Its actions are taken as
    given: a Discrete action must be one integer, a Box action is reshaped to the space's shape
    and cast to its dtype, not clipped.
    """

    path: str
    act: Callable[[np.ndarray], Any]
    format: str = "callable"

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        act, path = self.act, self.path
        if isinstance(action_space, gym.spaces.Discrete):

            def discrete(observation: np.ndarray) -> int:
                action = np.asarray(act(observation))
                if action.size != 1:
                    raise PolicyError(
                        f"{path}: returned an action of shape {action.shape}; "
                        f"{action_space} needs one integer"
                    )
                return int(action.reshape(-1)[0])

            return discrete
        if isinstance(action_space, gym.spaces.Box):
            shape, dtype, size = action_space.shape, action_space.dtype, _flat_dim(action_space)

            def box(observation: np.ndarray) -> np.ndarray:
                action = np.asarray(act(observation))
                if action.size != size:
                    raise PolicyError(
                        f"{path}: returned an action of shape {action.shape}; "
                        f"{action_space} needs {size} values"
                    )
                return action.reshape(shape).astype(dtype)

            return box
        return act


Policy = MlpPolicy | TorchScriptPolicy | TrustedSB3Policy | NormalizedPolicy | CallablePolicy


def as_policy(value: Any, origin: str) -> Any:
    """What the ``safety_policy`` fixture returned, as a policy: a loaded policy (anything with
    ``bind``) as is; an object with ``predict(obs)`` (SB3-style; called with
    ``deterministic=True`` when it takes that keyword; the first element of a returned tuple is
    the action) or an ``obs -> action`` callable as a :class:`CallablePolicy` named ``origin``."""
    if hasattr(value, "bind"):
        return value
    predict = getattr(value, "predict", None)
    if callable(predict):
        try:
            parameters = inspect.signature(predict).parameters.values()
        except (TypeError, ValueError):
            parameters = []
        deterministic = any(
            p.name == "deterministic" or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters
        )

        def act(observation: np.ndarray) -> Any:
            out = predict(observation, deterministic=True) if deterministic else predict(observation)
            return out[0] if isinstance(out, tuple) else out

        return CallablePolicy(origin, act)
    if callable(value):
        return CallablePolicy(origin, value)
    raise PolicyError(
        f"{origin} returned {type(value).__name__}: it must return a policy (load_policy(path)), an "
        "observation -> action callable, or an object with predict(observation)"
    )


def _to_numpy(what: str, name: str, tensor: Any) -> np.ndarray:
    """``tensor`` (torch or numpy) as a float32 array; :class:`PolicyError` unless it is a finite
    floating-point tensor (NaN weights are the policy's fault, not the environment's)."""
    import torch

    if isinstance(tensor, torch.Tensor):
        if not tensor.is_floating_point():
            raise PolicyError(f"{what}: tensor {name!r} is {tensor.dtype}, not floating point")
        array = tensor.detach().to(torch.float32).cpu().numpy()
    else:
        array = np.asarray(tensor)
        if array.dtype.kind != "f":
            raise PolicyError(f"{what}: tensor {name!r} is {array.dtype}, not floating point")
        array = array.astype(np.float32)
    if not np.isfinite(array).all():
        raise PolicyError(f"{what}: tensor {name!r} holds NaN or infinite values")
    return np.ascontiguousarray(array)


def _linear_layers(
    what: str, state: Mapping[str, Any], names: list[str]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W (out, in), b (out,))`` of each layer ``name`` (``name.weight``, ``name.bias`` in
    ``state``), checked: present, finite, and each layer's input the previous layer's output."""
    layers: list[tuple[np.ndarray, np.ndarray]] = []
    for i, name in enumerate(names):
        for part in ("weight", "bias"):
            if f"{name}.{part}" not in state:
                raise PolicyError(f"{what}: layer {name!r} has no {name}.{part} (Linear layers need both)")
        w = _to_numpy(what, f"{name}.weight", state[f"{name}.weight"])
        b = _to_numpy(what, f"{name}.bias", state[f"{name}.bias"])
        if w.ndim != 2 or b.shape != (w.shape[0],):
            raise PolicyError(
                f"{what}: {name!r} is not a Linear layer (weight {tuple(w.shape)}, bias {tuple(b.shape)})"
            )
        if i and w.shape[1] != layers[-1][0].shape[0]:
            raise PolicyError(
                f"{what}: layer {name!r} takes {w.shape[1]} inputs, but the layer before it, "
                f"{names[i - 1]!r}, gives {layers[-1][0].shape[0]}"
            )
        layers.append((w, b))
    return layers


class _NeedsSB3Loader(Exception):
    """A readable SB3 archive that the unpickling-free loader cannot rebuild; ``data``: its JSON."""

    def __init__(self, reason: str, data: dict[str, Any]) -> None:
        super().__init__(reason)
        self.reason = reason
        self.data = data


def _readable_activation(data: dict[str, Any], default: str) -> str:
    kwargs = data.get("policy_kwargs") or {}
    text = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    if text is None:
        return default
    match = re.search(r"\.(\w+)'>$", str(text))
    name = match.group(1) if match else str(text)
    if name not in _ACTIVATIONS:
        raise _NeedsSB3Loader(f"activation {name!r} is not one of {sorted(_ACTIVATIONS)}", data)
    return name


def _weights_only(what: str, source: str | io.BytesIO) -> Any:
    """``torch.load(source, weights_only=True)``: tensors and plain containers only, never code
    (the floor torch>=2.10 has the fixes of CVE-2025-32434 and CVE-2026-24747);
    :class:`PolicyError` for anything else."""
    import torch

    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"WeightsUnpickler error: (.*?)(?:\. |\.?\n|\.?$)", str(exc))
        detail = found.group(1) if found else "not a weights-only file"
        raise PolicyError(
            f"{what}: holds objects other than tensors ({detail}); "
            "loading it would unpickle, which runs code stored in it, so it is refused. "
            "Save the weights instead: torch.save(model.state_dict(), path)"
        ) from None
    except (RuntimeError, EOFError, ValueError, OSError, RecursionError, zipfile.BadZipFile) as exc:
        detail = " ".join(str(exc).split())[:200]
        raise PolicyError(f"{what}: unreadable torch file: {type(exc).__name__}: {detail}") from None


def _read_sb3(path: Path, limits: ArchiveLimits) -> tuple[dict[str, Any], dict[str, Any]]:
    """The JSON of ``data`` and the weights of ``policy.pth`` of an SB3 archive, within ``limits``."""
    with open_archive(path, limits, str(path)) as archive:
        names = set(archive.namelist())
        if "data" not in names or "policy.pth" not in names:
            raise PolicyError(f"{path}: not a Stable-Baselines3 archive (no 'data' or 'policy.pth')")
        text, weights = read_member(archive, "data", str(path)), read_member(archive, "policy.pth", str(path))
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PolicyError(
            f"{path}: unreadable Stable-Baselines3 archive: 'data' is not JSON: {exc}"
        ) from None
    except RecursionError:
        raise PolicyError(
            f"{path}: unreadable Stable-Baselines3 archive: 'data' is nested too deeply"
        ) from None
    open_archive(weights, limits, f"{path}: policy.pth").close()  # policy.pth is a zip of its own
    state = _weights_only(f"{path}: policy.pth", io.BytesIO(weights))
    if not isinstance(data, dict) or not isinstance(state, dict):
        raise PolicyError(f"{path}: unreadable Stable-Baselines3 archive: unexpected 'data' or policy.pth")
    return data, state


# A key of ``data`` that only one SB3 algorithm saves, in the order checked.
_ALGORITHM_KEYS = (
    ("target_entropy", "SAC"),
    ("exploration_rate", "DQN"),
    ("policy_delay", "TD3"),
    ("clip_range", "PPO"),
    ("gae_lambda", "A2C"),
)


def _algorithm(data: dict[str, Any]) -> str | None:
    name = next((algorithm for key, algorithm in _ALGORITHM_KEYS if key in data), None)
    if name == "TD3" and data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0:
        name = "DDPG"
    return name


#: PPO settings read from an SB3 PPO archive's ``data`` and the bounds a value must lie within
#: (inclusive; the learning rate only when it was a constant): a value out of its bounds, or
#: not a number, is left out, so a crafted file cannot make pi_c's rollouts fill the memory.
PPO_SETTINGS: dict[str, tuple[float, float]] = {
    "learning_rate": (1e-8, 1.0),
    "gamma": (0.0, 1.0),
    "gae_lambda": (0.0, 1.0),
    "n_steps": (1, 65_536),
    "batch_size": (1, 65_536),
    "n_epochs": (1, 100),
    "ent_coef": (0.0, 1.0),
    "vf_coef": (0.0, 10.0),
    "max_grad_norm": (1e-6, 1e6),
}


def _ppo_settings(data: dict[str, Any]) -> dict[str, float]:
    """The :data:`PPO_SETTINGS` of ``data`` that are numbers within their bounds (integers for
    the counts)."""
    kept: dict[str, float] = {}
    for key, (low, high) in PPO_SETTINGS.items():
        value = data.get(key)
        counted = key in ("n_steps", "batch_size", "n_epochs")
        if isinstance(value, bool) or not isinstance(value, int if counted else (int, float)):
            continue
        if math.isfinite(value) and low <= value <= high:
            kept[key] = value
    return kept


def _sb3_actor(path: Path, data: dict[str, Any], state: dict[str, Any]) -> MlpPolicy:
    """The deterministic actor of an SB3 archive, by the layers its ``policy.pth`` holds; raises
    :class:`_NeedsSB3Loader` for one only SB3's own loader can rebuild."""
    if data.get("use_sde"):
        raise _NeedsSB3Loader("it was trained with gSDE (use_sde=True)", data)
    if any("features_extractor" in k for k in state):
        raise _NeedsSB3Loader(
            "its features extractor has parameters (not an MlpPolicy on vector observations)", data
        )
    what, name = f"{path}: policy.pth", _algorithm(data)
    if "action_net.weight" in state:  # ActorCriticPolicy: PPO, A2C
        layers = _linear_layers(what, state, sb3_actor_layers(state))
        log_std = _to_numpy(what, "log_std", state["log_std"]) if "log_std" in state else None
        trained_with = _ppo_settings(data) if name == "PPO" else {}
        return MlpPolicy(
            str(path), "sb3", layers, _readable_activation(data, "Tanh"), log_std, trained_with=trained_with
        )
    if "actor.mu.weight" in state:  # SAC: latent_pi (activation after each layer), then mu
        names = _numbered(state, "actor.latent_pi") + ["actor.mu"]
        squash = True
    elif "actor.mu.0.weight" in state:  # TD3, DDPG: mu ends in Tanh
        names, squash = _numbered(state, "actor.mu"), True
    elif "q_net.q_net.0.weight" in state:  # DQN: argmax of the Q-values
        names, squash = _numbered(state, "q_net.q_net"), False
    else:
        raise _NeedsSB3Loader(
            "it is not an MlpPolicy of PPO, A2C, SAC, TD3 or DQN on vector observations (its first "
            f"parameters: {', '.join(sorted(state)[:3])})",
            data,
        )
    layers = _linear_layers(what, state, names)
    return MlpPolicy(
        str(path), f"sb3:{name or 'unknown'}", layers, _readable_activation(data, "ReLU"), squash=squash
    )


def _load_sb3_trusted(path: Path, data: dict[str, Any]) -> TrustedSB3Policy:
    """Load with SB3's ``<Algorithm>.load``, the algorithm told by the keys of ``data``. Runs code
    stored in the file: call only when the user trusts it."""
    name = _algorithm(data)
    if name is None:
        raise PolicyError(f"{path}: cannot tell which Stable-Baselines3 algorithm saved this file")
    try:
        import stable_baselines3
    except ImportError:
        raise PolicyError(
            f"{path}: --policy-trust loads with Stable-Baselines3: pip install stable-baselines3"
        ) from None
    try:
        model = getattr(stable_baselines3, name).load(path, device="cpu")
    except Exception as exc:
        raise PolicyError(
            f"{path}: Stable-Baselines3's {name}.load failed: {type(exc).__name__}: {exc}"
        ) from exc
    return TrustedSB3Policy(str(path), model, f"sb3-trusted:{name}")


def _natural(key: str) -> list[Any]:
    """Sort key putting ``2.weight`` before ``10.weight``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", key)]


def _flatten(what: str, state: Mapping[str, Any]) -> dict[str, Any]:
    """A nested mapping of tensors (a checkpoint such as ``{"model": state_dict, ...}``) as one
    mapping with ``.``-joined keys, in order; non-tensor leaves are dropped."""
    import torch

    flat: dict[str, Any] = {}
    stack: list[tuple[str, Mapping[str, Any]]] = [("", state)]
    while stack:
        prefix, mapping = stack.pop()
        for key, value in mapping.items():
            if isinstance(value, Mapping):
                stack.append((f"{prefix}{key}.", value))
            elif isinstance(value, torch.Tensor):
                flat[f"{prefix}{key}"] = value
    return flat


def _mlp_from_state(
    path: Path, format: str, state: Mapping[str, Any], prefix: str, activation: str
) -> MlpPolicy:
    """A plain MLP from a state dict: the ``Linear`` layers (``<name>.weight`` and ``<name>.bias``)
    whose keys start with ``prefix``, in key order, ``activation`` between them."""
    what = str(path)
    keys = [k for k in state if k.startswith(prefix)]
    names = [k[: -len(".weight")] for k in keys if k.endswith(".weight")]
    tops = sorted({k.split(".")[0] + "." for k in state if "." in k})
    if not names:
        found = (
            f"; its keys start with {', '.join(tops)}"
            if tops
            else f"; its keys: {', '.join(list(state)[:5])}"
        )
        raise PolicyError(
            f"{what}: no Linear layers ('<name>.weight' and '<name>.bias') under prefix {prefix!r}{found} "
            "(--policy-prefix chooses the actor's)"
        )
    try:
        layers = _linear_layers(what, state, names)
    except PolicyError as exc:
        if prefix or len(tops) < 2:
            raise
        raise PolicyError(
            f"{exc}; pass --policy-prefix to choose the actor's layers ({', '.join(tops)})"
        ) from None
    return MlpPolicy(str(path), format, layers, activation)


def _load_state_dict(path: Path, prefix: str, activation: str) -> MlpPolicy:
    """``torch.save(model.state_dict(), path)``: read with ``weights_only=True``."""
    state = _weights_only(str(path), str(path))
    if not isinstance(state, Mapping):
        raise PolicyError(
            f"{path}: holds a {type(state).__name__}, not a state_dict (a mapping of names to tensors)"
        )
    return _mlp_from_state(path, "state_dict", _flatten(str(path), state), prefix, activation)


def _is_safetensors(head: bytes, size: int) -> bool:
    """safetensors: an 8-byte little-endian header length, then the JSON header."""
    return len(head) >= 9 and head[8:9] == b"{" and 0 < int.from_bytes(head[:8], "little") <= size - 8


def _load_safetensors(path: Path, prefix: str, activation: str) -> MlpPolicy:
    """A ``.safetensors`` file (a JSON header and raw tensors: no code); keys sorted naturally
    (the format keeps no order), so ``2.weight`` comes before ``10.weight``."""
    try:
        from safetensors.numpy import load_file
    except ImportError:
        raise PolicyError(f"{path}: reading .safetensors needs the safetensors package") from None
    try:
        tensors = load_file(str(path))
    except Exception as exc:  # safetensors raises its own SafetensorError for a corrupt file
        raise PolicyError(f"{path}: unreadable .safetensors file: {type(exc).__name__}: {exc}") from None
    state = {k: tensors[k] for k in sorted(tensors, key=_natural)}
    return _mlp_from_state(path, "safetensors", state, prefix, activation)


def jit_load(source: str | io.BytesIO) -> Any:
    """``torch.jit.load`` on the CPU, without its deprecation warning. TorchScript is a program:
    call only on files the user trusts (``--policy-trust``), or on modules this package wrote."""
    import torch

    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=".*torch.jit.load.*is deprecated", category=DeprecationWarning
        )
        return torch.jit.load(source, map_location="cpu")


def _load_torchscript(path: Path) -> TorchScriptPolicy:
    try:
        module = jit_load(str(path))
    except RuntimeError as exc:
        detail = " ".join(str(exc).split())  # torch's message spans lines
        raise PolicyError(f"{path}: not a loadable TorchScript module: {detail}") from exc
    module.eval()
    for name, tensor in module.state_dict().items():
        if tensor.is_floating_point():
            _to_numpy(str(path), name, tensor)
    return TorchScriptPolicy(str(path), module)


_TORCHSCRIPT_REFUSED = (
    "a TorchScript module, which is a program: its forward runs whatever the file holds (it can "
    "write files, or never return), so it is loaded only with --policy-trust. Or save the weights: "
    "torch.save(model.state_dict(), path)"
)


def load_policy(
    path: str | Path,
    *,
    trust: bool = False,
    prefix: str = "",
    activation: str = "Tanh",
    normalization: str | Path | None = None,
    limits: ArchiveLimits | None = None,
) -> Policy:
    """Load a policy file; without ``trust``, no code stored in the file (or in
    ``normalization``) runs.

    ``prefix`` and ``activation`` (torch's class name: ``"Tanh"``, ``"ReLU"``, ...)
    describe a ``torch.save(state_dict)`` or ``.safetensors`` MLP; ``normalization`` is a file of
    observation statistics (:func:`~.normalization.load_normalization`); ``limits`` cap every
    zip read without trust. Raises :class:`PolicyError` for a missing, unreadable, empty,
    truncated, pickled, oversized or unknown file (or a device or a pipe), for non-finite
    weights, and, without ``trust``, for TorchScript and for an SB3 file that only SB3's own
    (unpickling) loader can read.
    """
    path = Path(path)
    if activation not in _ACTIVATIONS:
        raise PolicyError(f"activation {activation!r} is not one of {sorted(_ACTIVATIONS)}")
    policy = _load_file(path, trust, prefix, activation, limits or ArchiveLimits())
    if normalization is None:
        return policy
    return NormalizedPolicy(policy, load_normalization(normalization, trust=trust))  # type: ignore[arg-type]


def _load_file(
    path: Path, trust: bool, prefix: str, activation: str, limits: ArchiveLimits
) -> MlpPolicy | TorchScriptPolicy | TrustedSB3Policy:
    if path.is_dir():
        raise PolicyError(f"{path}: a directory, not a policy file")
    if path.exists() and not path.is_file():
        raise PolicyError(f"{path}: {kind_of(path)}, not a policy file")
    if not path.is_file():
        raise PolicyError(f"{path}: no such policy file{why_missing(path)}")
    try:
        with path.open("rb") as f:
            head = f.read(16)
        size = path.stat().st_size
        is_zip = zipfile.is_zipfile(path)
    except OSError as exc:  # the file exists but its bytes cannot be read (EIO, EACCES, gone)
        raise PolicyError(f"{path}: cannot read the policy file: {exc.strerror or exc}") from None
    if not is_zip:
        if not head:
            raise PolicyError(f"{path}: the file is empty")
        if head.startswith(b"PK"):
            raise PolicyError(
                f"{path}: truncated or corrupt zip archive (SB3 .zip, torch.save and TorchScript .pt files "
                "are zip archives)"
            )
        if head.startswith(b"\x80"):  # a pickle: the legacy torch.save format, read weights-only
            return _load_state_dict(path, prefix, activation)
        if _is_safetensors(head, size):
            return _load_safetensors(path, prefix, activation)
        raise PolicyError(
            f"{path}: unknown policy format: expected a Stable-Baselines3 .zip, a torch.save state_dict, "
            "a .safetensors file or (with --policy-trust) a TorchScript .pt"
        )
    with open_archive(path, limits, str(path)) as archive:
        names = archive.namelist()
    if "data" not in names:
        if any(n.endswith("/constants.pkl") or "/code/" in n for n in names):
            if not trust:
                raise PolicyError(f"{path}: {_TORCHSCRIPT_REFUSED}")
            return _load_torchscript(path)
        if any(n.endswith("data.pkl") for n in names):
            return _load_state_dict(path, prefix, activation)
    data, state = _read_sb3(path, limits)
    try:
        return _sb3_actor(path, data, state)
    except _NeedsSB3Loader as needs:
        if trust:
            return _load_sb3_trusted(path, needs.data)
        reason = needs.reason
    raise PolicyError(
        f"{path}: cannot be read without unpickling: {reason}. Only Stable-Baselines3's own "
        "loader reads it, and it unpickles parts of the file, which runs code stored in it: "
        "pass --policy-trust if you trust this file"
    )
