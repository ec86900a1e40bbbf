"""A loaded policy as a trainable torch module, and saving it back in its input format."""

from __future__ import annotations

import dataclasses
import io
import os
import stat
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ..files import write_atomic
from ..policies import MlpPolicy, Policy, TorchScriptPolicy, jit_load, sb3_actor_layers

_TORCH_ACTIVATIONS = {
    "Tanh": nn.Tanh,
    "ReLU": nn.ReLU,
    "ELU": nn.ELU,
    "LeakyReLU": nn.LeakyReLU,
    "Sigmoid": nn.Sigmoid,
    "Identity": nn.Identity,
}
#: log std of the Gaussian used for a continuous TorchScript policy without a ``log_std``.
DEFAULT_LOG_STD = 0.0


class PolicyNetwork(nn.Module):
    """pi_theta(a | s): logits (Categorical) or means with a state-independent std (Gaussian).

    ``forward``: observations (B, obs_dim) -> logits or means (B, out_dim). The std is not
    trained by refinement (only the means move), so deterministic behaviour is what changes.
    """

    def __init__(self, body: nn.Module, discrete: bool, log_std: torch.Tensor | None) -> None:
        super().__init__()
        self.body = body
        self.discrete = discrete
        self.register_buffer("log_std", log_std if log_std is not None else torch.zeros(0))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.body(observations)

    def distribution(self, observations: torch.Tensor) -> torch.distributions.Distribution:
        out = self(observations)
        if self.discrete:
            return torch.distributions.Categorical(logits=out)
        std = torch.exp(self.log_std).expand_as(out)
        return torch.distributions.Independent(torch.distributions.Normal(out, std), 1)

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a | s): observations (B, obs_dim), actions (B,) or (B, act_dim) -> (B,)."""
        return self.distribution(observations).log_prob(actions)

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic network outputs (B, out_dim) as numpy, for argmax or clipping."""
        with torch.no_grad():
            return self(torch.as_tensor(np.asarray(observations, dtype=np.float32))).numpy()


def to_network(policy: Policy, action_space: gym.Space) -> PolicyNetwork:
    """A trainable copy of ``policy`` (its weights are not shared)."""
    discrete = isinstance(action_space, gym.spaces.Discrete)
    if isinstance(policy, MlpPolicy):
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(policy.layers):
            linear = nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                linear.weight.copy_(torch.from_numpy(w))
                linear.bias.copy_(torch.from_numpy(b))
            layers.append(linear)
            if i < len(policy.layers) - 1:
                layers.append(_TORCH_ACTIVATIONS[policy.activation]())
        log_std = (
            None
            if discrete
            else torch.from_numpy(
                policy.log_std
                if policy.log_std is not None
                else np.full(policy.out_dim, DEFAULT_LOG_STD, dtype=np.float32)
            )
        )
        return PolicyNetwork(nn.Sequential(*layers), discrete, log_std)
    module = jit_load(io.BytesIO(_torchscript_bytes(policy)))
    log_std = None
    if not discrete:
        named = dict(module.named_parameters())
        log_std = (
            named["log_std"].detach().clone()
            if "log_std" in named
            else torch.full((int(np.prod(action_space.shape)),), DEFAULT_LOG_STD)
        )
    return PolicyNetwork(module, discrete, log_std)


def _torchscript_bytes(policy: TorchScriptPolicy) -> bytes:
    buffer = io.BytesIO()
    torch.jit.save(policy.module, buffer)
    return buffer.getvalue()


def export(network: PolicyNetwork, original: Policy) -> Policy:
    """The refined policy as the same kind of object as ``original`` (not yet saved)."""
    if isinstance(original, MlpPolicy):
        linears = [m for m in network.body if isinstance(m, nn.Linear)]
        layers = [
            (
                m.weight.detach().numpy().astype(np.float32).copy(),
                m.bias.detach().numpy().astype(np.float32).copy(),
            )
            for m in linears
        ]
        return dataclasses.replace(original, layers=layers)
    return TorchScriptPolicy(original.path, network.body)


def save(policy: Policy, original_path: str | Path, out: str | Path) -> Path:
    """Write ``policy`` to ``out`` atomically, in the format of the file it was loaded from.

    SB3 archives keep every member of the original except the policy weights, so SB3's own
    ``PPO.load`` and ``load_policy`` both read the result. ``out`` must differ from the input, and
    gets the input's permission bits.
    """
    original_path, out = Path(original_path), Path(out)
    if os.path.realpath(out) == os.path.realpath(original_path):  # no RuntimeError on a link loop
        raise ValueError(f"refusing to overwrite the input policy {original_path}")
    mode = stat.S_IMODE(original_path.stat().st_mode)
    if isinstance(policy, TorchScriptPolicy):
        write_atomic(out, _torchscript_bytes(policy), mode)
        return out
    with zipfile.ZipFile(original_path) as archive:
        members = {info: archive.read(info.filename) for info in archive.infolist()}
        state = torch.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    names = sb3_actor_layers(state)
    for name, (w, b) in zip(names, policy.layers, strict=True):
        state[f"{name}.weight"] = torch.from_numpy(w.copy())
        state[f"{name}.bias"] = torch.from_numpy(b.copy())
    weights = io.BytesIO()
    torch.save(state, weights)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for info, data in members.items():
            archive.writestr(info, weights.getvalue() if info.filename == "policy.pth" else data)
    write_atomic(out, buffer.getvalue(), mode)
    return out
