"""Planted failure modes: does the search leave a mode it found, and are modes counted right?

Two synthetic problems, no simulator (the search API alone, as ``first_failure.py`` runs its
Styblinski problem): the robustness of a point ``u`` of the unit cube is its signed distance to
the nearest of some planted balls, ``min_i ||u - c_i|| - R``, so failures fill the balls.

* ``one-ball-4d``: one ball filling 1% of the 4-D cube (R = 0.212), budget 120.
* ``three-balls-6d``: three balls in the 6-D cube, each filling 0.2% of it (R = 0.270), centres
  near corners of the cube shrunk by R, at least 2 R + 0.2 apart, budget 200.

Per run: rollouts to the first failure (to the end of its batch, as ``first_failure.py``
counts), the share of the rollouts after the first failure that land in the shell
``R <= ||u - c|| < 1.5 R`` around a ball that already holds a failure, the balls found (holding
at least one failure), and the failure modes the library reports (``pytest_policysafety.modes``;
``null`` for code without it).

    python benchmarks/failure_modes.py --problems three-balls-6d --seeds 0 1 2 3 4 \
        --out three_balls.json
    python benchmarks/failure_modes.py --problems one-ball-4d --seeds 0 1 2 3 4 5 6 7 8 9 \
        --out one_ball.json

``--variant`` runs BO as one of ``search_variants.py``'s variants of the committed search.

BO (batches of 4) and random search (one point at a time), interleaved per seed. Writes
``benchmarks/results/failure_modes/<--out>`` (default ``summary.json``) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import time
from datetime import date
from pathlib import Path

import numpy as np
from examples import machine, result_path
from threadpoolctl import threadpool_limits

from pytest_policysafety.falsify import SEARCHES
from pytest_policysafety.search.regions import FailureRegions

try:
    from pytest_policysafety.search.regions import group_failures
except ImportError:  # the code before failure modes (benchmarked for comparison)
    group_failures = None

ROOT = Path(__file__).resolve().parent.parent


def ball_radius(dim: int, fraction: float) -> float:
    """Radius of the ``dim``-ball whose volume is ``fraction`` of the unit cube."""
    unit_ball = math.pi ** (dim / 2) / math.gamma(dim / 2 + 1)
    return (fraction / unit_ball) ** (1 / dim)


def planted_centres(dim: int, count: int, radius: float, gap: float, seed: int) -> np.ndarray:
    """``count`` centres (count, dim) with each ball inside the cube and balls ``gap`` apart."""
    rng = np.random.default_rng(seed)
    while True:  # corners of the box the centres may take, moved inwards by up to 0.08
        corners = rng.integers(0, 2, (count, dim))
        centres = np.abs(corners - (radius + rng.uniform(0, 0.08, (count, dim))))
        distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        if count == 1 or distances[np.triu_indices(count, 1)].min() >= 2 * radius + gap:
            return centres


def problem(name: str) -> dict:
    if name == "one-ball-4d":
        dim, count, fraction, budget = 4, 1, 0.01, 120
    elif name == "three-balls-6d":
        dim, count, fraction, budget = 6, 3, 0.002, 200
    else:
        raise SystemExit(f"unknown problem {name!r}")
    radius = ball_radius(dim, fraction)
    return {
        "dim": dim,
        "budget": budget,
        "radius": radius,
        "fraction_each": fraction,
        "centres": planted_centres(dim, count, radius, 0.2, 2026),
    }


def run(search: str, p: dict, seed: int, batch: int) -> dict:
    centres, radius, dim = p["centres"], p["radius"], p["dim"]
    regions = FailureRegions(dim, 0.1)
    points: list[np.ndarray] = []
    values: list[float] = []
    started = time.perf_counter()

    def evaluate(us: np.ndarray) -> list[dict[str, float]]:
        distances = np.linalg.norm(us[:, None, :] - centres[None], axis=-1)  # (q, balls)
        out = []
        for u, r in zip(us, distances.min(1) - radius, strict=True):
            points.append(np.array(u))
            values.append(float(r))
            if r < 0:
                regions.add(u)
            out.append({"robustness": float(r)})
        return out

    SEARCHES[search](batch=batch).run(evaluate, regions, p["budget"], seed)
    wall = time.perf_counter() - started
    x, y = np.array(points), np.array(values)
    distances = np.linalg.norm(x[:, None, :] - centres[None], axis=-1)
    nearest = distances.argmin(1)
    failing = np.flatnonzero(y < 0)
    first = int(failing[0]) if failing.size else None
    found = sorted({int(nearest[i]) for i in failing})
    shell = None
    if first is not None and first + 1 < len(y):
        # a later rollout is "in a found mode's shell" when within 1.5 R of a ball found by then
        in_shell = 0
        for i in range(first + 1, len(y)):
            known = {int(nearest[j]) for j in failing if j < i}
            d = distances[i, sorted(known)]
            in_shell += bool(((d >= radius) & (d < 1.5 * radius)).any())
        shell = in_shell / (len(y) - first - 1)
    modes = None
    if group_failures is not None and failing.size:
        modes = len(group_failures(x, [{"robustness": v} for v in y], seed))
    return {
        "first_failure": None if first is None else batch * math.ceil((first + 1) / batch),
        "failing": int(failing.size),
        "shell_share": shell,
        "inside_share_after_first": None
        if first is None or first + 1 >= len(y)
        else float(np.mean(y[first + 1 :] < 0)),
        "balls_found": found,
        "modes": modes,
        "wall_s": wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--problems", nargs="+", default=["one-ball-4d", "three-balls-6d"])
    parser.add_argument("--searches", nargs="+", default=["bo", "random"])
    parser.add_argument(
        "--out", default="summary.json", help="file name in benchmarks/results/failure_modes/"
    )
    parser.add_argument(
        "--variant",
        default="default",
        help="a variant of search_variants.py's VARIANTS (or several joined by '+')",
    )
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    from search_variants import VARIANTS  # the committed search patched for this run

    patches = contextlib.ExitStack()
    for part in args.variant.split("+"):
        patches.enter_context(VARIANTS[part]())
    results = {}
    for name in args.problems:
        p = problem(name)
        runs: dict[str, list[dict]] = {s: [] for s in args.searches}
        for seed in args.seeds:  # interleaved, so both searches see the same machine load
            for search in runs:
                runs[search].append(run(search, p, seed, 4 if search == "bo" else 1))
                print(name, search, seed, json.dumps(runs[search][-1]), flush=True)
        results[name] = {
            **{k: v for k, v in p.items() if k != "centres"},
            "centres": p["centres"].tolist(),
            "runs": runs,
        }
        balls = len(p["centres"])
        print(f"\n{name}: {balls} ball(s), R = {p['radius']:.3f}, budget {p['budget']}, seeds {args.seeds}")
        print(
            "| search | median rollouts to first failure | median share after the first failure in "
            "a found ball's shell (max) | median failing | all balls found | seeds reported as "
            f"{balls} mode(s) | median wall s |"
        )
        print("|---|---|---|---|---|---|---|")
        for search, rs in runs.items():
            firsts = [r["first_failure"] or p["budget"] + 1 for r in rs]
            shells = [r["shell_share"] for r in rs if r["shell_share"] is not None]
            exact = sum(r["modes"] == balls for r in rs) if group_failures is not None else "-"
            print(
                f"| {search} | {statistics.median(firsts):g} | "
                + (f"{statistics.median(shells):.0%} ({max(shells):.0%})" if shells else "-")
                + f" | {statistics.median(r['failing'] for r in rs):g} | "
                f"{sum(len(r['balls_found']) == balls for r in rs)}/{len(rs)} | {exact} | "
                f"{statistics.median(r['wall_s'] for r in rs):.2f} |",
                flush=True,
            )
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/failure_modes.py --problems {' '.join(args.problems)} --seeds "
        + " ".join(map(str, args.seeds))
        + f" --out {args.out}"
        + (f" --variant {args.variant}" if args.variant != "default" else ""),
        "problems": results,
    }
    result_path(__file__, args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
