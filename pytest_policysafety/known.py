"""Known counterexamples: the store replay phase of :func:`~.falsify.find_counterexamples`.

Before a search, every stored entry of the spec (:mod:`.store`) that fits the current bounds is
rolled out once more, with its own episode seed, through the same rollouts as the search. When
one still fails (or faults) the spec fails on it and no search runs: the result is made of the
replays (:func:`result_from_replays`).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import EnvironmentFault, SpecError
from .failure_log import FailureLog
from .modes import group_into_modes, represent_by
from .result import Counterexample, SpecResult
from .spec import SafetySpec
from .store import CounterexampleStore, StoreWarning
from .trajectory import Trajectory
from .workers import Rollouts


@dataclass(frozen=True)
class Replayed:
    """One stored entry run again: its rollout now and the robustness of that rollout."""

    entry: dict[str, Any]
    trajectory: Trajectory
    robustness: dict[str, float]
    #: seconds since the first replay began, when this one ended
    elapsed_s: float

    @property
    def failed(self) -> bool:
        return min(self.robustness.values()) < 0


@dataclass
class KnownCounterexamples:
    """What replaying one spec's stored counterexamples gave, before any search.

    ``replayed``: every entry that fits the current bounds, in file order, run once each with its
    stored episode seed, except those in ``faults``: (entry, fault) of the entries whose rollout
    was an :class:`EnvironmentFault` now (phase ``"store replay"``, ``evaluation`` the entry's
    1-based position in the file), a finding like a still-failing entry. ``out_of_bounds``:
    (entry, reason) of the others, kept in the file. ``interrupted``: Ctrl-C stopped the replay.
    ``added``, ``new_modes``, ``write_error``: what recording this run's findings in the store did.
    """

    path: Path
    shown_path: str
    replayed: list[Replayed] = field(default_factory=list)
    out_of_bounds: list[tuple[dict[str, Any], str]] = field(default_factory=list)
    replay_s: float = 0.0
    added: int = 0
    #: failure modes this run's search added (its entries: ``added``)
    new_modes: int = 0
    #: failure modes the still-failing stored counterexamples fall into
    known_modes: int = 0
    write_error: str | None = None
    faults: list[tuple[dict[str, Any], EnvironmentFault]] = field(default_factory=list)
    interrupted: bool = False

    @property
    def still_failing(self) -> list[Replayed]:
        return [r for r in self.replayed if r.failed]

    @property
    def findings(self) -> bool:
        """True when a stored entry still fails or faults: the spec fails, and no search runs."""
        return bool(self.still_failing or self.faults)

    def summary(self) -> dict[str, Any]:
        """The report's ``store`` section: counts, the file, and the entries that did not fit."""
        return {
            "path": str(self.path),
            "replayed": len(self.replayed),
            "still_failing": len(self.still_failing),
            "now_passing": len(self.replayed) - len(self.still_failing),
            "out_of_bounds": len(self.out_of_bounds),
            "out_of_bounds_entries": [
                {"params": entry.get("params"), "episode_seed": entry.get("episode_seed"), "reason": reason}
                for entry, reason in self.out_of_bounds
            ],
            "faults": len(self.faults),
            "fault_entries": [
                {"params": entry.get("params"), "episode_seed": entry.get("episode_seed"), **fault.to_json()}
                for entry, fault in self.faults
            ],
            "added": self.added,
            "known_modes": self.known_modes,
            "new_modes": self.new_modes,
            "replay_s": round(self.replay_s, 6),
            "write_error": self.write_error,
        }

    def warn(self) -> None:
        """For a passing spec: a :class:`StoreWarning` for out-of-bounds entries, if any."""
        from .notes import out_of_bounds_text

        if self.out_of_bounds:
            warnings.warn(StoreWarning(out_of_bounds_text(self)), stacklevel=2)


def replay_stored(
    store: CounterexampleStore,
    spec: SafetySpec,
    rollouts: Rollouts,
    fixtures: Mapping[str, Any] | None,
    known: KnownCounterexamples,
) -> None:
    """Run every stored entry of ``store`` that fits ``spec``'s current bounds once, with its
    episode seed, on ``rollouts``, into ``known``.

    Guarantees: one rollout per fitting entry, in file order, with the stored params written
    exactly (so the same policy reproduces the stored robustness bit for bit); entries that name
    other parameters or lie outside the bounds go to ``known.out_of_bounds`` with the reason; an
    entry whose rollout is an :class:`EnvironmentFault` goes to ``known.faults`` and the replay
    goes on with the next. The file is not changed. On Ctrl-C ``known`` holds the replays done
    before it (``interrupted`` set) and the interrupt propagates.
    """
    fitting = []
    for position, entry in enumerate(store.entries(spec.name), start=1):
        reason = misfit(spec, entry["params"])
        if reason is None:
            fitting.append((position, entry))
        else:
            known.out_of_bounds.append((entry, reason))
    started = time.perf_counter()
    xs = [spec.space.to_vector(entry["params"]) for _, entry in fitting]
    seeds = [entry["episode_seed"] for _, entry in fitting]
    done = 0
    try:
        while done < len(fitting):  # a fault ends one map; the entries after it still run
            try:
                for trajectory in rollouts.map(xs[done:], seeds[done:]):
                    robustness = spec.robustness(trajectory, fixtures)
                    entry = fitting[done][1]
                    known.replayed.append(
                        Replayed(entry, trajectory, robustness, time.perf_counter() - started)
                    )
                    done += 1
            except EnvironmentFault as fault:  # a finding about this entry
                position, entry = fitting[done]
                fault.phase, fault.evaluation = "store replay", position
                known.faults.append((entry, fault))
                done += 1
    except KeyboardInterrupt:
        known.interrupted = True
        raise
    finally:
        known.replay_s = time.perf_counter() - started


def result_from_replays(
    known: KnownCounterexamples, spec: SafetySpec, result: SpecResult, fixtures: Mapping[str, Any] | None
) -> None:
    """Make ``result`` (fresh) the replays' result: when a stored counterexample still fails or
    faults, or the replay was interrupted.

    ``evaluations`` are the replays (one per replayed entry), ``failures`` the still-failing
    ones, grouped into ``failure_modes`` by the mode each was stored with (:func:`stored_modes`;
    ``counterexamples``: their representatives), ``shrunk``
    the first still-failing entry stored as shrunk (or None), ``most_severe`` the lowest; saddle
    steps recomputed. ``faults`` (and ``fault``, the first) are the replays' faults.
    """
    result.known = known
    result.phase = "store replay"
    result.interrupted = known.interrupted
    seeds = [r.trajectory.seed for r in known.still_failing] + [f.seed for _, f in known.faults]
    result.episode_seed = seeds[0] if seeds else result.episode_seed
    for _, fault in known.faults:
        result.record_fault(fault)
    result.timing["rollout_s"] = known.replay_s
    log = FailureLog(result, spec.space)
    for replayed in known.replayed:
        log.rollout(replayed.trajectory, replayed.robustness, replayed.elapsed_s)
    if not result.failures:
        return
    saddled: dict[int, Counterexample] = {}

    def with_saddle(c: Counterexample) -> Counterexample:  # each replay's saddle step once
        if c.evaluation not in saddled:
            saddled[c.evaluation] = dataclasses.replace(
                c, saddle_step=spec.saddle_step(c.trajectory, fixtures)
            )
        return saddled[c.evaluation]

    group_into_modes(result, spec.space, with_saddle, stored_modes(known, result.failures))
    known.known_modes = len(result.failure_modes)
    shrunk = next(
        (i for i, r in enumerate(known.replayed) if r.failed and r.entry.get("kind") == "shrunk"), None
    )
    if shrunk is not None:
        failure = next(c for c in result.failures if c.evaluation == shrunk + 1)
        result.shrunk = with_saddle(failure)
        represent_by(result, result.shrunk, failure.region, spec.space)


def stored_modes(known: KnownCounterexamples, failures: list[Counterexample]) -> list[list[int]] | None:
    """Indices into ``failures`` (still-failing replays) grouped by the failure mode each entry
    was stored with (the run that found it: ``first_seen`` and ``found_by``, and its ``mode``),
    largest first, ties in file order; None when an entry has no ``mode`` (files written before
    entries kept it), and the GP groups the replays instead."""
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(failures):
        entry = known.replayed[c.evaluation - 1].entry
        if not isinstance(entry.get("mode"), int) or isinstance(entry.get("mode"), bool):
            return None
        found = entry.get("found_by") or {}
        key = (entry.get("first_seen"), found.get("search"), found.get("seed"), entry["mode"])
        groups.setdefault(key, []).append(i)
    return sorted(groups.values(), key=len, reverse=True)


def misfit(spec: SafetySpec, params: Mapping[str, Any]) -> str | None:
    """Why ``params`` cannot be replayed under the spec's current bounds, or None if they can."""
    unknown = [n for n in params if n not in spec.space.names]
    missing = [n for n in spec.space.names if n not in params]
    if unknown or missing:
        reasons = [f"unknown parameters {unknown}"] if unknown else []
        reasons += [f"no value for {missing}"] if missing else []
        return "; ".join(reasons)
    try:
        x = spec.space.to_vector(params)
    except (SpecError, TypeError, ValueError) as exc:
        return exc.problem if isinstance(exc, SpecError) else str(exc)
    outside = [
        f"{label}={float(value)!r} outside [{float(low)!r}, {float(high)!r}]"
        for label, value, low, high in zip(
            spec.space.labels(), x, spec.space.low, spec.space.high, strict=True
        )
        if not low <= value <= high
    ]
    return "; ".join(outside) or None
