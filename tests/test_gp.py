"""The GP posterior, Expected Improvement and the BO loop on analytic functions."""

import numpy as np
import pytest
from scipy.stats import norm
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

from pytest_policysafety.search import gp as gp_module
from pytest_policysafety.search.acquisition import expected_improvement
from pytest_policysafety.search.bo import BayesianSearch, RandomSearch
from pytest_policysafety.search.gp import REFIT_POINTS, PredicateGP, log_marginal_likelihood
from pytest_policysafety.search.regions import FailureRegions, group_failures


def branin(u):
    """Branin on the unit square (minimum 0.397887 at three points)."""
    x1, x2 = 15 * u[..., 0] - 5, 15 * u[..., 1]
    return (
        (x2 - 5.1 / (4 * np.pi**2) * x1**2 + 5 / np.pi * x1 - 6) ** 2
        + 10 * (1 - 1 / (8 * np.pi)) * np.cos(x1)
        + 10
    )


def _sklearn_kernel(gp):
    return ConstantKernel(gp.amplitude, "fixed") * Matern(gp.length_scales, "fixed", nu=2.5) + WhiteKernel(
        gp.noise, "fixed"
    )


def _smooth_data(n, dim, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.random((n, dim))
    return rng, x, np.sin(4 * x[:, 0]) + x[:, 1] ** 2 - x[:, 2:].sum(1)


def test_posterior_equals_scikit_learn_with_the_same_hyperparameters():
    rng, x, y = _smooth_data(40, 3)
    gp = PredicateGP(3, seed=0)
    gp.fit(x, y, optimise=True)
    reference = GaussianProcessRegressor(kernel=_sklearn_kernel(gp), optimizer=None, normalize_y=True).fit(
        x, y
    )
    test = rng.random((100, 3))
    mean, std = gp.predict(test)
    ref_mean, ref_std = reference.predict(test, return_std=True)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=1e-8)
    # sklearn's std includes the white-noise variance; ours is the latent function's
    noise = gp.noise * np.std(y) ** 2
    np.testing.assert_allclose(std**2 + noise, ref_std**2, rtol=0, atol=1e-8)


def test_log_marginal_likelihood_and_gradient_match_scikit_learn_and_finite_differences():
    _, x, y = _smooth_data(30, 4)
    z = (y - y.mean()) / y.std()
    theta = np.log([0.7, 0.2, 0.5, 1.3, 0.1, 1e-3])  # s^2, four length scales, n^2
    value, grad = log_marginal_likelihood(theta, x, z)
    kernel = ConstantKernel() * Matern(np.ones(4), nu=2.5) + WhiteKernel()
    ref_value, ref_grad = (
        GaussianProcessRegressor(kernel, optimizer=None)
        .fit(x, z)
        .log_marginal_likelihood(theta, eval_gradient=True)
    )
    assert value == pytest.approx(ref_value, abs=1e-9)
    h = 1e-5
    central = [
        (log_marginal_likelihood(theta + h * e, x, z)[0] - log_marginal_likelihood(theta - h * e, x, z)[0])
        / (2 * h)
        for e in np.eye(len(theta))
    ]
    np.testing.assert_allclose(grad, central, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9)


def test_hyperparameter_refit_raises_the_marginal_likelihood():
    _, x, y = _smooth_data(60, 3)
    gp = PredicateGP(3, seed=0)
    z = (y - y.mean()) / y.std()
    before = log_marginal_likelihood(gp.theta, x, z)[0]
    gp.fit(x, y, optimise=True)
    assert log_marginal_likelihood(gp.theta, x, z)[0] > before + 1.0


@pytest.mark.parametrize("refit_points", [REFIT_POINTS, 30])  # exact refit, and refit on a subset
def test_fit_is_deterministic(monkeypatch, refit_points):
    monkeypatch.setattr(gp_module, "REFIT_POINTS", refit_points)
    rng, x, y = _smooth_data(50, 2)
    test = rng.random((50, 2))
    results = []
    for _ in range(2):
        gp = PredicateGP(2, seed=3)
        gp.fit(x[:40], y[:40], optimise=True)
        gp.fit(x, y, optimise=True)
        results.append((gp.theta, *gp.predict(test)))
    for first, second in zip(*results, strict=True):
        assert np.array_equal(first, second)


def test_a_refit_does_not_depend_on_earlier_fits():
    _, x, y = _smooth_data(50, 3)
    fresh = PredicateGP(3, seed=0)
    fresh.fit(x, y, optimise=True)
    used = PredicateGP(3, seed=0)
    used.fit(x[:20] ** 2, y[:20], optimise=True)  # other data: other hyperparameters
    used.fit(x, y, optimise=True)
    assert np.array_equal(used.theta, fresh.theta)


def test_appending_rows_gives_the_same_posterior_as_a_fresh_factorisation():
    rng, x, y = _smooth_data(80, 3)
    extended = PredicateGP(3, seed=0)
    extended.fit(x[:50], y[:50], optimise=True)
    for m in (51, 55, 70, 80):  # one row, then batches, as BO and its fantasies append them
        extended.fit(x[:m], y[:m], optimise=False)
    fresh = PredicateGP(3, seed=0)
    fresh.theta = extended.theta.copy()
    fresh.fit(x, y, optimise=False)
    test = rng.random((100, 3))
    for a, b in zip(extended.predict(test), fresh.predict(test), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_a_believer_posterior_is_the_exact_posterior_given_observations_at_its_picks():
    rng, x, y = _smooth_data(40, 3)
    gp = PredicateGP(3, seed=0)
    gp.fit(x, y, optimise=True)
    points = rng.random((60, 3))
    believer = gp.believer(points)
    mean, std = gp.predict(points)
    np.testing.assert_allclose(believer.mean, mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(believer.std, std, rtol=0, atol=1e-12)
    picks = [7, 31, 2, 50]
    for j in picks:
        believer.observe(j)
    # the posterior covariance given the data and noisy observations at the picks, from scratch
    kernel = ConstantKernel(gp.amplitude, "fixed") * Matern(gp.length_scales, "fixed", nu=2.5)
    seen = np.vstack([x, points[picks]])
    k_seen = kernel(seen) + (gp.noise + 1e-10) * np.eye(len(seen))
    cross = kernel(seen, points)
    var = np.diag(kernel(points)) - np.einsum("ij,ij->j", cross, np.linalg.solve(k_seen, cross))
    np.testing.assert_allclose(
        believer.std, gp.y_scale * np.sqrt(np.maximum(var, 1e-18)), rtol=1e-6, atol=1e-9
    )
    np.testing.assert_array_equal(believer.mean, mean)  # a fantasy at the mean moves no mean
    assert (believer.std[picks] < 0.1 * std[picks]).all()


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


@pytest.mark.xfail(
    strict=True,
    reason="regression with the trust-region search (issue 20): the initial design's corners, where "
    "Branin is near 300, inflate s_k, the scale of the removal margin m_k = 0.5 s_k, so the removal "
    "around the basin at (9.42, 2.475) also covers the one at (pi, 2.275): 2 of 3 basins in seeds 0-3 "
    "(all 3 in 3 of 4 without corners; with a median-absolute-deviation scale, all 3 in 4 of 4 but "
    "worse on benchmarks/failure_modes.py). A known regression, open in issue 20.",
)
def test_region_removal_leaves_a_found_basin_for_the_others_and_each_basin_is_one_mode():
    regions = FailureRegions(2, 0.1)
    points, values = [], []

    def evaluate(us):
        out = []
        for u in us:
            value = float(branin(u)) - 2.0  # three separate basins fail
            if value < 0:
                regions.add(u)
            points.append(u)
            values.append({"f": value})
            out.append({"f": value})
        return out

    BayesianSearch().run(evaluate, regions, 80, seed=0)
    minima = np.array([[-np.pi, 12.275], [np.pi, 2.275], [9.42478, 2.475]])
    minima = (minima - [-5.0, 0.0]) / 15.0  # Branin's box [-5, 10] x [0, 15] in the unit square
    x = np.array(points)
    failing = [i for i, v in enumerate(values) if v["f"] < 0]
    basin = np.linalg.norm(x[:, None, :] - minima[None], axis=-1).argmin(1)
    assert {int(basin[i]) for i in failing} == {0, 1, 2}  # all three basins, not 80 points in one
    modes = group_failures(x, values, seed=0)
    assert len(modes) == 3  # one mode per basin
    assert sorted(int(i) for m in modes for i in m) == failing
    assert all(len({int(basin[i]) for i in m}) == 1 for m in modes)
