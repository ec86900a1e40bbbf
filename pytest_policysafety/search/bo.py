"""Bayesian-optimisation falsifier: one GP per predicate, Expected Improvement, region removal.

Each iteration (Algorithm 1 of Gangopadhyay & Dasgupta, NeurIPS 2021):

1. Fit one :class:`PredicateGP` per predicate ``k`` to the robustness values seen so far.
2. For each predicate, the incumbent ``best_k`` is the lowest robustness among evaluated points
   that lie outside every failure region (0 when there is none): improving on it means finding a
   new low, or a new failure, away from the failures already found.
3. The next point maximises ``max_k EI_k(u) / s_k`` over the allowed part of the cube, where
   ``s_k`` is predicate ``k``'s output standard deviation, so predicates of different scales
   compete in the same units.

The initial design is a scrambled Sobol sequence of ``max(8, 2 d)`` points (at most the budget).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import qmc

from .acquisition import expected_improvement, maximise
from .gp import PredicateGP
from .regions import FailureRegions

Evaluate = Callable[[np.ndarray], dict[str, float]]


def sobol_points(dim: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """The first ``n`` points (n, dim) of a scrambled Sobol sequence seeded from ``rng``."""
    engine = qmc.Sobol(dim, scramble=True, seed=rng)
    m = max(0, int(np.ceil(np.log2(max(n, 1)))))
    return engine.random_base2(m)[:n]


class BayesianSearch:
    """Propose-evaluate loop; ``refit_every``: iterations between hyperparameter refits."""

    name = "bo"

    def __init__(self, candidates: int = 1024, refit_every: int = 10) -> None:
        self.candidates = candidates
        self.refit_every = refit_every

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        """Call ``evaluate`` exactly ``budget`` times on points of the unit cube."""
        dim = regions.dim
        rng = np.random.default_rng([seed, 0xB0])
        xs: list[np.ndarray] = []
        ys: list[dict[str, float]] = []
        for u in sobol_points(dim, min(budget, max(8, 2 * dim)), rng):
            ys.append(evaluate(u))
            xs.append(u)
        gps: dict[str, PredicateGP] = {}
        last_refit = -self.refit_every
        while len(xs) < budget:
            x = np.array(xs)
            optimise = len(xs) - last_refit >= self.refit_every
            if optimise:
                last_refit = len(xs)
            allowed_seen = regions.allowed(x)
            models = []
            for k in ys[0]:
                y = np.array([r[k] for r in ys])
                gp = gps.setdefault(k, PredicateGP(dim, seed))
                gp.fit(x, y, optimise=optimise)
                best = float(y[allowed_seen].min()) if allowed_seen.any() else 0.0
                models.append((gp, best, max(gp.y_scale, 1e-12)))

            def acquisition(u: np.ndarray, models: list = models) -> np.ndarray:
                scores = [expected_improvement(*gp.predict(u), best) / scale for gp, best, scale in models]
                return np.max(scores, axis=0)

            u = maximise(acquisition, sobol_points(dim, self.candidates, rng), regions.allowed, rng)
            if u is None:  # every candidate lies in a failure region: sample anywhere
                u = rng.random(dim)
            ys.append(evaluate(u))
            xs.append(u)


class RandomSearch:
    """Uniform random points of the unit cube: the baseline."""

    name = "random"

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        rng = np.random.default_rng([seed, 0xA7])
        for _ in range(budget):
            evaluate(rng.random(regions.dim))
