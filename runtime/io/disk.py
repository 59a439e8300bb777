"""A full disk as one clear error: the file that could not be written and the space left.

Every writer of a run goes through :func:`diffssc_runtime.io.files.atomic_path` or the journal,
and both turn ``ENOSPC`` / ``EDQUOT`` into :class:`DiskFullError`. A dataset run stops at the
first one (exit 2) instead of computing every remaining scan only to fail writing it, and it
checks before the first scan that the output folder holds at least one scan's outputs.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

from ..errors import DiffsscError

#: errno values that mean "no room": the device is full, or the user's quota is spent.
FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(DiffsscError):
    """No space left where a file must be written; the run stops (the CLI exits with 2)."""


def free_bytes(path: str | os.PathLike) -> int | None:
    """Bytes free to this user on the file system of ``path`` (its nearest existing parent);
    None when it cannot be asked."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def human_bytes(n: int | None) -> str:
    """``1536 -> '1.5 KiB'`` (``None -> 'unknown'``)."""
    if n is None:
        return "unknown"
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if value < 1024 or unit == "TiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} TiB"


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is an ``OSError`` that means the disk (or the quota) is full."""
    return isinstance(exc, OSError) and exc.errno in FULL_ERRNOS


def disk_full_error(path: str | os.PathLike, exc: OSError | None = None) -> DiskFullError:
    """The error for a write of ``path`` that found no space (``exc``: the ``OSError``)."""
    why = exc.strerror if exc is not None and exc.strerror else "no space left on device"
    return DiskFullError(
        f"{path}: {why} ({human_bytes(free_bytes(Path(path).parent))} free there); free some space or "
        "choose another --out, then rerun: what was completed is kept and the run resumes"
    )


def check_free_space(folder: str | os.PathLike, need: int, what: str) -> None:
    """Refuse (``DiskFullError``) when ``folder`` has less than ``need`` bytes free for ``what``."""
    free = free_bytes(folder)
    if free is not None and free < need:
        raise DiskFullError(
            f"{folder}: {human_bytes(free)} free, {what} needs about {human_bytes(need)}; free some space or "
            "choose another --out"
        )
