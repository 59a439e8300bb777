"""ASPRS LAS / LAZ point clouds through laspy (the ``formats`` extra; LAZ with its lazrs backend).

LAS stores coordinates as int32 with a per-file scale and offset, so a float32 scan written to
LAS comes back equal within the file's scale (laspy's default 0.01 m; a writer that sets 1e-4 m
keeps every float32 LiDAR coordinate within 0.05 mm). Intensity is uint16.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .cloud import Scan
from .files import PathLike
from .optional import require


def read_las(path: PathLike) -> Scan:
    """A ``.las`` / ``.laz`` scan: scaled x, y, z as float32 and the uint16 intensity."""
    laspy = require("laspy", "LAS / LAZ scans", path)
    path = Path(path)
    if not path.is_file():
        raise InputError(f"LAS file not found: {path} (check the path)")
    try:
        las = laspy.read(str(path))
        xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float32)
        intensity = np.asarray(las.intensity)
    except Exception as exc:  # noqa: BLE001 - laspy raises its own and numpy errors for every damaged header
        hint = ("; LAZ needs a backend: pip install 'diffssc[formats]' (lazrs)" if "laz" in str(exc).lower() else
                "; the header or the point records are damaged: re-export it")
        raise InputError(f"{path}: not a readable LAS/LAZ file ({type(exc).__name__}: {exc}){hint}") from None
    if xyz.shape[0] == 0:
        raise InputError(f"{path}: the LAS file holds 0 points; nothing to complete")
    return Scan(np.ascontiguousarray(xyz), intensity.astype(np.float32), intensity.dtype.name)


__all__ = ["read_las"]
