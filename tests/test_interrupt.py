"""Ctrl-C during a search keeps every counterexample found so far."""

from __future__ import annotations

import json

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
    assert len(spec["history"]) == spec["evaluations"]
    stored = json.loads(
        (pytester.path / ".policysafety" / "test_specs" / "test_interrupted.json").read_text()
    )
    assert len(stored["counterexamples"]) == len(spec["counterexamples"])  # the store has them too
