"""Running a ``@safety_spec`` as a pytest test: the search, the result on the item, the failure."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import pytest

from .errors import PolicyError, SpecError
from .falsify import SafetySpecFailure, find_counterexamples
from .options import read_options
from .policies import Policy
from .result import SpecResult, failure_message, failure_notes
from .spec import SafetySpec

RESULT_KEY = pytest.StashKey[SpecResult]()
#: The spec and the fixture values it ran with, for ``--refine``.
RUN_KEY = pytest.StashKey[tuple]()


def run_spec_test(spec: SafetySpec, policy: Policy, request: Any, fixtures: Mapping[str, Any]) -> None:
    """The body of a ``@safety_spec`` test: search, keep the result on the item, fail with notes."""
    __tracebackhide__ = True
    options = read_options(request.config)
    budget = options.budget if options.budget is not None else spec.budget
    seed = options.seed if options.seed is not None else spec.seed
    try:
        result = find_counterexamples(
            spec, policy, budget=budget, seed=seed, search=options.search, fixtures=fixtures
        )
    except (SpecError, PolicyError) as exc:  # bad input: the message says it all, not the engine's frames
        raise exc.with_traceback(None) from None
    except Exception as exc:  # an error of the spec: its traceback from the user's code on
        raise exc.with_traceback(_from_user_code(exc.__traceback__, spec)) from exc.__cause__
    request.node.stash[RESULT_KEY] = result
    request.node.stash[RUN_KEY] = (spec, dict(fixtures), budget, seed)
    if result.passed:
        return
    invocation_dir = request.config.invocation_params.dir
    policy_arg = options.policy
    if policy_arg and Path(policy_arg).is_relative_to(invocation_dir):
        policy_arg = str(Path(policy_arg).relative_to(invocation_dir))
    parts = ["pytest", f"--policy={policy_arg}", f"--safety-seed={seed}"]
    if options.search != "bo":
        parts.append(f"--safety-search={options.search}")
    if options.budget is not None:
        parts.append(f"--safety-budget={options.budget}")
    parts.append(f"'{request.node.nodeid}'")
    error = SafetySpecFailure(failure_message(result), result)
    for note in failure_notes(result, " ".join(parts)):
        error.add_note(note)
    raise error from _environment_cause(result)


def _environment_cause(result: SpecResult) -> BaseException | None:
    """The exception an environment raised in the fault that ended the search, with its traceback
    from the environment's own frames on (shown above the failure); None for other failures."""
    cause = result.fault.__cause__ if result.fault is not None else None
    if cause is None or cause.__traceback__ is None:
        return cause
    return cause.with_traceback(cause.__traceback__.tb_next or cause.__traceback__)


def _from_user_code(tb: TracebackType | None, spec: SafetySpec) -> TracebackType | None:
    """The part of ``tb`` from the first frame of the spec function, its ``setup`` or its ``env``
    callable on (all of ``tb`` when none is in it)."""
    codes = {getattr(f, "__code__", None) for f in (spec.fn, spec.setup, spec.env)} - {None}
    entry = tb
    while entry is not None and entry.tb_frame.f_code not in codes:
        entry = entry.tb_next
    return entry or tb
