"""One reader registry: ``read_scan(path) -> Scan`` for every scan format the runtime reads.

The format is chosen from the file's suffix (the longest that matches: ``x.pcd.bin`` is
nuScenes, ``x.bin`` KITTI) and its first bytes are checked against what that format starts
with, so a file named for one format but holding another is refused naming both. A format whose
library is an extra (LAS / LAZ: laspy) imports it only when such a file is read, and says which
``pip install`` provides it. Adding a format is one ``ScanFormat`` entry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..errors import InputError
from . import kitti, las, npz, pcd, ply
from .cloud import INTENSITY_FIELDS, REMISSION, Scan
from .files import check_finite, read_bytes
from .optional import require


def _array_scan(pts: np.ndarray, path: Path, key: str) -> Scan:
    if pts.dtype.kind not in "fiu" or pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise InputError(f"{path}: {key} must be a numeric [N, 3] or [N, 4] array (x, y, z[, remission]), got "
                         f"{pts.dtype} {pts.shape}; save it with np.save(path, xyz.astype('float32'))")
    pts = pts.astype(np.float32)
    return Scan(np.ascontiguousarray(pts[:, :3]), pts[:, 3].copy() if pts.shape[1] == 4 else None,
                REMISSION if pts.shape[1] == 4 else None)


def _kitti(path: Path) -> Scan:
    scan = kitti.read_scan(path)  # [N, 4]
    return Scan(np.ascontiguousarray(scan[:, :3]), scan[:, 3].copy(), REMISSION)


def _nuscenes(path: Path) -> Scan:
    data = read_bytes(path, "nuScenes scan")
    if len(data) % 20:
        raise InputError(f"{path}: {len(data)} bytes is not a multiple of 20 (float32 x, y, z, intensity, ring per "
                         "point, nuScenes' .pcd.bin); the file is truncated or not a nuScenes sweep")
    rows = np.frombuffer(data, "<f4").reshape(-1, 5)  # [N, 5]
    return Scan(np.ascontiguousarray(rows[:, :3]), rows[:, 3].copy(), "float32")


def _npy(path: Path) -> Scan:
    read_bytes(path, "NPY scan")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc}); save it with np.save") from None
    return _array_scan(np.asarray(arr), path, "the array")


def _npz(path: Path) -> Scan:
    return _array_scan(npz.read_npz(path, required=("points",))["points"], path, "'points'")


def _ply(path: Path) -> Scan:
    props = ply.read_ply(path)
    name = next((n for n in INTENSITY_FIELDS if n in props), None)
    if name is None:
        return Scan(props["points"])
    return Scan(props["points"], props[name].astype(np.float32), props[name].dtype.name)


def _pcd_magic(head: bytes) -> bool:
    text = head.lstrip()
    return text.startswith((b"#", b"VERSION", b"FIELDS"))


@dataclass(frozen=True)
class ScanFormat:
    """One readable format: its name, suffixes, reader, the check of its first bytes, and the
    module it needs beyond the base install (its extra: ``optional.EXTRAS``)."""

    name: str
    suffixes: tuple[str, ...]
    read: Callable[[Path], Scan]
    starts: Callable[[bytes], bool] | None = None
    module: str | None = None


FORMATS: tuple[ScanFormat, ...] = (
    ScanFormat("nuScenes .pcd.bin (float32 x5)", (".pcd.bin",), _nuscenes),
    ScanFormat("SemanticKITTI .bin (float32 x4)", (".bin",), _kitti),
    ScanFormat("NPY", (".npy",), _npy, lambda h: h.startswith(b"\x93NUMPY")),
    ScanFormat("NPZ", (".npz",), _npz, lambda h: h.startswith(b"PK")),
    ScanFormat("PLY", (".ply",), _ply, lambda h: h.startswith(b"ply")),
    ScanFormat("PCD", (".pcd",), pcd.read_pcd, _pcd_magic),
    ScanFormat("LAS / LAZ", (".las", ".laz"), las.read_las, lambda h: h.startswith(b"LASF"), "laspy"),
)
SCAN_SUFFIXES: tuple[str, ...] = tuple(s for f in FORMATS for s in f.suffixes)


def scan_suffix(path: Path) -> str | None:
    """The registered suffix ``path`` ends with (the longest), or None."""
    name = path.name.lower()
    hits = [s for s in SCAN_SUFFIXES if name.endswith(s) and len(name) > len(s)]
    return max(hits, key=len) if hits else None


def format_of(path: Path) -> ScanFormat:
    """The format chosen by ``path``'s suffix; ``InputError`` listing the known ones otherwise."""
    suffix = scan_suffix(path)
    if suffix is None:
        raise InputError(f"{path}: unknown scan format; readable: "
                         + ", ".join(f"{f.name} ({' '.join(f.suffixes)})" for f in FORMATS))
    return next(f for f in FORMATS if suffix in f.suffixes)


def check_libraries(paths: Iterable[Path]) -> None:
    """Import the extra library of every format among ``paths`` (LAS / LAZ: laspy) before a run
    starts, so a missing extra is refused once, with its ``pip install`` line, not per scan
    after the model has loaded."""
    for fmt in {format_of(Path(p)) for p in paths if scan_suffix(Path(p)) is not None}:
        if fmt.module is not None:
            require(fmt.module, f"{fmt.name} scans", next(p for p in paths if format_of(Path(p)) == fmt))


def _sniff(head: bytes) -> str | None:
    return next((f.name for f in FORMATS if f.starts is not None and f.starts(head)), None)


def read_scan(path: str | Path) -> Scan:
    """Read ``path`` with the reader of its suffix, after checking its first bytes; coordinates
    are finite (NaN points are dropped by the formats that mark missing returns so, PCD and
    PointCloud2; any other non-finite coordinate is refused)."""
    path = Path(path)
    fmt = format_of(path)
    if fmt.starts is not None and path.is_file():
        with open(path, "rb") as fh:
            head = fh.read(64)
        if head and not fmt.starts(head):
            other = _sniff(head)
            raise InputError(f"{path}: named {fmt.name} but its content does not start like one"
                             + (f" (it looks like {other}); rename it to its format's suffix" if other else
                                "; the file is damaged or not a scan"))
    scan = fmt.read(path)
    check_finite(scan.points, path)
    return scan


__all__ = ["FORMATS", "SCAN_SUFFIXES", "ScanFormat", "check_libraries", "format_of", "read_scan", "scan_suffix"]
