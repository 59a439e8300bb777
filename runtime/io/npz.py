"""NPZ archives: written atomically, read with the required arrays named."""

from __future__ import annotations

import io
import zipfile
import zlib
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InputError
from .files import PathLike, atomic_write_bytes


def write_npz(path: PathLike, **arrays: np.ndarray) -> None:
    """Write arrays to an (uncompressed) `.npz` file atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_npz(path: PathLike, required: Iterable[str] = (), fix: str | None = None) -> dict[str, np.ndarray]:
    """Read an `.npz` into a dict; InputError if a `required` key is missing. ``fix``: what the
    refusals tell the user to do (default: write the file again with ``np.savez``)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"NPZ file not found: {p}")
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":
        raise InputError(f"{p}: not an NPZ archive (an .npz is a zip of .npy arrays, as numpy.savez writes; "
                         f"this file starts with {magic!r}); {fix or 'write it with np.savez(path, points=...)'}")
    try:
        with np.load(p, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError(f"{p}: not a readable .npz file, truncated or damaged ({type(exc).__name__}: {exc}); "
                         f"{fix or 'write it again (np.savez)'}") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"{p}: missing arrays {missing} (has {sorted(out)})" + (f"; {fix}" if fix else ""))
    return out
