"""One writer per journal: an exclusive lock held for the whole run.

``diffssc complete`` takes ``JOURNAL.lock`` (an ``flock``) before it reads the journal and keeps it
until the run ends; a second run into the same journal (the same ``--out`` and ``--shard``) is
refused naming the holder (pid, host, start time). The kernel drops the lock when its process
dies, even by ``kill -9``, so a killed run never leaves a stale lock: the rerun resumes at once.
Shards have their own journals and lock files, so array jobs run side by side.

A folder that one command builds or replaces whole (``diffssc import lidiff`` and ``diffssc
export`` into a model folder) is locked the same way by :meth:`RunLock.acquire_folder`.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Callable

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
    """The held lock of one journal or folder; :meth:`release` (or the process's end) frees it."""

    def __init__(self, path: Path, fd: int, transient: bool = False) -> None:
        self.path, self.fd, self.transient = path, fd, transient

    @classmethod
    def acquire(cls, journal: Path) -> "RunLock":
        """Lock ``journal`` for this process, or raise ``InputError`` naming the run that holds it."""
        return cls._take(lock_path(journal), lambda who, name: (
            f"{journal.parent}: another run is completing into this folder ({who}; lock {name}); wait for it to "
            "end, or complete into another --out (or another --shard)"))

    @classmethod
    def acquire_folder(cls, folder: Path, flag: str) -> "RunLock":
        """Lock ``folder`` for its one writer (a command that builds or replaces the whole folder,
        e.g. a model folder), or raise ``InputError`` naming ``flag`` and the process that holds it.

        The lock file is ``.NAME.lock`` beside the folder (the writer may replace the folder
        itself) and is removed on release."""
        return cls._take(folder_lock_path(folder), lambda who, name: (
            f"{flag} {folder}: another process is writing this folder ({who}; lock {name}); wait for it to end, "
            f"or choose another {flag}"), transient=True)

    @classmethod
    def _take(cls, path: Path, busy: Callable[[str, str], str], transient: bool = False) -> "RunLock":
        """The flock of the lock file ``path``; ``busy(holder, lock name)`` is the refusal when another
        process holds it. A ``transient`` file is removed on release: a lock taken on a file its
        previous holder removed meanwhile is taken again on the new file."""
        while True:
            fd = _open_lock(path)
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    raise InputError(busy(_holder(path), path.name)) from None
            if not transient or _same_file(fd, path):
                break
            os.close(fd)  # the holder removed the file between our open and our flock: lock the new one
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "argv": sys.argv[1:]}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        except OSError as exc:
            os.close(fd)
            raise (disk_full_error(path, exc) if is_disk_full(exc) else exc) from None
        return cls(path, fd, transient)

    def release(self) -> None:
        """Free the lock (idempotent)."""
        if self.fd < 0:
            return
        try:
            if self.transient:
                self.path.unlink(missing_ok=True)  # while still held: a waiter then sees another file
            else:
                os.ftruncate(self.fd, 0)
        except OSError:
            pass
        os.close(self.fd)  # closing the descriptor drops the flock
        self.fd = -1


def _open_lock(path: Path) -> int:
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise (disk_full_error(path, exc) if is_disk_full(exc) else
               InputError(f"{path}: cannot create the lock file ({exc.strerror}); make {path.parent} writable "
                          "or choose another folder")) from None


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def folder_lock_path(folder: Path) -> Path:
    """The lock file of ``folder``'s writer (``.NAME.lock`` beside it)."""
    return folder.parent / f".{folder.name}.lock"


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


__all__ = ["RunLock", "folder_lock_path", "is_locked", "holder", "lock_path"]
