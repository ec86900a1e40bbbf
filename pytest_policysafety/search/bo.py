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
from .regions import REMOVAL_MARGIN, FailureRegions, FoundModes

Evaluate = Callable[[np.ndarray], list[dict[str, float]]]
"""Evaluates a batch of points of the unit cube (q, dim); returns their robustness, in order."""


def sobol_points(dim: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """The first ``n`` points (n, dim) of a scrambled Sobol sequence seeded from ``rng``."""
    engine = qmc.Sobol(dim, scramble=True, seed=rng)
    m = max(0, int(np.ceil(np.log2(max(n, 1)))))
    return engine.random_base2(m)[:n]


def _scaled_ei(models: list[tuple[PredicateGP, float]]) -> Callable[[np.ndarray], np.ndarray]:
    """``u`` (m, dim) -> (m,): the largest of the predicates' EI, each over its output scale."""

    def acquisition(u: np.ndarray) -> np.ndarray:
        scores = [expected_improvement(*gp.predict(u), best) / max(gp.y_scale, 1e-12) for gp, best in models]
        return np.max(scores, axis=0)

    return acquisition


class BayesianSearch:
    """Propose-evaluate loop in batches of ``batch`` points.

    ``refit_every``: evaluations between hyperparameter refits. The points of a batch are picked
    one after another by the Kriging believer: after each pick, every predicate's GP is
    conditioned (hyperparameters fixed) on its own posterior mean there, as if that had been
    observed, so the next pick goes elsewhere. The batch size, not the number of workers that
    evaluate it, fixes the points: the same seed gives the same search whatever runs it.
    """

    name = "bo"

    def __init__(self, candidates: int = 1024, refit_every: int = 10, batch: int = 4) -> None:
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        self.candidates = candidates
        self.refit_every = refit_every
        self.batch = batch

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        """Evaluate exactly ``budget`` points of the unit cube, in batches of at most ``batch``."""
        dim = regions.dim
        rng = np.random.default_rng([seed, 0xB0])
        design = sobol_points(dim, min(budget, max(8, 2 * dim)), rng)
        xs: list[np.ndarray] = list(design)
        ys: list[dict[str, float]] = list(evaluate(design))
        gps: dict[str, PredicateGP] = {}
        last_refit = -self.refit_every
        while len(xs) < budget:
            x = np.array(xs)
            optimise = len(xs) - last_refit >= self.refit_every
            if optimise:
                last_refit = len(xs)
            names = list(ys[0])
            observed = {k: np.array([r[k] for r in ys]) for k in names}
            for k in names:
                gps.setdefault(k, PredicateGP(dim, seed)).fit(x, observed[k], optimise=optimise)
            # the GPs' estimate of the modes found so far; it follows the fantasies of a batch
            found = FoundModes(
                [(gps[k], x[observed[k] < 0]) for k in names],
                [REMOVAL_MARGIN * gps[k].y_scale for k in names],
            )

            def allowed(u: np.ndarray, found: FoundModes = found) -> np.ndarray:
                allowed = regions.allowed(u)
                allowed[allowed] = ~found.contains(u[allowed])
                return allowed

            allowed_seen = allowed(x)
            best = {}
            for k in names:
                best[k] = float(observed[k][allowed_seen].min()) if allowed_seen.any() else 0.0
                if (observed[k] < 0).any():  # a mode is found: improving means a new failure
                    best[k] = min(best[k], 0.0)
            picks: list[np.ndarray] = []
            believed: dict[str, list[float]] = {k: [] for k in names}
            for _ in range(min(self.batch, budget - len(xs))):
                if picks:  # Kriging believer: condition on the believed values of the picks so far
                    fantasy_x = np.vstack([x, picks])
                    for k in names:
                        gps[k].fit(fantasy_x, np.append(observed[k], believed[k]), optimise=False)
                acquisition = _scaled_ei([(gps[k], best[k]) for k in names])
                u = maximise(acquisition, sobol_points(dim, self.candidates, rng), allowed, rng)
                if u is None:  # every candidate lies in a failure region: sample anywhere
                    u = rng.random(dim)
                for k in names:
                    mean = float(gps[k].predict(u[None, :])[0][0])
                    believed[k].append(mean)
                    best[k] = min(best[k], mean)
                picks.append(u)
            ys.extend(evaluate(np.array(picks)))
            xs.extend(picks)


class RandomSearch:
    """Uniform random points of the unit cube, evaluated in batches: the baseline."""

    name = "random"

    def __init__(self, batch: int = 16) -> None:
        self.batch = batch

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        rng = np.random.default_rng([seed, 0xA7])
        points = rng.random((budget, regions.dim))
        for start in range(0, budget, self.batch):
            evaluate(points[start : start + self.batch])
