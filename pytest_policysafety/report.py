"""The session's JSON report and terminal summary, from the specs' records."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def write_report(
    path: Path, options: Any, records: Iterable[dict[str, Any]], refinement: dict[str, Any] | None = None
) -> None:
    """Write ``{"policy", "seed", "search", "specs": [...]}`` to ``path`` atomically, with a
    ``refinement`` section under ``--refine``.

    Specs are sorted by node id, so serial and ``pytest -n`` runs write the same file.
    """
    report = {
        "policy": options.policy,
        "seed": options.seed,
        "search": options.search,
        "specs": sorted(records, key=lambda r: r["nodeid"]),
    }
    if refinement is not None:
        report["refinement"] = refinement
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(path)


def summary_lines(records: Iterable[dict[str, Any]]) -> list[str]:
    """A table: spec, outcome, rollouts, failing, distinct, lowest robustness, seconds."""
    rows = [("spec", "outcome", "rollouts", "failing", "distinct", "lowest", "time s")]
    for r in sorted(records, key=lambda r: r["nodeid"]):
        lows = [v for e in r["history"] for v in e["robustness"].values()]
        rows.append(
            (
                r["nodeid"],
                "interrupted" if r.get("interrupted") else r["outcome"],
                str(r["evaluations"]),
                str(r["failing_evaluations"]),
                str(r["distinct_counterexamples"]),
                f"{min(lows):.4g}" if lows else "-",
                f"{sum(r['timing'].values()):.1f}",
            )
        )
    return format_table(rows, left=2)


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
