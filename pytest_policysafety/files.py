"""Atomic file writes: the store, the JSON report, the xdist interrupt spool, refined policies."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: Path, data: str | bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``data`` (text as UTF-8) so that readers see the old file or the new,
    never a torn one; ``mode``: the new file's permission bits (default: the umask's).

    Creates the parent directories; the temporary file (``.<name>.<pid>.tmp`` beside the file
    replaced) is fsynced before ``os.replace`` and removed whatever stops the write. A symbolic
    link stays: the file it points to is replaced. An existing path that is neither a file nor a
    directory (a device such as ``/dev/null``, a named pipe, ``/dev/stdout`` on a pipe or a
    terminal) is written into and never replaced (``mode`` is not applied): replacing it would put
    a file in a device's place, which as root breaks ``/dev/null`` for every process.
    """
    data = data.encode("utf-8") if isinstance(data, str) else data
    if path.exists() and not path.is_file() and not path.is_dir():
        with open(path, "wb") as handle:
            handle.write(data)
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
