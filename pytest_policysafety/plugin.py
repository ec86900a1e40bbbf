"""pytest hooks of pytest-policysafety. Cheap to import: the engine is imported when a spec runs."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

from .search import SEARCH_NAMES

# (flag, ini key, metavar, help); each option's dest is its flag without dashes, with underscores.
_OPTIONS = [
    (
        "--policy",
        "safety_policy",
        "PATH",
        "policy file to test: Stable-Baselines3 .zip, torch.save state_dict, .safetensors, "
        "or TorchScript .pt with --policy-trust",
    ),
    (
        "--policy-prefix",
        "policy_prefix",
        "PREFIX",
        "a state_dict or .safetensors policy's actor layers are the keys starting with PREFIX (e.g. actor.)",
    ),
    (
        "--policy-activation",
        "policy_activation",
        "NAME",
        "activation between a state_dict or .safetensors policy's layers: tanh (default), relu, elu, "
        "leaky_relu, sigmoid, identity",
    ),
    (
        "--policy-normalization",
        "policy_normalization",
        "PATH",
        "observation statistics (.npz or .json; SB3's vecnormalize.pkl with --policy-trust) applied "
        "before the policy",
    ),
    (
        "--policy-max-members",
        "policy_max_members",
        "N",
        "refuse a policy zip with more members than N (default 10000), checked before reading",
    ),
    (
        "--policy-max-member-mb",
        "policy_max_member_mb",
        "MB",
        "refuse a policy zip with a member that inflates to more than MB MiB (default 512), checked "
        "before reading",
    ),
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
        "--safety-rollout-timeout",
        "safety_rollout_timeout",
        "SECONDS",
        "stop a rollout that runs longer and report it as an environment fault (default 600; 0: no limit)",
    ),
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
        "--refine-checks",
        "refine_checks",
        "N",
        "fresh searches, each with its own seed, that the refined policy must pass per spec (default 2)",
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
        "run code from policy files: TorchScript modules, SB3's own loader (which unpickles), "
        "a pickled vecnormalize.pkl",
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
    from .interrupts import Spool, register_worker, sigterm_as_interrupt

    reporter = _Reporter(config, options, Spool())
    config.pluginmanager.register(reporter, "policysafety-reporter")
    sigterm_as_interrupt(config, forward=reporter.spool.signal_workers)
    register_worker(config)


@pytest.fixture(scope="session")
def safety_policy(pytestconfig: pytest.Config) -> Any:
    """The policy under test, loaded once per session from ``--policy``. Override it in a
    conftest.py to return a policy made in code: any ``observation -> action`` callable, an
    object with ``predict(observation)`` (an SB3 model), or a ``load_policy`` result."""
    from .errors import PolicyError
    from .options import read_options
    from .policies import load_policy

    __tracebackhide__ = True
    options = read_options(pytestconfig)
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
        from .spec_test import PLOT_KEY, RESULT_KEY

        result = item.stash.get(RESULT_KEY, None)
        if result is not None:
            from .result import spec_record
            from .spec_test import ORIGIN_KEY
            from .store import STORE_KEY, store_summary

            store = item.stash.get(STORE_KEY, None)
            record = spec_record(item.nodeid, result)
            record["summary"] += store_summary(store)
            record["store"] = store
            origin = item.stash.get(ORIGIN_KEY, None)
            record["policy"] = {"fixture": origin} if origin is not None else None  # None: --policy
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

    def __init__(self, config: pytest.Config, options: Any, spool: Any) -> None:
        self.config = config
        self.options = options
        self.spool = spool  # interrupted records of xdist workers (interrupts.Spool)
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
