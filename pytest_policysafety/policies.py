"""Load trained policies and run them deterministically, without running code from the file.

Two formats:

* Stable-Baselines3 ``.zip`` (PPO, A2C; ``MlpPolicy`` on vector observations, discrete or
  continuous actions). Read without unpickling anything: the weights come from ``policy.pth``
  via ``torch.load(weights_only=True)`` and the activation from the readable part of ``data``.
  The network runs as a numpy forward pass, which costs less per step than the simulators.
  Any other SB3 file (SAC, TD3, DQN, custom or non-MLP policies) needs SB3's own loader, which
  unpickles parts of ``data`` and so runs code stored in the file: only with ``trust=True``
  (``--policy-trust``).
* TorchScript ``.pt``: ``forward`` maps a batch of observations ``(B, obs_dim)`` to logits
  (discrete actions) or action means (continuous); an optional ``log_std`` parameter is kept for
  refinement. Deterministic actions are ``argmax`` of the logits, or the means clipped to the
  action space. TorchScript's loader reads no pickled Python objects; pickled torch files
  (``torch.save(model)``) are refused.
"""

from __future__ import annotations

import io
import json
import pickle
import re
import warnings
import zipfile
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .errors import PolicyError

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


def _action_decoder(space: gym.Space) -> Callable[[np.ndarray], Any]:
    """Network output (out_dim,) -> deterministic action: argmax (an ``int``) for Discrete
    spaces, the means clipped to the bounds (a new array) for Box spaces."""
    if isinstance(space, gym.spaces.Discrete):
        start = int(space.start)
        return lambda out: int(out.argmax()) + start
    low, high, shape, dtype = space.low, space.high, space.shape, space.dtype
    return lambda out: np.clip(out.reshape(shape), low, high).astype(dtype)


def sb3_actor_layers(state: Mapping[str, Any]) -> list[str]:
    """Names of the actor's linear layers in an SB3 ``ActorCriticPolicy`` state dict, input first:
    ``mlp_extractor.policy_net.<i>`` for each hidden layer, then ``action_net``."""
    hidden = sorted(
        int(m.group(1)) for k in state if (m := re.fullmatch(r"mlp_extractor\.policy_net\.(\d+)\.weight", k))
    )
    return [f"mlp_extractor.policy_net.{i}" for i in hidden] + ["action_net"]


def _check_spaces(
    policy: Policy, obs_dim: int, out_dim: int, observation_space: gym.Space, action_space: gym.Space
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
    """

    path: str
    format: str
    layers: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    log_std: np.ndarray | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def forward(self, observations: np.ndarray) -> np.ndarray:
        """Logits or action means: observations (B, obs_dim) -> (B, out_dim), float32."""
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

        decode = _action_decoder(action_space)
        return lambda observation: decode(forward(observation))


@dataclass(eq=False)
class TorchScriptPolicy:
    """A TorchScript module: (B, obs_dim) -> logits or means (B, out_dim)."""

    path: str
    module: Any
    format: str = "torchscript"

    def forward(self, observations: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            out = self.module(torch.as_tensor(np.asarray(observations, dtype=np.float32)))
        return out.detach().cpu().numpy().reshape(len(observations), -1)

    def bind(self, observation_space: gym.Space, action_space: gym.Space) -> Actor:
        obs_dim = _flat_dim(observation_space)
        try:
            out_dim = self.forward(np.zeros((1, obs_dim), dtype=np.float32)).shape[1]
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


Policy = MlpPolicy | TorchScriptPolicy | TrustedSB3Policy


class _NeedsSB3Loader(Exception):
    """A readable SB3 archive that the unpickling-free loader cannot rebuild; ``data``: its JSON."""

    def __init__(self, reason: str, data: dict[str, Any]) -> None:
        super().__init__(reason)
        self.reason = reason
        self.data = data


def _readable_activation(data: dict[str, Any]) -> str:
    kwargs = data.get("policy_kwargs") or {}
    text = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    if text is None:
        return "Tanh"  # ActorCriticPolicy's default
    match = re.search(r"\.(\w+)'>$", str(text))
    name = match.group(1) if match else str(text)
    if name not in _ACTIVATIONS:
        raise _NeedsSB3Loader(f"activation {name!r} is not one of {sorted(_ACTIVATIONS)}", data)
    return name


def _load_sb3(path: Path) -> MlpPolicy:
    """The actor of an SB3 archive, from ``policy.pth`` (weights only) and the JSON of ``data``;
    raises :class:`_NeedsSB3Loader` for a readable archive it cannot rebuild."""
    import torch

    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if "data" not in names or "policy.pth" not in names:
                raise PolicyError(f"{path}: not a Stable-Baselines3 archive (no 'data' or 'policy.pth')")
            data = json.loads(archive.read("data"))
            weights = archive.read("policy.pth")
    except (zipfile.BadZipFile, zlib.error, EOFError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PolicyError(f"{path}: unreadable Stable-Baselines3 archive: {exc}") from exc
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # SB3's own loader reads policy.pth with weights_only=True too: trust would not help.
        detail = re.search(r"WeightsUnpickler error: ([^.]*)", str(exc))
        raise PolicyError(
            f"{path}: policy.pth holds objects other than tensors, which would run code when "
            f"loaded, so it is refused ({detail.group(1) if detail else 'not a weights-only file'})"
        ) from exc
    except (RuntimeError, EOFError) as exc:
        raise PolicyError(f"{path}: unreadable Stable-Baselines3 archive: policy.pth: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(state, dict):
        raise PolicyError(f"{path}: unreadable Stable-Baselines3 archive: unexpected 'data' or policy.pth")
    if data.get("use_sde"):
        raise _NeedsSB3Loader("it was trained with gSDE (use_sde=True)", data)
    extractor = [k for k in state if "features_extractor" in k]
    if extractor or "action_net.weight" not in state:
        raise _NeedsSB3Loader(
            "it is not an actor-critic MlpPolicy (PPO, A2C) on vector observations (its first "
            f"parameters: {', '.join(sorted(state)[:3])})",
            data,
        )
    to_np = lambda t: t.detach().cpu().numpy().astype(np.float32)  # noqa: E731
    layers = [
        (to_np(state[f"{name}.weight"]), to_np(state[f"{name}.bias"])) for name in sb3_actor_layers(state)
    ]
    log_std = to_np(state["log_std"]) if "log_std" in state else None
    return MlpPolicy(str(path), "sb3", layers, _readable_activation(data), log_std)


# A key of ``data`` that only one SB3 algorithm saves, in the order checked.
_ALGORITHM_KEYS = (
    ("target_entropy", "SAC"),
    ("exploration_rate", "DQN"),
    ("policy_delay", "TD3"),
    ("clip_range", "PPO"),
    ("gae_lambda", "A2C"),
)


def _load_sb3_trusted(path: Path, data: dict[str, Any]) -> TrustedSB3Policy:
    """Load with SB3's ``<Algorithm>.load``, the algorithm told by the keys of ``data``. Runs code
    stored in the file: call only when the user trusts it."""
    name = next((algorithm for key, algorithm in _ALGORITHM_KEYS if key in data), None)
    if name == "TD3" and data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0:
        name = "DDPG"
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


def jit_load(source: str | io.BytesIO) -> Any:
    """``torch.jit.load`` on the CPU, without its deprecation warning: TorchScript is one of the
    contract's policy formats, and loading it runs no pickled Python code."""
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
    return TorchScriptPolicy(str(path), module)


_PICKLED_TORCH = (
    "loading it would unpickle, which runs code stored in it, so it is refused. "
    "Save the policy as TorchScript: torch.jit.script(model).save(path)"
)


def load_policy(path: str | Path, *, trust: bool = False) -> Policy:
    """Load a policy file; without ``trust``, no code stored in the file runs.

    Raises :class:`PolicyError` for a missing, empty, truncated, pickled or unknown file, and,
    without ``trust``, for an SB3 file that only SB3's own (unpickling) loader can read.
    """
    path = Path(path)
    if not path.is_file():
        raise PolicyError(f"{path}: no such policy file")
    if not zipfile.is_zipfile(path):
        with path.open("rb") as f:
            head = f.read(4)
        if not head:
            problem = "the file is empty"
        elif head.startswith(b"PK"):
            problem = "truncated or corrupt zip archive (SB3 .zip and TorchScript .pt files are zip archives)"
        elif head.startswith(b"\x80"):
            problem = f"a pickle file (legacy torch.save format); {_PICKLED_TORCH}"
        else:
            problem = "unknown policy format: expected a Stable-Baselines3 .zip or a TorchScript .pt"
        raise PolicyError(f"{path}: {problem}")
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except zipfile.BadZipFile as exc:
        raise PolicyError(f"{path}: corrupt zip archive: {exc}") from exc
    if "data" not in names:
        if any(n.endswith("/constants.pkl") or "/code/" in n for n in names):
            return _load_torchscript(path)
        if any(n.endswith("data.pkl") for n in names):
            raise PolicyError(f"{path}: a pickled torch file (torch.save); {_PICKLED_TORCH}")
    try:
        return _load_sb3(path)
    except _NeedsSB3Loader as exc:
        needs = exc
    if trust:
        return _load_sb3_trusted(path, needs.data)
    raise PolicyError(
        f"{path}: cannot be read without unpickling: {needs.reason}. Only Stable-Baselines3's own "
        "loader reads it, and it unpickles parts of the file, which runs code stored in it: "
        "pass --policy-trust if you trust this file"
    )
