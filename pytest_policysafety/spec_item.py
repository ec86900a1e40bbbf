"""Running a ``@safety_spec`` as a pytest test item: options, store or search, the result on the
item, the failure a user reads. The pytest layer: the engine never imports this module."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import pytest

from .errors import PolicyError, SpecError
from .falsify import SafetySpecFailure, SearchInterrupted, find_counterexamples
from .notes import failure_message, failure_notes
from .options import Options, flag_of, options_of
from .policies import Policy, as_policy
from .policy_fixture import POLICY_FIXTURE, policy_origin, provenance
from .progress import live_progress
from .report import spec_record
from .result import SpecResult
from .search import DEFAULT_BATCH
from .spec import SafetySpec
from .store import CounterexampleStore

RESULT_KEY = pytest.StashKey[SpecResult]()


@dataclass(frozen=True)
class ItemRun:
    """How a spec item ran, for ``--refine``: the spec, its fixture values, budget and seed."""

    spec: SafetySpec
    fixtures: dict[str, Any]
    budget: int
    seed: int


#: The spec and the fixture values it ran with, for ``--refine``.
RUN_KEY = pytest.StashKey[ItemRun]()
#: The report's ``store`` section of a spec, or None when the store is off.
STORE_KEY = pytest.StashKey[dict | None]()
#: The PNG plot of a failing spec under ``--safety-artifacts``, for pytest-html.
PLOT_KEY = pytest.StashKey[Path]()
#: ``<file>::safety_policy`` when the spec's policy came from a fixture override, else None.
ORIGIN_KEY = pytest.StashKey[str | None]()


def run_spec_item(
    spec: SafetySpec,
    policy: Policy,
    request: Any,
    fixtures: Mapping[str, Any],
    executor: Executor | None = None,
) -> None:
    """The body of a ``@safety_spec`` test: falsify the spec (the store's entries replayed first),
    keep the result on the item, fail with notes.

    Ctrl-C (or SIGTERM, which the plugin turns into it) at any phase keeps what was found: the
    store gets the counterexamples, the report the record (``interrupted``), then the interrupt
    goes on to stop the session.
    """
    __tracebackhide__ = True
    options = options_of(request.config)
    origin = policy_origin(request.node)
    request.node.stash[ORIGIN_KEY] = origin
    try:
        policy = as_policy(policy, origin or POLICY_FIXTURE)
    except PolicyError as exc:
        raise exc.with_traceback(None) from None
    budget = options.budget if options.budget is not None else spec.budget
    seed = options.seed if options.seed is not None else spec.seed
    store = None
    if options.store is not None:
        store = CounterexampleStore(
            options.store,
            request.node.nodeid,
            request.config.invocation_params.dir,
            # the store's provenance: the --policy file, or the fixture (the file never ran)
            policy=provenance(origin) or options.policy,
        )
    try:
        with live_progress(request.config, request.node.nodeid) as progress:
            result = find_counterexamples(
                spec,
                policy,
                budget=budget,
                seed=seed,
                search=options.search,
                batch=options.batch,
                fixtures=fixtures,
                workers=options.workers,
                executor=executor,
                progress=progress,
                certify=options.certify,
                confidence=options.confidence,
                rollout_timeout=options.rollout_timeout,
                store=store,
            )
    except SearchInterrupted as interrupt:  # keep what was found (the store has it), then let pytest stop
        reporter = request.config.pluginmanager.getplugin("policysafety-reporter")
        if reporter is not None:
            record = spec_record(request.node.nodeid, interrupt.result)
            known = interrupt.result.known
            record["store"] = known.summary() if known is not None else None
            reporter.add(record)
        raise
    except (SpecError, PolicyError) as exc:  # bad input: the message says it all, not the engine's frames
        raise exc.with_traceback(None) from None
    except Exception as exc:  # an error of the spec: its traceback from the user's code on
        raise exc.with_traceback(_from_user_code(exc.__traceback__, spec)) from exc.__cause__
    result.spec = request.node.name  # messages name the test with its parametrize id: test_x[150]
    request.node.stash[STORE_KEY] = result.known.summary() if result.known is not None else None
    request.node.stash[RESULT_KEY] = result
    request.node.stash[RUN_KEY] = ItemRun(spec, dict(fixtures), budget, seed)
    artifacts = None
    if options.artifacts is not None:
        from .artifacts import ArtifactWarning, write_spec_artifacts

        try:
            artifacts = write_spec_artifacts(
                options.artifacts, request.node.nodeid, spec, policy, result, fixtures, render=options.render
            )
        except OSError as exc:  # a full disk, a folder gone: the spec's verdict still stands
            problems = [f"could not write the artifacts of {request.node.nodeid}: {exc}"]
        else:
            problems = artifacts.problems
            if artifacts.plot is not None:
                request.node.stash[PLOT_KEY] = artifacts.plot
        for problem in problems:
            warnings.warn(ArtifactWarning(problem), stacklevel=1)
    if result.passed:
        if result.known is not None:
            result.known.warn()
        return
    error = SafetySpecFailure(failure_message(result), result)
    explain = lambda c: spec.explain(c.trajectory, c.robustness, fixtures)  # noqa: E731
    for note in failure_notes(result, reproduce_command(request, options, seed, result, origin), explain):
        error.add_note(note)
    if artifacts is not None and artifacts.files:
        error.add_note(artifacts.note())
    raise error from _environment_cause(result)


def reproduce_command(
    request: Any, options: Options, seed: int, result: SpecResult, origin: str | None
) -> str:
    """The command that re-runs this spec item as it ran: the options that changed its search
    (named by the options table), the seed, the node id."""
    invocation_dir = request.config.invocation_params.dir
    policy_arg = options.policy
    if policy_arg and Path(policy_arg).is_relative_to(invocation_dir):
        policy_arg = str(Path(policy_arg).relative_to(invocation_dir))
    given = {"policy": policy_arg if origin is None else None, "seed": seed}
    if options.search != "bo":
        given["search"] = options.search
    if options.bo_batch not in (None, DEFAULT_BATCH):
        given["batch"] = options.bo_batch
    if options.budget is not None:
        given["budget"] = options.budget
    if result.certificate is not None:
        given["certify"] = f"{options.certify:g}"
        if options.confidence != 0.95:
            given["confidence"] = f"{options.confidence:g}"
    parts = ["pytest", *(f"{flag_of(name)}={value}" for name, value in given.items() if value is not None)]
    return " ".join([*parts, f"'{request.node.nodeid}'"])


def _environment_cause(result: SpecResult) -> BaseException | None:
    """The exception an environment raised in the fault that ended a phase, with its traceback
    cut to the frames outside gymnasium and this package (shown above the failure; the frame
    that raised when every frame is theirs); None for other failures."""
    cause = result.fault.__cause__ if result.fault is not None else None
    if cause is None or cause.__traceback__ is None:
        return cause
    entries = []
    tb: TracebackType | None = cause.__traceback__
    while tb is not None:
        entries.append(tb)
        tb = tb.tb_next
    keep = [e for e in entries if not _library_frame(e)] or entries[-1:]
    trimmed = None
    for entry in reversed(keep):
        trimmed = TracebackType(trimmed, entry.tb_frame, entry.tb_lasti, entry.tb_lineno)
    return cause.with_traceback(trimmed)


def _library_frame(entry: TracebackType) -> bool:
    """A frame of gymnasium's or this package's own code."""
    import gymnasium

    filename = entry.tb_frame.f_code.co_filename
    roots = (Path(gymnasium.__file__).parent, Path(__file__).parent)
    return any(Path(filename).is_relative_to(root) for root in roots)


def _from_user_code(tb: TracebackType | None, spec: SafetySpec) -> TracebackType | None:
    """The part of ``tb`` from the first frame of the spec function, its ``setup`` or its ``env``
    callable on (all of ``tb`` when none is in it)."""
    codes = {getattr(f, "__code__", None) for f in (spec.fn, spec.setup, spec.env)} - {None}
    entry = tb
    while entry is not None and entry.tb_frame.f_code not in codes:
        entry = entry.tb_next
    return entry or tb
