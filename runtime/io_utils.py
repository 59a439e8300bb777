"""Atomic file writing: write to a temporary file in the same folder, then rename."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Iterator


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o644 & ~mask


_DEFAULT_MODE = _umask_mode()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed onto `path`.

    On an exception the temporary file is removed and `path` is left untouched, so a
    reader never sees a partial file. The temporary is named before it is created, inside the
    ``try``: a KeyboardInterrupt (Ctrl-C, or SIGTERM in ``diffssc complete``) at any point,
    even right after the file appears, leaves nothing behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    try:
        os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        yield tmp_path
        os.chmod(tmp_path, _DEFAULT_MODE)  # created 0600 above; published files are 0644 & ~umask
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def check_writable_dir(folder: str | os.PathLike, flag: str) -> None:
    """Create ``folder`` if needed and prove it writable, before any long job writes there;
    raises ``InputError`` naming ``flag`` (the option that chose the folder) otherwise."""
    from .errors import InputError

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".diffssc_write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{flag} {folder} is not writable ({exc.strerror}); choose another {flag}") from exc


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
