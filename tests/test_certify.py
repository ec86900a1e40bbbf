"""Certified passes: the Clopper-Pearson bound, uncertainty models, and certification end to end.

The planted spec fails exactly when ``masspole`` lies in a comb of 1000 thin teeth covering a
known fraction ``p`` of its bounds, one tooth in the middle of each of 1000 equal cells (so not at
the bounds or the nominal value, which the search and the shrinker try): CartPole really runs (5
steps, committed policy), the failure rate under uniform uncertainty is ``p``, and the comb is far
too fine for the search's GP to model, so certification is what is tested.
Outcomes asserted with fixed seeds are overwhelmingly likely for any seed (stated per test); how
often the certificate is right over many seeds is measured in benchmarks/certification.py.
"""

import json

import numpy as np
import pytest
import scipy.stats

from pytest_policysafety import (
    SpecError,
    UncertaintyModel,
    certify,
    failure_rate_bound,
    find_counterexamples,
    replay,
    rollouts_needed,
    safety_spec,
    truncated_normal,
)
from pytest_policysafety.notes import failure_message, failure_notes, passed_summary
from pytest_policysafety.report import spec_figures, spec_record
from pytest_policysafety.space import ParameterSpace

LOW, HIGH = 0.05, 0.15
TEETH = 1000


def comb(p: float, budget: int = 10):
    """A CartPole spec whose failure rate under uniform uncertainty over its bounds is ``p``."""

    @safety_spec(
        env="CartPole-v1",
        bounds={"masspole": (LOW, HIGH), "length": (0.4, 0.6)},
        horizon=5,
        budget=budget,
        shrink_budget=10,
    )
    def planted(trajectory):
        u = (trajectory.params["masspole"] - LOW) / (HIGH - LOW)
        return abs((u * TEETH) % 1.0 - 0.5) - p / 2

    return planted.safety_spec


@pytest.mark.parametrize(
    ("failures", "rollouts", "confidence"),
    [(0, 299, 0.95), (0, 1, 0.5), (1, 10, 0.99), (3, 100, 0.95), (10, 50, 0.9), (49, 50, 0.95)],
)
def test_bound_is_the_beta_quantile_and_the_binomial_tail_at_it_is_one_minus_confidence(
    failures, rollouts, confidence
):
    bound = failure_rate_bound(failures, rollouts, confidence)
    assert bound == pytest.approx(
        scipy.stats.beta.ppf(confidence, failures + 1, rollouts - failures), rel=1e-9
    )
    # Clopper-Pearson's definition: at the bound, seeing at most k failures has probability 1 - C
    assert scipy.stats.binom.cdf(failures, rollouts, bound) == pytest.approx(1 - confidence, rel=1e-6)


def test_bound_is_one_when_every_rollout_failed():
    assert failure_rate_bound(7, 7, 0.95) == 1.0


@pytest.mark.parametrize(
    ("rate", "confidence", "expected"),
    [(0.01, 0.95, 299), (0.05, 0.95, 59), (0.001, 0.95, 2995), (0.01, 0.99, 459)],
)
def test_rollouts_needed_is_the_smallest_clean_run_whose_bound_is_below_the_rate(rate, confidence, expected):
    n = rollouts_needed(rate, confidence)
    assert n == expected
    assert failure_rate_bound(0, n, confidence) < rate <= failure_rate_bound(0, n - 1, confidence)


@pytest.mark.parametrize(
    "call",
    [
        lambda: failure_rate_bound(3, 2, 0.95),
        lambda: failure_rate_bound(0, 0, 0.95),
        lambda: failure_rate_bound(0, 10, 1.0),
        lambda: rollouts_needed(0.0, 0.95),
        lambda: rollouts_needed(0.01, 0.0),
    ],
)
def test_bad_bound_arguments_are_refused(call):
    with pytest.raises(ValueError):
        call()


SPACE = ParameterSpace("model", {"mass": (0.05, 0.15), "length": (0.4, 0.6), "state": [(-0.05, 0.05)] * 2})


def test_default_model_is_uniform_over_the_bounds():
    model = UncertaintyModel(SPACE)
    x = model.sample(np.random.default_rng(0), 4000)
    assert model.uniform and model.describe() == "uniform uncertainty over the bounds"
    assert np.all((x >= SPACE.low) & (x <= SPACE.high))
    for j in range(SPACE.dim):
        u = (x[:, j] - SPACE.low[j]) / (SPACE.high[j] - SPACE.low[j])
        assert scipy.stats.kstest(u, "uniform").pvalue > 0.01


def test_truncated_normal_and_scipy_distributions_are_sampled_truncated_to_the_bounds():
    model = UncertaintyModel(
        SPACE,
        {"mass": truncated_normal(0.14, 0.02), "state": [None, scipy.stats.beta(2, 5, loc=-0.05, scale=0.1)]},
    )
    x = model.sample(np.random.default_rng(1), 4000)
    assert np.all((x >= SPACE.low) & (x <= SPACE.high))
    mass = scipy.stats.truncnorm((0.05 - 0.14) / 0.02, (0.15 - 0.14) / 0.02, loc=0.14, scale=0.02)
    assert scipy.stats.kstest(x[:, 0], mass.cdf).pvalue > 0.01
    assert scipy.stats.kstest((x[:, 1] - 0.4) / 0.2, "uniform").pvalue > 0.01
    assert scipy.stats.kstest((x[:, 2] + 0.05) / 0.1, "uniform").pvalue > 0.01
    assert scipy.stats.kstest(x[:, 3], scipy.stats.beta(2, 5, loc=-0.05, scale=0.1).cdf).pvalue > 0.01
    assert model.describe() == (
        "uncertainty mass ~ normal(mean=0.14, std=0.02), state[1] ~ beta(2, 5, loc=-0.05, scale=0.1) "
        "truncated to the bounds, other parameters uniform over the bounds"
    )


def test_a_distribution_far_in_a_tail_still_samples_inside_the_bounds_with_its_shape():
    model = UncertaintyModel(SPACE, {"length": truncated_normal(0.0, 0.05)})  # bounds 8-12 sd out
    x = model.sample(np.random.default_rng(2), 2000)[:, 1]
    assert np.all((x >= 0.4) & (x <= 0.6))
    assert scipy.stats.kstest(x, scipy.stats.truncnorm(8.0, 12.0, loc=0.0, scale=0.05).cdf).pvalue > 0.01
    assert np.mean(x < 0.41) == pytest.approx(1 - np.exp(-1.6), abs=0.03)  # log density slope -160


@pytest.mark.parametrize(
    ("uncertainty", "message"),
    [
        ({"mass_": truncated_normal(0.1, 0.01)}, "not in bounds"),
        ({"mass": scipy.stats.poisson(3)}, "discrete"),
        ({"mass": 0.1}, "truncated_normal"),
        ({"mass": truncated_normal(10.0, 0.001)}, "no probability in its bounds"),
        ({"state": [truncated_normal(0.0, 0.01)] * 3}, "lists 3 distributions"),
    ],
)
def test_a_bad_uncertainty_model_is_a_spec_error_naming_the_problem(uncertainty, message):
    with pytest.raises(SpecError, match=message):
        UncertaintyModel(SPACE, uncertainty)


def test_truncated_normal_refuses_a_non_positive_std():
    with pytest.raises(ValueError, match="std must be positive"):
        truncated_normal(0.1, 0.0)


def test_certify_draws_from_the_model_and_its_claim_names_the_model():
    """The same failing slab, mass > 0.13: 20% of the box, far in the tail of N(0.07, 0.01)."""
    space = ParameterSpace("slab", {"mass": (0.05, 0.15)})

    def rollouts(points):
        return [{"robustness": 0.13 - float(x[0])} for x in points]

    uniform = certify(rollouts, UncertaintyModel(space), 0.01, 0.95, seed=0)
    assert uniform.rollouts == 299 and not uniform.holds
    assert uniform.failures == pytest.approx(0.2 * 299, abs=4 * np.sqrt(299 * 0.2 * 0.8))
    assert uniform.bound == failure_rate_bound(uniform.failures, 299, 0.95)
    # P(mass > 0.13) under N(0.07, 0.01) truncated: about 1e-9; 299 clean rollouts are certain
    narrow = certify(
        rollouts, UncertaintyModel(space, {"mass": truncated_normal(0.07, 0.01)}), 0.01, 0.95, seed=0
    )
    assert narrow.holds and narrow.failures == 0
    assert narrow.claim() == (
        "failure rate < 1% with 95% confidence under uncertainty mass ~ normal(mean=0.07, std=0.01) "
        "truncated to the bounds (299 rollouts)"
    )


def test_a_rate_far_below_the_target_is_certified_and_the_claim_is_on_the_verdict(cartpole_policy):
    # p = 1e-5: the 10 search and 299 certification rollouts all pass with probability 0.997
    spec = comb(1e-5)
    result = find_counterexamples(spec, cartpole_policy, certify=0.01, confidence=0.95, seed=0)
    assert result.passed
    assert len(result.evaluations) == 10  # certification rollouts are not search evaluations
    certificate = result.certificate
    assert (certificate.rollouts, certificate.failures, certificate.holds) == (299, 0, True)
    assert certificate.bound == pytest.approx(1 - 0.05 ** (1 / 299))
    assert passed_summary(result).startswith(
        "no counterexample in 10 guided rollouts; failure rate < 1% with 95% confidence under "
        "uniform uncertainty over the bounds (299 rollouts); seed 0"
    )
    section = result.to_json()["certificate"]
    assert {k: section[k] for k in ("rate", "confidence", "rollouts", "failures", "model", "holds")} == {
        "rate": 0.01,
        "confidence": 0.95,
        "rollouts": 299,
        "failures": 0,
        "model": "uniform uncertainty over the bounds",
        "holds": True,
    }
    assert section["bound"] == certificate.bound
    assert result.timing["certify_s"] > 0


def test_certification_is_deterministic_in_the_seed(cartpole_policy):
    spec = comb(0.05, budget=3)
    runs = [find_counterexamples(spec, cartpole_policy, certify=0.01, seed=s) for s in (0, 0, 1)]
    points = [[c.params for c in r.failures] for r in runs]
    assert points[0] == points[1] and points[0] != points[2]
    assert runs[0].certificate == runs[1].certificate


def test_a_rate_above_the_target_is_refused_and_its_failures_are_counterexamples(cartpole_policy):
    # p = 0.05, five times the rate: 299 clean rollouts have probability 2e-7. Seed 0's three
    # search rollouts pass (asserted), so the failures below are certification's own.
    spec = comb(0.05, budget=3)
    result = find_counterexamples(spec, cartpole_policy, certify=0.01, seed=0)
    assert not any(e.failed for e in result.evaluations)
    certificate = result.certificate
    assert not result.passed and not certificate.holds
    assert certificate.failures == len(result.failures) > 0
    assert certificate.bound == failure_rate_bound(certificate.failures, 299, 0.95) > 0.01
    assert all(c.evaluation is None and 1 <= c.certification <= 299 for c in result.failures)
    assert 1 <= len(result.counterexamples) <= len(result.failures)
    assert result.most_severe is not None and result.shrunk is not None
    assert min(result.shrunk.robustness.values()) < 0
    for c in result.counterexamples:
        _, robustness = replay(spec, cartpole_policy, c.params, seed=c.trajectory.seed)
        assert robustness == c.robustness and min(robustness.values()) < 0
    message = failure_message(result)
    assert f"0 failing rollouts of 3 and {certificate.failures} of 299 certification rollouts" in message
    notes = "\n".join(failure_notes(result, None))
    assert "Most severe counterexample (certification rollout " in notes
    assert (
        f"Certification: {certificate.failures} of 299 certification rollouts failed under uniform" in notes
    )
    assert "first failure at rollout" not in notes  # the search had none
    section = result.to_json()
    assert section["outcome"] == "failed" and section["certificate"]["holds"] is False
    assert section["failing_evaluations"] == 0 and section["evaluations"] == 3
    # each mode is represented by a certification rollout, or by the shrunk counterexample
    assert all(
        "certification" in c or c["params"] == section["shrunk"]["params"] for c in section["counterexamples"]
    )
    assert sum(m["count"] for m in section["failure_modes"]) == certificate.failures
    # the summary table counts certification's failing rollouts and their robustness
    figures = spec_figures(spec_record("test_comb", result))
    assert figures["failing"] == certificate.failures and figures["rollouts"] == 3 + 299
    assert figures["lowest_robustness"] == min(result.most_severe.robustness.values()) < 0
    assert figures["modes"] == len(result.failure_modes) >= 1


def test_no_certification_after_a_search_that_failed(cartpole_policy):
    spec = comb(0.3, budget=10)  # the search fails with probability 1 - 0.7^10 = 0.97
    result = find_counterexamples(spec, cartpole_policy, certify=0.01, seed=0)
    assert any(e.failed for e in result.evaluations)
    assert result.certificate is None and "certify_s" not in result.timing


PLANTED = """
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15), "length": (0.4, 0.6)},
             horizon=5, budget=3, shrink_budget=5)
def test_comb(trajectory):
    u = (trajectory.params["masspole"] - 0.05) / 0.1
    return abs((u * 1000) % 1.0 - 0.5) - RATE / 2
"""


def test_certify_option_puts_the_claim_on_the_verbose_line_and_in_the_report(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(test_planted=PLANTED.replace("RATE", "1e-6"))
    report = tmp_path / "report.json"
    result = pytester.runpytest(
        f"--policy={cartpole_policy_path}", "-v", "--safety-certify=0.05", f"--safety-report={report}"
    )
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(
        [
            "*test_comb PASSED (no counterexample in 3 guided rollouts; failure rate < 5% with 95% "
            "confidence under uniform uncertainty over the bounds (59 rollouts); seed 0*"
        ]
    )
    (spec,) = json.loads(report.read_text())["specs"]
    assert spec["certificate"]["rollouts"] == 59 and spec["certificate"]["holds"] is True
    assert spec["evaluations"] == 3


def test_a_failed_certification_fails_the_test_and_says_how_to_reproduce(pytester, cartpole_policy_path):
    pytester.makepyfile(test_planted=PLANTED.replace("RATE", "0.05"))
    pytester.makeini("[pytest]\nsafety_certify = 0.01\nsafety_confidence = 0.9\n")
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*SafetySpecFailure: safety spec 'test_comb' violated: *; 0 failing rollouts of 3 and * of "
            "230 certification rollouts in * failure mode*",
            "*Certification: * of 230 certification rollouts failed under uniform uncertainty over the "
            "bounds: failure rate < *% with 90% confidence, not < 1%",
            "*Reproduce: pytest * --safety-certify=0.01 --safety-confidence=0.9 'test_planted.py::test_comb'",
        ]
    )


def test_a_spec_uncertainty_model_is_used_and_named_in_the_claim(cartpole_policy):
    @safety_spec(
        env="CartPole-v1",
        bounds={"masspole": (LOW, HIGH), "length": (0.4, 0.6)},
        horizon=5,
        budget=3,
        uncertainty={"length": truncated_normal(0.5, 0.02)},
    )
    def modelled(trajectory):
        return 1.0

    result = find_counterexamples(modelled.safety_spec, cartpole_policy, certify=0.05)
    assert result.certificate.model == (
        "uncertainty length ~ normal(mean=0.5, std=0.02) truncated to the bounds, other parameters uniform "
        "over the bounds"
    )
    assert f"under {result.certificate.model} (59 rollouts)" in passed_summary(result)


def test_a_bad_uncertainty_argument_names_the_spec():
    @safety_spec(
        env="CartPole-v1",
        bounds={"masspole": (LOW, HIGH)},
        uncertainty={"mass": truncated_normal(0.1, 0.01)},
    )
    def misnamed(trajectory):
        return 1.0

    with pytest.raises(SpecError, match="'misnamed'.*uncertainty names \\['mass'\\]"):
        misnamed()  # a malformed spec is an error when its test runs, not at import
