"""What `pytest --refine` costs against training the policy from scratch, side by side.

Per repeat, one after the other on the same machine: ``python example_project/train.py cartpole``
(into a temporary folder; the shipped policy is not touched), then for each setting
``pytest example_project/test_cartpole.py -k heavier_pole --policy=<shipped> --refine ...``
with that setting's extra flags. Each command's wall time is measured around the subprocess;
the refinement's split (pi_c, correction, re-checks, per round) comes from its JSON report.
Then, outside the timed command, the written policy is searched 3 more times with seeds that no
re-check used (5000, 6000, 7000; same world, the spec's budget) and its nominal reward taken.

    python benchmarks/refine_cost.py --repeats 2 --settings default epochs-3 --out cartpole.json

Writes ``benchmarks/results/refine_cost/<--out>`` and prints a Markdown table of medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

from examples import ROOT, example_module, example_policy_path, machine, result_path, save_json

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.evidence import nominal_states_and_reward

SPEC = "test_pole_upright_with_heavier_pole"
FINAL_SEEDS = (5000, 6000, 7000)
#: Named settings: the extra ``pytest --refine`` flags of each.
SETTINGS = {
    "default": [],
    "steps-10000": ["--refine-steps=10000"],
    "steps-5000": ["--refine-steps=5000"],
    "epochs-3": ["--refine-epochs=3"],
}


def timed(command: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    started = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    return time.perf_counter() - started, done


def train(folder: Path) -> dict:
    wall, done = timed([sys.executable, "example_project/train.py", "cartpole", "--out", str(folder)], ROOT)
    if done.returncode:
        raise SystemExit(f"train.py failed:\n{done.stderr[-2000:]}")
    return {"wall_s": wall, "printed": done.stdout.strip().splitlines()[-1]}


def refine(name: str, folder: Path) -> dict:
    out, report = folder / f"{name}.zip", folder / f"{name}.json"
    command = [
        sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
        "example_project/test_cartpole.py", "-k", "heavier_pole",
        f"--policy={example_policy_path('cartpole')}", "--refine", f"--refine-out={out}",
        "--safety-store=none", f"--safety-report={report}", *SETTINGS[name],
    ]  # fmt: skip
    wall, done = timed(command, ROOT)
    section = json.loads(report.read_text())["refinement"]
    rounds = section["iterations"]
    spec = section["specs"][0] if section.get("specs") else {}
    row = {
        "setting": name,
        "flags": SETTINGS[name],
        "exit": done.returncode,
        "wall_s": wall,
        "refinement_s": section["wall_s"],
        "first_search_s": wall - section["wall_s"],  # the spec's own search, start-up, saving
        "subpolicy_s": sum(r.get("subpolicy_s", 0.0) for r in rounds),
        "correction_s": sum(r.get("correction_s", 0.0) for r in rounds),
        "recheck_s": sum(r.get("recheck_s", 0.0) for r in rounds),
        "rounds": len(rounds),
        "passed": section.get("passed"),
        "corrected_states": [r["corrected_states"] for r in rounds],
        "before": spec.get("before"),
        "after": spec.get("after"),
    }
    if section.get("output"):
        spec_object = getattr(example_module("cartpole"), SPEC).safety_spec
        refined = load_policy(section["output"])
        row["final_searches"] = [
            len(find_counterexamples(spec_object, refined, seed=s, episode_seed=spec_object.seed).failures)
            for s in FINAL_SEEDS
        ]
        row["final_reward"] = nominal_states_and_reward(spec_object, refined, 20, 0)[1]
    return row


def table(rows: list[dict], trains: list[dict]) -> str:
    train_s = statistics.median(t["wall_s"] for t in trains)
    lines = [
        f"train.py cartpole: median {train_s:.1f} s over {len(trains)} runs "
        "(" + ", ".join(f"{t['wall_s']:.1f}" for t in trains) + ")",
        "",
        "| setting | runs | median wall s | / train.py | pi_c s | correction s | re-checks s | rounds | "
        "passed | known failures after | fresh failing (3 more seeds) | reward after |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r["setting"] for r in rows):
        mine = [r for r in rows if r["setting"] == name]
        med = lambda key, mine=mine: statistics.median(r[key] for r in mine)  # noqa: E731
        lines.append(
            f"| {name} | {len(mine)} | {med('wall_s'):.1f} | {med('wall_s') / train_s:.2f} | "
            f"{med('subpolicy_s'):.1f} | {med('correction_s'):.1f} | {med('recheck_s'):.1f} | "
            f"{', '.join(str(r['rounds']) for r in mine)} | {', '.join(str(r['passed']) for r in mine)} | "
            f"{', '.join(str((r['after'] or {}).get('known_failures', '-')) for r in mine)} | "
            f"{'; '.join(', '.join(map(str, r.get('final_searches', []))) for r in mine)} | "
            + ", ".join(f"{r.get('final_reward', float('nan')):.1f}" for r in mine)
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--settings", nargs="+", default=["default"], choices=sorted(SETTINGS))
    parser.add_argument("--out", default="cartpole.json")
    args = parser.parse_args()
    trains, rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for repeat in range(args.repeats):
            trains.append(train(folder))
            print(f"repeat {repeat}: train.py {trains[-1]['wall_s']:.1f} s", flush=True)
            for name in args.settings:
                rows.append({"repeat": repeat, **refine(name, folder)})
                row = rows[-1]
                print(f"repeat {repeat}: {name} {row['wall_s']:.1f} s, passed {row['passed']}", flush=True)
    path = result_path(__file__, args.out)
    document = {"date": str(date.today()), "machine": machine(), "spec": SPEC}
    document.update(train=trains, refine=rows)
    save_json(path, document)
    print(table(rows, trains))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
