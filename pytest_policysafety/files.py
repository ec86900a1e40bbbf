"""Atomic file writes: the store, the JSON report, the xdist interrupt spool, refined policies."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: Path, data: str | bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``data`` (text as UTF-8) so that readers see the old file or the new,
    never a torn one; ``mode``: the new file's permission bits (default: the umask's).

    Creates the parent directories; the temporary file (``.<name>.<pid>.tmp`` beside ``path``) is
    fsynced before ``os.replace`` and removed whatever stops the write.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(data.encode("utf-8") if isinstance(data, str) else data)
            handle.flush()
            os.fsync(handle.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
