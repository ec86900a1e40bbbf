"""Our search beside other falsifiers and optimisers, each through its own public API, on the same
robustness functions: rollouts to the first counterexample, and failure modes found per budget.

Problems (every one a function of points of the unit cube; a point fails when it is negative):

* ``cartpole``: ``first_failure.py``'s rare failure of the committed CartPole policy (7-D, 0.74%
  of the box).
* ``styblinski-1%``, ``styblinski-0.1%``: ``first_failure.py``'s 4-D Styblinski-Tang sub-level sets.
* ``synthetic-40d``: ``high_dim_search.py``'s 40 parameters of which 4 matter, 0.1% failing.
* ``three-balls-6d``: ``failure_modes.py``'s three planted balls in 6-D, scored by the balls
  holding at least one failure after 50, 100 and 200 evaluations (every tool runs the whole
  budget; a ball is "found" by a failing point inside it, whatever the tool reports).

Tools, each run once per seed with the seed passed to it (VerifAI draws from NumPy's global
generator, seeded before each run):

* ``ours-bo`` (batches of 4, the default), ``ours-bo-seq`` (batch 1), ``ours-random``;
* ``optuna-gp`` (``GPSampler`` at its defaults), ``optuna-gp-det`` (``deterministic_objective=True``,
  documented for noise-free objectives, as these are); ``optuna-tpe`` (``TPESampler`` defaults),
  ``optuna-tpe-mv`` (``multivariate=True``);
* ``cma`` (pycma's ``CMAEvolutionStrategy`` from the cube's centre, ``sigma0 = 0.25``, a quarter of
  the range as its documentation advises, bounds [0, 1]); ``cma-ipop`` (the same with
  increasing-population restarts, ``cma.fmin2(restarts=9, incpopsize=2)``);
* ``psytaliro-random`` (``UniformRandom``), ``psytaliro-da`` (``DualAnnealing``), each with
  ``min_cost=0`` (stop at a violation, the documented falsification mode);
* ``verifai-ce``, ``verifai-halton``, ``verifai-mab``, ``verifai-bo`` (VerifAI's cross-entropy,
  Halton, multi-armed-bandit and GPyOpt Bayesian-optimisation samplers, their default parameters).

A first-failure count is every evaluation up to and including the first failing one (to the end
of its batch for a tool that evaluates batches: a batch is paid for whole); a tool that found nothing counts
as budget + 1. Wall time is the run's, rollouts included.

    python benchmarks/peers.py --problems cartpole --seeds 0-19 --out cartpole

Writes ``benchmarks/results/peers/<out>.json`` (every run) and prints a Markdown table. Peers are
benchmark-only dependencies: ``pip install -r benchmarks/requirements-peers.txt``, then
``-r benchmarks/requirements-peers-verifai.txt`` (two steps: their attrs pins conflict).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from datetime import date
from importlib import metadata
from pathlib import Path

import numpy as np
from examples import machine, parse_seeds, result_path, save_json
from failure_modes import problem as planted_problem
from first_failure import analytic_problem, cartpole_problem
from high_dim_search import synthetic_problem
from threadpoolctl import threadpool_limits

from pytest_policysafety.falsify import SEARCHES
from pytest_policysafety.search.regions import FailureRegions

ROOT = Path(__file__).resolve().parent.parent
Robustness = Callable[[np.ndarray], np.ndarray]
"""Points (m, dim) of the unit cube -> robustness (m,)."""


class Stop(Exception):
    """Raised by the counting wrapper at the first failure (first-failure problems only)."""


class Counter:
    """Counts evaluations of ``robustness``; remembers each point and value; raises :class:`Stop`
    at the first failure when ``stop`` is set, and past ``budget`` always."""

    def __init__(self, robustness: Robustness, budget: int, stop: bool) -> None:
        self.robustness, self.budget, self.stop = robustness, budget, stop
        self.points: list[np.ndarray] = []
        self.values: list[float] = []
        self.first: int | None = None
        self.rollout_s = 0.0

    def __call__(self, us: np.ndarray) -> np.ndarray:
        us = np.atleast_2d(np.clip(np.asarray(us, dtype=float), 0.0, 1.0))
        if len(self.points) + len(us) > self.budget:
            us = us[: self.budget - len(self.points)]
        started = time.perf_counter()
        values = self.robustness(us) if len(us) else np.zeros(0)
        self.rollout_s += time.perf_counter() - started
        for u, v in zip(us, values, strict=True):
            self.points.append(u)
            self.values.append(float(v))
            if v < 0 and self.first is None:
                self.first = len(self.points)
        if (self.stop and self.first is not None) or len(self.points) >= self.budget:
            raise Stop
        return values

    def one(self, u) -> float:
        return float(self(np.asarray(u, dtype=float)[None, :])[0])


# ----------------------------------------------------------------------------------------------
# tools: (counter, dim, budget, seed) -> None; they call counter until it raises Stop


def ours(search: str, batch: int):
    def run(counter: Counter, dim: int, budget: int, seed: int) -> None:
        regions = FailureRegions(dim, 0.1)

        def evaluate(us: np.ndarray) -> list[dict[str, float]]:
            values = counter(us)
            for u, v in zip(us, values, strict=True):
                if v < 0:
                    regions.add(u)
            return [{"robustness": float(v)} for v in values]

        SEARCHES[search](batch=batch).run(evaluate, regions, budget, seed)

    return run


def optuna_tool(kind: str, **settings):
    def run(counter: Counter, dim: int, budget: int, seed: int) -> None:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.ERROR)
        sampler = (
            optuna.samplers.GPSampler(seed=seed, **settings)
            if kind == "gp"
            else optuna.samplers.TPESampler(seed=seed, **settings)
        )
        study = optuna.create_study(sampler=sampler)

        def objective(trial) -> float:
            return counter.one([trial.suggest_float(f"x{i}", 0.0, 1.0) for i in range(dim)])

        study.optimize(objective, n_trials=budget, catch=())

    return run


def cma_tool(restarts: int):
    def run(counter: Counter, dim: int, budget: int, seed: int) -> None:
        import cma

        options = {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9, "maxfevals": budget}
        if restarts:
            cma.fmin2(counter.one, [0.5] * dim, 0.25, options, restarts=restarts, incpopsize=2)
            return
        es = cma.CMAEvolutionStrategy([0.5] * dim, 0.25, options)
        while True:
            xs = es.ask()
            es.tell(xs, [counter.one(x) for x in xs])

    return run


def psytaliro_tool(kind: str):
    def run(counter: Counter, dim: int, budget: int, seed: int) -> None:
        from staliro import TestOptions, costfunc, staliro
        from staliro.optimizers import DualAnnealing, UniformRandom

        @costfunc
        def cost(inputs) -> float:
            return counter.one([inputs.static[f"x{i}"] for i in range(dim)])

        optimizer = UniformRandom(min_cost=0.0) if kind == "random" else DualAnnealing(min_cost=0.0)
        options = TestOptions(
            static_inputs={f"x{i}": (0.0, 1.0) for i in range(dim)}, iterations=budget, seed=seed + 1
        )
        staliro(cost, optimizer, options)

    return run


def verifai_tool(kind: str):
    def run(counter: Counter, dim: int, budget: int, seed: int) -> None:
        from verifai.features import Box, Feature, FeatureSpace
        from verifai.samplers import FeatureSampler

        np.random.seed(seed)
        space = FeatureSpace({"u": Feature(Box(*[(0.0, 1.0)] * dim))})
        make = {
            "ce": FeatureSampler.crossEntropySamplerFor,
            "halton": FeatureSampler.haltonSamplerFor,
            "mab": FeatureSampler.multiArmedBanditSamplerFor,
            "bo": FeatureSampler.bayesianOptimizationSamplerFor,
        }[kind]
        sampler = make(space)
        feedback = None
        while True:
            sample = sampler.nextSample(feedback)
            feedback = counter.one(np.array(sample.u, dtype=float))

    return run


TOOLS: dict[str, tuple[Callable, str | None]] = {
    "ours-bo": (ours("bo", 4), None),
    "ours-bo-seq": (ours("bo", 1), None),
    "ours-random": (ours("random", 1), None),
    "optuna-gp": (optuna_tool("gp"), "optuna"),
    "optuna-gp-det": (optuna_tool("gp", deterministic_objective=True), "optuna"),
    "optuna-tpe": (optuna_tool("tpe"), "optuna"),
    "optuna-tpe-mv": (optuna_tool("tpe", multivariate=True), "optuna"),
    "cma": (cma_tool(0), "cma"),
    "cma-ipop": (cma_tool(9), "cma"),
    "psytaliro-random": (psytaliro_tool("random"), "psy-taliro"),
    "psytaliro-da": (psytaliro_tool("da"), "psy-taliro"),
    "verifai-ce": (verifai_tool("ce"), "verifai"),
    "verifai-halton": (verifai_tool("halton"), "verifai"),
    "verifai-mab": (verifai_tool("mab"), "verifai"),
    "verifai-bo": (verifai_tool("bo"), "verifai"),
}


def make_problem(name: str) -> dict:
    """``{"robustness", "dim", "budget", "modes"}``; ``modes``: planted centres and radius, or None."""
    if name == "cartpole":
        robustness, _, dim = cartpole_problem(1)
        return {"robustness": robustness, "dim": dim, "budget": 400, "modes": None}
    if name.startswith("styblinski-"):
        robustness, _, _ = analytic_problem(float(name.split("-")[1].rstrip("%")) / 100)
        return {"robustness": robustness, "dim": 4, "budget": 400, "modes": None}
    if name == "synthetic-40d":
        robustness, _, dim = synthetic_problem()
        return {"robustness": robustness, "dim": dim, "budget": 400, "modes": None}
    if name == "three-balls-6d":
        p = planted_problem(name)
        centres, radius = p["centres"], p["radius"]

        def balls(us: np.ndarray) -> np.ndarray:
            return np.linalg.norm(us[:, None, :] - centres[None], axis=-1).min(1) - radius

        return {"robustness": balls, "dim": p["dim"], "budget": p["budget"], "modes": (centres, radius)}
    raise SystemExit(f"unknown problem {name!r}")


def balls_found(counter: Counter, modes, at: int) -> int:
    centres, radius = modes
    x, y = np.array(counter.points[:at]), np.array(counter.values[:at])
    if not (y < 0).any():
        return 0
    nearest = np.linalg.norm(x[y < 0][:, None, :] - centres[None], axis=-1).argmin(1)
    return len(set(nearest.tolist()))


def run_one(tool: str, p: dict, seed: int, budget: int) -> dict:
    counter = Counter(p["robustness"], budget, stop=p["modes"] is None)
    started = time.perf_counter()
    error = None
    try:
        TOOLS[tool][0](counter, p["dim"], budget, seed)
    except Stop:
        pass
    except Exception as e:  # a peer that breaks is reported, not hidden
        error = f"{type(e).__name__}: {e}"
    wall = time.perf_counter() - started
    out = {"seed": seed, "evaluations": len(counter.points), "wall_s": wall, "rollout_s": counter.rollout_s}
    if error:
        out["error"] = error
    if p["modes"] is None:
        # a batch is evaluated whole before the counter stops: the count runs to the batch's end
        out["first_failure"] = None if counter.first is None else len(counter.points)
    else:
        out["balls_found"] = {
            str(b): balls_found(counter, p["modes"], b) for b in (50, 100, 200) if b <= budget
        }
    return out


def version(dist: str | None) -> str:
    if dist is None:
        return metadata.version("pytest-policysafety")
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def summary(name: str, p: dict, tools: dict[str, list[dict]], budget: int) -> list[str]:
    lines = []
    if p["modes"] is None:
        lines.append(
            "| tool | version | found | median rollouts to first failure | min-max | median wall s |"
        )
        lines.append("|---|---|---|---|---|---|")
        for tool, runs in tools.items():
            counts = [r["first_failure"] or budget + 1 for r in runs]
            found = sum(r["first_failure"] is not None for r in runs)
            errors = sum("error" in r for r in runs)
            lines.append(
                f"| {tool} | {version(TOOLS[tool][1])} | {found}/{len(runs)}"
                + (f" ({errors} errors)" if errors else "")
                + f" | {statistics.median(counts):g} | {min(counts)}-{max(counts)} | "
                f"{statistics.median(r['wall_s'] for r in runs):.2f} |"
            )
    else:
        at = [b for b in (50, 100, 200) if b <= budget]
        lines.append(
            "| tool | version | "
            + " | ".join(f"balls found by {b}: median (all 3)" for b in at)
            + " | median wall s |"
        )
        lines.append("|---|---|" + "---|" * len(at) + "---|")
        for tool, runs in tools.items():
            cells = []
            for b in at:
                found = [r["balls_found"][str(b)] for r in runs]
                cells.append(f"{statistics.median(found):g} ({sum(f == 3 for f in found)}/{len(runs)})")
            lines.append(
                f"| {tool} | {version(TOOLS[tool][1])} | "
                + " | ".join(cells)
                + f" | {statistics.median(r['wall_s'] for r in runs):.2f} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--problems", nargs="+", default=["cartpole"])
    parser.add_argument("--tools", nargs="+", default=[t for t in TOOLS if t != "verifai-bo"])
    parser.add_argument("--seeds", default="0-19", help="a-b or a,b,c")
    parser.add_argument("--budget", type=int, default=None, help="default: the problem's")
    parser.add_argument("--out", required=True, help="run name: benchmarks/results/peers/<out>.json")
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    seeds = parse_seeds(args.seeds)
    results = {}
    for name in args.problems:
        p = make_problem(name)
        budget = args.budget or p["budget"]
        tools: dict[str, list[dict]] = {t: [] for t in args.tools}
        for tool in tools:  # untimed: imports (torch for Optuna's GP) and first-call set-up
            run_one(tool, p, 10_000, 12)
        for seed in seeds:  # interleaved, so every tool sees the same machine load
            for tool in tools:
                tools[tool].append(run_one(tool, p, seed, budget))
                print(name, tool, json.dumps(tools[tool][-1]), flush=True)
        results[name] = {"dim": p["dim"], "budget": budget, "runs": tools}
        print(f"\n{name}: d = {p['dim']}, budget {budget}, seeds {args.seeds}")
        print("\n".join(summary(name, p, tools, budget)), flush=True)
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "python": platform.python_version(),
        "command": f"python benchmarks/peers.py --problems {' '.join(args.problems)} --tools "
        f"{' '.join(args.tools)} --seeds {args.seeds}"
        + (f" --budget {args.budget}" if args.budget else "")
        + f" --out {args.out}",
        "versions": {t: version(TOOLS[t][1]) for t in args.tools},
        "problems": results,
    }
    save_json(result_path(__file__, f"{args.out}.json"), out)


if __name__ == "__main__":
    main()
