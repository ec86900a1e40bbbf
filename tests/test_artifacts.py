"""What a reviewer sees: artifacts, summary table, live progress, JUnit XML and pytest-html.

Real CartPole policy, real rollouts and plots. One session with every reporting option runs once
per module, in a subprocess under ``pytest -n 2`` as CI would run it (the xdist controller then
writes the summary, the JUnit XML and the HTML report); the other tests run their own sessions.
"""

import importlib
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

SPECS = """
import numpy as np
from pytest_policysafety import safety_spec

HEAVY = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "force_mag": (7.0, 12.0),
         "state": [(-0.05, 0.05)] * 4}
PAPER = {"masspole": (0.05, 0.15), "length": (0.4, 0.6), "force_mag": (8.0, 12.0)}

@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=10, shrink_budget=8)
def test_heavy_pole(trajectory):
    return {"angle": 0.2 - np.abs(trajectory.signal("theta")).max()}

@safety_spec(env="CartPole-v1", bounds=PAPER, budget=6)
def test_on_track(trajectory):
    return {"position": 2.4 - np.abs(trajectory.signal("x")).max()}
"""
HEAVY_ID = "test_specs.py::test_heavy_pole"
ON_TRACK_ID = "test_specs.py::test_on_track"
HEAVY_FOLDER = "test_specs.py__test_heavy_pole"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run_pytest(cwd: Path, *args: str, **popen: object) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        **popen,
    )


EAGER_PROGRESS = """
from pytest_policysafety import progress

progress.DELAY_S = progress.LINE_INTERVAL_S = progress.TTY_INTERVAL_S = 0.0
"""


@pytest.fixture(scope="module")
def session(tmp_path_factory, cartpole_policy_path):
    """One run with --safety-artifacts, --safety-render, --junitxml (default xunit2) and --html,
    under ``-n 2``, with progress due from the first rollout."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("pytest_html")
    pytest.importorskip("xdist")
    root = tmp_path_factory.mktemp("reviewer")
    (root / "test_specs.py").write_text(SPECS)
    (root / "pytest.ini").write_text("[pytest]\n")
    (root / "conftest.py").write_text(EAGER_PROGRESS)
    run = _run_pytest(
        root,
        f"--policy={cartpole_policy_path}",
        "-n",
        "2",
        "--safety-artifacts=artifacts",
        "--safety-render",
        "--safety-report=report.json",
        "--junitxml=junit.xml",
        "--html=report.html",
    )
    assert run.returncode == 1, run.stdout + run.stderr  # the heavy pole fails, the other passes
    report = {s["nodeid"]: s for s in json.loads((root / "report.json").read_text())["specs"]}
    return root, run, report


def test_a_failing_spec_gets_trajectory_files_numpy_and_pandas_read(session):
    pd = pytest.importorskip("pandas")
    root, _, report = session
    folder = root / "artifacts" / HEAVY_FOLDER
    shrunk = report[HEAVY_ID]["shrunk"]
    arrays = np.load(folder / "shrunk.npz", allow_pickle=False)
    steps = shrunk["steps"]
    assert arrays["observations"].shape == (steps + 1, 4)
    assert arrays["actions"].shape == (steps,) and arrays["rewards"].shape == (steps,)
    assert list(arrays["predicates"]) == ["angle"] and arrays["robustness"].shape == (steps + 1, 1)

    table = pd.read_csv(folder / "shrunk.csv")
    assert len(table) == steps + 1 and list(table["step"]) == list(range(steps + 1))
    assert np.array_equal(
        table[["x", "x_dot", "theta", "theta_dot"]].to_numpy(np.float32), arrays["observations"]
    )
    assert table["action"].iloc[-1] != table["action"].iloc[-1]  # no action in the last observation: NaN
    # the last row is the whole episode: the reported robustness, to the last bit
    assert table["robustness_angle"].iloc[-1] == shrunk["robustness"]["angle"] < 0
    assert np.array_equal(table["robustness_angle"].to_numpy(), arrays["robustness"][:, 0], equal_nan=True)
    # the first negative row is the reported saddle step
    assert int(np.argmax(table["robustness_angle"].to_numpy() < 0)) == shrunk["saddle_step"]

    params = json.loads((folder / "shrunk.json").read_text())
    assert params["params"] == shrunk["params"] and params["saddle_step"] == shrunk["saddle_step"]
    assert params["nodeid"] == HEAVY_ID and params["seed"] == shrunk["seed"]


def test_every_distinct_counterexample_is_written_and_a_passing_spec_gets_only_its_failure_map(session):
    root, _, report = session
    heavy = report[HEAVY_ID]
    index = json.loads((root / "artifacts" / HEAVY_FOLDER / "spec.json").read_text())
    distinct = [f for f in index["files"] if f.startswith("counterexamples/distinct_") and f.endswith(".npz")]
    assert len(distinct) == heavy["distinct_counterexamples"] >= 1
    for i, c in enumerate(heavy["counterexamples"], start=1):
        written = json.loads(
            (root / "artifacts" / HEAVY_FOLDER / f"counterexamples/distinct_{i}.json").read_text()
        )
        assert written["params"] == c["params"] and written["robustness"] == c["robustness"]
    assert all((root / "artifacts" / HEAVY_FOLDER / f).is_file() for f in index["files"])
    assert "failure-map.png" in index["files"]
    passing = root / "artifacts" / "test_specs.py__test_on_track"
    assert sorted(p.name for p in (root / "artifacts").iterdir()) == sorted([HEAVY_FOLDER, passing.name])
    assert sorted(p.name for p in passing.iterdir()) == ["failure-map.png", "spec.json"]


def test_the_plot_is_a_png_and_the_gif_has_a_frame_per_kept_step(session):
    from PIL import Image

    from pytest_policysafety.gif import gif_steps

    root, _, report = session
    folder = root / "artifacts" / HEAVY_FOLDER
    assert (folder / "shrunk.png").read_bytes()[:8] == PNG_MAGIC
    with Image.open(folder / "shrunk.png") as png:
        assert png.format == "PNG" and png.width >= 800 and png.height >= 600
    steps = report[HEAVY_ID]["shrunk"]["steps"]
    with Image.open(folder / "shrunk.gif") as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == len(gif_steps(steps))
        gif.seek(0)
        first = np.asarray(gif.convert("RGB"))
        gif.seek(gif.n_frames - 1)
        last = np.asarray(gif.convert("RGB"))
    assert first.shape == last.shape and not np.array_equal(first, last)  # the pole moved


def test_gif_frames_subsample_long_episodes_and_keep_the_last_step():
    from pytest_policysafety.gif import MAX_GIF_FRAMES, gif_steps

    assert gif_steps(60) == list(range(61))
    for steps in (MAX_GIF_FRAMES, 499, 500, 1600):
        kept = gif_steps(steps)
        assert kept[0] == 0 and kept[-1] == steps and len(kept) <= MAX_GIF_FRAMES + 1
        assert len(set(np.diff(kept[:-1]))) <= 1  # evenly spaced but for the last


def test_the_failure_notes_point_at_the_artifacts_and_no_warning_is_raised(session):
    root, run, _ = session
    assert f"Artifacts in {root / 'artifacts' / HEAVY_FOLDER}: shrunk.npz, shrunk.csv" in run.stdout
    assert "warnings summary" not in run.stdout and "Warning" not in run.stdout, run.stdout


def test_the_summary_table_has_every_figure(session):
    _, run, report = session
    lines = run.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("spec "))
    assert lines[header].split() == [
        "spec", "outcome", "rollouts", "failing", "modes", "lowest", "robustness", "time", "s",
    ]  # fmt: skip
    heavy = report[HEAVY_ID]
    row = next(line for line in lines[header:] if line.startswith(HEAVY_ID)).split()
    lowest = min(v for e in heavy["history"] for v in e["robustness"].values())
    assert row[1:6] == ["failed", "10", str(heavy["failing_evaluations"]), str(len(heavy["failure_modes"])), f"{lowest:.4g}"]  # fmt: skip


def _properties(junit: Path) -> dict[str, str]:
    suite = ET.parse(junit).getroot().find("testsuite")
    assert all(case.find("properties") is None for case in suite.iter("testcase"))  # not valid xunit2
    return {p.get("name"): p.get("value") for p in suite.find("properties")}


def test_junit_xml_has_the_figures_as_testsuite_properties(session):
    root, _, report = session
    properties = _properties(root / "junit.xml")
    heavy = report[HEAVY_ID]
    prefix = f"policysafety[{HEAVY_ID}]."
    assert properties[prefix + "outcome"] == "failed"
    assert properties[prefix + "rollouts"] == "10"
    assert properties[prefix + "failing"] == str(heavy["failing_evaluations"])
    assert properties[prefix + "distinct"] == str(heavy["distinct_counterexamples"])
    assert (
        properties[prefix + "modes"]
        == str(len(heavy["failure_modes"]))
        == str(heavy["distinct_counterexamples"])
    )
    lowest = min(v for e in heavy["history"] for v in e["robustness"].values())
    assert float(properties[prefix + "lowest_robustness"]) == lowest
    assert float(properties[prefix + "time_s"]) > 0
    assert properties[f"policysafety[{ON_TRACK_ID}].outcome"] == "passed"


def test_pytest_html_shows_the_plot_with_the_failure(session):
    root, _, _ = session
    html = (root / "report.html").read_text()
    images = sorted((root / "assets").glob("*.png"))
    assert len(images) == 1 and "heavy_pole" in images[0].name  # the failing spec only
    assert images[0].read_bytes() == (root / "artifacts" / HEAVY_FOLDER / "shrunk.png").read_bytes()
    assert f"assets/{images[0].name}" in html


def test_a_second_run_replaces_the_spec_folder_and_keeps_other_files(specs, cartpole_policy_path):
    folder = specs.path / "artifacts" / HEAVY_FOLDER
    folder.mkdir(parents=True)
    (folder / "counterexamples").mkdir()
    (folder / "counterexamples" / "distinct_99.npz").write_bytes(b"stale")
    (folder / "spec.json").write_text(json.dumps({"files": ["counterexamples/distinct_99.npz"]}))
    (folder / "mine.txt").write_text("not the plugin's")
    args = (f"--policy={cartpole_policy_path}", "--safety-artifacts=artifacts", "-k", "heavy")
    specs.runpytest(*args).assert_outcomes(failed=1)
    assert not (folder / "counterexamples" / "distinct_99.npz").exists()
    assert (folder / "mine.txt").read_text() == "not the plugin's" and (folder / "shrunk.csv").is_file()


def test_without_matplotlib_the_data_is_written_with_a_message_what_to_install(specs, cartpole_policy_path):
    specs.makeconftest("""
        import sys

        sys.modules.pop("pytest_policysafety.plots", None)
        for name in [m for m in sys.modules if m.split(".")[0] == "matplotlib"] + ["matplotlib"]:
            sys.modules[name] = None  # import matplotlib (or any part of it) now raises ImportError
    """)
    result = specs.runpytest(
        f"--policy={cartpole_policy_path}", "--safety-artifacts=artifacts", "--safety-render", "-k", "heavy"
    )
    result.assert_outcomes(failed=1)
    message = "no plot: matplotlib is not installed; pip install 'pytest-policysafety[plots]'"
    assert message in result.stdout.str()  # in the failure's notes and the warnings summary
    folder = specs.path / "artifacts" / HEAVY_FOLDER
    assert (folder / "shrunk.npz").is_file() and (folder / "shrunk.csv").is_file()
    assert not (folder / "shrunk.png").exists() and not (folder / "shrunk.gif").exists()


@pytest.fixture
def specs(pytester):
    pytester.makepyfile(test_specs=SPECS)
    return pytester


@pytest.fixture
def eager_progress(monkeypatch):
    """Progress from the first rollout on, a line per rollout."""
    # the module the spec test will use: in-process pytester runs may have dropped an earlier one
    progress = importlib.import_module("pytest_policysafety.progress")
    monkeypatch.setattr(progress, "DELAY_S", 0.0)
    monkeypatch.setattr(progress, "LINE_INTERVAL_S", 0.0)


def test_progress_is_a_line_per_interval_when_not_on_a_terminal(specs, cartpole_policy_path, eager_progress):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "-k", "on_track")
    result.assert_outcomes(passed=1)
    lines = [
        line for line in result.outlines if line.startswith("policysafety test_specs.py::test_on_track: ")
    ]
    assert [line.split(": ")[1].split(" ")[0] for line in lines] == [f"{i}/6" for i in range(1, 7)]
    assert all(", lowest robustness " in line for line in lines)
    # pytest's own line goes on after the progress, with the file name again
    assert result.outlines[result.outlines.index(lines[-1]) + 1].startswith("test_specs.py .")


def test_progress_is_quiet_under_q(specs, cartpole_policy_path, eager_progress):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "-q", "-k", "on_track")
    result.assert_outcomes(passed=1)
    assert "rollouts, lowest robustness" not in result.stdout.str()


def test_progress_is_off_by_default_for_a_short_spec(specs, cartpole_policy_path):
    result = specs.runpytest(f"--policy={cartpole_policy_path}", "-k", "on_track")
    result.assert_outcomes(passed=1)
    assert "rollouts, lowest robustness" not in result.stdout.str()


def test_progress_rewrites_one_line_in_place_on_a_terminal(tmp_path, cartpole_policy_path):
    pty = pytest.importorskip("pty")
    (tmp_path / "test_specs.py").write_text(SPECS)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    (tmp_path / "conftest.py").write_text(
        "from pytest_policysafety import progress\nprogress.DELAY_S = 0.0\nprogress.TTY_INTERVAL_S = 0.0\n"
    )
    leader, follower = pty.openpty()
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--policy={cartpole_policy_path}"]
            + ["-k", "on_track", "--color=no"],
            cwd=tmp_path,
            env={**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"},
            stdout=follower,
            stderr=follower,
        )
        os.close(follower)
        output = b""
        while True:
            try:
                chunk = os.read(leader, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            output += chunk
        assert process.wait(timeout=600) == 0, output.decode()
    finally:
        os.close(leader)
    text = output.decode()
    # the terminal turns "\n" into "\r\n"; the progress line is rewritten after a bare "\r"
    line = next(line for line in text.split("\n") if "policysafety test_specs.py::test_on_track" in line)
    updates = line.split("\r")
    assert [u.split(": ")[1].split(" ")[0] for u in updates if u.strip()] == [f"{i}/6" for i in range(1, 7)]
    assert "test_specs.py ." in text.split(line)[1]


def test_under_xdist_the_workers_show_no_progress(session):
    _, run, _ = session
    assert "rollouts, lowest robustness" not in run.stdout + run.stderr
