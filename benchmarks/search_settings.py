"""The initial design's size and corners, on tuning seeds: how the search's defaults were chosen.

Rollouts to the first failure (to the end of the batch holding it, batches of 4) of the BO
search with each initial design in turn, on ``first_failure.py``'s problems (CartPole rare
failure, Styblinski-Tang 1% and 0.1%) and ``high_dim_search.py``'s ``synthetic-40d``, over the
tuning seeds (100-119 by default): never the seeds the other benchmarks report (0-19, 0-39).

    python benchmarks/search_settings.py --seeds 100-119

Writes ``benchmarks/results/search_settings/<--out>.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import statistics
from datetime import date
from pathlib import Path

from examples import machine, result_path, save_json
from first_failure import analytic_problem, cartpole_problem, first_failure
from high_dim_search import synthetic_problem
from threadpoolctl import threadpool_limits

from pytest_policysafety.falsify import SEARCHES
from pytest_policysafety.search.bo import DESIGN_CORNERS, DESIGN_POINTS, BayesianSearch

ROOT = Path(__file__).resolve().parent.parent
#: name -> (design size as a function of d, corners)
DESIGNS = {
    f"{DESIGN_POINTS} points, {DESIGN_CORNERS} corners (default)": (lambda d: DESIGN_POINTS, DESIGN_CORNERS),
    f"{DESIGN_POINTS} points, 2 corners": (lambda d: DESIGN_POINTS, 2),
    f"{DESIGN_POINTS} points, no corners": (lambda d: DESIGN_POINTS, 0),
    "max(8, min(2 d, 20)) points, no corners": (lambda d: max(8, min(2 * d, 20)), 0),
    "max(8, min(2 d, 20)) points, 4 corners": (lambda d: max(8, min(2 * d, 20)), 4),
}


def tuning_problem(name: str):
    """``(robustness, dim)`` of a tuning problem: cartpole, synthetic-40d, styblinski-<p>%."""
    if name == "cartpole":
        robustness, _, dim = cartpole_problem(1)
    elif name == "synthetic-40d":
        robustness, _, dim = synthetic_problem()
    else:
        robustness, _, _ = analytic_problem(float(name.split("-")[1].rstrip("%")) / 100)
        dim = 4
    return robustness, dim


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", default="100-119", help="a-b")
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument(
        "--problems", nargs="+", default=["cartpole", "styblinski-1%", "styblinski-0.1%", "synthetic-40d"]
    )
    parser.add_argument("--out", default="initial-design", help="run name")
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    first, last = (int(s) for s in args.seeds.split("-"))
    seeds = list(range(first, last + 1))
    results = {}
    for name in args.problems:
        robustness, dim = tuning_problem(name)
        results[name] = {}
        for design, (size, corners) in DESIGNS.items():
            SEARCHES["_setting"] = lambda batch, size=size, corners=corners, dim=dim: BayesianSearch(
                batch=batch, design=size(dim), corners=corners
            )
            runs = [first_failure("_setting", s, args.budget, 4, robustness, dim) for s in seeds]
            counts = [r["rollouts"] or args.budget + 1 for r in runs]
            results[name][design] = counts
            print(name, design, counts, flush=True)
    del SEARCHES["_setting"]
    print(
        f"\nseeds {args.seeds}, budget {args.budget}, batches of 4: "
        "median rollouts to the first failure (found)"
    )
    print("| initial design | " + " | ".join(args.problems) + " |")
    print("|---|" + "---|" * len(args.problems))
    for design in DESIGNS:
        cells = []
        for name in args.problems:
            counts = results[name][design]
            cells.append(
                f"{statistics.median(counts):g} ({sum(c <= args.budget for c in counts)}/{len(counts)})"
            )
        print(f"| {design} | " + " | ".join(cells) + " |")
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": f"python benchmarks/search_settings.py --seeds {args.seeds} --budget {args.budget} "
        f"--problems {' '.join(args.problems)} --out {args.out}",
        "rollouts_to_first_failure": results,
    }
    save_json(result_path(__file__, f"{args.out}.json"), out)


if __name__ == "__main__":
    main()
