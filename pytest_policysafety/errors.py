"""Exceptions raised for bad input, each naming the spec or file and the problem."""

from __future__ import annotations


class SpecError(ValueError):
    """A safety spec is malformed: its bounds, options or returned robustness.

    The message starts with the spec's name so that a collection error or a failed run points at
    the spec to fix.
    """

    __module__ = "pytest_policysafety"

    def __init__(self, spec_name: str, problem: str) -> None:
        self.spec_name = spec_name
        self.problem = problem
        super().__init__(f"safety spec {spec_name!r}: {problem}")

    def __reduce__(self) -> tuple:  # pickles (from a worker process) with its notes
        return type(self), (self.spec_name, self.problem), self.__dict__


class PolicyError(ValueError):
    """A policy file cannot be loaded or does not fit the environment it is run in."""

    __module__ = "pytest_policysafety"


class EnvironmentFault(Exception):
    """The environment raised, returned NaN or inf, or overran the rollout timeout during a
    rollout: a finding about the parameters.

    ``step`` is the number of ``env.step`` calls made when it happened (0: in ``reset``; None: not
    known, for a rollout stopped from outside its process), so a NaN in ``observations[t]`` is
    reported at step ``t``. ``problem`` says what went wrong; for an exception it is also the
    ``__cause__``. ``phase`` is the part of the run that met it (``"search"``,
    ``"certification"``, ``"shrinking"``, ``"store replay"``) and ``evaluation`` the 1-based
    rollout within that phase, once known.
    """

    __module__ = "pytest_policysafety"

    def __init__(self, spec_name: str, params: dict, seed: int, step: int | None, problem: str) -> None:
        self.spec_name = spec_name
        self.params = params
        self.seed = seed
        self.step = step
        self.problem = problem
        self.evaluation: int | None = None
        self.phase = "search"
        where = "during" if step is None else "in reset of" if step == 0 else f"at step {step} of"
        super().__init__(
            f"safety spec {spec_name!r}: the environment failed {where} the rollout with params "
            f"{params} (seed {seed}): {problem}"
        )

    def __reduce__(self) -> tuple:  # pickles (from a worker process) with its notes
        args = (self.spec_name, self.params, self.seed, self.step, self.problem)
        return type(self), args, self.__dict__

    def to_json(self) -> dict:
        return {
            "params": self.params,
            "seed": self.seed,
            "step": self.step,
            "problem": self.problem,
            "evaluation": self.evaluation,
            "phase": self.phase,
        }


class RolloutTimeout(EnvironmentFault):
    """A rollout ran longer than the rollout timeout (``--safety-rollout-timeout``) and was stopped:
    by its own check between steps (``step`` known) or, stuck inside one call, by killing its
    worker process (``step`` None)."""

    __module__ = "pytest_policysafety"
