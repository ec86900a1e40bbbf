"""Ctrl-C and SIGTERM at any phase keep every counterexample found so far."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from pytest_policysafety import load_policy

SPEC = """
import os
import signal

import numpy as np
from pytest_policysafety import safety_spec

calls = []

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25), "length": (0.4, 0.75)},
             budget=200, horizon=200)
def test_interrupted(trajectory):
    calls.append(1)
    if len(calls) == 40:  # a real SIGINT, as from Ctrl-C, in the middle of the search
        os.kill(os.getpid(), signal.SIGINT)
    return 0.1 - np.abs(trajectory.signal("theta")).max()

def test_never_reached():
    pass
"""


def test_ctrl_c_keeps_what_the_search_found_in_the_report(pytester, cartpole_policy_path, tmp_path):
    pytester.makepyfile(test_specs=SPEC)
    report = tmp_path / "report.json"
    result = pytester.runpytest_subprocess(
        f"--policy={cartpole_policy_path}", f"--safety-report={report}", "--safety-workers=2"
    )
    assert result.ret == 2  # pytest's "interrupted"
    result.stdout.fnmatch_lines(
        [
            "*test_specs.py::test_interrupted  interrupted *",
            "*SearchInterrupted: search of 'test_interrupted' interrupted after * rollouts*",
            "*no tests ran*",
        ]
    )
    (spec,) = json.loads(report.read_text())["specs"]
    assert spec["interrupted"] is True
    assert 39 <= spec["evaluations"] < 200
    assert spec["failing_evaluations"] > 0 and spec["counterexamples"]
    assert spec["summary"].startswith(f"interrupted during search after {spec['evaluations']} rollouts: ")
    assert len(spec["history"]) == spec["evaluations"]
    stored = json.loads(
        (pytester.path / ".policysafety" / "test_specs" / "test_interrupted.json").read_text()
    )
    assert len(stored["counterexamples"]) == len(spec["counterexamples"])  # the store has them too


# Ctrl-C and SIGTERM at every phase, in real subprocesses: the run stops, the report and the store
# keep what was found (marked interrupted), and no process it started survives it.

ENV_SPECS = """
import os
import signal
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from pytest_policysafety import safety_spec

BOUNDS = {"masspole": (0.05, 0.25), "length": (0.4, 0.75)}


class Signals(gym.Wrapper):
    # CartPole that, at its ``at``-th reset (counted per instance), touches the file MARKER and
    # sends ``sig`` to its own process, or (``hang``) never returns from that reset.
    def __init__(self, at, sig=None, hang=False):
        super().__init__(gym.make("CartPole-v1"))
        self.at, self.sig, self.hang, self.resets = at, sig, hang, 0

    def reset(self, **kwargs):
        self.resets += 1
        if self.resets == self.at:
            Path(os.environ["MARKER"]).touch()
            if self.sig is not None:
                os.kill(os.getpid(), self.sig)
            while self.hang:
                time.sleep(1)
        return self.env.reset(**kwargs)


def upright(trajectory):
    return 0.1 - np.abs(trajectory.signal("theta")).max()
"""


def _start(pytester, *args, env=None):
    """pytest in a new session (process group), with MARKER set; returns the Popen."""
    environ = {**os.environ, "MARKER": str(pytester.path / "marker"), **(env or {})}
    return subprocess.Popen(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args],
        cwd=pytester.path,
        env=environ,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _wait_for(path, process, seconds=240):
    deadline = time.monotonic() + seconds
    while not path.exists():
        assert process.poll() is None, process.communicate()[0]
        assert time.monotonic() < deadline, "the run never reached the point to interrupt"
        time.sleep(0.1)


def _descendants(pid):
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _finish(process, children, seconds=60):
    """Wait for ``process`` to exit (a hang fails the test), then check none of ``children`` is
    alive. Returns (exit status, output)."""
    out, _ = process.communicate(timeout=seconds)
    gone, alive = psutil.wait_procs(children, timeout=5)
    assert not alive, f"processes left behind: {alive}\n{out}"
    return process.returncode, out


def _record(report, name):
    specs = {s["nodeid"].split("::")[-1]: s for s in json.loads(report.read_text())["specs"]}
    return specs[name]


def test_sigterm_after_the_report_is_written_ends_the_process_without_a_traceback(
    pytester, cartpole_policy_path, tmp_path
):
    # the SIGTERM arrives in pytest's teardown, after the session's report and store are written
    # (as when a CI job is cancelled while pytest exits): before, the plugin's handler raised
    # KeyboardInterrupt there and Python printed pytest's frames
    pytester.makeconftest(
        """
import os
import signal
import time

def pytest_unconfigure(config):
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)
"""
    )
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + """
@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=12, horizon=200, shrink_budget=0)
def test_heavy(trajectory):
    return upright(trajectory)
"""
    )
    report = tmp_path / "report.json"
    process = _start(pytester, f"--policy={cartpole_policy_path}", f"--safety-report={report}")
    status, out = _finish(process, [])
    assert status == -signal.SIGTERM, out  # the default action: ended at once, by the signal
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out
    record = _record(report, "test_heavy")
    assert record["outcome"] == "failed" and record["failing_evaluations"] > 0
    # the record's one-line summary says what was found, not "no violation"
    assert record["summary"].startswith("safety spec 'test_heavy' violated: "), record["summary"]
    assert f"{record['failing_evaluations']} failing rollouts of 12" in record["summary"]


def test_only_the_first_sigterm_interrupts_so_a_second_cannot_break_the_cleanup(pytestconfig):
    # GNU timeout signals pytest and then its process group: the second SIGTERM reached pytest
    # while it terminated its rollout workers, and the KeyboardInterrupt it raised there lost the
    # spec's record (seen as "KeyboardInterrupt: SIGTERM" at selectors.py, no report entry)
    from pytest_policysafety.interrupts import sigterm_as_interrupt

    session_handler = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        restore = sigterm_as_interrupt(pytestconfig)
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        os.kill(os.getpid(), signal.SIGTERM)  # ignored: the run is already stopping
        time.sleep(0.2)
        restore()
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, session_handler)


def test_ctrl_c_while_shrinking_keeps_the_search_and_the_best_shrunk_point(
    pytester, cartpole_policy_path, tmp_path
):
    budget = 16
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + f"""
@safety_spec(env=lambda: Signals(at={budget + 3}, sig=signal.SIGINT), bounds=BOUNDS, budget={budget},
             horizon=200, nominal={{"masspole": 0.1, "length": 0.5}})
def test_shrinking(trajectory):
    return upright(trajectory)
"""
    )
    report = tmp_path / "report.json"
    process = _start(
        pytester, f"--policy={cartpole_policy_path}", f"--safety-report={report}", "--safety-workers=1"
    )
    status, out = _finish(process, [], seconds=240)
    assert status == 2, out
    assert (
        "SearchInterrupted: search of 'test_shrinking' interrupted during shrinking after 16 rollouts" in out
    )
    record = _record(report, "test_shrinking")
    assert record["interrupted"] is True and record["interrupted_phase"] == "shrinking"
    assert record["evaluations"] == budget and record["counterexamples"]
    assert record["shrunk"] is None or min(record["shrunk"]["robustness"].values()) < 0
    stored = json.loads((pytester.path / ".policysafety" / "test_specs" / "test_shrinking.json").read_text())
    assert len(stored["counterexamples"]) >= len(record["counterexamples"])


def _touch_after(calls):
    """A spec body line: touch MARKER after this many calls of the spec."""
    return f"""
    calls.append(1)
    if len(calls) == {calls}:
        Path(os.environ["MARKER"]).touch()
"""


def test_sigterm_during_a_search_with_workers_writes_report_and_store_and_leaves_no_worker(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + """
calls = []

@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=400, horizon=200)
def test_long_search(trajectory):"""
        + _touch_after(24)
        + """
    return upright(trajectory)
"""
    )
    report = tmp_path / "report.json"
    process = _start(
        pytester, f"--policy={cartpole_policy_path}", f"--safety-report={report}", "--safety-workers=2"
    )
    _wait_for(pytester.path / "marker", process)
    children = _descendants(process.pid)
    assert len(children) >= 2  # the rollout workers
    process.send_signal(signal.SIGTERM)
    status, out = _finish(process, children)
    assert status == 2, out  # pytest's "interrupted", not a silent 0
    assert "SearchInterrupted: search of 'test_long_search' interrupted by SIGTERM after" in out
    record = _record(report, "test_long_search")
    assert record["interrupted"] is True and record["interrupted_phase"] == "search"
    # the spec's 24th call touched the marker: 23 calls had returned (the signal may land in the 24th)
    assert 23 <= record["evaluations"] < 400 and record["failing_evaluations"] > 0
    stored = json.loads(
        (pytester.path / ".policysafety" / "test_specs" / "test_long_search.json").read_text()
    )
    assert len(stored["counterexamples"]) == len(record["counterexamples"])


def test_ctrl_c_with_a_rollout_hung_in_a_worker_stops_at_once_and_kills_the_workers(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(
        test_specs=ENV_SPECS
        # at its 12th reset a worker's environment hangs: past the 8-point first batch however the
        # pool shares it out, so the search has results to keep when Ctrl-C comes
        + """
@safety_spec(env=lambda: Signals(at=12, hang=True), bounds=BOUNDS, budget=200, horizon=200,
             nominal={"masspole": 0.1, "length": 0.5})
def test_hangs(trajectory):
    return upright(trajectory)
"""
    )
    report = tmp_path / "report.json"
    process = _start(
        pytester,
        f"--policy={cartpole_policy_path}",
        f"--safety-report={report}",
        "--safety-workers=2",
        "--safety-rollout-timeout=0",  # nothing but the interrupt stops it
    )
    _wait_for(pytester.path / "marker", process)
    time.sleep(1.0)  # the parent is now waiting for the hung rollout
    children = _descendants(process.pid)
    os.killpg(process.pid, signal.SIGINT)  # Ctrl-C in a terminal signals the whole group
    status, out = _finish(process, children, seconds=30)
    assert status == 2, out
    record = _record(report, "test_hangs")
    assert record["interrupted"] is True and record["evaluations"] >= 4
    assert record["outcome"] == ("failed" if record["failing_evaluations"] else "interrupted")


def test_sigterm_during_certification_keeps_the_search(pytester, cartpole_policy_path, tmp_path):
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + """
@safety_spec(env=lambda: Signals(at=9, sig=signal.SIGTERM), bounds={"masspole": (0.09, 0.11)}, budget=6,
             horizon=50, nominal={"masspole": 0.1})
def test_certified(trajectory):
    return 1.0
"""
    )
    report = tmp_path / "report.json"
    process = _start(
        pytester,
        f"--policy={cartpole_policy_path}",
        f"--safety-report={report}",
        "--safety-workers=1",
        "--safety-certify=0.05",
    )
    status, out = _finish(process, [], seconds=240)
    assert status == 2, out
    assert "interrupted by SIGTERM during certification after 6 rollouts" in out
    record = _record(report, "test_certified")
    assert record["interrupted_phase"] == "certification" and record["evaluations"] == 6
    # no failure, but no verdict either: the certification it asked for never finished
    assert record["outcome"] == "interrupted" and record["failing_evaluations"] == 0


def test_ctrl_c_during_store_replay_keeps_the_store_and_reports_the_replays(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + """
@safety_spec(env=lambda: Signals(at=2, sig=signal.SIGINT), bounds=BOUNDS, budget=6, horizon=50,
             nominal={"masspole": 0.1, "length": 0.5})
def test_replayed(trajectory):
    return 1.0
"""
    )
    stored = pytester.path / ".policysafety" / "test_specs" / "test_replayed.json"
    stored.parent.mkdir(parents=True)
    entries = [{"params": {"masspole": 0.1, "length": 0.5 + i / 100}, "episode_seed": i} for i in range(3)]
    text = json.dumps({"format": 1, "counterexamples": entries})
    stored.write_text(text)
    report = tmp_path / "report.json"
    process = _start(
        pytester, f"--policy={cartpole_policy_path}", f"--safety-report={report}", "--safety-workers=1"
    )
    status, out = _finish(process, [], seconds=240)
    assert status == 2, out
    assert "interrupted during store replay after 1 rollouts" in out
    record = _record(report, "test_replayed")
    assert record["interrupted_phase"] == "store replay" and record["evaluations"] == 1
    assert stored.read_text() == text  # untouched: nothing new was found


XDIST_SPECS = """
calls = []

@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=400, horizon=200)
def test_first(trajectory):
    if len(calls) == 20:
        Path(os.environ["MARKER"] + "-first").touch()
    calls.append(1)
    return upright(trajectory)

@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=400, horizon=200, seed=1)
def test_second(trajectory):
    if len(calls) == 20:
        Path(os.environ["MARKER"] + "-second").touch()
    calls.append(1)
    return upright(trajectory)
"""


@pytest.mark.parametrize("how", ["ctrl-c to the group", "sigterm to the controller"])
def test_interrupting_pytest_n_2_reports_what_each_worker_found(
    pytester, cartpole_policy_path, tmp_path, how
):
    pytest.importorskip("xdist")
    pytester.makepyfile(test_specs=ENV_SPECS + XDIST_SPECS)
    report = tmp_path / "report.json"
    process = _start(pytester, f"--policy={cartpole_policy_path}", f"--safety-report={report}", "-n", "2")
    for name in ("first", "second"):
        _wait_for(pytester.path / f"marker-{name}", process)
    children = _descendants(process.pid)
    if how == "ctrl-c to the group":
        os.killpg(process.pid, signal.SIGINT)
    else:
        process.send_signal(signal.SIGTERM)
    status, out = _finish(process, children)
    assert status == 2, out
    records = {r["nodeid"].split("::")[-1]: r for r in json.loads(report.read_text())["specs"]}
    assert set(records) == {"test_first", "test_second"}, out
    for record in records.values():
        assert record["interrupted"] is True and 20 <= record["evaluations"] < 400
    for name in records:
        assert (pytester.path / ".policysafety" / "test_specs" / f"{name}.json").exists()


def test_sigterm_during_refinement_reports_the_rounds_so_far_and_writes_no_policy(
    pytester, cartpole_policy_path, tmp_path
):
    policy = pytester.path / "cartpole.zip"
    policy.write_bytes(cartpole_policy_path.read_bytes())
    # the environment touches MARKER at its first reset after the last test: refinement has begun
    pytester.makeconftest(
        """
import os

def pytest_runtest_logfinish(nodeid):
    os.environ["REFINING"] = "1"
"""
    )
    pytester.makepyfile(
        test_specs=ENV_SPECS
        + """

class Armed(gym.Wrapper):
    def __init__(self):
        super().__init__(gym.make("CartPole-v1"))

    def reset(self, **kwargs):
        if os.environ.get("REFINING"):
            Path(os.environ["MARKER"]).touch()
        return self.env.reset(**kwargs)


@safety_spec(env=Armed, bounds={**BOUNDS, "force_mag": (7.0, 12.0), "state": [(-0.05, 0.05)] * 4},
             budget=40, shrink_budget=5)
def test_heavy_pole(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""
    )
    report = tmp_path / "report.json"
    process = _start(pytester, f"--policy={policy}", "--refine", f"--safety-report={report}")
    _wait_for(pytester.path / "marker", process)
    process.send_signal(signal.SIGTERM)
    status, out = _finish(process, [])
    assert status == 2, out  # interrupted, not a verdict on the policy
    assert "refinement interrupted by SIGTERM in round 1 of 3, so no policy was written\n" in out
    assert "interrupts.py" not in out  # the summary's last line names the interrupted code, as for Ctrl-C
    section = json.loads(report.read_text())["refinement"]
    assert section["interrupted"] is True and section["output"] is None and section["iterations"] == []
    record = _record(report, "test_heavy_pole")
    assert record["outcome"] == "failed" and record["counterexamples"]  # the search's findings are kept
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]


HEAVY_POLE_SPEC = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25), "length": (0.4, 0.75),
             "force_mag": (7.0, 12.0), "state": [(-0.05, 0.05)] * 4}, budget=40, shrink_budget=5)
def test_heavy_pole(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""


def _refinement_signalled(pytester, policy_path, report, where, when, *refine, store="none"):
    """Run ``pytest --refine`` with ``refine``'s options on a project with the heavy-pole spec and
    pi_old, whose conftest wraps ``where`` ("module.name": the name as the module
    ``pytest_policysafety.refine.<module>`` looks it up) to send SIGTERM to its own process on the
    calls for which ``when`` (a Python expression in ``calls``, the calls so far) is true; return
    its exit status and output. ``store``: ``--safety-store``."""
    module, name = where.split(".")
    policy = pytester.path / "cartpole.zip"
    policy.write_bytes(policy_path.read_bytes())
    pytester.makeconftest(
        f"""
import os
import signal

import pytest_policysafety.refine.{module} as module

real, calls = module.{name}, []


def wrapped(*args, **kwargs):
    calls.append(1)
    if {when}:
        os.kill(os.getpid(), signal.SIGTERM)
    return real(*args, **kwargs)


module.{name} = wrapped
"""
    )
    pytester.makepyfile(test_specs=HEAVY_POLE_SPEC)
    options = [
        f"--policy={policy}",
        "--refine",
        *refine,
        f"--safety-store={store}",
        f"--safety-report={report}",
    ]
    return _finish(_start(pytester, *options), [], seconds=300)


def test_sigterm_in_a_rounds_second_try_keeps_the_first_tries_figures(
    pytester, cartpole_policy_path, tmp_path
):
    # the real refinement, with the signal sent (to this process) as the round's second try begins
    report = tmp_path / "report.json"
    status, out = _refinement_signalled(
        pytester, cartpole_policy_path, report, "rounds.refine_policy", "len(calls) == 2",
        "--refine-steps=8000", "--refine-iterations=1", "--refine-checks=1", "--refine-tries=2",
    )  # fmt: skip
    assert status == 2, out
    assert "refinement interrupted by SIGTERM in round 1 of 1, try 2 of 2, so no policy was written\n" in out
    section = json.loads(report.read_text())["refinement"]
    assert section["interrupted"] is True and section["output"] is None
    # the first try's figures are kept, re-check included; the try in progress is not recorded
    (round_1,) = section["iterations"]
    assert round_1["interrupted"] is True and round_1["interrupted_try"] == 2
    assert round_1["passed"] is False and "tries" not in round_1
    (spec,) = round_1["specs"].values()
    assert spec["known_replayed"] > 0 and len(spec["fresh_searches"]) == 1
    assert round_1["corrected_trajectories"] > 0 and round_1["round_wall_s"] == round_1["wall_s"]
    assert _record(report, "test_heavy_pole")["outcome"] == "failed"
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]


def test_sigterm_as_a_finished_round_is_scored_keeps_the_round_and_says_where(
    pytester, cartpole_policy_path, tmp_path
):
    # the real refinement, with the signal sent as round 1's candidates are replayed on every
    # failure known at the round's end, for round 2's choice
    # (a correction with this learning rate leaves pi_new at pi_old: round 1 does not pass)
    report = tmp_path / "report.json"
    status, out = _refinement_signalled(
        pytester, cartpole_policy_path, report, "rounds._replay_unseen", "len(calls) == 1",
        "--refine-steps=8000", "--refine-lr=1e-9", "--refine-iterations=2", "--refine-checks=1",
    )  # fmt: skip
    assert status == 2, out
    assert (
        "refinement interrupted by SIGTERM after round 1 of 2, while scoring its candidates on every failure "
        "known at its end, so no policy was written (1 round finished, none passed)\n"
    ) in out
    section = json.loads(report.read_text())["refinement"]
    assert section["interrupted"] is True and section["output"] is None
    (round_1,) = section["iterations"]  # the finished round is kept, with its re-check
    assert round_1["interrupted_scoring"] is True and "interrupted" not in round_1
    assert round_1["passed"] is False and round_1["known_failures"] > 0
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]


def test_sigterm_as_pi_c_s_checkpoints_are_judged_stops_the_round_and_writes_no_policy(
    pytester, cartpole_policy_path, tmp_path
):
    # the real refinement, with the signal sent at the first replay that judges one of pi_c's
    # checkpoints (--refine-checkpoints), after its training and before the correction
    report = tmp_path / "report.json"
    status, out = _refinement_signalled(
        pytester, cartpole_policy_path, report, "algorithm.replay_known",
        "any(f.name == '_keep_best_checkpoint' for f in __import__('traceback').extract_stack())",
        "--refine-subpolicy=box", "--refine-steps=2048", "--refine-checkpoints=3",
        "--refine-iterations=1", "--refine-checks=1",
    )  # fmt: skip
    assert status == 2, out
    assert "refinement interrupted by SIGTERM in round 1 of 1, so no policy was written\n" in out
    assert "Traceback" not in out and "interrupts.py" not in out
    assert "pi_c kept at" not in out  # the judging did not finish
    section = json.loads(report.read_text())["refinement"]
    assert section["interrupted"] is True and section["output"] is None and section["iterations"] == []
    record = _record(report, "test_heavy_pole")
    assert record["outcome"] == "failed" and record["counterexamples"]  # the search's findings are kept
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]


def test_sigterm_as_the_written_policys_failures_are_stored_keeps_the_policy_and_says_so(
    pytester, cartpole_policy_path, tmp_path
):
    # the real refinement, with the signal sent as the written policy's failures begin to be added
    # to the counterexample store: the policy is written by then, and is kept
    report = tmp_path / "report.json"
    status, out = _refinement_signalled(
        pytester, cartpole_policy_path, report, "session.store_left", "len(calls) == 1",
        "--refine-steps=8000", "--refine-iterations=1", "--refine-out=out/best.zip", store=".policysafety",
    )  # fmt: skip
    assert status == 2, out
    written = pytester.path / "out" / "best.zip"
    assert (
        f"; interrupted while adding its failures to the counterexample store (0 added), so pytest "
        f"--policy={written} may pass where it fails\n"
    ) in out
    assert "Traceback" not in out and "interrupts.py" not in out
    section = json.loads(report.read_text())["refinement"]
    assert section["interrupted"] is True and section["output"] == str(written)
    assert section["stored"] == {"added": 0, "files": [], "kind": "refinement"}
    assert load_policy(written).format == "sb3"  # the written policy is whole
    entries = json.loads((pytester.path / ".policysafety/test_specs/test_heavy_pole.json").read_text())
    assert entries["counterexamples"] and all(e["kind"] != "refinement" for e in entries["counterexamples"])
