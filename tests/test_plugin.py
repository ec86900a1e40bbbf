"""The pytest plugin end to end: real policy, real rollouts, run through pytester."""

import json
import os
import stat

import pytest

from pytest_policysafety.options import OPTIONS

SPECS = """
import numpy as np
import pytest
from pytest_policysafety import safety_spec

HEAVY = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "force_mag": (7.0, 12.0),
         "state": [(-0.05, 0.05)] * 4}
PAPER = {"masspole": (0.05, 0.15), "length": (0.4, 0.6), "force_mag": (8.0, 12.0),
         "state": [(-0.05, 0.05)] * 4}

@pytest.fixture
def limit():
    return 0.2

@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=30, shrink_budget=30)
def test_heavy_pole(trajectory, limit):
    return {"angle": limit - np.abs(trajectory.signal("theta")).max()}

@safety_spec(env="CartPole-v1", bounds=PAPER, budget=30)
def test_on_track(trajectory):
    x, v = trajectory.observations[:, 0], trajectory.observations[:, 1]
    return {"position": 2.4 - np.abs(x).max(), "momentum": 2.0 - np.abs(v).max()}
"""


@pytest.fixture
def specs(pytester):
    pytester.makepyfile(test_specs=SPECS)
    return pytester


def test_failing_spec_fails_with_the_counterexample_in_the_notes(specs, cartpole_policy_path):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines(
        [
            "*SafetySpecFailure: safety spec 'test_heavy_pole' violated: 'angle' (-*); * failing rollouts of 30 in * failure mode*",
            "*Shrunk counterexample (* shrinking rollouts):",
            "*    params = {'masspole': *, 'length': *, 'force_mag': *, 'state': [[]*]}",
            "*    robustness: angle=-* (violated)",
            "*    saddle step: * of * steps (first step at which the spec is violated)",
            "*Most severe counterexample (rollout * of 30):",
            "* failing rollouts of 30 (bo search, seed 0) in * failure mode*; first failure at rollout *",
            "*Failure mode 1 of *: * failing rollout*, violating 'angle'; representative (*):",
            "*    params = {'masspole': *, 'length': *, 'force_mag': *, 'state': [[]*]}",
            "*    robustness: angle=-* (violated)*",
            "*    its failures span lower = {'masspole': *",
            "*                      upper = {'masspole': *",
            f"*Reproduce: pytest --policy={cartpole_policy_path} --safety-seed=0 'test_specs.py::test_heavy_pole'",
        ]
    )


def test_passing_spec_says_what_was_tried_in_verbose_output(specs, cartpole_policy_path):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "-v", "-k", "on_track")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(
        ["*test_on_track PASSED (no violation in 30 BO rollouts, seed 0, lowest robustness * (momentum))*"]
    )
    result.stdout.fnmatch_lines(["*policysafety*", "*test_specs.py::test_on_track*passed*30*0*0*"])


def test_json_report_has_the_contracted_fields(specs, cartpole_policy_path, tmp_path):
    report_path = tmp_path / "out" / "report.json"
    result = specs.runpytest(
        f"--policy={cartpole_policy_path}", f"--safety-report={report_path}", "--safety-seed=3"
    )
    result.assert_outcomes(passed=1, failed=1)
    report = json.loads(report_path.read_text())
    assert report["policy"] == str(cartpole_policy_path)
    assert report["seed"] == 3 and report["search"] == "bo"
    by_id = {s["nodeid"]: s for s in report["specs"]}
    failed, passed = by_id["test_specs.py::test_heavy_pole"], by_id["test_specs.py::test_on_track"]
    for spec in (failed, passed):
        for key in (
            "nodeid",
            "outcome",
            "budget",
            "evaluations",
            "first_failure_at",
            "failing_evaluations",
            "distinct_counterexamples",
            "failure_modes",
            "counterexamples",
            "shrunk",
            "history",
            "timing",
        ):
            assert key in spec
        assert spec["budget"] == spec["evaluations"] == len(spec["history"]) == 30
        assert set(spec["timing"]) - {"modes_s"} == {"rollout_s", "search_s", "shrink_s"}
        for entry in spec["history"]:
            assert set(entry) >= {"params", "robustness", "elapsed_s"}
            assert isinstance(entry["params"]["masspole"], float)
            assert isinstance(entry["params"]["state"], list) and len(entry["params"]["state"]) == 4
    assert passed["outcome"] == "passed" and passed["shrunk"] is None and passed["first_failure_at"] is None
    assert failed["outcome"] == "failed" and failed["failing_evaluations"] > 0
    assert (
        failed["distinct_counterexamples"]
        == len(failed["counterexamples"])
        == len(failed["failure_modes"])
        >= 1
    )
    modes = failed["failure_modes"]
    assert sum(m["count"] for m in modes) == failed["failing_evaluations"]
    assert [m["count"] for m in modes] == sorted((m["count"] for m in modes), reverse=True)
    assert any(m["params"] == failed["shrunk"]["params"] for m in modes)
    for mode in modes:
        assert set(mode) == {"count", "params", "robustness", "lower", "upper", "predicates"}
        assert mode["predicates"] == ["angle"] and mode["robustness"]["angle"] < 0
        assert mode["lower"]["masspole"] <= mode["upper"]["masspole"]
    assert passed["failure_modes"] == [] and passed["distinct_counterexamples"] == 0
    assert failed["first_failure_at"] == 1 + next(
        i for i, e in enumerate(failed["history"]) if min(e["robustness"].values()) < 0
    )
    for c in failed["counterexamples"]:
        assert set(c) >= {"params", "robustness", "saddle_step"} and c["robustness"]["angle"] < 0
    assert set(failed["shrunk"]) >= {"params", "robustness"} and failed["shrunk"]["robustness"]["angle"] < 0


def test_the_shrunk_counterexample_pasted_back_still_fails(
    specs, cartpole_policy_path, cartpole_policy, tmp_path
):
    report_path = tmp_path / "report.json"
    specs.runpytest(f"--policy={cartpole_policy_path}", f"--safety-report={report_path}", "-k", "heavy")
    shrunk = json.loads(report_path.read_text())["specs"][0]["shrunk"]
    module = specs.path / "test_specs.py"
    import importlib.util

    loaded = importlib.util.spec_from_file_location("pasted_specs", module)
    pasted = importlib.util.module_from_spec(loaded)
    loaded.loader.exec_module(pasted)
    from pytest_policysafety import replay

    _, robustness = replay(pasted.test_heavy_pole, cartpole_policy, shrunk["params"], fixtures={"limit": 0.2})
    assert robustness == shrunk["robustness"] and robustness["angle"] < 0


def test_options_override_budget_seed_and_search(specs, cartpole_policy_path, tmp_path):
    report_path = tmp_path / "r.json"
    result = specs.runpytest(
        f"--policy={cartpole_policy_path}",
        "--safety-budget=12",
        "--safety-seed=5",
        "--safety-search=random",
        f"--safety-report={report_path}",
        "-k",
        "on_track",
    )
    result.assert_outcomes(passed=1)
    spec = json.loads(report_path.read_text())["specs"][0]
    assert spec["evaluations"] == 12 and spec["seed"] == 5 and spec["search"] == "random"


def test_the_batch_size_is_part_of_the_search_and_of_its_reproduce_command(
    specs, cartpole_policy_path, tmp_path
):
    runs = {}
    # the flag, its ini key, and neither (the default, 4)
    for name, args in [("1", ["--safety-batch=1"]), ("1", ["-o", "safety_batch=1"]), ("4", [])]:
        report_path = tmp_path / f"batch-{name}.json"
        result = specs.runpytest(
            f"--policy={cartpole_policy_path}",
            *args,
            f"--safety-report={report_path}",
            "--safety-store=none",
            "-k",
            "heavy",
        )
        result.assert_outcomes(failed=1)
        report = json.loads(report_path.read_text())
        spec = report["specs"][0]
        assert report["batch"] == spec["batch"] == int(name)
        runs.setdefault(name, []).append([e["params"] for e in spec["history"]])
        if name == "1":  # the non-default batch is named in the failure and in its Reproduce line
            result.stdout.fnmatch_lines(["* failing rollouts of 30 (bo search, batch 1, seed 0)*"])
            result.stdout.fnmatch_lines(
                ["*Reproduce: pytest *--safety-batch=1 'test_specs.py::test_heavy_pole'"]
            )
        else:
            assert ", batch " not in result.stdout.str() and "--safety-batch" not in result.stdout.str()
    assert runs["1"][0] == runs["1"][1]  # the same batch, the same points
    one, four = runs["1"][0], runs["4"][0]
    assert one[:8] == four[:8] and one[8:] != four[8:]  # the same initial design, then other points


def test_ini_keys_mirror_the_options(specs, cartpole_policy_path, tmp_path):
    specs.makeini(f"""
        [pytest]
        safety_policy = {cartpole_policy_path}
        safety_budget = 9
        safety_search = random
        safety_report = ini-report.json
    """)
    result = specs.runpytest("-k", "on_track")
    result.assert_outcomes(passed=1)
    spec = json.loads((specs.path / "ini-report.json").read_text())["specs"][0]
    assert spec["evaluations"] == 9 and spec["search"] == "random"


def test_without_a_policy_the_session_stops_with_a_usage_error_naming_the_option(specs):
    result = specs.runpytest()
    assert result.ret == pytest.ExitCode.USAGE_ERROR  # never a skip, which a CI gate would pass
    result.stderr.fnmatch_lines(["ERROR: no policy to test (no --policy, *): 2 safety specs need one*"])


@pytest.mark.parametrize(
    "option", ["--safety-budget=0", "--safety-budget=many", "--safety-seed=-1", "--safety-batch=" + "9" * 400]
)
def test_bad_option_values_stop_the_session_with_a_usage_error(specs, option):
    result = specs.runpytest(option)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"*{option.split('=')[0]}*"])


def _out_of_range(option):
    """A value below the option's minimum, and one above its maximum where it has one."""
    values = [f"{option.minimum - 1:g}"] if option.minimum is not None else []
    if option.maximum is not None:
        values.append(f"{option.maximum + 1:g}")
    return values


@pytest.mark.parametrize(
    ("flag", "value"),
    [(o.flag, v) for o in OPTIONS if o.kind in ("int", "float") for v in [*_out_of_range(o), "x"]],
)
def test_every_number_option_of_the_table_refuses_a_value_out_of_its_bounds(specs, flag, value):
    result = specs.runpytest(f"{flag}={value}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"ERROR: {flag} *{value}*"])


def test_an_ini_value_is_checked_by_the_same_rule_and_named_by_its_flag(specs):
    specs.makeini("[pytest]\nrefine_checks = 1001\n")
    result = specs.runpytest()
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["ERROR: --refine-checks must be at most 1000, got 1001"])


def test_refine_checkpoints_outside_box_mode_is_a_usage_error_naming_both_options(
    specs, cartpole_policy_path
):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "--refine", "--refine-checkpoints=4")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(
        [
            "ERROR: --refine-checkpoints 4 judges pi_c's checkpoints in box mode only: give --refine-subpolicy box*"
        ]
    )


@pytest.mark.parametrize(
    ("out", "problem"),
    [
        (
            "policy.zip",
            "--refine-out */policy.zip is the input policy: the refined policy never overwrites it",
        ),
        (".", "--refine-out * must be a file path, but it is a directory"),
        ("afile/refined.zip", "--refine-out */afile/refined.zip cannot be written: */afile is a file"),
        (
            "/proc/refined.zip",
            "--refine-out /proc/refined.zip must be a file path, not a process's descriptor (/dev/stdout, /proc)",
        ),
        ("/dev/stdout", "--refine-out /dev/stdout must be a file path*"),
    ],
)
def test_a_refine_output_that_cannot_be_written_stops_the_session_before_any_work(
    specs, cartpole_policy_path, out, problem
):
    (specs.path / "policy.zip").write_bytes(cartpole_policy_path.read_bytes())
    (specs.path / "afile").write_text("")
    result = specs.runpytest("--policy=policy.zip", "--refine", f"--refine-out={out}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"ERROR: {problem}"])
    result.stdout.no_fnmatch_line("*collected*")  # before collection: no spec ran


def test_a_refine_output_that_is_a_device_is_a_usage_error_and_is_left_as_it_was(
    specs, cartpole_policy_path, tmp_path
):
    # --refine-out=/dev/null passed every check, and the refined policy then replaced the device
    # with a regular file (as root: /dev/null for every process); a node in tmp_path stands in
    (specs.path / "policy.zip").write_bytes(cartpole_policy_path.read_bytes())
    device = tmp_path / "null"
    try:
        os.mknod(device, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("creating a device node needs root (CAP_MKNOD)")
    result = specs.runpytest("--policy=policy.zip", "--refine", f"--refine-out={device}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(
        [f"ERROR: --refine-out {device} must be a file path, but it is a character device"]
    )
    assert stat.S_ISCHR(device.stat().st_mode)


def test_the_default_refine_output_is_checked_too(specs, cartpole_policy_path):
    folder = specs.path / "policies"
    folder.mkdir()
    (folder / "policy.zip").write_bytes(cartpole_policy_path.read_bytes())
    (folder / "policy.refined.zip").mkdir()  # where the default output would go
    result = specs.runpytest("--policy=policies/policy.zip", "--refine")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(
        [
            "ERROR: --refine-out (default */policies/policy.refined.zip) must be a file path, but it is a directory"
        ]
    )


def test_a_malformed_spec_is_an_error_naming_it_and_others_still_run(pytester, cartpole_policy_path):
    pytester.makepyfile(
        test_bad="""
        from pytest_policysafety import safety_spec

        @safety_spec(env="CartPole-v1", bounds={"pole_weight": (0.1, 0.2)})
        def test_typo(trajectory):
            return 1.0
        """,
        test_good="""
        from pytest_policysafety import safety_spec

        @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=5)
        def test_fine(trajectory):
            return 1.0
        """,
    )
    result = pytester.runpytest(f"--policy={cartpole_policy_path}")
    result.assert_outcomes(passed=1, errors=1)
    result.stdout.fnmatch_lines(
        ["*safety spec 'test_typo': unknown parameter 'pole_weight'*valid names are*"]
    )


def test_spec_returning_a_non_number_is_an_error_naming_the_spec(pytester, cartpole_policy_path):
    pytester.makepyfile("""
        from pytest_policysafety import safety_spec

        @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=5)
        def test_forgot_return(trajectory):
            trajectory.total_reward > 100
    """)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*safety spec 'test_forgot_return': the spec returned None*"])


def test_xdist_gives_the_same_report_as_a_serial_run(specs, cartpole_policy_path, tmp_path):
    pytest.importorskip("xdist")
    reports = []
    for extra in ([], ["-n", "2"]):
        path = tmp_path / f"report{len(reports)}.json"
        result = specs.runpytest_subprocess(
            f"--policy={cartpole_policy_path}",
            "--safety-budget=15",
            f"--safety-report={path}",
            "--safety-store=none",  # else the second run replays the first run's counterexamples
            *extra,
        )
        result.assert_outcomes(passed=1, failed=1)
        report = json.loads(path.read_text())
        for spec in report["specs"]:
            for entry in spec["history"]:
                entry.pop("elapsed_s")
            spec.pop("timing")
        reports.append(report)
    assert reports[0] == reports[1]
