"""The example project: every spec file runs against its own shipped policy.

The default run checks each file end to end with a tiny budget; ``-m slow`` runs them at their
full budgets and checks the outcomes the docs report.
"""

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "example_project"
# environment -> (passed, failed) at the specs' own budgets, seed 0
EXPECTED = {"cartpole": (2, 1), "pendulum": (0, 1), "lunarlander": (3, 1), "bipedalwalker": None}


def run_example(pytester, env, *args):
    policy = EXAMPLES / "policies" / f"{env}.zip"
    if not policy.exists():
        pytest.skip(f"{policy.name} is not trained yet")
    shutil.copy(EXAMPLES / f"test_{env}.py", pytester.path / f"test_{env}.py")
    return pytester.runpytest(f"--policy={policy}", "-p", "no:cacheprovider", *args)


@pytest.mark.parametrize("env", ["cartpole", "pendulum", "lunarlander"])
def test_each_example_file_runs_against_its_policy(pytester, env):
    result = run_example(pytester, env, "--safety-budget=3")
    outcomes = result.parseoutcomes()
    assert outcomes.get("errors", 0) == 0 and outcomes.get("passed", 0) + outcomes.get("failed", 0) >= 1


@pytest.mark.slow
@pytest.mark.parametrize("env", sorted(EXPECTED))
def test_examples_at_full_budget_give_the_documented_outcomes(pytester, env):
    result = run_example(pytester, env)
    if EXPECTED[env] is None:
        assert result.parseoutcomes().get("errors", 0) == 0
        return
    passed, failed = EXPECTED[env]
    result.assert_outcomes(passed=passed, failed=failed)
