"""What an inflating zip member costs the loader: time and peak memory of ``load_policy``.

Builds the shipped CartPole zip with its ``data`` member replaced by ``--mib`` MiB of spaces,
deflated (1536 MiB gives a 1.67 MB file), and loads it in a fresh process per ``--python`` given,
each importing ``pytest_policysafety`` from wherever that interpreter's install points (to
compare a branch with the checks against one without them).

    python benchmarks/policy_limits.py --mib 1536 --python .venv/bin/python /work/main/.venv/bin/python

Writes ``benchmarks/results/policy_limits/summary.json`` and prints one line per interpreter.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from datetime import date
from pathlib import Path

from examples import machine, result_path

ROOT = Path(__file__).resolve().parent.parent
CHILD = """
import resource, sys, time
import pytest_policysafety
from pytest_policysafety import load_policy
started = time.perf_counter()
try:
    load_policy(sys.argv[1])
    outcome = "loaded"
except Exception as exc:
    outcome = f"{type(exc).__name__}: {exc}"
print(time.perf_counter() - started)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print(pytest_policysafety.__file__)
print(outcome.replace(chr(10), " "))
"""


def bomb(out: Path, mib: int) -> Path:
    source = ROOT / "example_project" / "policies" / "cartpole.zip"
    with zipfile.ZipFile(source) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    chunk = b" " * (1 << 20)  # written a MiB at a time: the children inherit this process's peak RSS
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            if name != "data":
                archive.writestr(name, data)
                continue
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                for _ in range(mib):
                    member.write(chunk)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mib", type=int, default=1536)
    parser.add_argument("--python", nargs="+", default=[sys.executable])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = bomb(Path(folder) / "bomb.zip", args.mib)
        size = path.stat().st_size
        for python in args.python:
            done = subprocess.run(
                [os.path.abspath(python), "-c", CHILD, str(path)],
                capture_output=True,
                text=True,
                cwd=folder,
                check=True,
            )
            seconds, rss, package, outcome = done.stdout.strip().splitlines()[-4:]
            row = {
                "python": python,
                "package": package,
                "seconds": float(seconds),
                "peak_rss_mib": float(rss),
                "outcome": outcome,
            }
            rows.append(row)
            print(f"{package}: {float(seconds):.2f} s, peak RSS {float(rss):.0f} MiB: {outcome[:120]}")
    result = {"date": str(date.today()), "machine": machine(), "member_mib": args.mib, "file_bytes": size}
    result["rows"] = rows
    out = result_path(__file__, "summary.json")
    out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
