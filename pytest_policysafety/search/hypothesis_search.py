"""Hypothesis as a search: its own generation plus ``target()`` on the worst robustness.

For comparison with the BO and random searches. Hypothesis stops exploring soon after the first
failing example, so the test body never fails: it records every evaluation and steers
generation towards violations with ``target(-min robustness)``.
"""

from __future__ import annotations

import numpy as np

from .bo import Evaluate
from .regions import FailureRegions


class HypothesisSearch:
    name = "hypothesis"

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        """Call ``evaluate`` at most ``budget`` times (fewer only if Hypothesis stops early)."""
        from hypothesis import HealthCheck, Phase, given, settings, target
        from hypothesis import seed as hypothesis_seed
        from hypothesis import strategies as st

        calls = 0
        unit = st.floats(0.0, 1.0, allow_nan=False)

        @hypothesis_seed(seed)
        @settings(
            max_examples=budget,
            database=None,
            deadline=None,
            phases=[Phase.generate, Phase.target],
            suppress_health_check=list(HealthCheck),
            report_multiple_bugs=False,
        )
        @given(st.lists(unit, min_size=regions.dim, max_size=regions.dim))
        def search(u: list[float]) -> None:
            nonlocal calls
            if calls >= budget:
                return
            calls += 1
            robustness = evaluate(np.array([u], dtype=float))[0]
            target(-min(robustness.values()), label="violation")

        search()
