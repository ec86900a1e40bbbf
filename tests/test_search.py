"""The BO loop's trust region and initial design, on analytic problems (no simulator)."""

import numpy as np
import pytest

from pytest_policysafety.search import trust_region
from pytest_policysafety.search.bo import (
    DESIGN_CORNERS,
    DESIGN_POINTS,
    BayesianSearch,
    RandomSearch,
    axis_moves,
    choose_batch,
    initial_design,
)
from pytest_policysafety.search.gp import PredicateGP
from pytest_policysafety.search.regions import FailureRegions
from pytest_policysafety.search.trust_region import TrustRegion


def _record(search, f, dim, budget, seed, stop_at_failure=False):
    """The points (n, dim) ``search`` evaluates on ``f`` (m, dim) -> (m,), and the values (n,)."""
    points, values = [], []

    class Found(Exception):
        pass

    def evaluate(us):
        ys = f(us)
        points.extend(us)
        values.extend(ys)
        if stop_at_failure and (ys < 0).any():
            raise Found
        return [{"f": float(y)} for y in ys]

    try:
        search.run(evaluate, FailureRegions(dim, 0.1), budget, seed)
    except Found:
        pass
    return np.array(points), np.array(values)


def _sphere_40d(us):
    """40 parameters of which 4 matter: fails within 0.16 of (0.2, 0.2, 0.2, 0.2) in them."""
    return np.linalg.norm(us[:, [0, 13, 26, 39]] - 0.2, axis=1) - 0.16


def test_the_trust_region_box_is_narrow_where_the_length_scale_is_short_and_inside_the_cube():
    region = TrustRegion(dim=3, batch=4)
    low, high = region.bounds(np.array([0.5, 0.5, 0.95]), np.array([0.1, 1.0, 10.0]))
    sides = high - low
    assert sides[0] < sides[1]  # short length scale, narrow side
    assert np.all(low >= 0) and np.all(high <= 1)
    assert high[2] == 1.0  # clipped at the cube's face
    # the side is L * l_j / geomean(l): geomean(0.1, 1, 10) = 1, so 0.8 * 0.1 in dimension 0
    assert sides[0] == pytest.approx(trust_region.INITIAL_LENGTH * 0.1)


def test_trust_region_candidates_lie_in_the_box_and_move_about_20_of_40_coordinates():
    region = TrustRegion(dim=40, batch=4)
    centre = np.full(40, 0.5)
    scales = np.linspace(0.1, 2.0, 40)
    candidates = region.candidates(centre, scales, 512, np.random.default_rng(0))
    low, high = region.bounds(centre, scales)
    assert candidates.shape == (512, 40)
    assert np.all(candidates >= low) and np.all(candidates <= high)
    moved = (candidates != centre).sum(1)
    assert moved.min() >= 1
    assert 15 <= moved.mean() <= 25
    again = region.candidates(centre, scales, 512, np.random.default_rng(0))
    assert np.array_equal(candidates, again)  # a function of the generator


def test_the_trust_region_grows_after_successes_shrinks_after_failures_and_restarts():
    region = TrustRegion(dim=8, batch=4)  # failure tolerance ceil(max(4 / 4, 8 / 4)) = 2
    for _ in range(trust_region.SUCCESS_TOLERANCE):
        region.update(improved=True)
    assert region.length == 2 * trust_region.INITIAL_LENGTH
    region.update(improved=True)
    region.update(improved=False)  # a failure clears the run of successes
    region.update(improved=False)
    assert region.length == trust_region.INITIAL_LENGTH
    for _ in range(2 * 7):  # halved 7 times: 0.8 / 128 < 2^-7, so back to the start
        region.update(improved=False)
    assert region.length == trust_region.INITIAL_LENGTH


def test_the_initial_design_is_four_distinct_corners_then_sobol_points_inside():
    assert (DESIGN_POINTS, DESIGN_CORNERS) == (8, 4)
    design = initial_design(7, 8, np.random.default_rng(0))
    assert design.shape == (8, 7)
    assert np.all((design[:4] == 0) | (design[:4] == 1))
    assert len({tuple(c) for c in design[:4]}) == 4  # four distinct corners
    assert np.all((design[4:] > 0) & (design[4:] < 1))  # then Sobol points inside the cube
    # a 1-D cube has two corners: no corner is repeated (a repeated point makes K singular)
    line = initial_design(1, 8, np.random.default_rng(0))
    assert sorted(line[:2, 0]) == [0.0, 1.0] and np.all((line[2:] > 0) & (line[2:] < 1))
    assert len(initial_design(40, 3, np.random.default_rng(0))) == 3  # never more than asked


def test_the_search_evaluates_the_initial_design_first_as_one_batch():
    batches = []

    def evaluate(us):
        batches.append(us.copy())
        return [{"f": 1.0 + float(u.sum())} for u in us]

    BayesianSearch().run(evaluate, FailureRegions(5, 0.1), 20, seed=1)
    assert np.array_equal(batches[0], initial_design(5, 8, np.random.default_rng([1, 0xB0])))
    assert [len(b) for b in batches] == [8, 4, 4, 4]  # then batches of 4, to the budget exactly


def test_same_seed_same_points_bit_for_bit_and_another_seed_searches_differently():
    a, _ = _record(BayesianSearch(), _sphere_40d, 40, 60, seed=3)
    b, _ = _record(BayesianSearch(), _sphere_40d, 40, 60, seed=3)
    c, _ = _record(BayesianSearch(), _sphere_40d, 40, 60, seed=4)
    assert len(a) == 60  # the budget is honoured exactly
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_after_a_failure_a_batch_spreads_over_candidate_modes_instead_of_crowding_the_best():
    # data in x0 >= 0.5 only, failing near x0 = 0.9; the pool: 20 near-copies of the best
    # candidate there, and one point of the unexplored half
    rng = np.random.default_rng(0)
    x = rng.random((30, 2)) * [0.5, 1.0] + [0.5, 0.0]
    y = 1.0 - 2.0 * np.exp(-(((x[:, 0] - 0.9) / 0.1) ** 2))
    gp = PredicateGP(2, seed=0)
    gp.fit(x, y, optimise=True)
    crowd = np.array([0.9, 0.5]) + 1e-3 * rng.standard_normal((20, 2))
    pool = np.vstack([crowd, [[0.1, 0.5]]])
    allowed = np.ones(len(pool), bool)
    picks = np.array(choose_batch(pool, allowed, [(gp, 0.0)], 4, rng))  # failed: incumbent 0
    assert len(np.unique(picks, axis=0)) == 4
    assert (picks[:, 0] == 0.1).sum() == 1  # the unexplored half is in the batch
    before = np.array(choose_batch(pool, allowed, [(gp, 2.0)], 4, rng))  # no failure yet
    assert (np.abs(before[:, 0] - 0.9) < 0.01).all()  # the plain top 4: all in the crowd
    assert np.array_equal(picks, np.array(choose_batch(pool, allowed, [(gp, 0.0)], 4, rng)))


def test_axis_moves_redraw_one_coordinate_of_the_centre_over_the_whole_range():
    centre = np.full(6, 0.5)
    moves = axis_moves(centre, 200, np.random.default_rng(0))
    changed = moves != centre
    assert moves.shape == (200, 6)
    assert (changed.sum(1) <= 1).all() and changed.any(0).all()  # one coordinate each, every one
    assert moves.min() >= 0.0 and moves.max() <= 1.0 and np.ptp(moves[changed]) > 0.8


def test_a_stalled_search_is_still_the_same_points_for_the_same_seed():
    # never fails and soon stops improving: the stall rule adds its candidates in 8 of the batches
    def bowl(us):
        return 1.0 + np.linalg.norm(us[:, :2] - 0.3, axis=1)

    a, _ = _record(BayesianSearch(), bowl, 10, 100, seed=5)
    b, _ = _record(BayesianSearch(), bowl, 10, 100, seed=5)
    assert len(a) == 100 and np.array_equal(a, b)


def test_bo_finds_a_small_failure_region_among_40_parameters_far_sooner_than_random():
    # the failing set is about 0.3% of the cube: random search needs about 300 points by median
    bo, rnd = [], []
    for seed in range(3):
        for search, counts in ((BayesianSearch(), bo), (RandomSearch(batch=1), rnd)):
            _, values = _record(search, _sphere_40d, 40, 300, seed, stop_at_failure=True)
            counts.append(len(values) if (values < 0).any() else 301)
    assert np.median(bo) <= 60
    assert np.median(bo) * 3 <= np.median(rnd)
