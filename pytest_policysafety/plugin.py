"""pytest hooks of pytest-policysafety. Cheap to import: the engine is imported when a spec runs."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

from .search import SEARCH_NAMES

# (flag, ini key, help, choices); each option's dest is its flag without dashes, with underscores.
_OPTIONS = [
    ("--policy", "safety_policy", "policy file to test: Stable-Baselines3 .zip or TorchScript .pt", None),
    ("--safety-budget", "safety_budget", "rollouts per spec, overriding every spec's budget", None),
    ("--safety-seed", "safety_seed", "seed for every spec, overriding the specs' own", None),
    ("--safety-search", "safety_search", f"falsifier: {', '.join(SEARCH_NAMES)} (default bo)", SEARCH_NAMES),
    ("--safety-report", "safety_report", "write a JSON report of every spec to this path", None),
    (
        "--refine-out",
        "refine_out",
        "where --refine writes the refined policy (default <name>.refined.<ext>)",
        None,
    ),
    (
        "--refine-iterations",
        "refine_iterations",
        "refine and re-check at most this many times (default 3)",
        None,
    ),
    (
        "--refine-steps",
        "refine_steps",
        "PPO steps for the sub-policy pi_c per iteration (default 20000)",
        None,
    ),
    ("--refine-beta", "refine_beta", "weight of the spec penalty in pi_c's reward (default 10)", None),
]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("policysafety", "safety specs for RL policies (pytest-policysafety)")
    group.addoption(
        "--refine",
        action="store_true",
        default=False,
        help="refine a failing policy on its counterexamples and re-check it (ini: refine)",
    )
    parser.addini("refine", help="refine a failing policy (see --refine)", type="bool", default=False)
    for flag, ini, help_text, choices in _OPTIONS:
        group.addoption(
            flag,
            dest=flag.lstrip("-").replace("-", "_"),
            default=None,
            choices=choices,
            metavar=None if choices else "VALUE",
            help=f"{help_text} (ini: {ini})",
        )
        parser.addini(ini, help=help_text, default="")


def pytest_configure(config: pytest.Config) -> None:
    from .spec_test import read_options

    options = read_options(config)  # a bad option stops the session before collection
    if options.refine and importlib.util.find_spec("stable_baselines3") is None:
        raise pytest.UsageError(
            "--refine trains the sub-policy with Stable-Baselines3: pip install 'pytest-policysafety[refine]'"
        )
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
        self.refinement: dict[str, Any] | None = None

    @pytest.hookimpl(wrapper=True)
    def pytest_runtestloop(self, session: pytest.Session) -> Any:
        result = yield
        if self.options.refine and not hasattr(self.config, "workerinput") and not session.shouldfail:
            from .refine.session import refine_session

            self.refinement = refine_session(session, self.options)
        return result

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        record = getattr(report, "policysafety", None)
        if record is not None and report.when == "call":
            self.records.append(record)

    def pytest_sessionfinish(self, session: pytest.Session) -> None:
        if hasattr(self.config, "workerinput"):
            return
        if self.refinement is not None:
            self._refined_exit_status(session)
        if self.options.report:
            from .report import write_report

            write_report(Path(self.options.report), self.options, self.records, self.refinement)

    def _refined_exit_status(self, session: pytest.Session) -> None:
        """Under --refine the exit status is the final policy's: 0 when the refined policy passes
        every re-checked spec and no other test failed."""
        if session.exitstatus not in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED):
            return
        spec_ids = {s["nodeid"] for s in self.refinement.get("specs", [])}
        reporter = self.config.pluginmanager.getplugin("terminalreporter")
        failed = reporter.stats.get("failed", []) if reporter else []
        other_failures = [r for r in failed if r.nodeid not in spec_ids]
        passed = self.refinement["passed"] and not other_failures
        session.exitstatus = pytest.ExitCode.OK if passed else pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        if not self.records or hasattr(self.config, "workerinput"):
            return
        from .report import summary_lines

        terminalreporter.section("policysafety")
        for line in summary_lines(self.records):
            terminalreporter.write_line(line)
        if self.refinement is not None:
            from .refine.session import summary_lines as refinement_lines

            terminalreporter.section("policysafety refinement")
            for line in refinement_lines(self.refinement):
                terminalreporter.write_line(line)
        if self.options.report:
            terminalreporter.write_line(f"JSON report: {self.options.report}")
