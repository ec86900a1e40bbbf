"""Stopping a session from outside: SIGTERM as Ctrl-C, and interrupted records under pytest-xdist.

SIGTERM is what ``timeout``, a cancelled CI job and ``docker stop`` send. While a session runs, it
raises ``KeyboardInterrupt`` in the main thread, exactly as Ctrl-C does, so the same path keeps
what was found (the store, the JSON report marked ``interrupted``), the rollout workers are
terminated, and pytest exits with status 2 (interrupted).

Under ``pytest -n N`` a spec interrupted in an xdist worker never gets a test report, which is
how records normally reach the controller. Each worker therefore writes such a record to a spool
directory the controller made for the session (its path travels in ``workerinput``), and the
controller reads the spool once the workers are down. Workers also leave their pid there, so a
SIGTERM sent to the controller alone is passed on to them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from .files import write_atomic

#: ``workerinput`` key of the spool directory.
SPOOL_KEY = "policysafety_spool"


def sigterm_as_interrupt(config: pytest.Config, forward: Any = None) -> Callable[[], None]:
    """Make SIGTERM raise ``KeyboardInterrupt("SIGTERM")`` until the returned function is called
    or ``config`` is unconfigured, then restore the previous handler. Only from the main thread
    (the only one signals reach), and only over the default handler: a handler someone else
    installed is theirs. ``forward()`` runs first (passing the signal on to xdist workers).

    Only the first SIGTERM raises: the run is then stopping, and a second one (``timeout`` sends
    one to the process and one to its process group) is ignored, so it cannot interrupt the
    cleanup that keeps the record. SIGKILL remains the hard stop.

    Call the returned function once everything the session found is written (report, store):
    a SIGTERM after that point has nothing left to keep, and raising it in pytest's own
    teardown would only print pytest's frames; the default action ends the process at once.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGTERM)
    if previous not in (signal.SIG_DFL, None):
        return lambda: None

    stopping = False

    def on_sigterm(signum: int, frame: Any) -> None:
        # pytest's summary then names the code the signal interrupted, as for Ctrl-C, not this line
        __tracebackhide__ = True
        nonlocal stopping
        if stopping:  # already stopping: `timeout` and CI runners signal the process and its group,
            return  # and a second KeyboardInterrupt in the cleanup would lose what the first keeps
        stopping = True
        if forward is not None:
            forward()
        raise KeyboardInterrupt("SIGTERM")

    def restore() -> None:
        if signal.getsignal(signal.SIGTERM) is on_sigterm:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)

    signal.signal(signal.SIGTERM, on_sigterm)
    config.add_cleanup(restore)
    return restore


class Spool:
    """The controller's spool directory for interrupted records of xdist workers."""

    def __init__(self) -> None:
        self.path: Path | None = None

    def workerinput(self, node: Any) -> None:
        """Give ``node`` (an xdist worker about to start) the spool's path."""
        if self.path is None:
            self.path = Path(tempfile.mkdtemp(prefix="policysafety-spool-"))
        node.workerinput[SPOOL_KEY] = str(self.path)

    def signal_workers(self) -> None:
        """Pass SIGTERM on to every worker that registered its pid."""
        if self.path is None:
            return
        for pid_file in self.path.glob("*.pid"):
            try:
                os.kill(int(pid_file.read_text()), signal.SIGTERM)
            except (OSError, ValueError):  # already gone, or half written
                pass

    def collect(self) -> list[dict[str, Any]]:
        """Every record the workers spooled; the directory is removed."""
        if self.path is None:
            return []
        records = []
        for file in sorted(self.path.glob("*.json")):
            try:
                records.append(json.loads(file.read_text()))
            except (OSError, ValueError):  # a worker killed mid-write: its record is lost, not the others
                pass
        shutil.rmtree(self.path, ignore_errors=True)
        self.path = None
        return records


def worker_spool(config: pytest.Config) -> Path | None:
    """In an xdist worker, the controller's spool directory (None elsewhere)."""
    given = getattr(config, "workerinput", {}).get(SPOOL_KEY)
    return Path(given) if given else None


def register_worker(config: pytest.Config) -> None:
    """In an xdist worker: leave this process's pid in the spool, for SIGTERM forwarding."""
    spool = worker_spool(config)
    if spool is not None:
        write_atomic(spool / f"{os.getpid()}.pid", str(os.getpid()))


def spool_record(config: pytest.Config, record: dict[str, Any]) -> bool:
    """In an xdist worker, write ``record`` to the spool and return True; False elsewhere."""
    spool = worker_spool(config)
    if spool is None:
        return False
    write_atomic(spool / f"{uuid.uuid4().hex}.json", json.dumps(record))
    return True
