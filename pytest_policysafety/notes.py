"""The text a user reads about a spec: the failure's message and notes, a pass's summary.

The one notes builder: a spec failed by its search, by certification, by an environment fault,
or by stored counterexamples (``SpecResult.stored``: no search ran) is described here.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from .errors import EnvironmentFault
from .result import Counterexample, SpecResult, format_params
from .store import provenance

if TYPE_CHECKING:
    from .known import KnownCounterexamples


def _format_robustness(robustness: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:.6g}" + (" (violated)" if v < 0 else "") for k, v in robustness.items())


#: Lines explaining a counterexample's violation, and whether to keep its saddle step line.
Explain = Callable[[Counterexample], tuple[list[str], bool]]


def _describe(c: Counterexample, explain: Explain | None = None, *, stored: bool = False) -> list[str]:
    """The lines of one counterexample: params ready to paste, robustness, how each predicate
    fails (``explain``), the saddle step. ``stored``: a stored counterexample replayed now (its
    episode seed shown, the robustness it has now)."""
    lines, keep_saddle = explain(c) if explain is not None else ([], True)
    steps = len(c.trajectory)
    if stored:
        saddle = (
            f"saddle step: {c.saddle_step} of {steps} steps"
            if c.saddle_step is not None
            else (f"saddle step: none in {steps} steps")
        )
    else:
        saddle = (
            f"saddle step: {c.saddle_step} of {steps} steps (first step at which the spec is violated)"
            if c.saddle_step is not None
            else f"saddle step: none (only the whole episode of {steps} steps violates it)"
        )
    return [
        f"    params = {format_params(c.params)}",
        *([f"    episode seed: {c.trajectory.seed}"] if stored else []),
        f"    robustness{' now' if stored else ''}: {_format_robustness(c.robustness)}",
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
    """The one-line assertion message of a failed spec (one failed by stored counterexamples,
    ``result.stored``, says so: no search ran)."""
    if result.stored:
        return _stored_message(result)
    if result.fault is not None:
        return (
            f"{result.fault} ({fault_where(result.fault)}); "
            f"{counted(len(result.failures), 'failing rollout')} of {len(result.evaluations)} before it"
        )
    return (
        f"safety spec {result.spec!r} violated: {violated_predicates(result)}; "
        f"{_failing(result)}{_in_modes(result)}"
    )


def _stored_message(result: SpecResult) -> str:
    known = result.known
    assert known is not None
    replayed = len(known.replayed) + len(known.faults)
    counts = f"{len(known.still_failing)} of {replayed} stored counterexamples still fail"
    if known.faults:
        counts += f", {len(known.faults)} met an environment fault"
    if not known.still_failing:
        fault = known.faults[0][1]
        where = f"stored counterexample {fault.evaluation} in {known.shown_path}"
        return f"{fault} ({where}); {counts}; no search was run"
    n = len(result.failure_modes)
    return (
        f"safety spec {result.spec!r} violated by a KNOWN counterexample from the store "
        f"({known.shown_path}): {violated_predicates(result)}; {counts}, in "
        f"{n} known failure mode{'' if n == 1 else 's'} "
        "(a search for new ones runs once they pass); no search was run"
    )


def counted(count: int, singular: str, plural: str | None = None) -> str:
    """``"1 known failure"``, ``"3 known failures"``: ``count`` and the noun in its number."""
    return f"{count} {singular if count == 1 else plural or singular + 's'}"


def _in_modes(result: SpecResult) -> str:
    """`` in 3 failure modes``: how many modes the failing rollouts fall into."""
    return f" in {counted(len(result.failure_modes), 'failure mode')}"


def _failing(result: SpecResult) -> str:
    """How many rollouts failed, of the search's and of certification's."""
    text = f"{counted(result.failing_evaluations, 'failing rollout')} of {len(result.evaluations)}"
    if result.certificate is not None:
        text += f" and {result.certificate.failures} of {result.certificate.rollouts} certification rollouts"
    return text


def failure_notes(result: SpecResult, reproduce: str | None, explain: Explain | None = None) -> list[str]:
    """Exception notes for a failed spec: shrunk and most severe counterexamples, modes, counts,
    what the store held, the ``Reproduce:`` command. ``explain`` adds lines on how each
    counterexample fails (:meth:`SafetySpec.explain`)."""
    if result.stored:
        return _stored_notes(result, reproduce, explain)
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
    batch = f", batch {result.named_batch}" if result.named_batch is not None else ""
    notes.append(
        f"{_failing(result)} ({result.search} search{batch}, seed {result.seed}){_in_modes(result)}"
        + (f"; first failure at rollout {first}" if first is not None else "")
    )
    notes.extend(_mode_note(result, i) for i in range(len(result.failure_modes)))
    if result.certificate is not None:
        notes.append(f"Certification: {result.certificate.claim()}")
    notes.extend(fault_notes(result))
    if result.known is not None:
        notes.extend(store_notes(result.known))
    if reproduce:
        notes.append(f"Reproduce: {reproduce}")
    return notes


def _stored_notes(result: SpecResult, reproduce: str | None, explain: Explain | None) -> list[str]:
    known = result.known
    assert known is not None
    notes = []
    shown = [("Stored shrunk counterexample, still failing", result.shrunk)] if result.shrunk else []
    if result.most_severe is not None and result.most_severe is not result.shrunk:
        shown.append(("Most severe stored counterexample, still failing", result.most_severe))
    for title, c in shown:
        entry = known.replayed[c.evaluation - 1].entry
        notes.append(f"{title} ({provenance(entry)}):\n" + "\n".join(_describe(c, explain, stored=True)))
    for entry, fault in known.faults:
        notes.append(
            f"Stored counterexample {fault.evaluation} met an environment fault when replayed, a "
            f"finding (it stays in the store) ({provenance(entry)}):\n"
            f"    params = {format_params(fault.params)}\n    episode seed: {fault.seed}\n"
            f"    problem: {fault.problem}"
        )
    notes += store_notes(known)
    notes.append(
        "Stored counterexamples are replayed before any search; to search afresh without "
        "them, pass --safety-store none"
    )
    if reproduce:
        notes.append(f"Reproduce: {reproduce}")
    return notes


def store_notes(known: KnownCounterexamples) -> list[str]:
    """Notes on what the store held besides the failure being reported: entries that now pass,
    entries out of bounds, what this run added, a write error."""
    notes = []
    passing = len(known.replayed) - len(known.still_failing)
    if passing:
        notes.append(
            f"{passing} stored counterexample(s) of {known.shown_path} now pass "
            "(kept in the store as regression tests)"
        )
    if known.out_of_bounds:
        notes.append(out_of_bounds_text(known))
    if known.added:
        notes.append(
            f"{known.new_modes} new failure mode(s) added to the store, in {known.added} entries (each "
            f"mode's representative, the shrunk and the most severe counterexample): {known.shown_path}"
        )
    if known.write_error:
        notes.append(f"could not write the counterexample store: {known.write_error}")
    return notes


def out_of_bounds_text(known: KnownCounterexamples) -> str:
    """The stored entries that no longer fit the spec's bounds, one line each, with the reason."""
    lines = [
        f"{len(known.out_of_bounds)} stored counterexample(s) in {known.shown_path} no longer fit "
        "the spec's bounds and were not replayed (they stay in the store; widen the bounds "
        "back, or delete the entries if the change is meant):"
    ]
    lines += [
        f"    params = {format_params(entry.get('params', {}))}, episode seed "
        f"{entry.get('episode_seed')}: {reason}"
        for entry, reason in known.out_of_bounds
    ]
    return "\n".join(lines)


def store_summary(section: Mapping[str, Any] | None) -> str:
    """What the store contributed to a passing spec, for ``-v`` output ("" when nothing)."""
    if not section or not (section["replayed"] or section["out_of_bounds"]):
        return ""
    text = f"; store: {section['replayed']} replayed, {section['now_passing']} now pass"
    if section["out_of_bounds"]:
        text += f", {section['out_of_bounds']} out of bounds (not replayed)"
    return text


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
        f"    robustness: {_format_robustness(c.robustness)}"
        + (
            f"\n    its failures span lower = {format_params(mode.lower)}\n"
            f"                      upper = {format_params(mode.upper)}"
            if mode.count > 1  # one failure spans only its own point
            else ""
        )
    )


def fault_notes(result: SpecResult) -> list[str]:
    """One line per rollout whose worker process died; empty when none did."""
    return [
        f"A worker process died during the rollout of params {format_params(f['params'])} "
        f"(seed {f['seed']}: {f['error']}); retried once: {f.get('retried', 'no')}"
        for f in result.worker_faults
    ]


def record_summary(result: SpecResult) -> str:
    """One line on what the run found, for the JSON report's ``summary``: the failure message
    when something failed (a violation, a fault, a stored counterexample), else
    :func:`passed_summary`; an interrupted run says where it stopped first."""
    if result.passed:
        text = passed_summary(result)
    elif result.stored or result.fault is not None or result.shrunk or result.most_severe:
        text = failure_message(result)
    else:  # failing rollouts, and an interrupt before the most severe of them was chosen
        text = f"{_failing(result)}{_in_modes(result)}"
    if result.interrupted:
        text = f"interrupted during {result.phase} after {len(result.evaluations)} rollouts: " + text
    return text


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
