"""Files: atomic writes (a temporary file in the same folder, then rename), and reading whole
files with errors that name them.

A temporary is named ``.NAME.PID-XXXXXXXXXXXX.tmp``: the target's name and the writing
process, so a cleanup removes only what a dead writer left (:func:`remove_stale_temporaries`)
and never the file another live run is writing.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import InputError
from .disk import disk_full_error, is_disk_full

_TEMPORARY = re.compile(r"\.(?P<target>.+)\.(?:(?P<pid>\d+)-)?[0-9a-f]{12}\.tmp")


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o644 & ~mask


_DEFAULT_MODE = _umask_mode()


def temporary_path(path: str | os.PathLike) -> Path:
    """A name for a temporary of ``path`` (file or folder) beside it, unique to this writer and
    naming its pid: ``.NAME.PID-XXXXXXXXXXXX.tmp`` (:func:`stale_temporary` reads it back)."""
    path = Path(path)
    return path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(6)}.tmp"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed onto `path`.

    On an exception the temporary file is removed and `path` is left untouched, so a
    reader never sees a partial file. The temporary is named before it is created, inside the
    ``try``: a KeyboardInterrupt (Ctrl-C, or SIGTERM in ``diffssc complete``) at any point,
    even right after the file appears, leaves nothing behind. A full disk (or quota) raises
    ``DiskFullError`` naming ``path`` and the space left.
    """
    path = Path(path)
    tmp_path = temporary_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        yield tmp_path
        os.chmod(tmp_path, _DEFAULT_MODE)  # created 0600 above; published files are 0644 & ~umask
        os.replace(tmp_path, path)
    except OSError as exc:
        if is_disk_full(exc):
            raise disk_full_error(path, exc) from None
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def check_writable_dir(folder: str | os.PathLike, flag: str) -> None:
    """Create ``folder`` if needed and prove it writable, before any long job writes there;
    raises ``InputError`` naming ``flag`` (the option that chose the folder) otherwise."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # A name of this process's own: two runs started at once into one folder must not
        # remove each other's probe (the loser would read "not writable" instead of the lock's refusal).
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".diffssc_write_test.", delete=True):
            pass
    except OSError as exc:
        raise InputError(f"{flag} {folder} is not writable ({exc.strerror}); choose another {flag}") from exc


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process writes nothing outside an open atomic_path: its leftovers are stale
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_temporary(name: str) -> str | None:
    """The target name of ``name`` when it is a temporary of :func:`atomic_path` whose writer is
    no longer running (or unnamed: written before the pid was part of the name); else None."""
    m = _TEMPORARY.fullmatch(name)
    if m is None or (m.group("pid") is not None and _alive(int(m.group("pid")))):
        return None
    return m.group("target")


def remove_stale_temporaries(paths: Iterable[Path] | None = None, folder: Path | None = None) -> int:
    """Delete the temporaries (files or folders) dead writers left: for any of ``paths`` (beside
    each), or for every file under ``folder`` (recursively). A temporary of a live process
    (another run writing the same folder) is kept. Returns how many were removed."""
    by_dir: dict[Path, set[str] | None] = {}
    for p in paths or ():
        names = by_dir.setdefault(p.parent, set())
        assert names is not None
        names.add(p.name)
    if folder is not None and folder.is_dir():
        for d in [folder, *(p for p in folder.rglob("*") if p.is_dir())]:
            by_dir[d] = None
    removed = 0
    for d, names in by_dir.items():
        if not d.is_dir():
            continue
        for entry in os.scandir(d):
            target = stale_temporary(entry.name)
            if target is not None and (names is None or target in names):
                if entry.is_dir(follow_symlinks=False):  # a temporary folder (a model folder being built)
                    shutil.rmtree(entry.path, ignore_errors=True)
                else:
                    Path(entry.path).unlink(missing_ok=True)
                removed += 1
    return removed


PathLike = str | os.PathLike


def read_bytes(path: PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p} (check the path / dataset layout)")
    return p.read_bytes()


def check_finite(points: np.ndarray, path: PathLike | str) -> None:
    """Raise InputError naming `path` and the count of points with NaN/Inf coordinates."""
    bad = ~np.isfinite(points).all(axis=1)  # [N]
    n_bad = int(bad.sum())
    if n_bad:
        raise InputError(
            f"{path}: {n_bad} of {len(points)} points have NaN/Inf coordinates; "
            f"drop them before writing the scan (e.g. points[np.isfinite(points).all(1)])"
        )
