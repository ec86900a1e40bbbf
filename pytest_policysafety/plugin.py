"""pytest hooks of pytest-policysafety. Cheap to import: the engine is imported when a spec runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from .search import SEARCH_NAMES

_RECORDS = pytest.StashKey[list]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("policysafety", "safety specs for RL policies (pytest-policysafety)")
    options = [
        (
            "--policy",
            "policy",
            "safety_policy",
            "policy file to test: Stable-Baselines3 .zip or TorchScript .pt",
            None,
        ),
        (
            "--safety-budget",
            "safety_budget",
            "safety_budget",
            "rollouts per spec, overriding every spec's budget",
            None,
        ),
        (
            "--safety-seed",
            "safety_seed",
            "safety_seed",
            "seed for every spec, overriding the specs' own",
            None,
        ),
        (
            "--safety-search",
            "safety_search",
            "safety_search",
            f"falsifier: {', '.join(SEARCH_NAMES)} (default bo)",
            SEARCH_NAMES,
        ),
        (
            "--safety-report",
            "safety_report",
            "safety_report",
            "write a JSON report of every spec to this path",
            None,
        ),
    ]
    for flag, dest, ini, help_text, choices in options:
        group.addoption(
            flag,
            dest=dest,
            default=None,
            choices=choices,
            metavar=None if choices else "VALUE",
            help=f"{help_text} (ini: {ini})",
        )
        parser.addini(ini, help=help_text, default="")


def pytest_configure(config: pytest.Config) -> None:
    from .spec_test import read_options

    options = read_options(config)  # a bad option stops the session before collection
    config.pluginmanager.register(_Reporter(config, options), "policysafety-reporter")


@pytest.fixture(scope="session")
def safety_policy(pytestconfig: pytest.Config) -> Any:
    """The policy under test, loaded once per session from ``--policy``."""
    from .policies import load_policy
    from .spec_test import read_options

    path = read_options(pytestconfig).policy
    if path is None:
        pytest.skip("no policy to test: run with --policy=PATH (or set safety_policy in the ini file)")
    return load_policy(path)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    report = yield
    if call.when == "call":
        from .spec_test import RESULT_KEY

        result = item.stash.get(RESULT_KEY, None)
        if result is not None:
            record = {"nodeid": item.nodeid, **result.to_json()}
            report.policysafety = record  # travels to the xdist controller with the report
            for key in ("evaluations", "failing_evaluations", "distinct_counterexamples"):
                report.user_properties.append((f"policysafety_{key}", record[key]))
    return report


def pytest_report_teststatus(report: pytest.TestReport, config: pytest.Config) -> Any:
    record = getattr(report, "policysafety", None)
    if record is None or report.when != "call" or not report.passed:
        return None
    lowest = min(
        ((k, v) for e in record["history"] for k, v in e["robustness"].items()),
        key=lambda p: p[1],
        default=None,
    )
    low = f", lowest robustness {lowest[1]:.4g} ({lowest[0]})" if lowest else ""
    return "passed", ".", f"PASSED ({record['evaluations']} rollouts{low})"


class _Reporter:
    """Collects every spec's record (from workers too, under xdist) for the report and summary."""

    def __init__(self, config: pytest.Config, options: Any) -> None:
        self.config = config
        self.options = options
        self.records: list[dict[str, Any]] = []

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        record = getattr(report, "policysafety", None)
        if record is not None and report.when == "call":
            self.records.append(record)

    def pytest_sessionfinish(self) -> None:
        if hasattr(self.config, "workerinput") or not self.options.report:
            return
        from .report import write_report

        write_report(Path(self.options.report), self.options, self.records)

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        if not self.records or hasattr(self.config, "workerinput"):
            return
        from .report import summary_lines

        terminalreporter.section("policysafety")
        for line in summary_lines(self.records):
            terminalreporter.write_line(line)
        if self.options.report:
            terminalreporter.write_line(f"JSON report: {self.options.report}")
