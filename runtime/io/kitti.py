"""SemanticKITTI scans, labels and sequence folders (numpy only).

- velodyne `.bin`: float32 (x, y, z, remission), 16 bytes per point.
- `.label`: uint32 per point, semantic = low 16 bits, instance = high 16 bits.
- a sequence folder `root/sequences/SS/` holds `velodyne/`, `labels/`, `calib.txt`,
  `poses.txt` and `times.txt` (``poses.py``).

Every writer is atomic (temp file + rename, ``files.atomic_write_bytes``), so an error leaves no
partial file; every reader raises InputError naming the file and the fix (docs/design.md,
"Data and evaluation facts").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .files import PathLike, atomic_write_bytes, check_finite, read_bytes
from .poses import camera_to_lidar_poses, read_poses, read_times, read_tr


def read_scan(path: PathLike) -> np.ndarray:
    """Read a velodyne `.bin` scan.

    Returns:
        [N, 4] float32 (x, y, z, remission).
    Raises:
        InputError: size not a multiple of 16 bytes, or NaN/Inf coordinates.
    """
    data = read_bytes(path, "velodyne scan")
    if len(data) % 16:
        raise InputError(
            f"{path}: {len(data)} bytes is not a multiple of 16 (float32 x, y, z, remission per "
            f"point); the file is truncated or not a velodyne .bin - re-export or re-download it"
        )
    scan = np.frombuffer(data, dtype="<f4").reshape(-1, 4).copy()  # [N, 4]
    check_finite(scan[:, :3], path)
    return scan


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
    data = read_bytes(path, "label")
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
