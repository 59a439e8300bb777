"""SemanticKITTI calibration, poses and times, and the camera <-> LiDAR frame change.

`poses.txt` holds one 3x4 row-major camera-frame pose per line; the LiDAR pose is
inv(Tr) @ P @ Tr with Tr from the "Tr:" line of `calib.txt`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..errors import InputError
from .files import PathLike, atomic_write_bytes, read_bytes


def rotation_rpy(roll: np.ndarray | float, pitch: np.ndarray | float, yaw: np.ndarray | float) -> np.ndarray:
    """``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` ``[..., 3, 3]`` float64 (radians; the arguments
    broadcast): a sensor's roll about x, pitch about y and yaw about z, as poses compose them."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (roll, pitch, yaw)))
    cy, sy, cr, sr, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    shape = roll.shape + (3, 3)
    rz = np.zeros(shape); rz[..., 0, 0] = cy; rz[..., 0, 1] = -sy; rz[..., 1, 0] = sy; rz[..., 1, 1] = cy; rz[..., 2, 2] = 1
    ry = np.zeros(shape); ry[..., 0, 0] = cp; ry[..., 0, 2] = sp; ry[..., 2, 0] = -sp; ry[..., 2, 2] = cp; ry[..., 1, 1] = 1
    rx = np.zeros(shape); rx[..., 1, 1] = cr; rx[..., 1, 2] = -sr; rx[..., 2, 1] = sr; rx[..., 2, 2] = cr; rx[..., 0, 0] = 1
    return rz @ ry @ rx


def read_calib(path: PathLike) -> dict[str, np.ndarray]:
    """Parse `calib.txt` -> {key: [12] float64} (P0..P3, Tr)."""
    text = read_bytes(path, "calibration").decode("ascii", errors="replace")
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
    text = read_bytes(path, "poses").decode("ascii", errors="replace")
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
    text = read_bytes(path, "times").decode("ascii", errors="replace")
    try:
        return np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: non-numeric timestamps") from None


def write_times(path: PathLike, times: np.ndarray) -> None:
    """Write [M] timestamps, one per line (atomic)."""
    atomic_write_bytes(path, "".join(f"{t:.6e}\n" for t in np.asarray(times)).encode())


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a [4, 4] transform to [N, 3] points -> [N, 3] float64."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]  # [N, 3]
    pose = np.asarray(pose, dtype=np.float64)
    rot, t = pose[:3, :3], pose[:3, 3]
    # explicit broadcasting: numpy's matmul on [N, 3] x [3, 3] is ~5x slower on this CPU
    return pts[:, 0:1] * rot[:, 0] + pts[:, 1:2] * rot[:, 1] + pts[:, 2:3] * rot[:, 2] + t  # [N, 3]
