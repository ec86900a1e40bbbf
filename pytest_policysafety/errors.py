"""Exceptions raised for bad input, each naming the spec or file and the problem."""

from __future__ import annotations


class SpecError(ValueError):
    """A safety spec is malformed: its bounds, options or returned robustness.

    The message starts with the spec's name so that a collection error or a failed run points at
    the spec to fix.
    """

    def __init__(self, spec_name: str, problem: str) -> None:
        self.spec_name = spec_name
        self.problem = problem
        super().__init__(f"safety spec {spec_name!r}: {problem}")


class PolicyError(ValueError):
    """A policy file cannot be loaded or does not fit the environment it is run in."""
