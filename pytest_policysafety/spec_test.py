"""Running a ``@safety_spec`` as a pytest test: the search, the result on the item, the failure."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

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
    result = find_counterexamples(
        spec,
        policy,
        budget=budget,
        seed=seed,
        search=options.search,
        fixtures=fixtures,
        certify=options.certify,
        confidence=options.confidence,
    )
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
    if result.certificate is not None:
        parts.append(f"--safety-certify={options.certify:g}")
        if options.confidence != 0.95:
            parts.append(f"--safety-confidence={options.confidence:g}")
    parts.append(f"'{request.node.nodeid}'")
    error = SafetySpecFailure(failure_message(result), result)
    for note in failure_notes(result, " ".join(parts)):
        error.add_note(note)
    raise error
