"""The one place a rollout's outcome is recorded: Algorithm 1's "add the failure, remove its region".

The search, certification and the store replay all record through a :class:`FailureLog`, so a
failing rollout becomes the same :class:`~.result.Counterexample` whichever phase found it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .result import Counterexample, Evaluation, SpecResult
from .space import ParameterSpace
from .trajectory import Trajectory

if TYPE_CHECKING:
    from .search.regions import FailureRegions


class FailureLog:
    """Records one spec's rollouts into ``result``.

    Guarantees: :meth:`rollout` appends the next :class:`Evaluation` (1-based ``index``, in
    call order); a failing one (lowest robustness below 0) also joins ``result.failures`` with
    that index, and its point is removed from the search (``regions.add``, in the unit cube)
    when the log has ``regions``. :meth:`certification` adds only failing certification
    rollouts to ``result.failures`` (their count lives in the certificate), never to the
    evaluations or the regions.
    """

    def __init__(
        self, result: SpecResult, space: ParameterSpace, regions: FailureRegions | None = None
    ) -> None:
        self.result = result
        self.space = space
        self.regions = regions

    def rollout(self, trajectory: Trajectory, robustness: dict[str, float], elapsed_s: float) -> Evaluation:
        """Record a search (or store replay) rollout; ``elapsed_s``: seconds since its phase began."""
        result = self.result
        evaluation = Evaluation(len(result.evaluations) + 1, trajectory.params, robustness, elapsed_s)
        result.evaluations.append(evaluation)
        if evaluation.failed:
            result.failures.append(
                Counterexample(trajectory.params, robustness, None, trajectory, None, evaluation.index)
            )
            if self.regions is not None:
                self.regions.add(self.space.to_unit(self.space.to_vector(trajectory.params)))
        return evaluation

    def certification(self, index: int, trajectory: Trajectory, robustness: dict[str, float]) -> bool:
        """Record certification rollout ``index`` (1-based); True when it failed."""
        failed = min(robustness.values()) < 0
        if failed:
            self.result.failures.append(
                Counterexample(
                    trajectory.params, robustness, None, trajectory, None, None, certification=index
                )
            )
        return failed
