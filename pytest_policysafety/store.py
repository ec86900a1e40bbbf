"""The counterexample store: a spec's failure modes, kept as reviewable JSON and replayed first.

Layout, under the store directory (default ``<rootdir>/.policysafety``): one file per spec, named
from the test's node id, not from the spec's body, so entries survive editing the body::

    example_project/test_cartpole.py::test_pole_upright_with_heavier_pole
    -> example_project/test_cartpole/test_pole_upright_with_heavier_pole.json

Each file is ``{"format": 1, "nodeid", "spec", "counterexamples": [entry, ...]}``, pretty-printed
with sorted keys, entries in the order they were first found. An entry is one failing rollout:
``params``, ``episode_seed``, ``robustness`` and ``saddle_step`` as found, ``kind`` (``mode``: a
failure mode's representative, ``shrunk``, ``most_severe``; ``refinement``: a failure known at
the end of ``pytest --refine`` that the policy it wrote still fails; files written before failure
modes also hold ``distinct``), ``mode`` (the index of its failure mode in the run that found it:
the entries of one run with one ``mode`` replay as one known mode), ``found_by`` (search and seed;
``{"search": "refinement", "seed": <--refine-seed>}`` for the refinement's),
``policy`` (file name and sha256, or ``{"fixture": "<file>::safety_policy"}`` for a policy given
in code), the spec's ``bounds`` at the time and ``first_seen`` (UTC; files written by earlier
versions also hold a ``last_seen``, kept as it was). Entries with the same params and episode
seed are one entry. A run that adds nothing writes nothing: replaying the store leaves it byte
for byte unchanged.

Writes are atomic (a temporary file, fsynced, then ``os.replace``): a reader, or a run after an
interruption, sees the old file or the new one, never a torn one. Each read-modify-write holds an
exclusive ``fcntl.flock`` on ``<store>/.lock``, so concurrent sessions and ``pytest -n`` workers
lose no entry.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import SpecError
from .files import write_atomic
from .result import SpecResult
from .spec import SafetySpec

if TYPE_CHECKING:
    from .known import KnownCounterexamples

try:
    import fcntl
except ImportError:  # Windows: atomic replace still prevents torn files; no cross-process lock
    fcntl = None  # type: ignore[assignment]

FORMAT = 1
#: Kept out of version control by the ``.gitignore`` the store writes into its directory.
_IGNORED = (".lock", "*.tmp")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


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


def provenance(entry: Mapping[str, Any]) -> str:
    """Where a stored entry came from: when it was first seen, which search found it on which policy."""
    found = entry.get("found_by") or {}
    policy = entry.get("policy") or {}
    digest = str(policy.get("sha256", ""))[:12]
    source = (
        f"the fixture {policy['fixture']}"
        if "fixture" in policy
        else f"{policy.get('file')} (sha256 {digest}...)"
    )
    if found.get("search") == "refinement":  # left failing by the policy pytest --refine wrote
        by = f"left failing by pytest --refine (--refine-seed {found.get('seed')}) in policy {source}"
    else:
        by = (
            f"found by {found.get('search')} search"
            + (f" (batch {found['batch']})" if "batch" in found else "")
            + f" with seed {found.get('seed')} on policy {source}"
        )
    return (
        f"first seen {entry.get('first_seen')}, "
        + (f"last seen {entry['last_seen']}, " if "last_seen" in entry else "")
        + by
    )


class CounterexampleStore:
    """One spec's entries in the store directory ``root``: read them, add what a search found.

    ``shown_from``: messages show the file relative to this directory; ``policy``: the provenance
    recorded with new entries, the ``--policy`` path (its file name and sha256 are stored) or
    ``{"fixture": "<file>::safety_policy"}`` for a policy given in code.
    """

    def __init__(
        self,
        root: str | Path,
        nodeid: str,
        shown_from: str | Path | None = None,
        policy: str | dict[str, Any] | None = None,
    ) -> None:
        self.root = Path(root)
        self.nodeid = nodeid
        self.policy = policy
        self.path = spec_file(self.root, nodeid)
        base = Path(shown_from) if shown_from is not None else None
        self.shown_path = (
            str(self.path.relative_to(base))
            if base is not None and self.path.is_relative_to(base)
            else str(self.path)
        )

    def entries(self, spec_name: str) -> list[dict[str, Any]]:
        """The stored entries, in file order; [] when the file does not exist.

        Raises :class:`SpecError` naming the file when it is not a store file (bad JSON or text
        that is not UTF-8, an unresolved merge, an entry without ``params`` or ``episode_seed``)
        or cannot be read (a directory, a loop of symbolic links, no permission).
        """
        try:
            return self._entries(spec_name)
        except OSError as exc:
            raise SpecError(
                spec_name,
                f"the counterexample store file {self.shown_path} cannot be read "
                f"({exc.strerror or exc}); fix it or delete it",
            ) from None

    def _entries(self, spec_name: str) -> list[dict[str, Any]]:
        """:meth:`entries`, but an ``OSError`` reading the file is raised as it is: under
        :meth:`add` it is a write's error, which does not stand in for the spec's verdict."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        except UnicodeDecodeError as exc:
            raise SpecError(
                spec_name,
                f"the counterexample store file {self.shown_path} is not UTF-8 text ({exc}); "
                "fix it or delete it",
            ) from None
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

    def record(self, known: KnownCounterexamples, result: SpecResult, spec: SafetySpec) -> None:
        """Keep what this run's search found: one entry per failure mode (its representative),
        plus the shrunk and the most severe counterexample (``kind`` ``mode``, ``shrunk``,
        ``most_severe``); ``known.added`` counts the entries, ``known.new_modes`` the modes.

        Writes nothing when nothing failed, when a stored counterexample failed the spec or
        faulted (no search ran: nothing new was found) or when every entry is already stored: the
        file changes only when something is added, so a run that only replays the store leaves it
        byte for byte unchanged (a CI job commits only new entries). A write error (or a
        file that stopped being a store file during the run) goes to ``known.write_error`` and a
        :class:`StoreWarning`, not over the spec's own outcome.
        """
        if result.passed or known.findings:  # still-failing and faulting replays are stored already
            return
        found = [c for c in [*result.counterexamples, result.shrunk, result.most_severe] if c is not None]
        found_by = {"search": result.search, "seed": result.seed} | (
            {"batch": result.named_batch} if result.named_batch is not None else {}
        )
        entries = [
            new_entry(
                c.params,
                c.trajectory.seed,
                c.robustness,
                c.saddle_step,
                "shrunk" if c is result.shrunk else "most_severe" if c is result.most_severe else "mode",
                c.region,
                found_by,
            )
            for c in found
        ]
        try:
            known.added = self.add(spec, entries)
        except (OSError, SpecError) as exc:  # the file went bad during the run: a write's error
            if isinstance(exc, SpecError):  # its problem names the file
                known.write_error = exc.problem
                warning = f"could not write the counterexample store: {exc.problem}"
            else:
                known.write_error = f"{self.shown_path}: {exc}"
                warning = f"could not write the counterexample store {known.write_error}"
            warnings.warn(StoreWarning(warning), stacklevel=2)
            return
        if known.added:
            known.new_modes = len(result.failure_modes)

    def add(self, spec: SafetySpec, entries: Sequence[Mapping[str, Any]]) -> int:
        """Append the ``entries`` (``params``, ``episode_seed``, ``robustness``, ``saddle_step``,
        ``kind``, ``mode``, ``found_by``) that the file does not hold yet (same params and episode
        seed; the first of equal ones), each with this store's ``policy``, the spec's ``bounds``
        and ``first_seen`` now; returns how many were added.

        The file is written (atomically, under the store's lock) only when one is added. Raises
        :class:`SpecError` when the file is not a store file, ``OSError`` when it cannot be written.
        """
        now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        try:
            identity = _policy_identity(self.policy)
        except OSError as exc:  # the policy file went away during the run
            raise OSError(
                f"cannot read the policy file {self.policy} for the entries' provenance: {exc}"
            ) from None
        extra = {"policy": identity, "bounds": _bounds(spec), "first_seen": now}
        with _locked(self.root):
            stored = self._entries(spec.name)
            keys = {_key(e, spec) for e in stored}
            added = 0
            for entry in entries:
                key = _key(entry, spec)
                if key not in keys:  # the most severe may be a mode's representative
                    stored.append({**entry, **extra})
                    keys.add(key)
                    added += 1
            if added:
                document = {
                    "format": FORMAT,
                    "nodeid": self.nodeid,
                    "spec": spec.name,
                    "counterexamples": stored,
                }
                write_atomic(self.path, dumps(document) + "\n")
            return added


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


def _key(entry: Mapping[str, Any], spec: SafetySpec) -> tuple[Any, int]:
    """An entry's identity: its params as the spec's point (``12`` and ``12.0`` are one value),
    or as their JSON when they do not fit the spec (another version's bounds), and its seed."""
    try:
        params: Any = tuple(float(v) for v in spec.space.to_vector(entry["params"]))
    except (SpecError, TypeError, ValueError):
        params = json.dumps(entry["params"], sort_keys=True)
    return params, int(entry["episode_seed"])


def _bounds(spec: SafetySpec) -> dict[str, Any]:
    return {
        p.name: [[lo, hi] for lo, hi in zip(p.low, p.high, strict=True)]
        if p.vector
        else [p.low[0], p.high[0]]
        for p in spec.space.parameters
    }


def new_entry(
    params: Mapping[str, Any],
    episode_seed: int,
    robustness: Mapping[str, float] | None,
    saddle_step: int | None,
    kind: str,
    mode: int,
    found_by: Mapping[str, Any],
) -> dict[str, Any]:
    """One failing rollout as :meth:`CounterexampleStore.add` takes it (the module's fields
    before ``policy``, ``bounds`` and ``first_seen``, which ``add`` fills in); ``robustness`` and
    ``saddle_step`` None for a rollout that faulted."""
    return {
        "params": params,
        "episode_seed": int(episode_seed),
        "robustness": robustness,
        "saddle_step": saddle_step,
        "kind": kind,
        "mode": mode,
        "found_by": found_by,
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
