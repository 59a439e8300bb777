"""SemanticKITTI / SSC / PLY / NPZ file formats and sequence-folder readers (numpy only).

Facts (docs/design.md, "Data and evaluation facts"):

- velodyne `.bin`: float32 (x, y, z, remission), 16 bytes per point.
- `.label`: uint32 per point, semantic = low 16 bits, instance = high 16 bits.
- `poses.txt`: one 3x4 row-major camera-frame pose per line; the LiDAR pose is
  inv(Tr) @ P @ Tr with Tr from the "Tr:" line of `calib.txt`.
- SSC voxels: `.bin` / `.invalid` / `.occluded` bit-packed MSB-first (np.packbits), C-order
  [x, y, z] with z fastest; `.label` uint16 RAW ids. V_kitti = 256x256x32 at 0.2 m, origin
  (0, -25.6, -2.0) (the paper's z in [-3.2, 3.2] is wrong); V_pano = 512x256x32, origin
  (-51.2, -25.6, -2.0).

Every writer is atomic (temp file + rename, runtime.io_utils), so an error leaves no partial file.
Every reader raises InputError naming the file and the fix.
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .errors import InputError
from .geometry import grid_cells
from .io_utils import atomic_write_bytes

PathLike = str | os.PathLike

V_SPHERE_RADIUS: float = 60.0
"""Radius (metres) of V_sphere, the paper's completion range around the sensor."""


def in_v_sphere(points: np.ndarray, radius: float = V_SPHERE_RADIUS) -> np.ndarray:
    """``[N]`` bool: the points ``[N, >=3]`` (sensor frame) within ``radius`` metres of the sensor."""
    xyz = np.asarray(points)[:, :3]  # [N, 3]
    return np.einsum("ij,ij->i", xyz, xyz) <= radius * radius


# --------------------------------------------------------------------------- volumes


@dataclass(frozen=True)
class Volume:
    """An axis-aligned voxel volume in the LiDAR frame.

    Attributes:
        name: "kitti" or "pano" (or a custom name).
        origin: (3,) metres, the minimum corner of voxel [0, 0, 0].
        shape: (3,) voxels along x, y, z.
        voxel_size: edge length in metres.
    """

    name: str
    origin: tuple[float, float, float]
    shape: tuple[int, int, int]
    voxel_size: float

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def upper(self) -> tuple[float, float, float]:
        """(3,) maximum corner in metres."""
        return tuple(o + n * self.voxel_size for o, n in zip(self.origin, self.shape))  # type: ignore[return-value]

    def voxel_indices(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer voxel indices of points and a mask of those inside the volume.

        Args:
            points: [N, >=3] coordinates in this volume's frame.
        Returns:
            (ijk [N, 3] int64, inside [N] bool).
        """
        return grid_cells(points, np.asarray(self.origin), self.voxel_size, self.shape)

    def to_dict(self) -> dict:
        return {"name": self.name, "origin": list(self.origin), "shape": list(self.shape),
                "voxel_size": self.voxel_size}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Volume":
        return cls(str(d["name"]), tuple(float(v) for v in d["origin"]),  # type: ignore[arg-type]
                   tuple(int(v) for v in d["shape"]), float(d["voxel_size"]))  # type: ignore[arg-type]


V_KITTI = Volume("kitti", (0.0, -25.6, -2.0), (256, 256, 32), 0.2)
V_PANO = Volume("pano", (-51.2, -25.6, -2.0), (512, 256, 32), 0.2)
VOLUMES: dict[str, Volume] = {"kitti": V_KITTI, "pano": V_PANO}
VOXEL_DIRS: dict[str, str] = {"kitti": "voxels", "pano": "voxels_pano"}
"""Sub-folder of `sequences/SS/` holding the SSC files of each volume."""


def get_volume(name: str) -> Volume:
    """Volume by name ("kitti" or "pano")."""
    try:
        return VOLUMES[name]
    except KeyError:
        raise InputError(f"unknown volume {name!r}: use one of {sorted(VOLUMES)}") from None


# --------------------------------------------------------------------------- helpers


def _read_bytes(path: PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p} (check the path / dataset layout)")
    return p.read_bytes()


# --------------------------------------------------------------------------- scans and labels


def read_scan(path: PathLike) -> np.ndarray:
    """Read a velodyne `.bin` scan.

    Returns:
        [N, 4] float32 (x, y, z, remission).
    Raises:
        InputError: size not a multiple of 16 bytes, or NaN/Inf coordinates.
    """
    data = _read_bytes(path, "velodyne scan")
    if len(data) % 16:
        raise InputError(
            f"{path}: {len(data)} bytes is not a multiple of 16 (float32 x, y, z, remission per "
            f"point); the file is truncated or not a velodyne .bin - re-export or re-download it"
        )
    scan = np.frombuffer(data, dtype="<f4").reshape(-1, 4).copy()  # [N, 4]
    check_finite(scan[:, :3], path)
    return scan


def check_finite(points: np.ndarray, path: PathLike | str) -> None:
    """Raise InputError naming `path` and the count of points with NaN/Inf coordinates."""
    bad = ~np.isfinite(points).all(axis=1)  # [N]
    n_bad = int(bad.sum())
    if n_bad:
        raise InputError(
            f"{path}: {n_bad} of {len(points)} points have NaN/Inf coordinates; "
            f"drop them before writing the scan (e.g. points[np.isfinite(points).all(1)])"
        )


def write_scan(path: PathLike, scan: np.ndarray) -> None:
    """Write [N, 4] (x, y, z, remission) as float32 little-endian `.bin` (atomic)."""
    scan = np.asarray(scan, dtype="<f4")
    if scan.ndim != 2 or scan.shape[1] != 4:
        raise InputError(f"{path}: a scan must be [N, 4] (x, y, z, remission), got {scan.shape}")
    check_finite(scan[:, :3], path)
    atomic_write_bytes(path, scan.tobytes())


def read_label(path: PathLike, num_points: int | None = None) -> np.ndarray:
    """Read a point `.label` file.

    Args:
        path: file of uint32 values (semantic low 16 bits, instance high 16 bits).
        num_points: if given, the point count of the matching scan.
    Returns:
        [N] uint32 raw values (use `split_label`).
    Raises:
        InputError: size not a multiple of 4 or a point count that differs from the scan.
    """
    data = _read_bytes(path, "label")
    if len(data) % 4:
        raise InputError(f"{path}: {len(data)} bytes is not a multiple of 4 (uint32 per point)")
    label = np.frombuffer(data, dtype="<u4").copy()  # [N]
    if num_points is not None and len(label) != num_points:
        raise InputError(
            f"{path}: {len(label)} labels but the scan has {num_points} points; the label file "
            f"belongs to another scan - pair each labels/FFFFFF.label with velodyne/FFFFFF.bin"
        )
    return label


def split_label(label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint32 label values -> (semantic [N] uint16, instance [N] uint16)."""
    label = np.asarray(label, dtype=np.uint32)
    return (label & 0xFFFF).astype(np.uint16), (label >> 16).astype(np.uint16)


def join_label(semantic: np.ndarray, instance: np.ndarray | None = None) -> np.ndarray:
    """(semantic, instance) -> uint32 label values (instance in the high 16 bits).

    With instance None, `semantic` is taken as full uint32 label values (kept as they are).
    """
    if instance is None:
        return np.asarray(semantic).astype(np.uint32)
    sem = np.asarray(semantic).astype(np.uint32) & 0xFFFF
    return sem | (np.asarray(instance).astype(np.uint32) << 16)


def write_label(path: PathLike, semantic: np.ndarray, instance: np.ndarray | None = None) -> None:
    """Write a point `.label` file (uint32, atomic): semantic ids + instance ids, or full uint32
    label values when `instance` is None."""
    atomic_write_bytes(path, join_label(semantic, instance).astype("<u4").tobytes())


# --------------------------------------------------------------------------- calib, poses, times


def read_calib(path: PathLike) -> dict[str, np.ndarray]:
    """Parse `calib.txt` -> {key: [12] float64} (P0..P3, Tr)."""
    text = _read_bytes(path, "calibration").decode("ascii", errors="replace")
    out: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, _, values = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}:{line_no}: not a 'KEY: numbers' line: {line!r}") from None
    return out


def read_tr(path: PathLike) -> np.ndarray:
    """The LiDAR->camera transform Tr of `calib.txt` as a [4, 4] float64 matrix."""
    calib = read_calib(path)
    if "Tr" not in calib or calib["Tr"].size != 12:
        raise InputError(f"{path}: no 'Tr:' line with 12 numbers (velodyne->camera, 3x4 row-major)")
    return to_homogeneous(calib["Tr"].reshape(3, 4))


def write_calib(path: PathLike, entries: Mapping[str, np.ndarray]) -> None:
    """Write `calib.txt` lines 'KEY: 12 numbers' (each entry a 3x4 or 4x4 matrix), atomic."""
    lines = []
    for key, m in entries.items():
        flat = np.asarray(m, dtype=np.float64)[:3].reshape(-1)  # [12]
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in flat))
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def to_homogeneous(m34: np.ndarray) -> np.ndarray:
    """[..., 3, 4] -> [..., 4, 4] with a (0, 0, 0, 1) last row."""
    m34 = np.asarray(m34, dtype=np.float64)
    out = np.zeros(m34.shape[:-2] + (4, 4), dtype=np.float64)  # [..., 4, 4]
    out[..., :3, :] = m34
    out[..., 3, 3] = 1.0
    return out


def read_poses(path: PathLike) -> np.ndarray:
    """Read `poses.txt` (camera frame, 3x4 row-major per line) -> [M, 4, 4] float64."""
    text = _read_bytes(path, "poses").decode("ascii", errors="replace")
    rows = [line.split() for line in text.splitlines() if line.strip()]
    for i, r in enumerate(rows):
        if len(r) != 12:
            raise InputError(f"{path}:{i + 1}: expected 12 numbers (3x4 pose), got {len(r)}")
    try:
        poses = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)  # [M, 3, 4]
    except ValueError:
        raise InputError(f"{path}: non-numeric values in poses") from None
    check_poses(poses, path)
    return to_homogeneous(poses)


#: Pose translations beyond this (metres) are refused: no drive leaves a 1000 km box.
MAX_POSE_TRANSLATION = 1e6


def check_poses(poses: np.ndarray, path: PathLike) -> None:
    """Refuse poses ``[M, 3|4, 4]`` with NaN/Inf values, translations beyond 1000 km or a
    rotation block that is not a rotation (orthonormal, det +1, to 1e-3), naming the line."""
    rot, t = poses[:, :3, :3], poses[:, :3, 3]  # [M, 3, 3], [M, 3]
    finite = np.isfinite(poses.reshape(len(poses), -1)).all(axis=1)  # [M]
    with np.errstate(invalid="ignore", over="ignore"):
        ortho = np.abs(np.einsum("mij,mkj->mik", rot, rot) - np.eye(3)).max(axis=(1, 2)) <= 1e-3
        ortho &= np.abs(np.linalg.det(np.where(finite[:, None, None], rot, np.eye(3))) - 1.0) <= 1e-3
        near = np.abs(t).max(axis=1) <= MAX_POSE_TRANSLATION
    for ok, what in ((finite, "NaN/Inf values"), (near, f"a translation beyond {MAX_POSE_TRANSLATION:g} m"),
                     (ortho, "a rotation block that is not a rotation matrix")):
        bad = np.flatnonzero(~ok)
        if bad.size:
            raise InputError(f"{path}:{bad[0] + 1}: pose with {what} ({bad.size} such line(s)); fix or "
                             "regenerate the poses (one 3x4 [R | t] row-major per scan)")


def write_poses(path: PathLike, poses: np.ndarray) -> None:
    """Write [M, 4, 4] (or [M, 3, 4]) poses as 3x4 row-major lines (atomic)."""
    flat = np.asarray(poses, dtype=np.float64)[:, :3, :].reshape(len(poses), 12)  # [M, 12]
    text = "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in flat)
    atomic_write_bytes(path, text.encode())


def camera_to_lidar_poses(poses_cam: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """LiDAR-frame poses pose_lidar = inv(Tr) @ P @ Tr (docs/design.md), [M, 4, 4] float64."""
    tr = np.asarray(tr, dtype=np.float64)
    return np.linalg.inv(tr) @ np.asarray(poses_cam, dtype=np.float64) @ tr  # [M, 4, 4]


def lidar_to_camera_poses(poses_lidar: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Inverse of camera_to_lidar_poses: P = Tr @ pose_lidar @ inv(Tr), [M, 4, 4]."""
    tr = np.asarray(tr, dtype=np.float64)
    return tr @ np.asarray(poses_lidar, dtype=np.float64) @ np.linalg.inv(tr)  # [M, 4, 4]


def read_times(path: PathLike) -> np.ndarray:
    """Read `times.txt` -> [M] float64 seconds."""
    text = _read_bytes(path, "times").decode("ascii", errors="replace")
    try:
        return np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: non-numeric timestamps") from None


def write_times(path: PathLike, times: np.ndarray) -> None:
    """Write [M] timestamps, one per line (atomic)."""
    atomic_write_bytes(path, "".join(f"{t:.6e}\n" for t in np.asarray(times)).encode())


# --------------------------------------------------------------------------- SSC voxel files


def _check_voxel_size(path: PathLike, n_bytes: int, expected: int, volume: Volume, kind: str) -> None:
    if n_bytes != expected:
        raise InputError(
            f"{path}: {n_bytes} bytes, but a {kind} file of volume {volume.name!r} "
            f"{'x'.join(map(str, volume.shape))} must have {expected} bytes; wrong volume "
            f"(--volume kitti|pano) or a truncated file"
        )


def pack_bits(grid: np.ndarray) -> np.ndarray:
    """Bool/0-1 grid [X, Y, Z] -> packed uint8 [X*Y*Z/8], C order, MSB-first."""
    return np.packbits(np.asarray(grid, dtype=bool).reshape(-1), bitorder="big")


def unpack_bits(packed: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Packed uint8 -> bool grid of `shape` (MSB-first, C order, z fastest)."""
    return np.unpackbits(np.asarray(packed, dtype=np.uint8), bitorder="big").astype(bool).reshape(shape)


def read_voxel_bits(path: PathLike, volume: Volume = V_KITTI) -> np.ndarray:
    """Read a bit-packed `.bin` / `.invalid` / `.occluded` file -> [X, Y, Z] bool."""
    data = _read_bytes(path, "voxel")
    _check_voxel_size(path, len(data), volume.num_voxels // 8, volume, "bit-packed voxel")
    return unpack_bits(np.frombuffer(data, np.uint8), volume.shape)


def write_voxel_bits(path: PathLike, grid: np.ndarray) -> None:
    """Write a [X, Y, Z] bool grid bit-packed MSB-first (atomic)."""
    if np.asarray(grid).size % 8:
        raise InputError(f"{path}: voxel count {np.asarray(grid).size} is not a multiple of 8")
    atomic_write_bytes(path, pack_bits(grid).tobytes())


def read_voxel_label(path: PathLike, volume: Volume = V_KITTI) -> np.ndarray:
    """Read an SSC `.label` file (uint16 RAW ids) -> [X, Y, Z] uint16."""
    data = _read_bytes(path, "voxel label")
    _check_voxel_size(path, len(data), volume.num_voxels * 2, volume, "uint16 voxel .label")
    return np.frombuffer(data, "<u2").reshape(volume.shape).copy()


def write_voxel_label(path: PathLike, labels: np.ndarray) -> None:
    """Write a [X, Y, Z] grid of RAW ids as uint16 (atomic)."""
    atomic_write_bytes(path, np.asarray(labels).astype("<u2").tobytes())


# --------------------------------------------------------------------------- PLY

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
    "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8",
}


def write_ply(path: PathLike, points: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None, label_type: str = "ushort") -> None:
    """Write a binary little-endian PLY (atomic).

    Args:
        points: [N, 3] -> x, y, z float.
        colors: [N, 3] uint8 -> red, green, blue uchar (optional).
        labels: [N] -> label `label_type` ("ushort" or "uint") (optional).
    """
    pts = np.asarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{path}: PLY points must be [N, 3], got {pts.shape}")
    check_finite(pts, path)
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labels is not None:
        if label_type not in ("ushort", "uint"):
            raise InputError(f"PLY label_type must be 'ushort' or 'uint', got {label_type!r}")
        fields.append(("label", _PLY_TYPES[label_type]))
    rec = np.zeros(len(pts), dtype=fields)  # [N] structured
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8)  # [N, 3]
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if labels is not None:
        rec["label"] = np.asarray(labels)
    names = {"<f4": "float", "u1": "uchar", "<u2": "ushort", "<u4": "uint"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}"]
    header += [f"property {names[t]} {n}" for n, t in fields]
    header.append("end_header")
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode() + rec.tobytes())


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY vertex element -> {property name: [N] array}.

    Also adds "points" [N, 3] float32 (and "colors" [N, 3] uint8 when red/green/blue exist).
    """
    data = _read_bytes(path, "PLY")
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body = data[end + len(b"end_header\n"):]
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: only binary_little_endian PLY is supported")
    n_vertex, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n_vertex = int(parts[2])
            elif n_vertex == 0:
                raise InputError(f"{path}: the vertex element must come first")
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise InputError(f"{path}: unsupported vertex property {line!r}")
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    dtype = np.dtype(fields)
    if len(body) < n_vertex * dtype.itemsize:
        raise InputError(f"{path}: truncated: {n_vertex} vertices need {n_vertex * dtype.itemsize} "
                         f"bytes, found {len(body)}")
    rec = np.frombuffer(body, dtype=dtype, count=n_vertex)
    out = {name: rec[name].copy() for name, _ in fields}
    if not {"x", "y", "z"} <= out.keys():
        raise InputError(f"{path}: PLY vertices need x, y, z properties")
    out["points"] = np.stack([out["x"], out["y"], out["z"]], axis=1).astype(np.float32)  # [N, 3]
    if {"red", "green", "blue"} <= out.keys():
        out["colors"] = np.stack([out["red"], out["green"], out["blue"]], axis=1).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- NPZ


def write_npz(path: PathLike, **arrays: np.ndarray) -> None:
    """Write arrays to an (uncompressed) `.npz` file atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_npz(path: PathLike, required: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """Read an `.npz` into a dict; InputError if a `required` key is missing."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"NPZ file not found: {p}")
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":
        raise InputError(f"{p}: not an NPZ archive (an .npz is a zip of .npy arrays, as numpy.savez writes; "
                         f"this file starts with {magic!r}); write it with np.savez(path, points=...)")
    try:
        with np.load(p, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError(f"{p}: not a readable .npz file, truncated or damaged ({type(exc).__name__}: {exc}); "
                         "write it again (np.savez)") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"{p}: missing arrays {missing} (has {sorted(out)})")
    return out


# --------------------------------------------------------------------------- voxelization


def volume_flat_indices(points: np.ndarray, volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """Flat (C-order) voxel index ``[M]`` of the points of ``points [N, >=3]`` inside ``volume``,
    and the inside mask ``[N]``."""
    ijk, inside = volume.voxel_indices(points)
    ijk = ijk[inside]
    _, ny, nz = volume.shape
    return (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2], inside  # [M]


def majority_vote(flat: np.ndarray, labels: np.ndarray, unlabeled: int | None = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Sparse majority vote: the distinct voxels ``[U]`` (sorted) of ``flat [M]`` and the winning
    label ``[U]`` of each (highest count, ties -> smallest label; points labelled ``unlabeled``
    only win a voxel without any other label; None: they vote normally)."""
    flat = np.asarray(flat, np.int64)
    labels = np.asarray(labels, np.int64)
    if flat.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prio = np.zeros_like(labels) if unlabeled is None else (labels == unlabeled).astype(np.int64)
    key = (flat << 17) | (prio << 16) | labels  # [M] voxel, then priority, then label
    ukey, counts = np.unique(key, return_counts=True)  # sorted by voxel, prio, label
    vox, uprio, ulab = ukey >> 17, (ukey >> 16) & 1, ukey & 0xFFFF
    # best per voxel: lowest priority flag, then highest count, then smallest label
    order = np.lexsort((ulab, -counts, uprio, vox))
    vox_sorted = vox[order]
    first = np.ones(len(order), bool)
    first[1:] = vox_sorted[1:] != vox_sorted[:-1]
    return vox_sorted[first], ulab[order][first]


def voxelize_labels(points: np.ndarray, labels: np.ndarray, volume: Volume,
                    unlabeled: int | None = 0) -> tuple[np.ndarray, np.ndarray]:
    """Majority-vote labels of points per voxel of `volume`.

    Ties break towards the smallest label id (deterministic). Points labelled `unlabeled`
    only vote in voxels without any labelled point (pass None to let them vote normally).

    Args:
        points: [N, >=3] in the volume's frame.
        labels: [N] non-negative integer labels (raw ids or classes; < 65536).
        volume: target grid.
        unlabeled: label that votes with lowest priority.
    Returns:
        (grid [X, Y, Z] uint16 winning label (0 where no point),
         occupied [X, Y, Z] bool, True where at least one point fell).
    """
    labels = np.asarray(labels).astype(np.int64).reshape(-1)  # [N]
    flat, inside = volume_flat_indices(points, volume)  # [M], [N]
    grid = np.zeros(volume.num_voxels, np.uint16)
    occupied = np.zeros(volume.num_voxels, bool)
    occupied[flat] = True
    vox, winner = majority_vote(flat, labels[inside], unlabeled)
    grid[vox] = winner
    return grid.reshape(volume.shape), occupied.reshape(volume.shape)


# --------------------------------------------------------------------------- sequence folders


def sequence_dir(root: PathLike, sequence: str | int) -> Path:
    """`root/sequences/SS` (SS zero-padded); InputError if the folder is missing."""
    seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
    path = Path(root) / "sequences" / seq
    if not path.is_dir():
        have = sorted(p.name for p in (Path(root) / "sequences").glob("*") if p.is_dir()) \
            if (Path(root) / "sequences").is_dir() else []
        raise InputError(f"sequence folder missing: {path} (dataset root must hold "
                         f"sequences/SS/; found sequences {have or 'none'})")
    return path


def list_frames(seq_dir: PathLike) -> list[str]:
    """Sorted frame ids ('000000', ...) of `seq_dir/velodyne/*.bin`."""
    vdir = Path(seq_dir) / "velodyne"
    if not vdir.is_dir():
        raise InputError(f"missing folder {vdir} (a sequence needs velodyne/FFFFFF.bin scans)")
    return sorted(p.stem for p in vdir.glob("*.bin"))


@dataclass(frozen=True)
class SequenceInfo:
    """Paths and metadata of one sequence folder.

    Attributes:
        path: `root/sequences/SS`.
        frames: sorted frame ids.
        poses: [M, 4, 4] LiDAR-frame poses (inv(Tr) @ P @ Tr), one per frame.
        times: [M] seconds, or None when times.txt is absent.
    """

    path: Path
    frames: tuple[str, ...]
    poses: np.ndarray
    times: np.ndarray | None

    def scan_path(self, frame: str) -> Path:
        return self.path / "velodyne" / f"{frame}.bin"

    def label_path(self, frame: str) -> Path:
        return self.path / "labels" / f"{frame}.label"

    def read_scan(self, frame: str) -> np.ndarray:
        """[N, 4] float32 scan of `frame`."""
        return read_scan(self.scan_path(frame))

    def read_labels(self, frame: str, num_points: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantic [N] uint16, instance [N] uint16) of `frame`."""
        return split_label(read_label(self.label_path(frame), num_points))


def load_sequence(root: PathLike, sequence: str | int) -> SequenceInfo:
    """Open `root/sequences/SS`: frame list, LiDAR-frame poses and times, with checks.

    Frame index i of poses.txt belongs to velodyne scan number i (the SemanticKITTI convention),
    so scans must be numbered 000000.. consecutively.

    Raises:
        InputError: missing folder/calib/poses, or a poses/scan count mismatch.
    """
    path = sequence_dir(root, sequence)
    frames = list_frames(path)
    if not frames:
        raise InputError(f"{path / 'velodyne'}: no .bin scans")
    tr = read_tr(path / "calib.txt")
    poses_cam = read_poses(path / "poses.txt")
    if len(poses_cam) < len(frames) or any(int(f) >= len(poses_cam) for f in frames):
        raise InputError(
            f"{path / 'poses.txt'}: {len(poses_cam)} poses but {len(frames)} scans in "
            f"{path / 'velodyne'} (last {frames[-1]}); poses.txt needs one line per scan"
        )
    idx = np.array([int(f) for f in frames])
    poses = camera_to_lidar_poses(poses_cam[idx], tr)  # [M, 4, 4]
    times = None
    if (path / "times.txt").is_file():
        t = read_times(path / "times.txt")
        if len(t) >= len(poses_cam):
            times = t[idx]
        else:
            raise InputError(f"{path / 'times.txt'}: {len(t)} timestamps but {len(poses_cam)} poses")
    return SequenceInfo(path, tuple(frames), poses, times)


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a [4, 4] transform to [N, 3] points -> [N, 3] float64."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]  # [N, 3]
    pose = np.asarray(pose, dtype=np.float64)
    rot, t = pose[:3, :3], pose[:3, 3]
    # explicit broadcasting: numpy's matmul on [N, 3] x [3, 3] is ~5x slower on this CPU
    return pts[:, 0:1] * rot[:, 0] + pts[:, 1:2] * rot[:, 1] + pts[:, 2:3] * rot[:, 2] + t  # [N, 3]


__all__ = [
    "V_SPHERE_RADIUS", "in_v_sphere", "Volume", "V_KITTI", "V_PANO", "VOLUMES", "VOXEL_DIRS", "get_volume", "read_scan",
    "write_scan", "check_finite", "read_label", "write_label", "split_label", "join_label",
    "read_calib", "read_tr", "write_calib", "to_homogeneous", "read_poses", "write_poses",
    "camera_to_lidar_poses", "lidar_to_camera_poses", "read_times", "write_times", "pack_bits",
    "unpack_bits", "read_voxel_bits", "write_voxel_bits", "read_voxel_label", "write_voxel_label",
    "write_ply", "read_ply", "write_npz", "read_npz", "voxelize_labels", "sequence_dir",
    "list_frames", "SequenceInfo", "load_sequence", "transform_points",
]
