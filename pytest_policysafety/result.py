"""What a falsification run found, as data, as JSON and as the failure a user reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .errors import EnvironmentFault
from .search import DEFAULT_BATCH
from .space import Params
from .trajectory import Trajectory

if TYPE_CHECKING:
    from .certify import Certificate
    from .known import KnownCounterexamples


@dataclass(frozen=True)
class Evaluation:
    """One rollout of the search: ``index`` is 1-based, ``elapsed_s`` since the search began."""

    index: int
    params: Params
    robustness: dict[str, float]
    elapsed_s: float

    @property
    def lowest(self) -> float:
        return min(self.robustness.values())

    @property
    def failed(self) -> bool:
        return self.lowest < 0

    def to_json(self) -> dict[str, Any]:
        return {"params": self.params, "robustness": self.robustness, "elapsed_s": round(self.elapsed_s, 6)}


@dataclass(frozen=True)
class Counterexample:
    """A failing rollout with its trajectory; ``region``: index of its failure mode in
    ``SpecResult.failure_modes`` (None until the modes are grouped, after the search).

    ``evaluation``: its 1-based index among the search's rollouts; ``certification``: among the
    certification rollouts, when certification found it.
    """

    params: Params
    robustness: dict[str, float]
    saddle_step: int | None
    trajectory: Trajectory
    region: int | None = None
    evaluation: int | None = None
    certification: int | None = None

    @property
    def violated(self) -> list[str]:
        return [k for k, v in self.robustness.items() if v < 0]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "params": self.params,
            "robustness": self.robustness,
            "saddle_step": self.saddle_step,
            "steps": len(self.trajectory),
            "seed": self.trajectory.seed,
        }
        if self.evaluation is not None:
            out["evaluation"] = self.evaluation
        if self.certification is not None:
            out["certification"] = self.certification
        if self.region is not None:
            out["region"] = self.region
        return out


@dataclass(frozen=True)
class FailureMode:
    """Failing rollouts that one failure region connects (docs/falsification.md, "Failure modes").

    ``count``: its failing rollouts; ``representative``: the shrunk counterexample when it came
    from this mode, else the mode's most severe failure; ``lower``/``upper``: the box its
    failures span, in parameter units; ``predicates``: those some failure of it violates, in the
    spec's order.
    """

    count: int
    representative: Counterexample
    lower: Params
    upper: Params
    predicates: list[str]

    def to_json(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "params": self.representative.params,
            "robustness": self.representative.robustness,
            "lower": self.lower,
            "upper": self.upper,
            "predicates": self.predicates,
        }


@dataclass
class SpecResult:
    """Outcome of one spec against one policy.

    ``evaluations``: every search rollout, in order (``len == budget`` for BO and random).
    ``failure_modes``: the failing rollouts grouped into modes, largest first.
    ``counterexamples``: each failure mode's representative, in the order of ``failure_modes``.
    ``failures``: every failing rollout of the search, then of certification, with its trajectory.
    ``shrunk``: the shrunk form of the most severe failure, or None when nothing failed.
    ``fault``: the environment fault that ended the search, certification or store replay early
    (a finding), or None. ``faults``: every environment fault of the run, in order, each with its
    ``phase`` (``fault`` first when there is one; shrinking's come after the search's end).
    ``phase``: the phase running (``"store replay"``, ``"search"``, ``"certification"``,
    ``"saddle steps"``, ``"shrinking"``), ``"done"`` once the run is complete.
    ``certificate``: the failure-rate certificate (``--safety-certify``), None when none was drawn.
    """

    spec: str
    search: str
    seed: int
    budget: int
    horizon: int
    distinct_radius: float
    evaluations: list[Evaluation] = field(default_factory=list)
    counterexamples: list[Counterexample] = field(default_factory=list)
    failures: list[Counterexample] = field(default_factory=list)
    failure_modes: list[FailureMode] = field(default_factory=list)
    most_severe: Counterexample | None = None
    shrunk: Counterexample | None = None
    shrink_tries: int = 0
    episode_seed: int | None = None
    #: Points BO proposed at a time (part of the search: another batch, other points); None when
    #: no BO search ran (another search, or the store's replays failed and no search ran).
    batch: int | None = DEFAULT_BATCH
    #: Rollouts whose worker process died (each retried once): params, seed, error, retried.
    worker_faults: list[dict[str, Any]] = field(default_factory=list)
    #: True when Ctrl-C (or SIGTERM) stopped the run: what is here is what was found before it.
    interrupted: bool = False
    #: The environment's failure (exception, NaN, inf, timeout) that ended a phase, if one did.
    fault: EnvironmentFault | None = None
    faults: list[EnvironmentFault] = field(default_factory=list)
    phase: str = "search"
    certificate: Certificate | None = None
    #: What replaying the spec's stored counterexamples gave (None: no store); with findings
    #: (``stored``) the result is the replays', and no search ran.
    known: KnownCounterexamples | None = None
    timing: dict[str, float] = field(
        default_factory=lambda: {"rollout_s": 0.0, "search_s": 0.0, "shrink_s": 0.0}
    )

    @property
    def stored(self) -> bool:
        """True when stored counterexamples failed the spec (one still fails or faults): the
        evaluations are the replays, and no search ran."""
        return self.known is not None and self.known.findings

    @property
    def named_batch(self) -> int | None:
        """BO's batch when messages and the store must name it (not the default), else None."""
        return None if self.batch in (None, DEFAULT_BATCH) else self.batch

    @property
    def passed(self) -> bool:
        return (
            not self.failures and self.fault is None and (self.certificate is None or self.certificate.holds)
        )

    def record_fault(
        self, fault: EnvironmentFault, phase: str | None = None, evaluation: int | None = None
    ) -> None:
        """Keep ``fault`` as a finding of ``phase`` (default: the fault's own), at its 1-based
        ``evaluation`` within that phase; the first fault outside shrinking becomes ``fault``."""
        if phase is not None:
            fault.phase = phase
        if evaluation is not None:
            fault.evaluation = evaluation
        self.faults.append(fault)
        if fault.phase != "shrinking" and self.fault is None:
            self.fault = fault

    @property
    def failing_evaluations(self) -> int:
        """How many of the search's rollouts failed (certification's are counted by its certificate)."""
        return sum(e.failed for e in self.evaluations)

    @property
    def first_failure_at(self) -> int | None:
        return next((e.index for e in self.evaluations if e.failed), None)

    @property
    def failing_rollouts(self) -> int:
        """Every failing rollout: the search's and certification's."""
        return self.failing_evaluations + (self.certificate.failures if self.certificate else 0)

    @property
    def lowest(self) -> tuple[str, float] | None:
        """(predicate, value) of the lowest robustness seen in the search or certification."""
        rows = [e.robustness for e in self.evaluations] + [c.robustness for c in self.failures]
        pairs = [(k, v) for r in rows for k, v in r.items()]
        return min(pairs, key=lambda p: p[1]) if pairs else None

    def to_json(self) -> dict[str, Any]:
        return {
            # a run stopped before its budget without a finding has not passed: no verdict yet
            "outcome": "failed" if not self.passed else "interrupted" if self.interrupted else "passed",
            "search": self.search,
            "batch": self.batch,
            "seed": self.seed,
            "episode_seed": self.seed if self.episode_seed is None else self.episode_seed,
            "budget": self.budget,
            "evaluations": len(self.evaluations),
            "first_failure_at": self.first_failure_at,
            "failing_evaluations": self.failing_evaluations,
            "lowest_robustness": self.lowest[1] if self.lowest else None,
            "distinct_counterexamples": len(self.failure_modes),
            "distinct_radius": self.distinct_radius,
            "failure_modes": [m.to_json() for m in self.failure_modes],
            "counterexamples": [c.to_json() for c in self.counterexamples],
            "most_severe": self.most_severe.to_json() if self.most_severe else None,
            "shrunk": ({**self.shrunk.to_json(), "tries": self.shrink_tries} if self.shrunk else None),
            "environment_fault": self.fault.to_json() if self.fault else None,
            "environment_faults": [f.to_json() for f in self.faults],
            "history": [e.to_json() for e in self.evaluations],
            "worker_faults": self.worker_faults,
            "interrupted": self.interrupted,
            "interrupted_phase": self.phase if self.interrupted else None,
            "certificate": self.certificate.to_json() if self.certificate else None,
            "timing": {k: round(v, 6) for k, v in self.timing.items()},
        }


def format_params(params: Params) -> str:
    """A Python dict literal of ``params`` that can be pasted back into code."""
    return "{" + ", ".join(f"{k!r}: {v!r}" for k, v in params.items()) + "}"
