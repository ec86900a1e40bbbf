"""Zip archives from untrusted policy files, opened only after their directory passes the limits.

SB3 ``.zip`` files, ``torch.save`` files and TorchScript ``.pt`` files are all zip archives. A
crafted archive can declare a member that inflates to gigabytes (a 1.68 MB file held a 1.5 GiB
``data`` member), or millions of members. :func:`open_archive` reads the zip's central directory
(a few bytes per member) and refuses the archive when it has more members than
:attr:`ArchiveLimits.max_members` or a member whose declared uncompressed size exceeds
:attr:`ArchiveLimits.max_member_bytes`, before any member is read. Python's ``zipfile`` never
inflates a member beyond its declared size (a member that would is a CRC error), so the declared
sizes bound what reading costs.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

from .errors import PolicyError

MIB = 1 << 20


@dataclass(frozen=True)
class ArchiveLimits:
    """Caps on a policy archive, checked from its directory before reading.

    The defaults fit real policies with room to spare: an SB3 zip has 6 members, a ``torch.save``
    file one per tensor plus 5, and the largest member of the example policies is 103 KiB
    (BipedalWalker's optimizer state).
    """

    #: Members in the archive (``--policy-max-members``).
    max_members: int = 10_000
    #: Declared uncompressed size of any one member, in bytes (``--policy-max-member-mb``).
    max_member_bytes: int = 512 * MIB


def _member_problem(archive: zipfile.ZipFile, limits: ArchiveLimits) -> str | None:
    infos = archive.infolist()
    if len(infos) > limits.max_members:
        return (
            f"it has {len(infos)} members, more than the cap of {limits.max_members} (--policy-max-members)"
        )
    for info in infos:
        if info.file_size > limits.max_member_bytes:
            return (
                f"member {info.filename!r} inflates to {info.file_size / MIB:.4g} MiB, more than the cap of "
                f"{limits.max_member_bytes / MIB:.4g} MiB (--policy-max-member-mb)"
            )
    if infos and min(i.header_offset for i in infos) != 0:
        # The directory found is not the archive's own: a zip cut short whose last complete
        # directory belongs to an archive stored inside it (SB3's policy.pth is one).
        return "truncated or corrupt zip archive (its directory is not the file's own)"
    return None


def open_archive(source: str | Path | bytes, limits: ArchiveLimits, what: str) -> zipfile.ZipFile:
    """The zip ``source`` (a path, or the bytes of a member), its directory checked against
    ``limits``; raises :class:`PolicyError` starting with ``what`` (the file, or file: member)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise PolicyError(f"{what}: truncated or corrupt zip archive: {exc}") from None
    problem = _member_problem(archive, limits)
    if problem is not None:
        archive.close()
        raise PolicyError(f"{what}: {problem}")
    return archive


def read_member(archive: zipfile.ZipFile, name: str, what: str) -> bytes:
    """The bytes of member ``name`` (its size already capped by :func:`open_archive`)."""
    try:
        return archive.read(name)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError) as exc:
        raise PolicyError(f"{what}: unreadable member {name!r}: {exc}") from None
