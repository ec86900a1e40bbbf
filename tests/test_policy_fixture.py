"""Getting the policy in a session: the --policy options, policies given in code through the
``safety_policy`` fixture (and their provenance), and an empty or missing --policy as a usage error."""

import json

import pytest
import torch

SPECS = """
import numpy as np
from pytest_policysafety import safety_spec

HEAVY = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "force_mag": (7.0, 12.0),
         "state": [(-0.05, 0.05)] * 4}

@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=12, shrink_budget=4)
def test_heavy_pole(trajectory):
    return {"angle": 0.2 - np.abs(trajectory.signal("theta")).max()}

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=4, horizon=50)
def test_short(trajectory):
    return 1.0
"""

PLAIN = """
def test_plain():
    assert True
"""


@pytest.fixture
def specs(pytester):
    pytester.makepyfile(test_specs=SPECS)
    return pytester


@pytest.mark.parametrize(
    "args, ini, problem",
    [
        (["--policy="], None, "--policy is empty"),
        (["--policy=  "], None, "--policy is empty"),
        ([], None, "no policy to test (no --policy, and the ini key safety_policy is unset or empty)"),
        (
            [],
            "safety_policy =",
            "no policy to test (no --policy, and the ini key safety_policy is unset or empty)",
        ),
    ],
)
def test_an_empty_or_missing_policy_with_specs_collected_is_a_usage_error(specs, args, ini, problem):
    if ini is not None:
        specs.makeini(f"[pytest]\n{ini}\n")
    result = specs.runpytest(*args)
    assert result.ret == pytest.ExitCode.USAGE_ERROR  # an unset $POLICY must not pass a CI gate
    result.stderr.fnmatch_lines(
        [
            f"ERROR: {problem}: 2 safety specs need one (test_specs.py::test_heavy_pole and 1 more); "
            "pass --policy=PATH, set safety_policy in the ini file, or override the safety_policy fixture"
        ]
    )


def test_without_specs_collected_no_policy_is_needed(specs):
    specs.makepyfile(test_plain=PLAIN)
    specs.runpytest("test_plain.py").assert_outcomes(passed=1)
    specs.runpytest("-k", "plain").assert_outcomes(passed=1)  # the specs deselected
    result = specs.runpytest("--collect-only", "-q")
    assert result.ret == pytest.ExitCode.OK


def test_an_empty_policy_is_a_usage_error_under_xdist_too(specs):
    pytest.importorskip("xdist")
    result = specs.runpytest_subprocess("--policy=", "-n", "2")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--policy is empty: 2 safety specs need one*"])


def test_a_directory_as_policy_is_not_a_policy_file(specs):
    result = specs.runpytest(f"--policy={specs.path}", "-k", "short")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines([f"E   *PolicyError: {specs.path}: a directory, not a policy file"])


CALLABLE_CONFTEST = """
import numpy as np
import pytest

@pytest.fixture(scope="session")
def safety_policy():
    return lambda obs: 0  # always push left: the pole falls
"""


def test_a_callable_from_the_fixture_is_the_policy_and_its_provenance(specs, cartpole_policy_path, tmp_path):
    specs.makeconftest(CALLABLE_CONFTEST)
    report = tmp_path / "report.json"
    # --policy is given too (an ini default, say): the fixture's policy is the one that runs
    result = specs.runpytest(
        f"--policy={cartpole_policy_path}", f"--safety-report={report}", "--safety-workers=2"
    )
    result.assert_outcomes(passed=1, failed=1)
    out = result.stdout.str()
    result.stdout.fnmatch_lines(["*Reproduce: pytest --safety-seed=0 'test_specs.py::test_heavy_pole'"])
    assert "--policy=" not in out
    written = json.loads(report.read_text())
    assert written["policy"] == {"fixture": "conftest.py::safety_policy"}
    assert {s["nodeid"]: s["policy"] for s in written["specs"]} == {
        "test_specs.py::test_heavy_pole": {"fixture": "conftest.py::safety_policy"},
        "test_specs.py::test_short": {"fixture": "conftest.py::safety_policy"},
    }
    stored = json.loads((specs.path / ".policysafety" / "test_specs" / "test_heavy_pole.json").read_text())
    assert {json.dumps(e["policy"]) for e in stored["counterexamples"]} == {
        '{"fixture": "conftest.py::safety_policy"}'
    }
    replayed = specs.runpytest("-k", "heavy")  # no --policy needed: the fixture gives it
    replayed.assert_outcomes(failed=1)
    replayed.stdout.fnmatch_lines(["*on policy the fixture conftest.py::safety_policy*"])


SB3_CONFTEST = """
import pytest
from stable_baselines3 import PPO

@pytest.fixture(scope="session")
def safety_policy():
    return PPO.load({path!r}, device="cpu")
"""


def test_an_sb3_model_from_the_fixture_finds_what_the_same_file_finds(specs, cartpole_policy_path, tmp_path):
    """``predict(obs, deterministic=True)`` of the model in code, and the file read without SB3:
    the same rollouts, so the same search history."""
    histories = []
    for args in ([f"--policy={cartpole_policy_path}"], []):
        if not args:
            specs.makeconftest(SB3_CONFTEST.format(path=str(cartpole_policy_path)))
        report = tmp_path / f"report{len(histories)}.json"
        result = specs.runpytest(*args, f"--safety-report={report}", "--safety-store=none", "-k", "heavy")
        result.assert_outcomes(failed=1)
        spec = json.loads(report.read_text())["specs"][0]
        histories.append([(e["params"], e["robustness"]) for e in spec["history"]])
    assert histories[0] == histories[1]


def test_a_fixture_returning_no_policy_is_a_one_line_error(specs):
    specs.makeconftest("""
        import pytest

        @pytest.fixture(scope="session")
        def safety_policy():
            return 42
    """)
    result = specs.runpytest("-k", "short")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(
        [
            "E   *PolicyError: conftest.py::safety_policy returned int: it must return a policy (load_policy(path)), *"
        ]
    )
    assert "Traceback" not in result.stdout.str()


def test_an_override_that_wraps_the_plugin_s_fixture_still_needs_policy(specs, cartpole_policy_path):
    specs.makeconftest("""
        import pytest

        @pytest.fixture(scope="session")
        def safety_policy(safety_policy):
            return safety_policy
    """)
    assert specs.runpytest().ret == pytest.ExitCode.USAGE_ERROR
    specs.runpytest(f"--policy={cartpole_policy_path}", "-k", "short").assert_outcomes(passed=1)


def test_state_dict_options_and_their_ini_keys(specs, tmp_path):
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    path = tmp_path / "agent.pt"
    torch.save({"actor": module.state_dict()}, path)
    specs.runpytest(
        f"--policy={path}", "--policy-prefix=actor.", "--policy-activation=relu", "-k", "short"
    ).assert_outcomes(passed=1)
    specs.makeini(f"""
        [pytest]
        safety_policy = {path}
        policy_prefix = critic.
    """)
    result = specs.runpytest("-k", "short")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*PolicyError: *agent.pt: no Linear layers * under prefix 'critic.'*"])
    result = specs.runpytest("--policy-activation=swish")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--policy-activation must be one of *'tanh', 'relu'*, got 'swish'"])


def test_archive_limits_and_normalisation_options(specs, cartpole_policy_path, tmp_path):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "--policy-max-members=5", "-k", "short")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(
        ["*cartpole.zip: it has 6 members, more than the cap of 5 (--policy-max-members)"]
    )
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "--policy-max-member-mb=0.01", "-k", "short")
    result.stdout.fnmatch_lines(
        ["*cartpole.zip: member 'data' inflates to *, more than the cap of 0.01 MiB*"]
    )
    stats = specs.path / "obs.json"
    stats.write_text(json.dumps({"mean": [0.0] * 4, "var": [1.0] * 4, "epsilon": 1e-8, "clip": 10.0}))
    specs.makeini(f"""
        [pytest]
        safety_policy = {cartpole_policy_path}
        policy_normalization = obs.json
    """)
    specs.runpytest("-k", "short").assert_outcomes(passed=1)
    stats.write_text(json.dumps({"mean": [0.0] * 3, "var": [1.0] * 3, "epsilon": 1e-8, "clip": 10.0}))
    result = specs.runpytest("-k", "short")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(
        ["*obs.json: observation statistics of size 3, the environment's observation space is Box*"]
    )


def test_refine_skips_a_policy_from_the_fixture_and_formats_it_cannot_rebuild(
    specs, cartpole_policy_path, tmp_path
):
    path = tmp_path / "agent.pt"
    torch.save(
        torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)).state_dict(), path
    )
    result = specs.runpytest(
        f"--policy={path}", "--refine", "--safety-report=r.json", "--safety-store=none", "-k", "heavy"
    )
    refinement = json.loads((specs.path / "r.json").read_text())["refinement"]
    assert refinement["output"] is None and refinement["message"].endswith("is read as state_dict")
    specs.makeconftest(CALLABLE_CONFTEST)
    result = specs.runpytest(
        f"--policy={cartpole_policy_path}",
        "--refine",
        "--safety-report=r.json",
        "--safety-store=none",
        "-k",
        "heavy",
    )
    result.assert_outcomes(failed=1)
    refinement = json.loads((specs.path / "r.json").read_text())["refinement"]
    assert refinement["output"] is None
    assert (
        refinement["message"]
        == "refinement skipped: the specs ran the policy of the fixture conftest.py::safety_policy, not a file"
    )
