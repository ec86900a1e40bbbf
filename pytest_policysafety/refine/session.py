"""``pytest --refine``: refine the failing policy after the specs ran, re-check, keep the best."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from ..falsify import find_counterexamples
from ..policies import Policy, load_policy
from ..result import SpecResult
from ..spec_test import RESULT_KEY, RUN_KEY, Options
from .algorithm import RefineSettings, SpecFailures, nominal_states_and_reward, paired_distance, refine_policy
from .network import save

#: Each re-check uses a fresh falsifier seed: the run's seed plus this times the iteration.
RECHECK_SEED_STRIDE = 1000


def default_output(path: str | Path) -> Path:
    """``<name>.refined.<ext>`` next to the input."""
    path = Path(path)
    return path.with_name(f"{path.stem}.refined{path.suffix}")


def _figures(result: SpecResult, reward: float) -> dict[str, Any]:
    return {
        "failing_evaluations": len(result.failures),
        "distinct_counterexamples": len(result.counterexamples),
        "evaluations": len(result.evaluations),
        "seed": result.seed,
        "nominal_reward": reward,
    }


def refine_session(session: pytest.Session, options: Options) -> dict[str, Any] | None:
    """Refine ``--policy`` on every spec's failures, re-check with fresh seeds, save the best.

    Returns the report's ``refinement`` section, or None when no spec ran. The input file is never
    written to; the output is written atomically.
    """
    runs = [
        (item, item.stash[RESULT_KEY], item.stash[RUN_KEY])
        for item in session.items
        if RESULT_KEY in item.stash
    ]
    if not runs or options.policy is None:
        return None
    started = time.perf_counter()
    original = load_policy(options.policy)
    settings = RefineSettings(subpolicy_steps=options.refine_steps, beta=options.refine_beta)
    nominal = {
        item.nodeid: nominal_states_and_reward(spec, original, settings.nominal_rollouts, 0)[1]
        for item, _, (spec, _, _, _) in runs
    }
    before = {item.nodeid: _figures(result, nominal[item.nodeid]) for item, result, _ in runs}
    failures = {item.nodeid: list(result.failures) for item, result, _ in runs}
    section: dict[str, Any] = {
        "input": options.policy,
        "output": None,
        "iterations": [],
        "passed": False,
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
    }
    if not any(failures.values()):
        section.update(passed=True, message="every spec passed: nothing to refine")
        return section
    out = Path(options.refine_out) if options.refine_out else default_output(options.policy)
    current: Policy = original
    best: tuple[int, float, int, Policy, dict] | None = None
    for iteration in range(1, options.refine_iterations + 1):
        groups = [
            SpecFailures(spec, failures[item.nodeid], fixtures)
            for item, _, (spec, fixtures, _, _) in runs
            if failures[item.nodeid]
        ]
        refined = refine_policy(current, groups, RefineSettings(**{**section["settings"], "seed": iteration}))
        specs = {}
        for item, result, (spec, fixtures, budget, seed) in runs:
            recheck = find_counterexamples(
                spec,
                refined.policy,
                budget=budget,
                search=result.search,
                seed=seed + RECHECK_SEED_STRIDE * iteration,
                fixtures=fixtures,
            )
            reward = nominal_states_and_reward(spec, refined.policy, settings.nominal_rollouts, 0)[1]
            distance = paired_distance(
                spec, original, refined.policy, result.failures, settings.paired_rollouts, 0
            )
            specs[item.nodeid] = {**_figures(recheck, reward), "variation_distance": distance}
            failures[item.nodeid].extend(recheck.failures)  # nothing found is lost
        failing = sum(s["failing_evaluations"] for s in specs.values())
        mean_reward = sum(s["nominal_reward"] for s in specs.values()) / len(specs)
        record = {
            "iteration": iteration,
            "failing_evaluations": failing,
            "subpolicy_steps": refined.subpolicy_steps,
            "corrected_trajectories": refined.corrected_trajectories,
            "corrected_states": refined.corrected_states,
            "wall_s": refined.wall_s,
            "specs": specs,
        }
        section["iterations"].append(record)
        if best is None or (failing, -mean_reward) < (best[0], -best[1]):
            best = (failing, mean_reward, iteration, refined.policy, specs)
        if failing == 0:
            break
        current = refined.policy
    assert best is not None
    failing, _, iteration, policy, specs = best
    save(policy, options.policy, out)
    section.update(
        output=str(out),
        best_iteration=iteration,
        passed=failing == 0,
        wall_s=time.perf_counter() - started,
        specs=[
            {
                "nodeid": nodeid,
                "before": before[nodeid],
                "after": specs[nodeid],
                "variation_distance": specs[nodeid]["variation_distance"],
            }
            for nodeid in before
        ],
        message=(
            "the refined policy passes every spec"
            if failing == 0
            else f"refinement could not remove every failure: the best policy (iteration {iteration}) "
            f"still fails {failing} re-check rollouts"
        ),
    )
    return section


def summary_lines(section: dict[str, Any]) -> list[str]:
    """The before/after table per spec, and where pi_new went."""
    lines = [section.get("message", "")]
    if section.get("specs"):
        rows = [("spec", "failing", "distinct", "reward", "D_v")]
        for s in section["specs"]:
            b, a = s["before"], s["after"]
            rows.append(
                (
                    s["nodeid"],
                    f"{b['failing_evaluations']} -> {a['failing_evaluations']}",
                    f"{b['distinct_counterexamples']} -> {a['distinct_counterexamples']}",
                    f"{b['nominal_reward']:.1f} -> {a['nominal_reward']:.1f}",
                    f"{s['variation_distance']:.3g}",
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines += [
            "  ".join(
                c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
            )
            for r in rows
        ]
    if section.get("output"):
        lines.append(
            f"refined policy (iteration {section['best_iteration']} of {len(section['iterations'])}) "
            f"written to {section['output']}"
        )
    return lines
