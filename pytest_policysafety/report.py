"""The session's JSON report and terminal summary, from the specs' records."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .files import write_atomic
from .notes import record_summary
from .result import SpecResult


def write_report(
    path: Path, options: Any, records: Iterable[dict[str, Any]], refinement: dict[str, Any] | None = None
) -> None:
    """Write ``{"policy", "seed", "search", "batch", "specs": [...]}`` to ``path`` atomically, with a
    ``refinement`` section under ``--refine``. ``policy`` is the ``--policy`` path, or
    ``{"fixture": "<file>::safety_policy"}`` when every spec ran that fixture override's policy
    (each spec's ``policy`` says which it ran: null for ``--policy``).

    Specs are sorted by node id, so serial and ``pytest -n`` runs write the same file.
    """
    records = list(records)
    # the policy every spec ran: the --policy path, or the one fixture override they all used
    fixtures = [r.get("policy") for r in records]
    policy = (
        fixtures[0]
        if fixtures and None not in fixtures and fixtures.count(fixtures[0]) == len(fixtures)
        else options.policy
    )
    report = {
        "policy": policy,
        "seed": options.seed,
        "search": options.search,
        "batch": options.bo_batch,
        "specs": sorted(records, key=lambda r: r["nodeid"]),
    }
    if refinement is not None:
        report["refinement"] = refinement
    write_atomic(path, json.dumps(report, indent=1) + "\n")


def spec_record(nodeid: str, result: SpecResult) -> dict[str, Any]:
    """The JSON record of one spec's test, as the report and the terminal summary use it."""
    return {"nodeid": nodeid, **result.to_json(), "summary": record_summary(result)}


def spec_figures(record: dict[str, Any]) -> dict[str, str | int | float | None]:
    """One spec's figures, as the summary table and the JUnit XML properties show them:
    outcome, rollouts and failing (each counting the search's and certification's), distinct and
    modes (both the number of failure modes), lowest_robustness (of the search and of every
    failure; None without rollouts), time_s."""
    certificate = record.get("certificate") or {}
    return {
        "outcome": "interrupted" if record.get("interrupted") else record["outcome"],
        "rollouts": record["evaluations"] + certificate.get("rollouts", 0),
        "failing": record["failing_evaluations"] + certificate.get("failures", 0),
        "distinct": record["distinct_counterexamples"],
        "modes": len(record.get("failure_modes", [])),
        "lowest_robustness": record["lowest_robustness"],
        "time_s": round(sum(record["timing"].values()), 3),
    }


def summary_lines(records: Iterable[dict[str, Any]]) -> list[str]:
    """A table: spec, outcome, rollouts, failing, modes, lowest robustness, time."""
    rows = [("spec", "outcome", "rollouts", "failing", "modes", "lowest robustness", "time s")]
    for r in sorted(records, key=lambda r: r["nodeid"]):
        f = spec_figures(r)
        lowest = f["lowest_robustness"]
        rows.append(
            (
                r["nodeid"],
                str(f["outcome"]),
                str(f["rollouts"]),
                str(f["failing"]),
                str(f["modes"]),
                "-" if lowest is None else f"{lowest:.4g}",
                f"{f['time_s']:.1f}",
            )
        )
    return format_table(rows, left=2)


def junit_properties(record: dict[str, Any]) -> list[tuple[str, str]]:
    """``(name, value)`` pairs for the JUnit XML report's ``<testsuite><properties>``, named
    ``policysafety[<nodeid>].<figure>`` (the figures of :func:`spec_figures`)."""
    return [
        (f"policysafety[{record['nodeid']}].{name}", "" if value is None else str(value))
        for name, value in spec_figures(record).items()
    ]


def percent(share: float) -> str:
    """``share`` as a percentage without rounding it away: 0.95 -> "95%", 0.954 -> "95.4%"."""
    return f"{round(share * 100, 6):g}%"


def format_table(rows: list[tuple[str, ...]], *, left: int = 1) -> list[str]:
    """Rows of cells as aligned lines; the first ``left`` columns flush left, the rest right."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(
            cell.ljust(w) if i < left else cell.rjust(w)
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in rows
    ]
