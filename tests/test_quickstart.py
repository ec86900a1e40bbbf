"""docs/quickstart.md, run for real: its commands and files, in order, in a copy of the checkout.

Blocks are marked with an HTML comment on the line before the fence:

* ``<!-- quickstart: setup ... -->``: the install step. It is not run (it would build a virtual
  environment and download torch); instead ``.venv/bin/python`` and ``.venv/bin/pytest`` are
  made as shims that run this test's own interpreter with the copy on ``PYTHONPATH``, so the
  later commands run exactly as written. The step's text is checked, so an edited install line
  is noticed.
* ``<!-- quickstart: file PATH -->``: the block is written to ``PATH``.
* ``<!-- quickstart: run [exit=N] [expect="text"] -->``: the bash block runs; it must exit with
  ``N`` (default 0) and print ``text``.

Every ``bash`` block of the page must be marked, so no command goes untested.
"""

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
QUICKSTART = ROOT / "docs" / "quickstart.md"
BLOCK = re.compile(
    r"<!--\s*quickstart:\s*(?P<kind>\w+)(?P<args>.*?)-->\s*\n```(?P<lang>\w*)\n(?P<body>.*?)\n```", re.S
)
#: What a fresh checkout has: the repository minus what .gitignore keeps out of it.
NOT_IN_A_CHECKOUT = shutil.ignore_patterns(
    ".git",
    ".venv",
    "__pycache__",
    "*.egg-info",
    ".pytest_cache",
    ".hypothesis",
    ".policysafety",
    "*.refined.*",
)


def quickstart_blocks():
    text = QUICKSTART.read_text()
    blocks = [m.groupdict() for m in BLOCK.finditer(text)]
    assert len([b for b in blocks if b["lang"] == "bash"]) == text.count("```bash"), "an unmarked bash block"
    return blocks


def make_shims(checkout):
    bin_dir = checkout / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    env = f"PYTHONPATH={shlex.quote(str(checkout))} OMP_NUM_THREADS=1"
    for name, args in (("python", ""), ("pytest", " -m pytest")):
        shim = bin_dir / name
        shim.write_text(f'#!/bin/sh\n{env} exec {shlex.quote(sys.executable)}{args} "$@"\n')
        shim.chmod(0o755)


def test_the_quickstart_runs_as_written(tmp_path):
    checkout = tmp_path / "checkout"
    shutil.copytree(ROOT, checkout, ignore=NOT_IN_A_CHECKOUT)
    blocks = quickstart_blocks()
    kinds = [b["kind"] for b in blocks]
    assert kinds[0] == "setup" and kinds.count("run") >= 3 and "file" in kinds
    for block in blocks:
        if block["kind"] == "setup":
            assert block["body"] == "python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 -e ."
            make_shims(checkout)
        elif block["kind"] == "file":
            path = checkout / block["args"].split()[0]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(block["body"] + "\n")
        else:
            assert block["kind"] == "run" and block["lang"] == "bash"
            exit_code = re.search(r"exit=(\d+)", block["args"])
            expect = re.search(r'expect="([^"]*)"', block["args"])
            done = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", block["body"]],
                cwd=checkout,
                env={**os.environ, "PYTHONPATH": str(checkout)},
                capture_output=True,
                text=True,
                timeout=300,
            )
            output = done.stdout + done.stderr
            assert done.returncode == (int(exit_code.group(1)) if exit_code else 0), (
                f"{block['body']}\n{output}"
            )
            if expect:
                assert expect.group(1) in output, f"{block['body']}\n{output}"
