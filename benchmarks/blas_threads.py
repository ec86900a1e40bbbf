"""Why the search runs BLAS single-threaded: a spec's search with one BLAS thread and with the
library's default (one per core), on an idle machine and beside one CPU-bound process.

``find_counterexamples`` limits BLAS to one thread (threadpoolctl) for the whole search. Here the
"default threads" runs undo that limit, as the library did before, so both are measured side by
side in one run. The competing process is a busy loop in its own session (its own scheduler
autogroup), as another job or another agent on the machine would be.

    python benchmarks/blas_threads.py cartpole --repeats 1

Writes ``benchmarks/results/blas_threads/summary.json`` and prints a Markdown table: the median wall time
of each condition and whether the robustness values of every rollout equal the single-threaded
run's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import statistics
import time
from datetime import date

from examples import example_policy_path, example_specs, machine, result_path
from threadpoolctl import threadpool_info

import pytest_policysafety.falsify as falsify
from pytest_policysafety import find_counterexamples, load_policy

SPECS = {
    "cartpole": "test_pole_upright_with_heavier_pole",
    "lunarlander": "test_lands_between_the_flags_in_wind",
    "bipedalwalker": "test_recovers_from_a_small_tilt",
}


def _busy() -> None:
    os.setsid()  # a session of its own, like an unrelated job
    while True:
        pass


@contextlib.contextmanager
def competing_process(on: bool):
    if not on:
        yield
        return
    process = multiprocessing.get_context("fork").Process(target=_busy, daemon=True)
    process.start()
    try:
        yield
    finally:
        process.kill()
        process.join()


def search(spec, policy, single: bool) -> tuple[float, list]:
    limit = falsify.threadpool_limits
    if not single:  # the library before the limit: BLAS keeps its own thread count
        falsify.threadpool_limits = lambda **_: contextlib.nullcontext()
    try:
        started = time.perf_counter()
        result = find_counterexamples(spec, policy, workers=1)
        return time.perf_counter() - started, [e.robustness for e in result.evaluations]
    finally:
        falsify.threadpool_limits = limit


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="+", choices=sorted(SPECS))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    threads = sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
    command = f"python benchmarks/blas_threads.py {' '.join(args.envs)} --repeats {args.repeats}"
    rows = []
    for env in args.envs:
        spec = next(s for s in example_specs(env) if s.name == SPECS[env])
        policy = load_policy(example_policy_path(env))
        for busy in (False, True):
            times: dict[str, list[float]] = {"one thread": [], "default threads": []}
            results = {}
            with competing_process(busy):
                for _ in range(args.repeats):
                    for name, single in (("one thread", True), ("default threads", False)):
                        seconds, results[name] = search(spec, policy, single)
                        times[name].append(seconds)
            row = {
                "env": env,
                "spec": spec.name,
                "competing_process": busy,
                "wall_s": times,
                "median_s": {k: statistics.median(v) for k, v in times.items()},
                "same_results": results["one thread"] == results["default threads"],
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            out = {  # after every row: the slow rows can take many minutes
                "date": date.today().isoformat(),
                "machine": machine(),
                "command": command,
                "cores": len(os.sched_getaffinity(0)),
                "default_blas_threads": threads,
                "results": rows,
            }
            path = result_path(__file__, "summary.json")
            path.write_text(json.dumps(out, indent=1) + "\n")
    print("| spec | other process | one BLAS thread s | default BLAS threads s | ratio | same results |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        one, default = r["median_s"]["one thread"], r["median_s"]["default threads"]
        print(
            f"| {r['env']}: {r['spec']} | {'yes' if r['competing_process'] else 'no'} | {one:.1f} | "
            f"{default:.1f} | {default / one:.1f}x | {r['same_results']} |"
        )


if __name__ == "__main__":
    main()
