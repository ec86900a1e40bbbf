"""Which example specs the shipped policies fail, and how often: ``docs/environments.md``.

For every ``@safety_spec`` in ``example_project/test_<env>.py``: BO and random search at the
spec's budget over ``--seeds`` seeds; failing rollouts and failure modes per seed, the
modes found within the first 25, 50, 100 and 200 rollouts (a mode is found at the 1-based
index of its first failing search rollout), and the shrunk counterexample of seed 0.

    python benchmarks/environments.py cartpole pendulum lunarlander bipedalwalker --seeds 3

Writes ``benchmarks/results/environments/table1.json`` and prints Markdown. With ``--merge``
the environments run replace only their own rows of the file (an environment's policy retrained,
say), the other rows and the runs that measured them kept: ``runs`` lists each run's date,
commit, command and environments.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time
from datetime import date

from examples import ROOT, example_policy_path, example_specs, machine

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.result import SpecResult, format_params

#: Rollout counts at which "modes found so far" is reported (those within the spec's budget).
CHECKPOINTS = (25, 50, 100, 200)


def modes_found_at(result: SpecResult) -> list[int]:
    """Per failure mode (in ``result.failure_modes`` order), the 1-based index of the search
    rollout of its first failure; modes seen only in certification are left out."""
    first: dict[int, int] = {}
    for c in result.failures:
        if c.region is not None and c.evaluation is not None:
            first[c.region] = min(first.get(c.region, c.evaluation), c.evaluation)
    return [first[i] for i in sorted(first)]


def modes_within(found_at: list[int], budget: int) -> dict[str, int]:
    return {str(n): sum(i <= n for i in found_at) for n in CHECKPOINTS if n <= budget}


def _commit() -> str:
    """The measured tree's commit, with ``+dirty`` when it has uncommitted changes (outside
    ``benchmarks/results/``: a ``--merge`` run after another has the results file changed)."""
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)benchmarks/results"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return head + ("+dirty" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="*")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", default="environments/table1.json")
    parser.add_argument("--print-only", action="store_true", help="print the tables of --out, run nothing")
    parser.add_argument(
        "--merge",
        action="store_true",
        help="keep --out's rows of the environments not run now (and the runs that measured them)",
    )
    args = parser.parse_args()
    if args.print_only:
        print_table(json.loads((ROOT / "benchmarks" / "results" / args.out).read_text())["results"])
        return
    path = ROOT / "benchmarks" / "results" / args.out
    run = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "commit": _commit(),
        "command": f"python benchmarks/environments.py {' '.join(args.envs)} --seeds {args.seeds}"
        + (" --merge" if args.merge else ""),
        "envs": list(args.envs),
    }
    kept: list[dict] = []
    run_headers = [run]
    order = list(dict.fromkeys(args.envs))
    if args.merge and path.exists():
        old = json.loads(path.read_text())
        kept = [r for r in old["results"] if r["env"] not in args.envs]
        kept_envs = {r["env"] for r in kept}
        old_runs = old.get("runs") or [{k: old[k] for k in ("date", "commit", "command") if k in old}]
        for r in old_runs:
            envs = [
                e for e in r.get("envs", dict.fromkeys(x["env"] for x in old["results"])) if e in kept_envs
            ]
            if envs:
                run_headers.insert(-1, {**r, "envs": envs})
        order = list(dict.fromkeys([r["env"] for r in old["results"]] + order))

    def write(rows: list[dict]) -> None:
        """Rewritten after every spec, so a stopped run keeps what it measured."""
        merged = sorted(kept + rows, key=lambda r: order.index(r["env"]))  # stable: file order within an env
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"runs": run_headers, "results": merged}, indent=1) + "\n")

    rows: list[dict] = []
    if args.merge:
        write(rows)
    for env in args.envs:
        policy = load_policy(example_policy_path(env))
        for spec in example_specs(env):
            row = {"env": env, "spec": spec.name, "budget": spec.budget}
            for search in ("bo", "random"):
                runs = []
                for seed in range(args.seeds):
                    started = time.perf_counter()
                    result = find_counterexamples(spec, policy, search=search, seed=seed)
                    runs.append((result, time.perf_counter() - started))
                row[search] = {
                    "failing": [r.failing_evaluations for r, _ in runs],
                    "modes": [len(r.failure_modes) for r, _ in runs],
                    "mode_counts": [[m.count for m in r.failure_modes] for r, _ in runs],
                    "first_failure_at": [r.first_failure_at for r, _ in runs],
                    "mode_found_at": [modes_found_at(r) for r, _ in runs],
                    "modes_within": [modes_within(modes_found_at(r), spec.budget) for r, _ in runs],
                    "wall_s": [s for _, s in runs],
                    "rollout_s": [r.timing["rollout_s"] for r, _ in runs],
                    "search_overhead_s": [r.timing["search_s"] for r, _ in runs],
                }
                if search == "bo":
                    first = runs[0][0]
                    row["shrunk"] = (
                        None
                        if first.shrunk is None
                        else {
                            "params": format_params(first.shrunk.params),
                            "robustness": first.shrunk.robustness,
                            "saddle_step": first.shrunk.saddle_step,
                            "steps": len(first.shrunk.trajectory),
                            "shrinking_rollouts": first.shrink_tries,
                        }
                    )
            rows.append(row)
            print(json.dumps(row), flush=True)
            write(rows)
    print_table(rows)


def _cell(values: list) -> str:
    """Median, then each seed's value in brackets when they differ; "-" for a seed without one."""
    if any(v is None for v in values):
        return ", ".join("-" if v is None else f"{v:g}" for v in values)
    med = f"{statistics.median(values):g}"
    return med if len(set(values)) == 1 else f"{med} ({', '.join(f'{v:g}' for v in values)})"


def print_table(rows: list[dict]) -> None:
    """Table 1 of docs/environments.md and its modes found per budget, as Markdown."""
    print(
        "| spec | budget | failing BO | failing random | modes BO | modes random | first failure BO "
        "| first failure random | wall s BO | wall s random | BO overhead / rollout time |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        bo, rnd = r["bo"], r["random"]
        overhead = [o / t for o, t in zip(bo["search_overhead_s"], bo["rollout_s"], strict=True)]
        print(
            f"| {r['env']}: `{r['spec']}` | {r['budget']} | {_cell(bo['failing'])} | {_cell(rnd['failing'])} "
            f"| {_cell(bo['modes'])} | {_cell(rnd['modes'])} | {_cell(bo['first_failure_at'])} "
            f"| {_cell(rnd['first_failure_at'])} | {statistics.median(bo['wall_s']):.1f} "
            f"| {statistics.median(rnd['wall_s']):.1f} | {statistics.median(overhead):.0%} |"
        )
    print()
    print("| spec | search | " + " | ".join(f"within {n}" for n in CHECKPOINTS) + " |")
    print("|---|---|" + "---|" * len(CHECKPOINTS))
    for r in rows:
        if not any(r["bo"]["modes"]) and not any(r["random"]["modes"]):
            continue
        for search in ("bo", "random"):
            within = r[search]["modes_within"]
            cells = [_cell([w[str(n)] for w in within]) if n <= r["budget"] else "-" for n in CHECKPOINTS]
            name = "BO" if search == "bo" else "random"
            print(f"| {r['env']}: `{r['spec']}` | {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
