"""The counterexample store: a spec's failure modes, kept as reviewable JSON and replayed first.

Layout, under the store directory (default ``<rootdir>/.policysafety``): one file per spec, named
from the test's node id, not from the spec's body, so entries survive editing the body::

    example_project/test_cartpole.py::test_pole_upright_with_heavier_pole
    -> example_project/test_cartpole/test_pole_upright_with_heavier_pole.json

Each file is ``{"format": 1, "nodeid", "spec", "counterexamples": [entry, ...]}``, pretty-printed
with sorted keys, entries in the order they were first found. An entry is one failing rollout:
``params``, ``episode_seed``, ``robustness`` and ``saddle_step`` as found, ``kind`` (``mode``: a
failure mode's representative, ``shrunk``, ``most_severe``; files written before failure modes
also hold ``distinct``), ``found_by`` (search and seed), ``policy`` (file name and sha256, or
``{"fixture": "<file>::safety_policy"}`` for a policy given in code), the spec's ``bounds`` at the
time and ``first_seen`` (UTC; files written by earlier versions also hold a ``last_seen``, kept as
it was). Entries with the same params and episode seed are one entry. A run that adds nothing
writes nothing: replaying the store leaves it byte for byte unchanged.

Writes are atomic (a temporary file, fsynced, then ``os.replace``): a reader, or a run after an
interruption, sees the old file or the new one, never a torn one. Each read-modify-write holds an
exclusive ``fcntl.flock`` on ``<store>/.lock``, so concurrent sessions and ``pytest -n`` workers
lose no entry.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import re
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from .errors import EnvironmentFault, PolicyError, SpecError
from .files import write_atomic
from .modes import group_into_modes, represent_by
from .policies import Policy
from .result import Counterexample, Evaluation, SpecResult, format_params, violated_predicates
from .spec import SafetySpec
from .trajectory import Trajectory

try:
    import fcntl
except ImportError:  # Windows: atomic replace still prevents torn files; no cross-process lock
    fcntl = None  # type: ignore[assignment]

FORMAT = 1
#: The report's ``store`` section of a spec, or None when the store is off.
STORE_KEY = pytest.StashKey[dict | None]()
#: Kept out of version control by the ``.gitignore`` the store writes into its directory.
_IGNORED = (".lock", "*.tmp")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


class ReplayInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during store replay; ``known`` holds the replays done before it."""

    def __init__(self, known: KnownCounterexamples, reason: str = "") -> None:
        super().__init__(
            f"store replay of {known.shown_path} interrupted after {len(known.replayed)} entries"
        )
        self.known = known
        self.reason = reason  # "SIGTERM", or "" for Ctrl-C


class StoreWarning(UserWarning):
    """Stored counterexamples that could not be replayed (they no longer fit the spec's bounds)."""

    __module__ = "pytest_policysafety"


def spec_file(store: str | Path, nodeid: str) -> Path:
    """The store file of the test ``nodeid``: its path parts, the module without ``.py``, then the
    test name plus ``.json``.

    Guarantees: the path lies inside ``store``; different node ids give different paths (a part
    with characters other than letters, digits, ``_``, ``.`` and ``-`` is sanitised and gets a
    hash suffix of the original).
    """
    module, *names = nodeid.split("::")
    parts = module.split("/")
    if parts[-1].endswith(".py"):
        parts[-1] = parts[-1][: -len(".py")]
    parts += names or ["module"]
    safe = [_safe_part(p) for p in parts]
    safe[-1] += ".json"
    return Path(store, *safe)


def _safe_part(part: str) -> str:
    safe = _UNSAFE.sub("_", part)
    if safe != part or safe.startswith(".") or not safe:
        safe = f"{safe}-{hashlib.sha256(part.encode()).hexdigest()[:8]}"
    return safe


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
    """

    path: Path
    shown_path: str
    replayed: list[Replayed] = field(default_factory=list)
    out_of_bounds: list[tuple[dict[str, Any], str]] = field(default_factory=list)
    replay_s: float = 0.0
    horizon: int = 0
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

    def notes(self) -> list[str]:
        """Exception notes on what the store held besides the failure being reported."""
        notes = []
        passing = len(self.replayed) - len(self.still_failing)
        if passing:
            notes.append(
                f"{passing} stored counterexample(s) of {self.shown_path} now pass "
                "(kept in the store as regression tests)"
            )
        if self.out_of_bounds:
            notes.append(self._out_of_bounds_text())
        if self.added:
            notes.append(
                f"{self.new_modes} new failure mode(s) added to the store, in {self.added} entries (each "
                f"mode's representative, the shrunk and the most severe counterexample): {self.shown_path}"
            )
        if self.write_error:
            notes.append(f"could not write the counterexample store: {self.write_error}")
        return notes

    def warn(self) -> None:
        """For a passing spec: a :class:`StoreWarning` for out-of-bounds entries, if any."""
        if self.out_of_bounds:
            warnings.warn(StoreWarning(self._out_of_bounds_text()), stacklevel=2)

    def _out_of_bounds_text(self) -> str:
        lines = [
            f"{len(self.out_of_bounds)} stored counterexample(s) in {self.shown_path} no longer fit "
            "the spec's bounds and were not replayed (they stay in the store; widen the bounds "
            "back, or delete the entries if the change is meant):"
        ]
        lines += [
            f"    params = {format_params(entry.get('params', {}))}, episode seed "
            f"{entry.get('episode_seed')}: {reason}"
            for entry, reason in self.out_of_bounds
        ]
        return "\n".join(lines)

    def as_result(
        self,
        spec: SafetySpec,
        *,
        search: str,
        seed: int,
        budget: int,
        fixtures: Mapping[str, Any] | None,
    ) -> SpecResult:
        """The spec's result from the replays alone (no search was run): when a stored
        counterexample still fails or faults, or the replay was interrupted.

        ``evaluations`` are the replays (one per replayed entry), ``failures`` the still-failing
        ones, grouped into ``failure_modes`` (``counterexamples``: their representatives),
        ``shrunk`` the first still-failing entry stored as shrunk (or None), ``most_severe`` the
        lowest (None when none fails); saddle steps recomputed. ``faults`` (and ``fault``, the
        first) are the replays' faults.
        """
        failing = self.still_failing
        seeds = [r.trajectory.seed for r in failing] + [f.seed for _, f in self.faults]
        result = SpecResult(
            spec.name,
            search,
            seed,
            budget,
            self.horizon,
            spec.distinct_radius,
            episode_seed=seeds[0] if seeds else None,
        )
        result.phase = "store replay"
        result.interrupted = self.interrupted
        for _, fault in self.faults:
            result.record_fault(fault)
        result.timing["rollout_s"] = self.replay_s
        saddled: dict[int, Counterexample] = {}

        def with_saddle(c: Counterexample) -> Counterexample:  # each replay's saddle step once
            if c.evaluation not in saddled:
                saddled[c.evaluation] = dataclasses.replace(
                    c, saddle_step=spec.saddle_step(c.trajectory, fixtures)
                )
            return saddled[c.evaluation]

        for index, replayed in enumerate(self.replayed, start=1):
            result.evaluations.append(
                Evaluation(index, replayed.trajectory.params, replayed.robustness, replayed.elapsed_s)
            )
            if replayed.failed:
                result.failures.append(
                    Counterexample(
                        replayed.trajectory.params,
                        replayed.robustness,
                        None,
                        replayed.trajectory,
                        None,
                        index,
                    )
                )
        if not result.failures:
            return result
        group_into_modes(result, spec.space, with_saddle)
        self.known_modes = len(result.failure_modes)
        shrunk = next((r for r in failing if r.entry.get("kind") == "shrunk"), None)
        if shrunk is not None:
            index = self.replayed.index(shrunk) + 1
            failure = next(c for c in result.failures if c.evaluation == index)
            result.shrunk = with_saddle(failure)
            represent_by(result, result.shrunk, failure.region)
        return result

    def failure_message(self, result: SpecResult) -> str:
        """The assertion message of a spec failed by a stored counterexample (one that still
        fails, or else one whose replay met an environment fault)."""
        replayed = len(self.replayed) + len(self.faults)
        counts = f"{len(self.still_failing)} of {replayed} stored counterexamples still fail"
        if self.faults:
            counts += f", {len(self.faults)} met an environment fault"
        if not self.still_failing:
            fault = self.faults[0][1]
            where = f"stored counterexample {fault.evaluation} in {self.shown_path}"
            return f"{fault} ({where}); {counts}; no search was run"
        return (
            f"safety spec {result.spec!r} violated by a KNOWN counterexample from the store "
            f"({self.shown_path}): {violated_predicates(result)}; {counts}, in "
            f"{len(result.failure_modes)} known failure mode{'' if len(result.failure_modes) == 1 else 's'} "
            "(a search for new ones runs once they pass); no search was run"
        )

    def failure_notes(self, result: SpecResult, reproduce: str | None) -> list[str]:
        """Exception notes of a spec failed by a stored counterexample."""
        notes = []
        shown = [("Stored shrunk counterexample, still failing", result.shrunk)] if result.shrunk else []
        if result.most_severe is not None and result.most_severe is not result.shrunk:
            shown.append(("Most severe stored counterexample, still failing", result.most_severe))
        for title, c in shown:
            entry = self.replayed[c.evaluation - 1].entry
            notes.append(f"{title} ({_provenance(entry)}):\n" + "\n".join(_describe(c)))
        for entry, fault in self.faults:
            notes.append(
                f"Stored counterexample {fault.evaluation} met an environment fault when replayed, a "
                f"finding (it stays in the store) ({_provenance(entry)}):\n"
                f"    params = {format_params(fault.params)}\n    episode seed: {fault.seed}\n"
                f"    problem: {fault.problem}"
            )
        notes += self.notes()
        notes.append(
            "Stored counterexamples are replayed before any search; to search afresh without "
            "them, pass --safety-store none"
        )
        if reproduce:
            notes.append(f"Reproduce: {reproduce}")
        return notes


def _describe(c: Counterexample) -> list[str]:
    robustness = ", ".join(f"{k}={v:.6g}" + (" (violated)" if v < 0 else "") for k, v in c.robustness.items())
    saddle = (
        f"saddle step: {c.saddle_step} of {len(c.trajectory)} steps"
        if c.saddle_step is not None
        else f"saddle step: none in {len(c.trajectory)} steps"
    )
    return [
        f"    params = {format_params(c.params)}",
        f"    episode seed: {c.trajectory.seed}",
        f"    robustness now: {robustness}",
        f"    {saddle}",
    ]


def _provenance(entry: Mapping[str, Any]) -> str:
    found = entry.get("found_by") or {}
    policy = entry.get("policy") or {}
    digest = str(policy.get("sha256", ""))[:12]
    source = (
        f"the fixture {policy['fixture']}"
        if "fixture" in policy
        else f"{policy.get('file')} (sha256 {digest}...)"
    )
    return (
        f"first seen {entry.get('first_seen')}, "
        + (f"last seen {entry['last_seen']}, " if "last_seen" in entry else "")
        + f"found by {found.get('search')} search with seed {found.get('seed')} on policy {source}"
    )


class CounterexampleStore:
    """One spec's entries in the store directory ``root``: replay them, add what a search found."""

    def __init__(self, root: str | Path, nodeid: str, shown_from: str | Path | None = None) -> None:
        self.root = Path(root)
        self.nodeid = nodeid
        self.path = spec_file(self.root, nodeid)
        base = Path(shown_from) if shown_from is not None else None
        self.shown_path = (
            str(self.path.relative_to(base))
            if base is not None and self.path.is_relative_to(base)
            else str(self.path)
        )

    def entries(self, spec_name: str) -> list[dict[str, Any]]:
        """The stored entries, in file order; [] when the file does not exist.

        Raises :class:`SpecError` naming the file when it is not a store file (bad JSON, an
        unresolved merge, an entry without ``params`` or ``episode_seed``).
        """
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SpecError(
                spec_name,
                f"the counterexample store file {self.shown_path} is not valid JSON ({exc}); "
                "fix it (an unresolved merge?) or delete it",
            ) from None
        entries = data.get("counterexamples") if isinstance(data, dict) else None
        if not isinstance(entries, list):
            raise SpecError(spec_name, f"{self.shown_path} has no 'counterexamples' list")
        for i, entry in enumerate(entries):
            if (
                not isinstance(entry, dict)
                or not isinstance(entry.get("params"), dict)
                or isinstance(entry.get("episode_seed"), bool)
                or not isinstance(entry.get("episode_seed"), int)
            ):
                raise SpecError(
                    spec_name,
                    f"{self.shown_path}: counterexample {i} needs a 'params' mapping and an integer "
                    f"'episode_seed', got {entry!r}",
                )
        return entries

    def replay(
        self,
        spec: SafetySpec,
        policy: Policy,
        fixtures: Mapping[str, Any] | None = None,
        timeout: float | None = None,
    ) -> KnownCounterexamples:
        """Run every stored entry that fits ``spec``'s current bounds once, with its episode seed.

        Guarantees: one rollout per fitting entry, in file order, with the stored params written
        exactly (so the same policy reproduces the stored robustness bit for bit); entries that
        name other parameters or lie outside the bounds are returned in ``out_of_bounds`` with the
        reason; an entry whose rollout is an :class:`EnvironmentFault` (``timeout``: seconds a
        rollout may take) is returned in ``faults`` and the replay goes on. The file is not
        changed. Ctrl-C raises :class:`ReplayInterrupted` with the replays done so far.
        """
        known = KnownCounterexamples(self.path, self.shown_path)
        fitting = []
        for position, entry in enumerate(self.entries(spec.name), start=1):
            reason = _misfit(spec, entry["params"])
            if reason is None:
                fitting.append((position, entry))
            else:
                known.out_of_bounds.append((entry, reason))
        if not fitting:
            return known
        started = time.perf_counter()
        simulator = spec.simulator()
        try:
            env = simulator.env
            try:
                actor = policy.bind(env.observation_space, env.action_space)
            except PolicyError as exc:
                raise SpecError(spec.name, str(exc)) from exc
            known.horizon = simulator.horizon
            for position, entry in fitting:
                params = spec.space.to_params(spec.space.to_vector(entry["params"]))
                try:
                    trajectory = simulator.rollout(actor, params, entry["episode_seed"], timeout)
                except EnvironmentFault as fault:  # a finding about this entry; the others still run
                    fault.phase, fault.evaluation = "store replay", position
                    known.faults.append((entry, fault))
                    continue
                robustness = spec.robustness(trajectory, fixtures)
                known.replayed.append(Replayed(entry, trajectory, robustness, time.perf_counter() - started))
        except KeyboardInterrupt as interrupt:
            known.interrupted = True
            known.replay_s = time.perf_counter() - started
            raise ReplayInterrupted(known, str(interrupt)) from None
        finally:
            simulator.close()
        known.replay_s = time.perf_counter() - started
        return known

    def record(
        self,
        known: KnownCounterexamples,
        result: SpecResult,
        spec: SafetySpec,
        policy_path: str | dict[str, Any] | None,
    ) -> None:
        """Keep what this run's search found: one entry per failure mode (its representative),
        plus the shrunk and the most severe counterexample (``kind`` ``mode``, ``shrunk``,
        ``most_severe``); ``known.added`` counts the entries, ``known.new_modes`` the modes.

        Writes nothing when nothing failed, when a stored counterexample failed the spec or
        faulted (no search ran: nothing new was found) or when every entry is already stored: the
        file changes only when something is added, so a run that only replays the store leaves it
        byte for byte unchanged (a CI job commits only new entries). A write error goes to
        ``known.write_error`` and a :class:`StoreWarning`, not over the spec's own outcome.
        """
        if result.passed or known.findings:  # still-failing and faulting replays are stored already
            return
        found = [c for c in [*result.counterexamples, result.shrunk, result.most_severe] if c is not None]
        now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        policy = _policy_identity(policy_path)
        try:
            with _locked(self.root):
                entries = self.entries(spec.name)
                stored = {_key(e) for e in entries}
                for c in found:
                    kind = (
                        "shrunk"
                        if c is result.shrunk
                        else "most_severe"
                        if c is result.most_severe
                        else "mode"
                    )
                    entry = _entry(c, kind, result, spec, policy, now)
                    if _key(entry) not in stored:  # the most severe may be a mode's representative
                        entries.append(entry)
                        stored.add(_key(entry))
                        known.added += 1
                if not known.added:
                    return
                known.new_modes = len(result.failure_modes)
                document = {
                    "format": FORMAT,
                    "nodeid": self.nodeid,
                    "spec": spec.name,
                    "counterexamples": entries,
                }
                write_atomic(self.path, dumps(document) + "\n")
        except OSError as exc:
            known.write_error = f"{self.shown_path}: {exc}"
            warnings.warn(
                StoreWarning(f"could not write the counterexample store {known.write_error}"), stacklevel=2
            )


def dumps(value: Any, indent: str = "") -> str:
    """JSON with sorted keys, one key per line, and lists of numbers on one line (a bound, a
    state vector), so that a changed value is a one-line diff. ``json.loads`` reads it back equal.
    """
    inner = indent + "  "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(str(k))}: {dumps(value[k], inner)}" for k in sorted(value)]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + ",\n".join(inner + dumps(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value)


def _misfit(spec: SafetySpec, params: Mapping[str, Any]) -> str | None:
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


def _key(entry: Mapping[str, Any]) -> tuple[str, int]:
    return json.dumps(entry["params"], sort_keys=True), int(entry["episode_seed"])


def _bounds(spec: SafetySpec) -> dict[str, Any]:
    return {
        p.name: [[lo, hi] for lo, hi in zip(p.low, p.high, strict=True)]
        if p.vector
        else [p.low[0], p.high[0]]
        for p in spec.space.parameters
    }


def _entry(
    c: Counterexample, kind: str, result: SpecResult, spec: SafetySpec, policy: dict[str, Any], now: str
) -> dict[str, Any]:
    return {
        "params": c.params,
        "episode_seed": int(c.trajectory.seed),
        "robustness": c.robustness,
        "saddle_step": c.saddle_step,
        "kind": kind,
        "found_by": {"search": result.search, "seed": result.seed},
        "policy": policy,
        "bounds": _bounds(spec),
        "first_seen": now,
    }


def _policy_identity(path: str | dict[str, Any] | None) -> dict[str, Any]:
    """``{"file", "sha256"}`` of the ``--policy`` file, or the ``{"fixture": ...}`` given."""
    if isinstance(path, dict):
        return dict(path)
    if path is None:
        return {"file": None, "sha256": None}
    stat = os.stat(path)
    return {"file": Path(path).name, "sha256": _sha256(path, stat.st_mtime_ns, stat.st_size)}


@functools.lru_cache(maxsize=16)
def _sha256(path: str, mtime_ns: int, size: int) -> str:
    """The file's sha256; ``mtime_ns`` and ``size`` only key the cache."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``root/.lock`` (created with the store and its ``.gitignore``)."""
    root.mkdir(parents=True, exist_ok=True)
    ignore = root / ".gitignore"
    if not ignore.exists():
        write_atomic(ignore, "".join(f"{pattern}\n" for pattern in _IGNORED))
    with open(root / ".lock", "a") as handle:
        if fcntl is not None:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def store_summary(section: Mapping[str, Any] | None) -> str:
    """What the store contributed to a passing spec, for ``-v`` output ("" when nothing)."""
    if not section or not (section["replayed"] or section["out_of_bounds"]):
        return ""
    text = f"; store: {section['replayed']} replayed, {section['now_passing']} now pass"
    if section["out_of_bounds"]:
        text += f", {section['out_of_bounds']} out of bounds (not replayed)"
    return text
