"""The GP posterior, Expected Improvement and the BO loop on analytic functions."""

import numpy as np
import pytest
from scipy.stats import norm
from sklearn.gaussian_process import GaussianProcessRegressor

from pytest_policysafety.search.acquisition import expected_improvement, maximise
from pytest_policysafety.search.bo import BayesianSearch, RandomSearch
from pytest_policysafety.search.gp import PredicateGP
from pytest_policysafety.search.regions import FailureRegions


def branin(u):
    """Branin on the unit square (minimum 0.397887 at three points)."""
    x1, x2 = 15 * u[..., 0] - 5, 15 * u[..., 1]
    return (
        (x2 - 5.1 / (4 * np.pi**2) * x1**2 + 5 / np.pi * x1 - 6) ** 2
        + 10 * (1 - 1 / (8 * np.pi)) * np.cos(x1)
        + 10
    )


def test_posterior_equals_scikit_learn_with_the_same_hyperparameters():
    rng = np.random.default_rng(0)
    x = rng.random((40, 3))
    y = np.sin(4 * x[:, 0]) + x[:, 1] ** 2 - x[:, 2]
    gp = PredicateGP(3, seed=0)
    gp.fit(x, y, optimise=True)
    reference = GaussianProcessRegressor(kernel=gp.kernel, optimizer=None, normalize_y=True).fit(x, y)
    test = rng.random((100, 3))
    mean, std = gp.predict(test)
    ref_mean, ref_std = reference.predict(test, return_std=True)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-5, atol=1e-6)
    # sklearn's std includes the white-noise variance; ours is the latent function's
    noise = gp.noise * np.std(y) ** 2
    np.testing.assert_allclose(std**2 + noise, ref_std**2, rtol=1e-4, atol=1e-8)


def test_posterior_interpolates_the_data_and_is_uncertain_away_from_it():
    x = np.linspace(0, 1, 12)[:, None] * np.array([[1.0, 0.0]]) + np.array([[0.0, 0.5]])
    y = np.cos(5 * x[:, 0])
    gp = PredicateGP(2, seed=0)
    gp.fit(x, y, optimise=True)
    mean, std = gp.predict(x)
    np.testing.assert_allclose(mean, y, atol=1e-2)
    _, far = gp.predict(np.array([[0.5, 0.0], [0.5, 1.0]]))
    assert far.min() > 10 * std.max()


def test_fixed_hyperparameter_update_keeps_the_fitted_length_scales():
    rng = np.random.default_rng(1)
    x = rng.random((30, 2))
    y = branin(x)
    gp = PredicateGP(2, seed=0)
    gp.fit(x, y, optimise=True)
    scales = gp.length_scales
    gp.fit(
        np.vstack([x, rng.random((5, 2))]), np.concatenate([y, branin(rng.random((5, 2)))]), optimise=False
    )
    assert np.array_equal(gp.length_scales, scales)


@pytest.mark.parametrize("mean, std, best", [(0.3, 0.5, 0.0), (-1.0, 0.2, 0.0), (2.0, 1.5, 1.0)])
def test_expected_improvement_matches_monte_carlo(mean, std, best):
    samples = norm(mean, std).rvs(size=400_000, random_state=0)
    monte_carlo = np.maximum(best - samples, 0).mean()
    ei = expected_improvement(np.array([mean]), np.array([std]), best)[0]
    assert ei == pytest.approx(monte_carlo, rel=0.02, abs=1e-4)


def test_expected_improvement_grows_with_uncertainty_and_with_a_lower_mean():
    ei = expected_improvement(np.array([1.0, 1.0, 0.5]), np.array([0.1, 1.0, 0.1]), best=0.8)
    assert ei[1] > ei[0] and ei[2] > ei[0]


def test_maximise_skips_disallowed_points():
    candidates = np.array([[0.1, 0.1], [0.9, 0.9], [0.5, 0.5]])
    acquisition = lambda u: -np.abs(u - 0.1).sum(1)  # noqa: E731
    allowed = lambda u: np.linalg.norm(u - 0.1, axis=1) > 0.2  # noqa: E731
    best = maximise(acquisition, candidates, allowed, np.random.default_rng(0))
    assert allowed(best[None])[0]
    assert (
        maximise(acquisition, candidates, lambda u: np.zeros(len(u), bool), np.random.default_rng(0)) is None
    )


def _first_hit(search, seed, f, threshold, budget=60):
    seen = []

    def evaluate(us):
        seen.extend(float(f(u)) for u in us)
        return [{"f": v - threshold} for v in seen[-len(us) :]]

    search.run(evaluate, FailureRegions(2, 0.05), budget, seed)
    assert len(seen) == budget  # the budget is honoured exactly
    hits = [i for i, v in enumerate(seen) if v < threshold]
    return hits[0] + 1 if hits else budget + 1


def test_bo_reaches_a_rare_low_region_of_branin_in_fewer_evaluations_than_random():
    # Branin < 1.0 covers about 1% of the unit square.
    bo = [_first_hit(BayesianSearch(), s, branin, 1.0) for s in range(5)]
    rnd = [_first_hit(RandomSearch(), s, branin, 1.0) for s in range(5)]
    assert np.median(bo) < np.median(rnd)
    assert np.median(bo) <= 40


def test_region_removal_makes_later_failures_distinct():
    regions = FailureRegions(2, 0.1)
    found = []

    def evaluate(us):
        out = []
        for u in us:
            value = float(branin(u)) - 2.0  # three separate basins fail
            if value < 0:
                found.append(regions.add(u))
            out.append({"f": value})
        return out

    BayesianSearch().run(evaluate, regions, 80, seed=0)
    new = [is_new for _, is_new in found]
    assert regions.distinct >= 3  # all three basins, not 80 copies of one
    assert sum(new) == regions.distinct
