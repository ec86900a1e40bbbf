"""What a falsification run found, as data, as JSON and as the failure a user reads."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .errors import EnvironmentFault
from .space import Params
from .trajectory import Trajectory

if TYPE_CHECKING:
    from .certify import Certificate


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
    #: Rollouts whose worker process died (each retried once): params, seed, error, retried.
    worker_faults: list[dict[str, Any]] = field(default_factory=list)
    #: True when Ctrl-C (or SIGTERM) stopped the run: what is here is what was found before it.
    interrupted: bool = False
    #: The environment's failure (exception, NaN, inf, timeout) that ended a phase, if one did.
    fault: EnvironmentFault | None = None
    faults: list[EnvironmentFault] = field(default_factory=list)
    phase: str = "search"
    certificate: Certificate | None = None
    timing: dict[str, float] = field(
        default_factory=lambda: {"rollout_s": 0.0, "search_s": 0.0, "shrink_s": 0.0}
    )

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
            "outcome": "passed" if self.passed else "failed",
            "search": self.search,
            "seed": self.seed,
            "episode_seed": self.seed if self.episode_seed is None else self.episode_seed,
            "budget": self.budget,
            "evaluations": len(self.evaluations),
            "first_failure_at": self.first_failure_at,
            "failing_evaluations": self.failing_evaluations,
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


def spec_record(nodeid: str, result: SpecResult) -> dict[str, Any]:
    """The JSON record of one spec's test, as the report and the terminal summary use it."""
    return {"nodeid": nodeid, **result.to_json(), "summary": passed_summary(result)}


def format_params(params: Params) -> str:
    """A Python dict literal of ``params`` that can be pasted back into code."""
    return "{" + ", ".join(f"{k!r}: {v!r}" for k, v in params.items()) + "}"


def _format_robustness(robustness: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:.6g}" + (" (violated)" if v < 0 else "") for k, v in robustness.items())


#: Lines explaining a counterexample's violation, and whether to keep its saddle step line.
Explain = Callable[[Counterexample], tuple[list[str], bool]]


def _describe(c: Counterexample, explain: Explain | None = None) -> list[str]:
    lines, keep_saddle = explain(c) if explain is not None else ([], True)
    saddle = (
        f"saddle step: {c.saddle_step} of {len(c.trajectory)} steps "
        "(first step at which the spec is violated)"
        if c.saddle_step is not None
        else f"saddle step: none (only the whole episode of {len(c.trajectory)} steps violates it)"
    )
    return [
        f"    params = {format_params(c.params)}",
        f"    robustness: {_format_robustness(c.robustness)}",
        *(f"    {line}" for line in lines),
        *([f"    {saddle}"] if keep_saddle else []),
    ]


def violated_predicates(result: SpecResult) -> str:
    """The violated predicates of the shrunk (else the most severe) failure, with their values."""
    worst = result.shrunk or result.most_severe
    assert worst is not None
    return ", ".join(f"{k!r} ({worst.robustness[k]:.6g})" for k in worst.violated)


def fault_where(fault: EnvironmentFault) -> str:
    """Which rollout met ``fault``: "rollout 25 of the search", "certification rollout 3", ..."""
    n = fault.evaluation
    return {
        "search": f"rollout {n} of the search",
        "certification": f"certification rollout {n}",
        "shrinking": f"shrinking rollout {n}",
        "store replay": f"stored counterexample {n}",
    }.get(fault.phase, fault.phase)


def failure_message(result: SpecResult) -> str:
    """The one-line assertion message of a failed spec."""
    if result.fault is not None:
        return (
            f"{result.fault} ({fault_where(result.fault)}); "
            f"{len(result.failures)} failing rollouts of {len(result.evaluations)} before it"
        )
    return (
        f"safety spec {result.spec!r} violated: {violated_predicates(result)}; "
        f"{_failing(result)}{_in_modes(result)}"
    )


def _in_modes(result: SpecResult) -> str:
    """`` in 3 failure modes``: how many modes the failing rollouts fall into."""
    n = len(result.failure_modes)
    return f" in {n} failure mode{'' if n == 1 else 's'}"


def _failing(result: SpecResult) -> str:
    """How many rollouts failed, of the search's and of certification's."""
    text = f"{result.failing_evaluations} failing rollouts of {len(result.evaluations)}"
    if result.certificate is not None:
        text += f" and {result.certificate.failures} of {result.certificate.rollouts} certification rollouts"
    return text


def failure_notes(result: SpecResult, reproduce: str | None, explain: Explain | None = None) -> list[str]:
    """Exception notes for a failed spec: shrunk and most severe counterexamples, counts, seed.
    ``explain`` adds lines on how each counterexample fails (:meth:`SafetySpec.explain`)."""
    notes: list[str] = []
    if result.fault is not None:
        cause = result.fault.__cause__
        phase = "The search" if result.fault.phase == "search" else result.fault.phase.capitalize()
        notes.append(
            f"{phase} stopped at this environment fault: a finding about these parameters, "
            f"kept with the {len(result.evaluations)} rollouts before it"
            + (f" (traceback of the {type(cause).__name__} above)" if cause is not None else "")
            + f":\n    params = {format_params(result.fault.params)}\n    seed = {result.fault.seed}"
        )
    if result.shrunk is not None:
        notes.append(
            f"Shrunk counterexample ({result.shrink_tries} shrinking rollouts):\n"
            + "\n".join(_describe(result.shrunk, explain))
        )
    shrinking = [f for f in result.faults if f.phase == "shrinking"]
    if shrinking:
        notes.append(
            f"{len(shrinking)} shrinking rollout(s) met an environment fault, a finding too; each "
            "counted as not failing, so the shrunk counterexample is the best failing point seen:\n"
            + "\n".join(
                f"    params = {format_params(f.params)}, seed {f.seed}: {f.problem}" for f in shrinking
            )
        )
    severe = result.most_severe
    if severe is not None:
        where = (
            f"certification rollout {severe.certification} of {result.certificate.rollouts}"
            if severe.certification is not None and result.certificate is not None
            else f"rollout {severe.evaluation} of {len(result.evaluations)}"
        )
        notes.append(f"Most severe counterexample ({where}):\n" + "\n".join(_describe(severe, explain)))
    first = result.first_failure_at
    notes.append(
        f"{_failing(result)} ({result.search} search, seed {result.seed}){_in_modes(result)}"
        + (f"; first failure at rollout {first}" if first is not None else "")
    )
    notes.extend(_mode_note(result, i) for i in range(len(result.failure_modes)))
    if result.certificate is not None:
        notes.append(f"Certification: {result.certificate.claim()}")
    notes.extend(fault_notes(result))
    if reproduce:
        notes.append(f"Reproduce: {reproduce}")
    return notes


def _mode_note(result: SpecResult, i: int) -> str:
    """Failure mode ``i``: its size, predicates, representative (ready to paste) and box."""
    mode = result.failure_modes[i]
    c = mode.representative
    which = "the shrunk counterexample" if c is result.shrunk else "its most severe failure"
    return (
        f"Failure mode {i + 1} of {len(result.failure_modes)}: {mode.count} failing rollout"
        f"{'' if mode.count == 1 else 's'}, violating {', '.join(map(repr, mode.predicates))}; "
        f"representative ({which}):\n"
        f"    params = {format_params(c.params)}\n"
        f"    robustness: {_format_robustness(c.robustness)}\n"
        f"    its failures span lower = {format_params(mode.lower)}\n"
        f"                      upper = {format_params(mode.upper)}"
    )


def fault_notes(result: SpecResult) -> list[str]:
    """One line per rollout whose worker process died; empty when none did."""
    return [
        f"A worker process died during the rollout of params {format_params(f['params'])} "
        f"(seed {f['seed']}: {f['error']}); retried once: {f.get('retried', 'no')}"
        for f in result.worker_faults
    ]


def passed_summary(result: SpecResult) -> str:
    """What a passing spec tried, and with ``--safety-certify`` what it certifies, for ``-v`` output."""
    lowest = result.lowest
    low = f", lowest robustness {lowest[1]:.4g} ({lowest[0]})" if lowest else ""
    if result.certificate is not None:
        kind = _SEARCH_WORDS.get(result.search, result.search)
        return (
            f"no counterexample in {len(result.evaluations)} {kind} rollouts; "
            f"{result.certificate.claim()}; seed {result.seed}{low}"
        )
    kind = _SEARCH_NAMES.get(result.search, result.search)
    return f"no violation in {len(result.evaluations)} {kind} rollouts, seed {result.seed}{low}"


#: How the claim of a certified pass names the search's rollouts.
_SEARCH_WORDS = {"bo": "guided", "random": "random", "hypothesis": "Hypothesis"}
#: How a pass names the search's rollouts.
_SEARCH_NAMES = {"bo": "BO", "random": "random", "hypothesis": "Hypothesis"}
