"""Atomic file writes: the store, the JSON report, the xdist interrupt spool, refined policies."""

from __future__ import annotations

import errno
import os
import stat
import sys
from pathlib import Path

#: Where a path is a process's file descriptor (``/proc/<pid>/fd/N``, ``/dev/fd/N``; ``/dev/stdout``
#: and ``/dev/stderr`` link there): written into, never replaced.
DESCRIPTOR_FOLDERS = (Path("/proc"), Path("/dev/fd"))


def is_link_loop(path: Path) -> bool:
    """Whether ``path`` cannot be reached for a loop of symbolic links (``ELOOP``), in itself or
    in a folder on its way."""
    try:
        os.stat(path)
    except OSError as exc:
        return exc.errno == errno.ELOOP
    return False


def why_missing(path: Path) -> str:
    """Why ``path``, which is not there to read, is not: "" for a plain missing path, else
    " (a symbolic link loop)", " (a symbolic link loop on its way)" or " (a symbolic link to
    <target>, which does not exist)", to follow a message's "no such ... file"."""
    nowhere = link_to_nowhere(path)
    if nowhere is None and is_link_loop(path):
        nowhere = "a symbolic link loop on its way"
    return f" ({nowhere})" if nowhere else ""


def link_to_nowhere(path: Path) -> str | None:
    """What ``path`` is when it is a symbolic link that leads to nothing, for a message: "a
    symbolic link loop", "a symbolic link to <target>, which does not exist"; None for any
    other path (a link to something, a path that is no link)."""
    if not path.is_symlink() or path.exists():
        return None
    if is_link_loop(path):
        return "a symbolic link loop"
    return f"a symbolic link to {os.readlink(path)}, which does not exist"


def kind_of(path: Path) -> str:
    """What an existing ``path`` is, for a message: "a file", "a directory", "a character
    device", "a block device", "a named pipe", "a socket" (following links), or what
    :func:`link_to_nowhere` says of a link that leads to nothing."""
    nowhere = link_to_nowhere(path)
    if nowhere is not None:
        return nowhere
    mode = path.stat().st_mode
    for test, kind in (
        (stat.S_ISREG, "a file"),
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a named pipe"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return "not a regular file"


def written_in_place(path: Path) -> bool:
    """Whether :func:`write_atomic` writes into ``path`` instead of replacing it: an existing
    path that is neither a file nor a directory (a device such as ``/dev/null``, a named pipe),
    or one that is or links to a process's descriptor (:data:`DESCRIPTOR_FOLDERS`:
    ``/dev/stdout`` leads to whatever stdout is, a regular file when it is redirected to one, and
    replacing that file would take the shell's output away from it). A file or a folder
    elsewhere, ``/dev/shm`` included, is replaced as usual."""
    if path.exists() and not path.is_file() and not path.is_dir():
        return True
    step = Path(os.path.abspath(path))
    for _ in range(40):  # the links as written, not resolved: /dev/stdout -> /proc/self/fd/1
        if any(step.is_relative_to(folder) for folder in DESCRIPTOR_FOLDERS):
            return True
        if not step.is_symlink():
            return False
        step = Path(os.path.abspath(step.parent / os.readlink(step)))
    return False


def write_atomic(path: Path, data: str | bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``data`` (text as UTF-8) so that readers see the old file or the new,
    never a torn one; ``mode``: the new file's permission bits (default: the umask's).

    Creates the parent directories; the temporary file (``.<name>.<pid>.tmp`` beside the file
    replaced) is fsynced before ``os.replace`` and removed whatever stops the write. A symbolic
    link stays: the file it points to is replaced. A path :func:`written_in_place` (``/dev/null``,
    ``/dev/stdout``, a named pipe) is appended to and never replaced, and ``mode`` is not
    applied: replacing ``/dev/null`` would put a file in the device's place, which as root breaks
    it for every process. A named pipe without a reader raises ``OSError`` (ENXIO) at once
    instead of waiting for one.
    """
    data = data.encode("utf-8") if isinstance(data, str) else data
    if written_in_place(path):
        _append(path, data)
        return
    path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _append(path: Path, data: bytes) -> None:
    """Write ``data`` at the end of what ``path`` leads to, without truncating it; a path that is
    not there raises ``FileNotFoundError``.

    What is this process's own stdout or stderr (``/dev/stdout``, ``/dev/fd/1``, a log both are
    redirected to) is written through that descriptor, after Python's buffers: a second open
    of a log the shell opened without ``O_APPEND`` would be overwritten by the output after it."""
    target = os.stat(path)
    for fd, stream in ((1, sys.stdout), (2, sys.stderr)):
        try:
            ours = os.path.samestat(target, os.fstat(fd))
        except OSError:  # not open
            continue
        if ours:
            for buffered in {stream, sys.__stdout__, sys.__stderr__}:
                if buffered is not None:
                    buffered.flush()
            _write_all(fd, data)
            return
    fifo = stat.S_ISFIFO(target.st_mode)
    # a pipe opens at once or fails (ENXIO: no reader); the writes then block as usual
    nonblocking = getattr(os, "O_NONBLOCK", 0) if fifo else 0
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | nonblocking)  # never created: it is there
    try:
        if nonblocking:
            os.set_blocking(fd, True)
        _write_all(fd, data)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]
