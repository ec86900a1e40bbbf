"""The correction step: pi_old moves towards pi_c by the PPO clipped objective (equation 5).

With ``r(theta) = pi_theta(a | s) / pi_c(a | s)`` for states ``s`` of pi_c's corrected trajectories
and actions ``a ~ pi_c(. | s)``, and the advantage fixed to 1, the objective is::

    L_clip(theta) = E[min(r, clip(r, 1 - eps, 1 + eps))]

Its gradient raises pi_theta(a | s) towards pi_c's action and vanishes once ``r > 1 + eps``: each
sample can pull pi_theta only so far. theta starts at pi_old. Proximity to pi_old is kept by a
retention term on pi_old's own states ``S_old``, weighted by ``lambda``::

    maximise  L_clip(theta) - lambda * E_{s in S_old}[ KL(pi_old(. | s) || pi_theta(. | s)) ]

(for Gaussian policies with pi_old's fixed std ``sigma`` the KL is
``sum_j (mu_old_j - mu_theta_j)^2 / (2 sigma_j^2)``). Each minibatch estimates the expectation on
``batch_size`` states of ``S_old`` drawn afresh: the whole set (5,000 states) per minibatch made
the retention term three quarters of the correction's time (``benchmarks/correction_cost.py``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .network import PolicyNetwork
from .settings import CORRECTION_LEARNING_RATES, RefineSettings


def clipped_objective(log_prob: torch.Tensor, log_prob_reference: torch.Tensor, clip: float) -> torch.Tensor:
    """``mean(min(r, clip(r, 1 - clip, 1 + clip)))`` with ``r = exp(log_prob - log_prob_reference)``
    and advantage 1: log_prob (N,), log_prob_reference (N,) -> scalar."""
    ratio = torch.exp(log_prob - log_prob_reference)
    return torch.minimum(ratio, torch.clamp(ratio, 1.0 - clip, 1.0 + clip)).mean()


def retention_kl(network: PolicyNetwork, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Mean KL(pi_old || pi_theta) over ``states`` (M, obs_dim); ``reference``: pi_old's outputs."""
    out = network(states)
    if network.discrete:
        old = torch.log_softmax(reference, dim=-1)
        return (old.exp() * (old - torch.log_softmax(out, dim=-1))).sum(-1).mean()
    variance = torch.exp(2.0 * network.log_std)
    return ((out - reference) ** 2 / (2.0 * variance)).sum(-1).mean()


def reference_samples(
    subpolicy: torch.distributions.Distribution, old: PolicyNetwork, samples: int
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``samples`` draws of (actions (B,) or (B, act_dim), their log-probability (B,)) from the
    ratio's reference at B states, given pi_c's distribution there (``subpolicy``).

    Discrete actions: pi_c itself. Continuous: pi_c's means with the std of pi_old's network
    ``old``, the std the correction's pi_theta keeps (only its means move). Both sides of the
    ratio then share one std: the ratio is exactly 1 where pi_theta's mean is pi_c's, and the clip
    bounds how far each sample pulls the mean, whatever std PPO trained pi_c to.
    """
    if old.discrete:
        reference = subpolicy
    else:
        mean = subpolicy.mean
        std = torch.exp(old.log_std).expand_as(mean)
        reference = torch.distributions.Independent(torch.distributions.Normal(mean, std), 1)
    draws = []
    for _ in range(samples):
        action = reference.sample()
        draws.append((action, reference.log_prob(action)))
    return draws


@dataclass(frozen=True)
class CorrectionData:
    """States (N, obs_dim), actions of pi_c (N,) or (N, act_dim) and their log pi_c (N,)."""

    states: np.ndarray
    actions: np.ndarray
    log_prob: np.ndarray


def correct(
    network: PolicyNetwork,
    data: CorrectionData,
    retention_states: np.ndarray,
    *,
    clip: float = 0.2,
    learning_rate: float = CORRECTION_LEARNING_RATES["windows"],
    epochs: int = 30,
    batch_size: int = 256,
    retention: float = 1.0,
    seed: int = 0,
    failing: Callable[[PolicyNetwork], int] | None = None,
    patience: int = RefineSettings.patience,
) -> dict[str, Any]:
    """Update ``network`` (starting at pi_old) in place; returns the final objective values,
    ``epochs`` (passes run) and, with ``failing``, ``best_epoch`` and ``failing`` (per pass).

    At most ``epochs`` passes over ``data`` in minibatches of ``batch_size``; each minibatch's
    retention term is the mean KL over ``batch_size`` retention states drawn without replacement
    (all of them when there are fewer). ``failing``, asked after each pass, counts the corrected
    failures pi_theta still fails (the refinement replays them): the correction ends at the
    first pass with none, or after ``patience`` passes in a row without a new lowest count, and
    ``network`` is left at the earliest pass with the lowest count (the fewest updates from pi_old
    among the best), not the last. Without ``failing`` every pass runs and the last is kept.
    Deterministic for a given ``seed`` (and ``failing``).
    """
    generator = torch.Generator().manual_seed(seed)
    states = torch.as_tensor(data.states, dtype=torch.float32)
    actions = torch.as_tensor(data.actions)
    reference_log_prob = torch.as_tensor(data.log_prob, dtype=torch.float32)
    kept = torch.as_tensor(retention_states, dtype=torch.float32)
    with torch.no_grad():
        kept_reference = network(kept)
    optimiser = torch.optim.Adam(network.parameters(), lr=learning_rate)
    n, m = states.shape[0], kept.shape[0]
    objective = kl = torch.tensor(0.0)
    done = 0
    counts: list[int] = []
    best: tuple[int, int, dict[str, torch.Tensor]] | None = None  # (count, pass, weights)
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        for i in range(0, n, batch_size):
            batch = order[i : i + batch_size]
            objective = clipped_objective(
                network.log_prob(states[batch], actions[batch]), reference_log_prob[batch], clip
            )
            if retention:
                rows = torch.randperm(m, generator=generator)[:batch_size] if m > batch_size else slice(None)
                kl = retention_kl(network, kept[rows], kept_reference[rows])
            else:
                kl = torch.tensor(0.0)
            loss = -objective + retention * kl
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        done += 1
        if failing is None:
            continue
        counts.append(int(failing(network)))
        if best is None or counts[-1] < best[0]:
            best = (counts[-1], done, copy.deepcopy(network.state_dict()))
        if best[0] == 0 or done - best[1] >= patience:
            break
    figures: dict[str, Any] = {
        "clip_objective": float(objective.detach()),
        "retention_kl": float(kl.detach()),
        "epochs": done,
    }
    if best is not None:
        network.load_state_dict(best[2])
        figures.update(best_epoch=best[1], failing=counts)
    return figures
