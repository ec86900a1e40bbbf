"""pytest hooks of pytest-policysafety. Cheap to import: the engine is imported when a spec runs."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

from .search import SEARCH_NAMES

# (flag, ini key, metavar, help); each option's dest is its flag without dashes, with underscores.
_OPTIONS = [
    ("--policy", "safety_policy", "PATH", "policy file to test: Stable-Baselines3 .zip or TorchScript .pt"),
    ("--safety-budget", "safety_budget", "N", "rollouts per spec, overriding every spec's budget"),
    ("--safety-seed", "safety_seed", "N", "seed for every spec, overriding the specs' own"),
    ("--safety-search", "safety_search", None, f"falsifier: {', '.join(SEARCH_NAMES)} (default bo)"),
    ("--safety-report", "safety_report", "PATH", "write a JSON report of every spec to this path"),
    (
        "--safety-store",
        "safety_store",
        "PATH",
        "counterexamples replayed before each search (default <rootdir>/.policysafety; 'none': off)",
    ),
    (
        "--safety-artifacts",
        "safety_artifacts",
        "DIR",
        "write each failing spec's trajectory, plots and failure map to this directory",
    ),
    (
        "--safety-workers",
        "safety_workers",
        "N",
        "worker processes for rollouts (default: the number of cores; 1: in-process)",
    ),
    (
        "--safety-certify",
        "safety_certify",
        "RATE",
        "after a clean search, certify the failure rate is below RATE with independent rollouts "
        "drawn from the spec's uncertainty model (default uniform over the bounds)",
    ),
    ("--safety-confidence", "safety_confidence", "C", "confidence of --safety-certify (default 0.95)"),
    (
        "--refine-out",
        "refine_out",
        "PATH",
        "where --refine writes the refined policy (default <name>.refined.<ext>)",
    ),
    (
        "--refine-iterations",
        "refine_iterations",
        "N",
        "refine and re-check at most this many times (default 3)",
    ),
    (
        "--refine-steps",
        "refine_steps",
        "N",
        "PPO steps for the sub-policy pi_c per iteration (default 20000)",
    ),
    ("--refine-beta", "refine_beta", "X", "weight of the spec penalty in pi_c's reward (default 10)"),
    ("--refine-clip", "refine_clip", "X", "clip epsilon of the correction's PPO objective (default 0.2)"),
    ("--refine-lr", "refine_lr", "X", "learning rate of the correction (default 0.001)"),
    ("--refine-epochs", "refine_epochs", "N", "epochs of the correction (default 30)"),
]


# (flag, ini key, help) of the on/off options.
_FLAGS = [
    (
        "--policy-trust",
        "policy_trust",
        "load Stable-Baselines3 files with SB3's own loader, which unpickles (runs code from the file)",
    ),
    ("--safety-render", "safety_render", "with --safety-artifacts, also write a GIF of each counterexample"),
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
    for flag, ini, help_text in _FLAGS:
        group.addoption(flag, action="store_true", default=False, help=f"{help_text} (ini: {ini})")
        parser.addini(ini, help=help_text, type="bool", default=False)
    for flag, ini, metavar, help_text in _OPTIONS:
        choices = SEARCH_NAMES if flag == "--safety-search" else None
        dest = flag.lstrip("-").replace("-", "_")
        group.addoption(
            flag, dest=dest, default=None, choices=choices, metavar=metavar, help=f"{help_text} (ini: {ini})"
        )
        parser.addini(ini, help=help_text, default="")


def pytest_configure(config: pytest.Config) -> None:
    from .options import read_options

    options = read_options(config)  # a bad option stops the session before collection
    if options.refine and importlib.util.find_spec("stable_baselines3") is None:
        raise pytest.UsageError(
            "--refine trains the sub-policy with Stable-Baselines3: pip install 'pytest-policysafety[refine]'"
        )
    if options.refine and (config.getoption("numprocesses", None) or hasattr(config, "workerinput")):
        raise pytest.UsageError("--refine runs in one process (it needs every failure trajectory): drop -n")
    config.pluginmanager.register(_Reporter(config, options), "policysafety-reporter")


@pytest.fixture(scope="session")
def safety_policy(pytestconfig: pytest.Config) -> Any:
    """The policy under test, loaded once per session from ``--policy``."""
    from .options import read_options
    from .policies import load_policy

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
            from .result import passed_summary

            record = {"nodeid": item.nodeid, **result.to_json(), "summary": passed_summary(result)}
            report.policysafety = record  # travels to the xdist controller with the report
            for key in ("evaluations", "failing_evaluations", "distinct_counterexamples"):
                report.user_properties.append((f"policysafety_{key}", record[key]))
    return report


def pytest_report_teststatus(report: pytest.TestReport, config: pytest.Config) -> Any:
    record = getattr(report, "policysafety", None)
    if record is None or report.when != "call" or not report.passed:
        return None
    return "passed", ".", f"PASSED ({record['summary']})"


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
        if self.options.refine:
            from .refine.session import refine_session

            if session.shouldfail or session.shouldstop:
                self.refinement = {
                    "passed": False,
                    "iterations": [],
                    "message": ("refinement skipped: the session stopped early (-x or --maxfail)"),
                }
            else:
                from .refine.algorithm import global_state_kept

                with global_state_kept():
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
            from .refine.session import exit_status

            reporter = self.config.pluginmanager.getplugin("terminalreporter")
            failed = reporter.stats.get("failed", []) if reporter else []
            session.exitstatus = exit_status(self.refinement, session.exitstatus, [r.nodeid for r in failed])
        if self.options.report:
            from .report import write_report

            write_report(Path(self.options.report), self.options, self.records, self.refinement)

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
