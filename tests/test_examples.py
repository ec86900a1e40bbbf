"""The example project: every spec file runs against its own shipped policy.

Each file runs at its specs' full budgets (46 s for the four on 2 cores) and gives the outcomes
the docs report; CartPole's failure line is the README's, word for word.
"""

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "example_project"
# environment -> (passed, failed) at the specs' own budgets, seed 0
EXPECTED = {"cartpole": (3, 2), "pendulum": (0, 1), "lunarlander": (3, 2), "bipedalwalker": (0, 2)}


def run_example(pytester, env, *args):
    policy = EXAMPLES / "policies" / f"{env}.zip"
    if not policy.exists():
        pytest.skip(f"{policy.name} is not trained yet")
    shutil.copy(EXAMPLES / f"test_{env}.py", pytester.path / f"test_{env}.py")
    return pytester.runpytest(f"--policy={policy}", "-p", "no:cacheprovider", *args)


@pytest.mark.parametrize("env", sorted(EXPECTED))
def test_examples_at_full_budget_give_the_documented_outcomes(pytester, env):
    result = run_example(pytester, env, "--safety-store=none")
    passed, failed = EXPECTED[env]
    result.assert_outcomes(passed=passed, failed=failed)
    if env == "cartpole":
        readme = (ROOT / "README.md").read_text()
        documented = next(line for line in readme.splitlines() if "SafetySpecFailure" in line)
        assert documented in result.stdout.lines
