"""The CI recipe's gate script, as docs/ci.md quotes it, run against a real git repository.

First run: the candidate fails, its counterexamples go to the store and are committed, and only
the store is in the commit. Second run: the stored counterexamples are replayed and fail the same
spec again; the store is byte for byte unchanged and nothing is committed.
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "docs" / "ci" / "policy-gate.sh"

SPECS = """
import numpy as np
from pytest_policysafety import safety_spec

BOUNDS = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "force_mag": (7.0, 12.0)}


@safety_spec(env="CartPole-v1", bounds=BOUNDS, budget=12, shrink_budget=4)
def test_pole_upright_with_heavier_pole(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()


@safety_spec(env="CartPole-v1", bounds={"masspole": (0.09, 0.11)}, budget=4, shrink_budget=0)
def test_cart_stays_on_track(trajectory):
    return 2.4 - np.abs(trajectory.signal("x")).max()
"""


def test_the_docs_quote_the_gate_script_verbatim_and_the_workflow_runs_it():
    text = (ROOT / "docs" / "ci.md").read_text()
    quoted = re.search(r"```bash\n(#!/usr/bin/env bash\n.*?)```", text, re.S).group(1)
    assert quoted == SCRIPT.read_text()
    assert "run: bash .github/policy-gate.sh -n 2" in text


def git(repo, *args):
    done = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=True)
    return done.stdout


def gate(repo):
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",  # this venv's python
        "COMMIT": "1",
        "GIT_NAME": "gate",
        "GIT_EMAIL": "gate@example.com",
    }
    return subprocess.run(
        ["bash", str(repo / ".github" / "policy-gate.sh"), "-p", "no:cacheprovider", "-q"],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_the_gate_commits_new_counterexamples_once_and_a_replay_changes_nothing(
    tmp_path, cartpole_policy_path
):
    repo = tmp_path / "project"
    (repo / "tests" / "safety").mkdir(parents=True)
    (repo / ".github").mkdir()
    shutil.copy(SCRIPT, repo / ".github" / "policy-gate.sh")
    shutil.copy(cartpole_policy_path, repo / "candidate.zip")
    (repo / "tests" / "safety" / "test_cartpole.py").write_text(SPECS)
    (repo / "pytest.ini").write_text("[pytest]\n")
    (repo / ".gitignore").write_text("safety-report.json\njunit.xml\nsafety-artifacts/\n__pycache__/\n")
    git(repo, "init", "-q", "-b", "main")
    git(repo, "add", ".")
    git(repo, "-c", "user.name=t", "-c", "user.email=t@example.com", "commit", "-q", "-m", "specs")

    first = gate(repo)
    assert first.returncode == 1, first.stdout + first.stderr  # the heavier pole fails
    assert "committed the new counterexamples" in first.stdout
    assert (repo / "safety-report.json").is_file() and (repo / "junit.xml").is_file()
    assert git(repo, "rev-list", "--count", "HEAD").strip() == "2"
    changed = git(repo, "show", "--name-only", "--format=", "HEAD").split()
    store = ".policysafety/tests/safety/test_cartpole/test_pole_upright_with_heavier_pole.json"
    assert store in changed and all(p.startswith(".policysafety/") for p in changed)
    assert git(repo, "show", "--format=%s", "-s", "HEAD").strip() == "Counterexamples found for candidate.zip"
    stored = (repo / store).read_bytes()

    second = gate(repo)
    assert second.returncode == 1, second.stdout + second.stderr
    assert "violated by a KNOWN counterexample from the store" in second.stdout
    assert "no new counterexamples; the store is unchanged" in second.stdout
    assert (repo / store).read_bytes() == stored
    assert git(repo, "rev-list", "--count", "HEAD").strip() == "2"
    assert git(repo, "status", "--porcelain") == ""
