"""Certified passes: an exact binomial bound on the failure rate from independent rollouts.

After a search finds nothing, ``--safety-certify RATE`` draws ``n`` independent parameter points
from the spec's uncertainty model (uniform over the bounds unless the spec gives one), runs them,
and counts the failures ``k``. The one-sided Clopper-Pearson upper bound at confidence ``C``::

    p_U(k, n, C) = BetaQuantile(C; k + 1, n - k)          (k < n),     p_U(n, n, C) = 1
    p_U(0, n, C) = 1 - (1 - C)^(1/n)

satisfies ``P(p <= p_U) >= C`` for the true failure rate ``p``, whatever ``p`` is. The certificate
holds when ``p_U < RATE``. With no failure that needs ``n > log(1 - C) / log(1 - RATE)``
rollouts: 299 for 1% at 95%, 59 for 5% at 95%, 2995 for 0.1% at 95%.

The search's rollouts never count towards ``n``: they are chosen to find failures, not drawn
from the model, so they are not an independent sample of it. A failing certification rollout is a
counterexample like any other: the spec fails.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import beta

from .errors import EnvironmentFault
from .failure_log import FailureLog
from .spec import SafetySpec
from .trajectory import Trajectory
from .uncertainty import UncertaintyModel

#: Scores rollouts: points (n, dim) of the box -> one robustness mapping per point, in order.
ScoreRollouts = Callable[[np.ndarray], Sequence[Mapping[str, float]]]


def failure_rate_bound(failures: int, rollouts: int, confidence: float) -> float:
    """Clopper-Pearson one-sided upper bound on a failure rate, in ``(0, 1]``.

    ``failures`` of ``rollouts`` independent trials failed; the true rate is at most the result
    with probability at least ``confidence``.
    """
    if not 0 <= failures <= rollouts or rollouts < 1:
        raise ValueError(f"need 0 <= failures <= rollouts and rollouts >= 1, got {failures} of {rollouts}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence}")
    if failures == rollouts:
        return 1.0
    if failures == 0:  # the closed form, exact where the beta quantile loses digits (n in millions)
        return -math.expm1(math.log1p(-confidence) / rollouts)
    return float(beta.ppf(confidence, failures + 1, rollouts - failures))


def rollouts_needed(rate: float, confidence: float) -> int:
    """The smallest ``n`` with ``failure_rate_bound(0, n, confidence) < rate``."""
    if not 0 < rate < 1:
        raise ValueError(f"rate must lie strictly between 0 and 1, got {rate}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence}")
    n = max(1, math.floor(math.log1p(-confidence) / math.log1p(-rate)) + 1)
    while n > 1 and failure_rate_bound(0, n - 1, confidence) < rate:  # guard the float division
        n -= 1
    while failure_rate_bound(0, n, confidence) >= rate:
        n += 1
    return n


def percent(fraction: float) -> str:
    """``0.01`` -> ``"1%"``, ``0.0025`` -> ``"0.25%"``."""
    return f"{fraction * 100:.4g}%"


@dataclass(frozen=True)
class Certificate:
    """The outcome of certification: ``failures`` of ``rollouts`` drawn from ``model`` failed.

    ``bound`` is :func:`failure_rate_bound` of them; ``holds`` is ``bound < rate``.
    """

    rate: float
    confidence: float
    rollouts: int
    failures: int
    bound: float
    model: str

    @property
    def holds(self) -> bool:
        return self.bound < self.rate

    def claim(self) -> str:
        """The certified statement, or what the rollouts showed when it does not hold."""
        if self.holds:
            return (
                f"failure rate < {percent(self.rate)} with {percent(self.confidence)} confidence under "
                f"{self.model} ({self.rollouts} rollouts)"
            )
        return (
            f"{self.failures} of {self.rollouts} certification rollouts failed under {self.model}: "
            f"failure rate < {percent(self.bound)} with {percent(self.confidence)} confidence, "
            f"not < {percent(self.rate)}"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "rate": self.rate,
            "confidence": self.confidence,
            "rollouts": self.rollouts,
            "failures": self.failures,
            "bound": self.bound,
            "model": self.model,
            "holds": self.holds,
            "claim": self.claim(),
        }


def certify(
    rollouts: ScoreRollouts, model: UncertaintyModel, rate: float, confidence: float, seed: int
) -> Certificate:
    """Certify that the failure rate under ``model`` is below ``rate`` at ``confidence``.

    Draws :func:`rollouts_needed` points from ``model`` with a generator of its own seeded from
    ``seed`` (the same seed draws the same points), evaluates them with one call of ``rollouts``
    and bounds the failure rate from the failures (lowest robustness below 0).
    """
    n = rollouts_needed(rate, confidence)
    points = model.sample(np.random.default_rng([seed, 0xCE27]), n)
    scores = rollouts(points)
    if len(scores) != n:
        raise ValueError(f"rollouts returned {len(scores)} results for {n} points")
    failures = sum(min(s.values()) < 0 for s in scores)
    return Certificate(
        rate, confidence, n, failures, failure_rate_bound(failures, n, confidence), model.describe()
    )


def certify_search(
    spec: SafetySpec,
    run: Callable[[list[np.ndarray]], Iterator[tuple[Trajectory, dict[str, float]]]],
    log: FailureLog,
    rate: float,
    confidence: float,
) -> None:
    """Certify after a clean search: ``log.result.certificate`` and ``timing["certify_s"]`` are set.

    ``run(xs)`` rolls out the box points ``xs`` (each (dim,)) and yields (trajectory, robustness)
    for each, in order (in parallel where the search's rollouts are). Every failing
    certification rollout is recorded through ``log`` (it joins ``result.failures``), so the
    spec fails and the failure is grouped into modes, shrunk and reported like one the search
    found. An :class:`EnvironmentFault` propagates with its ``phase`` ("certification") and
    ``evaluation`` (the 1-based certification rollout) set.
    """
    started = time.perf_counter()
    result = log.result

    def rollouts(points: np.ndarray) -> list[dict[str, float]]:
        scores = []
        xs = list(points)
        outcomes = run(xs)
        for i in range(1, len(xs) + 1):
            try:
                trajectory, robustness = next(outcomes)
            except EnvironmentFault as fault:
                fault.phase, fault.evaluation = "certification", i
                raise
            log.certification(i, trajectory, robustness)
            scores.append(robustness)
        return scores

    result.certificate = certify(rollouts, spec.uncertainty, rate, confidence, result.seed)
    result.timing["certify_s"] = time.perf_counter() - started
