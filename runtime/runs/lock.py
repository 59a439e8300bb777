"""One writer per journal: an exclusive lock held for the whole run.

``diffssc complete`` takes ``JOURNAL.lock`` (an ``flock``) before it reads the journal and keeps it
until the run ends; a second run into the same journal (the same ``--out`` and ``--shard``) is
refused naming the holder (pid, host, start time). The kernel drops the lock when its process
dies, even by ``kill -9``, so a killed run never leaves a stale lock: the rerun resumes at once.
Shards have their own journals and lock files, so array jobs run side by side.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from ..errors import InputError
from ..io.disk import disk_full_error, is_disk_full

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no flock; runs are not locked there
    fcntl = None  # type: ignore[assignment]


def lock_path(journal: Path) -> Path:
    """The lock file of ``journal`` (``journal.jsonl.lock`` beside it)."""
    return journal.with_name(journal.name + ".lock")


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "another process"
    return f"pid {info.get('pid')} on {info.get('host', '?')} since {info.get('since', '?')}"


class RunLock:
    """The held lock of one journal; :meth:`release` (or the process's end) frees it."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self.fd = path, fd

    @classmethod
    def acquire(cls, journal: Path) -> "RunLock":
        """Lock ``journal`` for this process, or raise ``InputError`` naming the run that holds it."""
        path = lock_path(journal)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise (disk_full_error(path, exc) if is_disk_full(exc) else
                   InputError(f"{path}: cannot create the run's lock file ({exc.strerror})")) from None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise InputError(
                    f"{journal.parent}: another run is completing into this folder ({_holder(path)}; lock "
                    f"{path.name}); wait for it to end, or complete into another --out (or another --shard)"
                ) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "argv": sys.argv[1:]}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        except OSError as exc:
            os.close(fd)
            raise (disk_full_error(path, exc) if is_disk_full(exc) else exc) from None
        return cls(path, fd)

    def release(self) -> None:
        """Free the lock (idempotent)."""
        if self.fd < 0:
            return
        try:
            os.ftruncate(self.fd, 0)
        except OSError:
            pass
        os.close(self.fd)  # closing the descriptor drops the flock
        self.fd = -1


def is_locked(journal: Path) -> bool:
    """Whether a live run holds the lock of ``journal`` right now."""
    path = lock_path(journal)
    if fcntl is None or not path.is_file():
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # also drops the probe's own lock
    return False


def holder(journal: Path) -> str:
    """Who holds the lock of ``journal``, for messages."""
    return _holder(lock_path(journal))


__all__ = ["RunLock", "is_locked", "holder", "lock_path"]
