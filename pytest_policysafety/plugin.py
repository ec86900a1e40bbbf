"""pytest hooks of pytest-policysafety. Cheap to import: the engine is imported when a spec runs."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    from .options import add_options

    add_options(parser)


def pytest_configure(config: pytest.Config) -> None:
    from .options import options_of

    options = options_of(config)  # read once, here: a bad option stops the session before collection
    if options.refine and importlib.util.find_spec("stable_baselines3") is None:
        raise pytest.UsageError(
            "--refine trains the sub-policy with Stable-Baselines3: pip install 'pytest-policysafety[refine]'"
        )
    if options.refine and (config.getoption("numprocesses", None) or hasattr(config, "workerinput")):
        raise pytest.UsageError("--refine runs in one process (it needs every failure trajectory): drop -n")
    from .interrupts import Spool, register_worker, sigterm_as_interrupt

    spool = Spool()
    release_sigterm = sigterm_as_interrupt(config, forward=spool.signal_workers)
    config.pluginmanager.register(_Reporter(config, options, spool, release_sigterm), "policysafety-reporter")
    register_worker(config)


@pytest.fixture(scope="session")
def safety_policy(pytestconfig: pytest.Config) -> Any:
    """The policy under test, loaded once per session from ``--policy``. Override it in a
    conftest.py to return a policy made in code: any ``observation -> action`` callable, an
    object with ``predict(observation)`` (an SB3 model), or a ``load_policy`` result."""
    from .errors import PolicyError
    from .options import options_of
    from .policies import load_policy

    __tracebackhide__ = True
    options = options_of(pytestconfig)
    try:
        if options.policy is None:  # collection stops a session of specs without one; a direct request
            raise PolicyError(
                "no policy to test: run with --policy=PATH (or set safety_policy in the ini file)"
            )
        return load_policy(options.policy, **options.policy_load_kwargs())
    except PolicyError as exc:  # the message names the file and the problem; the loader's frames do not help
        raise exc.with_traceback(None) from None


def pytest_collection_finish(session: pytest.Session) -> None:
    if session.config.option.collectonly:
        return
    from .policy_fixture import check_policy_given

    check_policy_given(session.config, session.items)


@pytest.fixture(scope="session")
def safety_executor() -> Any:
    """Where rollouts run: None uses ``--safety-workers`` processes. Override it in a conftest.py
    to return any ``concurrent.futures.Executor`` (a Dask ``Client.get_executor()``, say)."""
    return None


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    report = yield
    if call.when == "call":
        from .spec_item import PLOT_KEY, RESULT_KEY

        result = item.stash.get(RESULT_KEY, None)
        if result is not None:
            from .notes import store_summary
            from .policy_fixture import provenance
            from .report import spec_record
            from .spec_item import ORIGIN_KEY, STORE_KEY

            store = item.stash.get(STORE_KEY, None)
            record = spec_record(item.nodeid, result)
            record["summary"] += store_summary(store)
            record["store"] = store
            record["policy"] = provenance(item.stash.get(ORIGIN_KEY, None))  # None: --policy
            report.policysafety = record  # travels to the xdist controller with the report
        plot = item.stash.get(PLOT_KEY, None)
        if plot is not None and item.config.getoption("htmlpath", None):  # pytest-html writes a report
            from .artifacts import html_extra

            report.extras = [*getattr(report, "extras", []), html_extra(plot)]
        if report.failed and _is_spec_error(item, call):
            report.policysafety_error = True  # shown as ERROR; travels to the xdist controller
    return report


def _is_spec_error(item: pytest.Item, call: pytest.CallInfo) -> bool:
    """A safety spec test that failed for another reason than a finding (a violation or an
    environment fault): the spec raised, is malformed, or does not fit the policy."""
    test = getattr(item, "obj", None)
    if call.excinfo is None or not (hasattr(test, "safety_spec") or hasattr(test, "spec_error")):
        return False
    from .falsify import SafetySpecFailure

    return not call.excinfo.errisinstance(SafetySpecFailure)


def pytest_report_teststatus(report: pytest.TestReport, config: pytest.Config) -> Any:
    if report.when == "call" and report.failed and getattr(report, "policysafety_error", False):
        return "error", "E", "ERROR"
    record = getattr(report, "policysafety", None)
    if record is None or report.when != "call" or not report.passed:
        return None
    return "passed", ".", f"PASSED ({record['summary']})"


def _junit_xml(config: pytest.Config) -> Any:
    """pytest's JUnit XML writer when ``--junitxml`` is given, else None.

    The figures go to ``<testsuite><properties>``, valid in every junit_family (per-testcase
    properties are not valid xunit2). ``record_testsuite_property`` writes there too, but is a
    no-op in xdist workers; records reach this process from the workers, so this adds them here,
    through the writer that fixture uses (as Hypothesis's plugin does).
    """
    try:
        from _pytest.junitxml import xml_key
    except ImportError:  # pytest moved it: no properties rather than a broken run
        return None
    return config.stash.get(xml_key, None)


class _Reporter:
    """Collects every spec's record (from workers too, under xdist) for the report and summary."""

    def __init__(
        self, config: pytest.Config, options: Any, spool: Any, release_sigterm: Callable[[], None]
    ) -> None:
        self.config = config
        self.options = options
        self.spool = spool  # interrupted records of xdist workers (interrupts.Spool)
        self.release_sigterm = release_sigterm  # interrupts.sigterm_as_interrupt's restore
        self.records: list[dict[str, Any]] = []
        self.refinement: dict[str, Any] | None = None
        self.report_error = ""  # why --safety-report could not be written, if it could not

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

                try:
                    with global_state_kept():
                        self.refinement = refine_session(session, self.options)
                except KeyboardInterrupt as stop:  # the report and summary still say what happened
                    self.refinement = getattr(stop, "refinement", None)
                    raise
        return result

    def add(self, record: dict[str, Any]) -> None:
        """Keep the record of a spec whose test never got a report (interrupted by Ctrl-C or
        SIGTERM); in an xdist worker it goes to the controller's spool."""
        from .interrupts import spool_record

        if not spool_record(self.config, record):
            self.records.append(record)

    @pytest.hookimpl(optionalhook=True)
    def pytest_configure_node(self, node: Any) -> None:  # xdist, in the controller
        self.spool.workerinput(node)

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        record = getattr(report, "policysafety", None)
        if record is not None and report.when == "call":
            self.records.append(record)
            junit = _junit_xml(self.config)
            if junit is not None:
                from .report import junit_properties

                for name, value in junit_properties(record):
                    junit.add_global_property(name, value)

    @pytest.hookimpl(trylast=True)  # after xdist has brought its workers down
    def pytest_sessionfinish(self, session: pytest.Session) -> None:
        if hasattr(self.config, "workerinput"):
            return
        known = {r["nodeid"] for r in self.records}
        self.records += [r for r in self.spool.collect() if r["nodeid"] not in known]
        if self.refinement is not None:
            from .refine.session import exit_status

            reporter = self.config.pluginmanager.getplugin("terminalreporter")
            failed = reporter.stats.get("failed", []) if reporter else []
            session.exitstatus = exit_status(self.refinement, session.exitstatus, [r.nodeid for r in failed])
        if self.options.report:
            from .report import write_report

            try:
                write_report(Path(self.options.report), self.options, self.records, self.refinement)
            except OSError as exc:  # checked writable at the start; a full disk, a folder gone since
                from .options import why_unwritable

                why = why_unwritable(Path(self.options.report), exc)
                self.report_error = f"--safety-report {self.options.report} could not be written: {why}"
                if session.exitstatus == pytest.ExitCode.OK:  # a CI gate must not pass without it
                    session.exitstatus = pytest.ExitCode.USAGE_ERROR
        self.release_sigterm()  # everything is written: a SIGTERM from here on just ends the process

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        if hasattr(self.config, "workerinput"):
            return
        if not self.records:
            if self.report_error:  # said even when no spec ran: the report was asked for
                terminalreporter.write_line(self.report_error, red=True)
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
        if self.report_error:
            terminalreporter.write_line(self.report_error, red=True)
        elif self.options.report:
            terminalreporter.write_line(f"JSON report: {self.options.report}")
