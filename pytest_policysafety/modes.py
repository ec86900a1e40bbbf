"""Failure modes of a spec's result: its failing rollouts grouped by the failure region that
connects them (the rule is :func:`.search.regions.group_failures`; docs/falsification.md)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from .result import Counterexample, FailureMode, SpecResult
from .search.regions import group_failures
from .space import ParameterSpace


def mode_groups(result: SpecResult, space: ParameterSpace) -> list[list[int]]:
    """Indices into ``result.failures``, one list per failure mode, largest mode first.

    The GPs are fitted on every search rollout (``result.evaluations``) plus the failures that
    are not among them (certification's, a store's replays); seeded by ``result.seed``, so the
    same result gives the same modes.
    """
    rows = [space.to_unit(space.to_vector(e.params)) for e in result.evaluations]
    robustness = [e.robustness for e in result.evaluations]
    row_of = []
    for c in result.failures:
        if c.evaluation is not None and c.certification is None and c.evaluation <= len(rows):
            row_of.append(c.evaluation - 1)
        else:
            row_of.append(len(rows))
            rows.append(space.to_unit(space.to_vector(c.params)))
            robustness.append(c.robustness)
    failure_at = {row: i for i, row in enumerate(row_of)}
    groups = group_failures(np.array(rows), robustness, result.seed)
    return [[failure_at[row] for row in group if row in failure_at] for group in groups]


def most_severe(failures: list[Counterexample]) -> Counterexample:
    """The failure with the lowest robustness (the first of equals)."""
    return min(failures, key=lambda c: min(c.robustness.values()))


def failure_modes(
    result: SpecResult, space: ParameterSpace, groups: list[list[int]], representatives: list[Counterexample]
) -> list[FailureMode]:
    """One :class:`FailureMode` per group of ``result.failures``, with its representative."""
    modes = []
    for group, representative in zip(groups, representatives, strict=True):
        members = [result.failures[i] for i in group]
        vectors = np.array([space.to_vector(c.params) for c in members])
        violated = {k for c in members for k in c.violated}
        modes.append(
            FailureMode(
                count=len(members),
                representative=representative,
                lower=space.to_params(vectors.min(0)),
                upper=space.to_params(vectors.max(0)),
                predicates=[k for k in members[0].robustness if k in violated],
            )
        )
    return modes


def group_into_modes(
    result: SpecResult,
    space: ParameterSpace,
    with_saddle: Callable[[Counterexample], Counterexample],
    groups: list[list[int]] | None = None,
) -> None:
    """Group ``result.failures`` into ``result.failure_modes``, largest first.

    Each failure's ``region`` becomes its mode's index; ``counterexamples`` are the modes' most
    severe failures (``with_saddle`` applied: it adds the saddle step), which are also the modes'
    representatives until a shrunk counterexample replaces one; ``most_severe`` the lowest.
    ``groups``: indices into ``result.failures`` per mode, largest first, when the modes are
    known already (stored counterexamples carry theirs); default :func:`mode_groups`.
    """
    started = time.perf_counter()
    if groups is None:
        groups = mode_groups(result, space)
    result.timing["modes_s"] = result.timing.get("modes_s", 0.0) + time.perf_counter() - started
    for mode, group in enumerate(groups):
        for i in group:
            result.failures[i] = dataclasses.replace(result.failures[i], region=mode)
    result.counterexamples = [with_saddle(most_severe([result.failures[i] for i in g])) for g in groups]
    result.most_severe = most_severe(result.counterexamples)
    result.failure_modes = failure_modes(result, space, groups, result.counterexamples)


def represent_by(result: SpecResult, shrunk: Counterexample, mode: int, space: ParameterSpace) -> None:
    """Make ``shrunk`` the representative of failure mode ``mode`` (and its counterexample); the
    mode's box grows to hold it (shrinking moves toward the nominal point, often out of the box
    the search's failures span)."""
    old = result.failure_modes[mode]
    point = space.to_vector(shrunk.params)
    lower = space.to_params(np.minimum(space.to_vector(old.lower), point))
    upper = space.to_params(np.maximum(space.to_vector(old.upper), point))
    result.failure_modes[mode] = dataclasses.replace(old, representative=shrunk, lower=lower, upper=upper)
    result.counterexamples[mode] = shrunk
