"""Live progress of a long spec on the terminal: rollouts done of the budget, lowest robustness.

A search shows nothing for its first ``DELAY_S`` seconds, so short specs stay quiet. After
that, on a terminal one line is rewritten in place; elsewhere (CI logs) a new line is written
every ``LINE_INTERVAL_S`` seconds, and one more with the final count. Nothing is shown under
``-q`` or in pytest-xdist workers (the controller owns the terminal there).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Any

import pytest

#: Seconds a search runs before its progress shows.
DELAY_S = 3.0
#: Seconds between updates of the line rewritten in place on a terminal.
TTY_INTERVAL_S = 0.5
#: Seconds between progress lines when the output is not a terminal.
LINE_INTERVAL_S = 5.0


class LiveProgress:
    """``progress(done, budget, lowest)`` for :func:`find_counterexamples`, written through
    pytest's terminal reporter with output capturing suspended; :meth:`close` ends the display
    so that pytest's own output continues on a fresh line."""

    def __init__(
        self,
        reporter: Any,
        capture: Any,
        nodeid: str,
        *,
        tty: bool,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.reporter = reporter
        self.capture = capture
        self.nodeid = nodeid
        self.tty = tty
        self.clock = clock
        self.started = clock()
        self.last_shown: float | None = None
        self.state: tuple[int, int, float] | None = None
        self.shown_state: tuple[int, int, float] | None = None

    def text(self, done: int, budget: int, lowest: float) -> str:
        elapsed = self.clock() - self.started
        line = (
            f"policysafety {self.nodeid}: {done}/{budget} rollouts, "
            f"lowest robustness {lowest:.4g} ({elapsed:.0f} s)"
        )
        if self.tty:  # one terminal line, or the carriage return cannot rewrite it
            width = shutil.get_terminal_size().columns - 1
            if len(line) > width:
                line = "..." + line[len(line) - width + 3 :]
        return line

    def __call__(self, done: int, budget: int, lowest: float) -> None:
        self.state = (done, budget, lowest)
        now = self.clock()
        if now - self.started < DELAY_S:
            return
        interval = TTY_INTERVAL_S if self.tty else LINE_INTERVAL_S
        if self.last_shown is None or now - self.last_shown >= interval:
            self._show()

    def _show(self) -> None:
        assert self.state is not None
        line = self.text(*self.state)
        with _uncaptured(self.capture):
            if self.last_shown is None:
                self.reporter.ensure_newline()  # leave pytest's current line as it is
                self.reporter.write(line, flush=True)
            elif self.tty:
                self.reporter.rewrite(line, erase=True)
                self.reporter.flush()
            else:
                self.reporter.write("\n" + line, flush=True)
        self.last_shown = self.clock()
        self.shown_state = self.state

    def close(self) -> None:
        """Show the final count (if anything was shown) and hand the line back to pytest."""
        if self.last_shown is None:
            return
        if self.state != self.shown_state:
            self._show()
        with _uncaptured(self.capture):
            if self.reporter.verbosity <= 0 and self.reporter.showfspath:
                # pytest writes the result letter after the file name it wrote at the test's start
                self.reporter.write_fspath_result(self.nodeid, "")
            else:
                self.reporter.ensure_newline()
            self.reporter.flush()


def _uncaptured(capture: Any) -> AbstractContextManager[Any]:
    """Output capturing suspended (``capture``: pytest's capture manager, or None)."""
    return capture.global_and_fixture_disabled() if capture is not None else nullcontext()


def _shown(config: pytest.Config) -> tuple[Any, Any] | None:
    """(terminal reporter, capture manager) when progress is shown; None under ``-q``, without
    a terminal reporter, and in an xdist worker (the controller owns the terminal there)."""
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is None or config.get_verbosity() < 0 or hasattr(config, "workerinput"):
        return None
    return reporter, config.pluginmanager.get_plugin("capturemanager")


@contextmanager
def live_progress(config: pytest.Config, nodeid: str) -> Iterator[LiveProgress | None]:
    """A :class:`LiveProgress` for the spec ``nodeid``, or None when progress is not shown
    (:func:`_shown`); closed when the block ends."""
    shown = _shown(config)
    if shown is None:
        yield None
        return
    reporter, capture = shown
    progress = LiveProgress(reporter, capture, nodeid, tty=bool(reporter.isatty()))
    try:
        yield progress
    finally:
        progress.close()


def phase_lines(config: pytest.Config, prefix: str) -> Callable[[str], None] | None:
    """``say(text)``: writes ``"<prefix>: <text> (<s> s)"`` as its own terminal line, with output
    capturing suspended, the seconds counted from this call; None when progress is not shown
    (:func:`_shown`). For phases of minutes, such as the rounds of ``--refine``, so that a CI
    log is never silent for long."""
    shown = _shown(config)
    if shown is None:
        return None
    reporter, capture = shown
    started = time.monotonic()

    def say(text: str) -> None:
        line = f"{prefix}: {text} ({time.monotonic() - started:.0f} s)"
        with _uncaptured(capture):
            reporter.write_line(line)
            reporter.flush()

    return say
