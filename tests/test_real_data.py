"""Real SemanticKITTI sample data (``$DIFFSSC_SHARED_DATA``, tests/conftest.py): counts, poses and registration.

These use the `kitti_full` / `kitti_sample` fixtures, which FAIL (not skip) under CI=true when the
data is missing. The data is never copied into the repository.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffssc_runtime.io import classes, kitti, poses

COUNTS = {"000000": 124668, "000001": 124605, "000002": 124478}


def _voxel_keys(points: np.ndarray, size: float = 0.2) -> np.ndarray:
    c = np.floor(points / size).astype(np.int64) + (1 << 20)  # [N, 3]
    return np.unique((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2])


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    ka, kb = _voxel_keys(a), _voxel_keys(b)
    inter = len(np.intersect1d(ka, kb, assume_unique=True))
    return inter / (len(ka) + len(kb) - inter)


def test_scans_and_labels_load(kitti_full: Path) -> None:
    seq = kitti.load_sequence(kitti_full, "00")
    assert seq.frames == tuple(COUNTS)
    for frame, n in COUNTS.items():
        scan = seq.read_scan(frame)
        assert scan.shape == (n, 4) and scan.dtype == np.float32
        sem, inst = seq.read_labels(frame, len(scan))
        assert len(sem) == n
        if frame == "000000":
            raw, cnt = np.unique(sem, return_counts=True)
            got = dict(zip(raw.tolist(), cnt.tolist()))
            assert got[40] == 34228 and got[50] == 18268
            assert got[10] == 4234 and got[255] == 88
            assert inst.max() > 0  # instance ids in the high 16 bits
            assert classes.learning_map(sem).max() <= 19


def test_lidar_poses_move_forward(kitti_full: Path) -> None:
    seq = kitti.load_sequence(kitti_full, "00")
    x = seq.poses[:, 0, 3]
    np.testing.assert_allclose(x, [0.0, 0.673, 1.375], atol=0.01)
    assert np.all(np.diff(x) > 0.5)
    assert seq.times is not None and np.all(np.diff(seq.times) > 0)
    np.testing.assert_allclose(seq.poses[:, 3], [[0, 0, 0, 1]] * 3)


def test_registration_raises_voxel_overlap(kitti_full: Path) -> None:
    seq = kitti.load_sequence(kitti_full, "00")
    scans = [seq.read_scan(f)[:, :3] for f in seq.frames]
    inv0 = np.linalg.inv(seq.poses[0])
    for k in (1, 2):
        unreg = _overlap(scans[0], scans[k])
        reg = _overlap(scans[0], poses.transform_points(scans[k], inv0 @ seq.poses[k]))
        assert 0.08 < unreg < 0.25 and reg > 0.3, (k, unreg, reg)
        assert reg > unreg + 0.15


def test_small_sample_loads(kitti_sample: Path) -> None:
    d = kitti_sample / "sequences" / "00"  # a 50-point subset without poses: read files directly
    scan = kitti.read_scan(d / "velodyne" / "000000.bin")
    assert scan.shape == (50, 4)
    assert len(kitti.read_label(d / "labels" / "000000.label", len(scan))) == 50
