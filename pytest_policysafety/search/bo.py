"""Bayesian-optimisation falsifier: one GP per predicate, Expected Improvement in a trust region,
region removal.

The initial design (:func:`initial_design`): :data:`DESIGN_POINTS` points, the first
:data:`DESIGN_CORNERS` of them distinct corners of the cube, the rest scrambled Sobol points.
Then each iteration (Algorithm 1 of Gangopadhyay & Dasgupta, NeurIPS 2021, with a trust region
after TuRBO-1, Eriksson et al., NeurIPS 2019):

1. Fit one :class:`PredicateGP` per predicate ``k`` (ARD Matern-5/2, length scales at most
   :data:`MAX_LENGTH_SCALE`) to the robustness values seen so far.
2. For each predicate, the incumbent ``best_k`` is the lowest robustness among evaluated points
   that lie outside every failure region, and at most 0 once ``k`` has failed anywhere:
   improving on it means a new low before the first failure, a new failure away from the modes
   already found after it.
3. Candidates: :data:`CANDIDATES` points of the trust region (:class:`.trust_region.TrustRegion`),
   a box around the centre ``c`` (the point of lowest ``min_k y_k / s_k`` outside the failure
   regions, ``s_k`` predicate ``k``'s output standard deviation) with sides proportional to the
   ARD length scales of the GP of the predicate lowest at ``c``. Once a failure is found, another
   :data:`CANDIDATES` Sobol points of the whole cube join them (the search then looks for other
   modes, which need not be near the centre). Without a centre (nothing outside the failure
   regions, or the batch after the region restarted), the whole cube's Sobol points alone.
   Before the first failure, when the last ``max(STALL_ROLLOUTS, d)`` rollouts since the region's
   last restart did not lower ``min_k y_k / s_k`` by :data:`STALL_DROP` of it (the region has
   converged on a local minimum above the failure level), :data:`AXIS_MOVES` candidates join
   them: the centre with one coordinate redrawn over the whole of [0, 1] (:func:`axis_moves`),
   which is how a search leaves a local minimum in a parameter the box is narrow in.
4. The batch (:func:`choose_batch`) scores the allowed candidates by ``max_k EI_k(u) / s_k``
   (predicates of different scales compete in the same units). Before the first failure it is
   the ``q`` of highest score; after it, a Kriging-believer batch (:func:`believer_batch`):
   each pick the best once the GPs are conditioned on their own means at the picks before it,
   so one batch can probe several new modes. Uniform random points stand in when fewer than
   ``q`` are allowed.
5. The region's side doubles after 3 batches in a row that lower ``min_k y_k / s_k``, halves
   after ``ceil(max(4 / q, d / q))`` that do not, and restarts (side 0.8, centre chosen among
   the points evaluated after the restart) when it falls below ``2^-7`` or a new failure is found.

Every choice is a function of the seed and the values returned: the same seed and the same
robustness give the same points, bit for bit, however many workers evaluate a batch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import qmc

from . import DEFAULT_BATCH, MAX_BATCH
from .acquisition import expected_improvement
from .gp import PredicateGP
from .regions import REMOVAL_MARGIN, FailureRegions, FoundModes
from .trust_region import TrustRegion

Evaluate = Callable[[np.ndarray], list[dict[str, float]]]
"""Evaluates a batch of points of the unit cube (q, dim); returns their robustness, in order."""

#: Points of the initial design (at most the budget).
DESIGN_POINTS = 8
#: Corners of the cube among them (at most ``2^d``): failures of control policies often sit at
#: extreme parameters, where a GP fitted to interior points has no reason to look first.
DESIGN_CORNERS = 4
#: Candidates scored per batch.
CANDIDATES = 1024
assert CANDIDATES >= MAX_BATCH  # a batch is picked among them
#: Before the first failure, the search has stalled when the last ``max(STALL_ROLLOUTS, d)``
#: rollouts since the region's last restart did not lower the best value by ``STALL_DROP`` of it.
STALL_ROLLOUTS = 40
STALL_DROP = 0.01
#: Candidates added while stalled: the centre with one coordinate redrawn over the whole of [0, 1].
AXIS_MOVES = 1024
#: Upper bound of the search GPs' length scales, in sides of the cube: past 10 a dimension is
#: already flat to the kernel (correlation above 0.99 across the cube), and the old bound of 100
#: let the ignored dimensions' scales squeeze the trust region's box in the ones that matter
#: (its sides are relative to the scales' geometric mean). Chosen on tuning seeds 100-119
#: (``benchmarks/search_variants.py``); the grouping of failures into modes keeps the GP's bound.
MAX_LENGTH_SCALE = 10.0


def sobol_points(dim: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """The first ``n`` points (n, dim) of a scrambled Sobol sequence seeded from ``rng``."""
    engine = qmc.Sobol(dim, scramble=True, seed=rng)
    m = max(0, int(np.ceil(np.log2(max(n, 1)))))
    return engine.random_base2(m)[:n]


def initial_design(dim: int, n: int, rng: np.random.Generator, corners: int = DESIGN_CORNERS) -> np.ndarray:
    """``n`` points (n, dim): ``min(corners, 2^dim, n)`` distinct corners of the cube (Sobol
    points rounded to 0 or 1, so they spread over the corners), then Sobol points inside it."""
    picked = np.round(sobol_points(dim, max(corners, 1), rng))[:corners]
    _, first = np.unique(picked, axis=0, return_index=True)
    picked = picked[np.sort(first)][:n]
    return np.vstack([picked, sobol_points(dim, n - len(picked), rng)])


def axis_moves(centre: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, dim): ``centre`` (dim,) with one coordinate each, chosen uniformly, redrawn
    uniformly over [0, 1]."""
    moves = np.repeat(centre[None], n, axis=0)
    moves[np.arange(n), rng.integers(len(centre), size=n)] = rng.random(n)
    return moves


def _max_scaled_ei(posteriors: list[tuple[np.ndarray, np.ndarray, float, float]]) -> np.ndarray:
    """(m,): the largest of the predicates' EI, each over its output scale; ``posteriors``: per
    predicate its mean (m,), standard deviation (m,), incumbent and output scale ``s_k``."""
    scores = [expected_improvement(mean, std, best) / max(s, 1e-12) for mean, std, best, s in posteriors]
    return np.max(scores, axis=0)


def _scaled_ei(models: list[tuple[PredicateGP, float]]) -> Callable[[np.ndarray], np.ndarray]:
    """``u`` (m, dim) -> (m,): the largest of the predicates' EI, each over its output scale."""

    def acquisition(u: np.ndarray) -> np.ndarray:
        return _max_scaled_ei([(*gp.predict(u), best, gp.y_scale) for gp, best in models])

    return acquisition


def choose_batch(
    pool: np.ndarray,
    allowed: np.ndarray,
    models: list[tuple[PredicateGP, float]],
    q: int,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """``q`` points (each (dim,)) among the allowed candidates of ``pool`` (m, dim), ``allowed``
    (m,) bool, scored by ``max_k EI_k / s_k`` over ``models`` (each a GP and its incumbent);
    uniform random points stand in when fewer than ``q`` are allowed.

    Before any predicate has failed (every incumbent above 0): the ``q`` of highest score, best
    first. After (:func:`believer_batch`): each pick the best under the posteriors conditioned on
    the picks before it, so a batch spreads over several candidate modes instead of crowding one.
    """
    if q > 1 and any(best <= 0 for _, best in models):
        picks = believer_batch(pool, allowed, models, q)
    else:
        picks = top_scored(pool, allowed, models, q)
    return picks + [rng.random(pool.shape[1]) for _ in range(q - len(picks))]


def top_scored(
    pool: np.ndarray, allowed: np.ndarray, models: list[tuple[PredicateGP, float]], q: int
) -> list[np.ndarray]:
    """At most ``q`` allowed points of ``pool`` (m, dim), those of highest ``max_k EI_k / s_k``,
    best first (fewer when fewer are allowed)."""
    scores = np.where(allowed, _scaled_ei(models)(pool), -np.inf)
    top = np.argsort(-scores, kind="stable")[:q]
    return [pool[j] for j in top if np.isfinite(scores[j])]


def believer_batch(
    pool: np.ndarray, allowed: np.ndarray, models: list[tuple[PredicateGP, float]], q: int
) -> list[np.ndarray]:
    """At most ``q`` distinct allowed points of ``pool`` (m, dim) (fewer when fewer are allowed),
    picked in turn: each the allowed candidate of highest ``max_k EI_k / s_k`` after every GP
    has been conditioned on its own posterior mean at the earlier picks (Kriging believer,
    :class:`.gp.Believer`: the variance near a pick shrinks, so its neighbours lose the EI it
    took) and each incumbent lowered to that mean where it is lower.

    Chosen on tuning seeds 100-119 of ``benchmarks/failure_modes.py``'s three-balls problem
    (``--variant fantasy-after-failure``): all three failure modes in 19 of 20 seeds against 17
    with the plain top ``q``; before the first failure it made no difference that held
    (``benchmarks/search_variants.py``, docs/benchmarks.md), so the first failure's search keeps
    the plain top ``q``."""
    believers = [gp.believer(pool) for gp, _ in models]
    scales = [gp.y_scale for gp, _ in models]
    bests = [best for _, best in models]
    allowed = allowed.copy()
    picks: list[np.ndarray] = []
    for _ in range(q):
        posteriors = [(b.mean, b.std, best, s) for b, best, s in zip(believers, bests, scales, strict=True)]
        scores = np.where(allowed, _max_scaled_ei(posteriors), -np.inf)
        j = int(np.argmax(scores))
        if not np.isfinite(scores[j]):
            break
        picks.append(pool[j])
        allowed[j] = False
        for b in believers:
            b.observe(j)
        bests = [min(best, float(b.mean[j])) for b, best in zip(believers, bests, strict=True)]
    return picks


class BayesianSearch:
    """Propose-evaluate loop in batches of ``batch`` points (the module docstring's algorithm).

    ``refit_every``: evaluations between hyperparameter refits. ``design``, ``corners``: the
    initial design's size and its corners. The batch size, not the number of workers that
    evaluate it, fixes the points: the same seed gives the same search whatever runs it.
    """

    name = "bo"

    def __init__(
        self,
        candidates: int = CANDIDATES,
        refit_every: int = 10,
        batch: int = DEFAULT_BATCH,
        *,
        design: int = DESIGN_POINTS,
        corners: int = DESIGN_CORNERS,
    ) -> None:
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        self.candidates = candidates
        self.refit_every = refit_every
        self.batch = batch
        self.design = design
        self.corners = corners

    def run(self, evaluate: Evaluate, regions: FailureRegions, budget: int, seed: int) -> None:
        """Evaluate exactly ``budget`` points of the unit cube, in batches of at most ``batch``
        after the initial design."""
        dim = regions.dim
        rng = np.random.default_rng([seed, 0xB0])
        design = initial_design(dim, min(budget, max(1, self.design)), rng, self.corners)
        xs: list[np.ndarray] = list(design)
        ys: list[dict[str, float]] = list(evaluate(design))
        gps: dict[str, PredicateGP] = {}
        region = TrustRegion(dim, self.batch)
        last_refit = -self.refit_every
        failures_seen = 0
        last_batch = 0
        since = 0  # the region's centre is chosen among the points evaluated from here on
        while len(xs) < budget:
            x = np.array(xs)
            optimise = len(xs) - last_refit >= self.refit_every
            if optimise:
                last_refit = len(xs)
            names = list(ys[0])
            observed = {k: np.array([r[k] for r in ys]) for k in names}
            for k in names:
                gps.setdefault(k, PredicateGP(dim, seed, MAX_LENGTH_SCALE)).fit(
                    x, observed[k], optimise=optimise
                )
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
            scales = {k: max(gps[k].y_scale, 1e-12) for k in names}
            scaled = np.min([observed[k] / scales[k] for k in names], axis=0)  # (n,)
            failing = int((scaled < 0).sum())
            if failing > failures_seen:  # a new failure: the region starts again elsewhere
                region.restart()
                failures_seen, since = failing, len(xs)
            elif last_batch:  # did the last batch lower the lowest value before it (in today's scales)?
                before = scaled[:-last_batch].min()
                if region.update(bool(scaled[-last_batch:].min() < before - 1e-3 * abs(before))):
                    since = len(xs)
            eligible = allowed_seen.copy()
            eligible[:since] = False
            if eligible.any():
                i = int(np.flatnonzero(eligible)[np.argmin(scaled[eligible])])
                lead = gps[min(names, key=lambda k: observed[k][i] / scales[k])]
                pool = region.candidates(x[i], lead.length_scales, self.candidates, rng)
            else:
                pool = sobol_points(dim, self.candidates, rng)
            window = max(STALL_ROLLOUTS, dim)
            if not failures_seen and eligible.any() and len(xs) - since > window:
                before = scaled[:-window].min()
                if not scaled[-window:].min() < before - STALL_DROP * abs(before):  # stalled
                    pool = np.vstack([pool, axis_moves(x[i], AXIS_MOVES, rng)])
            if failures_seen and eligible.any():  # looking for other modes: the whole cube as well
                pool = np.vstack([pool, sobol_points(dim, self.candidates, rng)])
            q = min(self.batch, budget - len(xs))
            picks = choose_batch(pool, allowed(pool), [(gps[k], best[k]) for k in names], q, rng)
            ys.extend(evaluate(np.array(picks)))
            xs.extend(picks)
            last_batch = len(picks)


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
