"""Certified passes: how often the certificate is right, and what it costs on the example specs.

``coverage``: a planted CartPole spec (5 steps, committed policy) fails exactly when ``masspole``
lies in a comb of 1000 teeth covering a known fraction ``p`` of its bounds (one tooth in the
middle of each of 1000 equal cells, so none at the bounds, where BO often looks), so its failure
rate under uniform uncertainty is ``p``. For each ``p`` and seed, ``find_counterexamples`` runs the
BO search (budget 20, far too few points to model the comb) and then certification of
``--safety-certify 0.01`` at 95%. A certificate is *wrong* when it certifies ``p < 1%`` while
``p >= 1%``; the Clopper-Pearson bound *covers* when ``p <= bound``. A second part certifies
directly (``certify`` with real rollouts, no search) under a truncated-normal model, for a spec
that fails when ``masspole`` exceeds a threshold whose probability under the model is ``p``.

    python benchmarks/certification.py coverage --seeds 200 --direct-seeds 1000

``examples``: every example spec with ``--safety-certify 0.01``: outcome, certificate, rollouts and
seconds. For a spec the search fails, the bound that 299 uniform rollouts reach is measured too
(``certify`` directly). With ``--maps DIR``, one failure map per spec is written there.

    python benchmarks/certification.py examples --maps /tmp/maps

``maps DIR``: the failure map of one spec per environment (``DOC_MAPS``), as the docs show them.

    python benchmarks/certification.py maps docs/images

Writes ``benchmarks/results/certification/{coverage,examples}.json`` and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import date
from pathlib import Path

import scipy.stats
from examples import example_policy_path, example_specs, result_path

from pytest_policysafety import (
    UncertaintyModel,
    certify,
    find_counterexamples,
    load_policy,
    rollouts_needed,
    safety_spec,
    truncated_normal,
    write_failure_map,
)

RATE, CONFIDENCE = 0.01, 0.95
LOW, HIGH = 0.05, 0.15
TEETH = 1000
PLANTED_RATES = (0.0, 0.0001, 0.001, 0.005, 0.01, 0.02, 0.05)
MODEL = truncated_normal(0.08, 0.02)
MODEL_RATES = (0.002, 0.01, 0.03)


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"


def comb(p: float, budget: int):
    @safety_spec(
        env="CartPole-v1",
        bounds={"masspole": (LOW, HIGH), "length": (0.4, 0.6)},
        horizon=5,
        budget=budget,
        shrink_budget=5,
    )
    def planted(trajectory):
        u = (trajectory.params["masspole"] - LOW) / (HIGH - LOW)
        return abs((u * TEETH) % 1.0 - 0.5) - p / 2

    return planted.safety_spec


def heavy_tail(threshold: float):
    @safety_spec(env="CartPole-v1", bounds={"masspole": (LOW, HIGH)}, horizon=5)
    def planted(trajectory):
        return threshold - trajectory.params["masspole"]

    return planted.safety_spec


def rollout_function(spec, policy):
    """``rollouts(points) -> robustness list`` for ``certify``, and the simulator to close."""
    simulator = spec.simulator()
    actor = policy.bind(simulator.env.observation_space, simulator.env.action_space)

    def rollouts(points):
        return [spec.robustness(simulator.rollout(actor, spec.space.to_params(x), spec.seed)) for x in points]

    return rollouts, simulator


def coverage(args: argparse.Namespace) -> None:
    policy = load_policy(example_policy_path("cartpole"))
    n = rollouts_needed(RATE, CONFIDENCE)
    rows = []
    for p in PLANTED_RATES:
        spec = comb(p, args.budget)
        runs = []
        for seed in range(args.seeds):
            result = find_counterexamples(spec, policy, seed=seed, certify=RATE, confidence=CONFIDENCE)
            c = result.certificate
            runs.append(
                {
                    "seed": seed,
                    "search_failed": any(e.failed for e in result.evaluations),
                    "certified": result.passed,
                    "failures": c.failures if c else None,
                    "bound": c.bound if c else None,
                }
            )
        rows.append({"p": p, "model": "uniform", "search_budget": args.budget, "runs": runs})
        print(f"p={p}: {sum(r['certified'] for r in runs)}/{len(runs)} certified", flush=True)
    # a non-uniform model, certified directly: P(masspole > t) = p under MODEL truncated to the bounds
    truncated = scipy.stats.truncnorm((LOW - 0.08) / 0.02, (HIGH - 0.08) / 0.02, loc=0.08, scale=0.02)
    for p in MODEL_RATES:
        spec = heavy_tail(float(truncated.isf(p)))
        model = UncertaintyModel(spec.space, {"masspole": MODEL})
        rollouts, simulator = rollout_function(spec, policy)
        runs = []
        for seed in range(args.direct_seeds):
            c = certify(rollouts, model, RATE, CONFIDENCE, seed)
            runs.append(
                {
                    "seed": seed,
                    "search_failed": None,
                    "certified": c.holds,
                    "failures": c.failures,
                    "bound": c.bound,
                }
            )
        simulator.close()
        rows.append({"p": p, "model": model.describe(), "search_budget": 0, "runs": runs})
        print(f"model p={p}: {sum(r['certified'] for r in runs)}/{len(runs)} certified", flush=True)
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": (
            f"python benchmarks/certification.py coverage --seeds {args.seeds} --budget {args.budget} "
            f"--direct-seeds {args.direct_seeds}"
        ),
        "rate": RATE,
        "confidence": CONFIDENCE,
        "certification_rollouts": n,
    }
    result_path(__file__, "coverage.json").write_text(with_rows(out, [compact(row) for row in rows]))
    print(
        "| planted rate p | model | certified | refused by the search | refused by certification "
        "| wrong certificates | bound covers p | P(certify) if the search is clean |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        runs, p = row["runs"], row["p"]
        drawn = [r for r in runs if r["bound"] is not None]
        certified = sum(r["certified"] for r in runs)
        by_search = sum(bool(r["search_failed"]) for r in runs)
        wrong = f"{certified if p >= RATE else 0}/{len(runs)}"
        if p >= RATE:
            ci = scipy.stats.binomtest(certified, len(runs)).proportion_ci(0.95)
            wrong += f" ({ci.low:.1%}-{ci.high:.1%})"
        covered = sum(p <= r["bound"] for r in drawn)
        model = "uniform" if row["model"] == "uniform" else "normal(0.08, 0.02)"
        search = f"{by_search}/{len(runs)}" if row["search_budget"] else "no search"
        print(
            f"| {p:g} | {model} | {certified}/{len(runs)} | {search} | {len(drawn) - certified}/{len(runs)} "
            f"| {wrong} | {covered}/{len(drawn)} | {(1 - p) ** n:.3f} |"
        )


def compact(row: dict) -> dict:
    """A row with one list per field over its seeds (seed i at index i; 1 = true, null = not run or
    not drawn); each bound is ``failure_rate_bound(failures, rollouts, confidence)``."""
    runs = row["runs"]
    flag = lambda v: None if v is None else int(v)  # noqa: E731
    return {
        **{k: v for k, v in row.items() if k != "runs"},
        "seeds": len(runs),
        "search_failed": [flag(r["search_failed"]) for r in runs],
        "certified": [flag(r["certified"]) for r in runs],
        "failures": [r["failures"] for r in runs],
    }


def with_rows(head: dict, rows: list[dict]) -> str:
    """``head`` as indented JSON with a ``rows`` list, one row per line."""
    text = json.dumps(head, indent=1)[: -len("\n}")]
    return text + ',\n "rows": [\n' + ",\n".join("  " + json.dumps(r) for r in rows) + "\n ]\n}\n"


def examples(args: argparse.Namespace) -> None:
    records = []
    for env in args.envs:
        policy = load_policy(example_policy_path(env))
        for spec in example_specs(env):
            budget = args.walker_budget if env == "bipedalwalker" else spec.budget
            started = time.perf_counter()
            result = find_counterexamples(spec, policy, budget=budget, certify=RATE, confidence=CONFIDENCE)
            wall = time.perf_counter() - started
            record = {
                "env": env,
                "spec": spec.name,
                "budget": budget,
                "outcome": "passed" if result.passed else "failed",
                "search_failures": sum(e.failed for e in result.evaluations),
                "wall_s": wall,
                "timing": result.timing,
                "certificate": result.certificate.to_json() if result.certificate else None,
            }
            if result.certificate is None:  # the search failed the spec: what would 299 rollouts show?
                rollouts, simulator = rollout_function(spec, policy)
                t = time.perf_counter()
                direct = certify(rollouts, spec.uncertainty, RATE, CONFIDENCE, spec.seed)
                record["direct"] = {**direct.to_json(), "seconds": time.perf_counter() - t}
                simulator.close()
            if args.maps:
                t = time.perf_counter()
                path = write_failure_map(spec, result, Path(args.maps) / f"failure_map_{env}_{spec.name}.png")
                record["map"] = {"path": path.name, "seconds": time.perf_counter() - t}
            records.append(record)
            print(json.dumps(record), flush=True)
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": "python benchmarks/certification.py examples "
        + " ".join(
            [f"--envs {' '.join(args.envs)}", f"--walker-budget {args.walker_budget}"]
            + ([f"--maps {args.maps}"] if args.maps else [])
        ),
        "rate": RATE,
        "confidence": CONFIDENCE,
        "specs": records,
    }
    name = "examples.json" if len(args.envs) > 1 else f"examples_{args.envs[0]}.json"
    result_path(__file__, name).write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| spec | search | outcome | certificate (1% at 95%) | certification rollouts "
        "| certification s | search s |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in records:
        c = r["certificate"] or r.get("direct")
        rollout_s = r["timing"]
        search_s = rollout_s["rollout_s"] + rollout_s["search_s"]
        if r["certificate"]:
            claim = "holds" if c["holds"] else f"refused: {c['failures']} failed, rate < {c['bound']:.3%}"
            seconds = rollout_s["certify_s"]
        else:
            claim = f"not drawn (search failed); direct: {c['failures']} failed, rate < {c['bound']:.3%}"
            seconds = c["seconds"]
        print(
            f"| {r['env']}::{r['spec']} | {r['search_failures']}/{r['budget']} failed | {r['outcome']} | "
            f"{claim} | {c['rollouts']} | {seconds:.1f} | {search_s:.1f} |"
        )


#: The spec of each environment whose failure map the docs show.
DOC_MAPS = {
    "cartpole": "test_pole_upright_with_heavier_pole",
    "pendulum": "test_swing_up_costs_at_most_300",
    "lunarlander": "test_lands_between_the_flags_in_wind",
    "bipedalwalker": "test_hull_angle_stays_in_range",
}


def maps(args: argparse.Namespace) -> None:
    """One failure map per environment, from the same search ``examples`` runs."""
    for env, name in DOC_MAPS.items():
        policy = load_policy(example_policy_path(env))
        spec = next(s for s in example_specs(env) if s.name == name)
        budget = args.walker_budget if env == "bipedalwalker" else spec.budget
        result = find_counterexamples(spec, policy, budget=budget)
        started = time.perf_counter()
        path = write_failure_map(spec, result, Path(args.dir) / f"failure_map_{env}.png")
        seconds = time.perf_counter() - started
        print(f"{path}: {len(result.failures)} of {budget} failed, drawn in {seconds:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="part", required=True)
    cov = sub.add_parser("coverage")
    cov.add_argument("--seeds", type=int, default=200)
    cov.add_argument("--budget", type=int, default=20)
    cov.add_argument("--direct-seeds", type=int, default=1000, help="seeds of the direct (no search) rows")
    ex = sub.add_parser("examples")
    ex.add_argument("--envs", nargs="+", default=["cartpole", "pendulum", "lunarlander", "bipedalwalker"])
    ex.add_argument("--walker-budget", type=int, default=100)
    ex.add_argument("--maps", default=None, help="write every spec's failure map to this directory")
    docs = sub.add_parser("maps")
    docs.add_argument("dir")
    docs.add_argument("--walker-budget", type=int, default=100)
    args = parser.parse_args()
    {"coverage": coverage, "examples": examples, "maps": maps}[args.part](args)


if __name__ == "__main__":
    main()
