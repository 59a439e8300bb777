"""File formats against the semantic-kitti-api conventions (its readers are restated here as
independent references), round-trips (byte-exact), SSC bit order and sizes, volumes, class tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diffssc_runtime.io import classes, kitti, npz, ply, ssc
from diffssc_runtime.io.poses import (
    camera_to_lidar_poses,
    lidar_to_camera_poses,
    read_poses,
    read_times,
    read_tr,
    write_calib,
    write_poses,
    write_times,
)
from diffssc_runtime.io.ssc import V_KITTI, V_PANO


def _rng() -> np.random.Generator:
    return np.random.default_rng(0)


def _api_pack(array: np.ndarray) -> np.ndarray:
    """semantic-kitti-api ``io_data.pack``: 8 voxels a byte, the first one in the high bit."""
    a = np.asarray(array, dtype=np.uint8).reshape(-1)
    return np.array(sum(a[k::8] << (7 - k) for k in range(8)), dtype=np.uint8)


def _api_unpack(compressed: np.ndarray) -> np.ndarray:
    """semantic-kitti-api ``io_data.unpack``: byte ``b`` -> ``b >> 7 & 1, ..., b & 1``."""
    out = np.zeros(compressed.shape[0] * 8, dtype=np.uint8)
    for k in range(8):
        out[k::8] = compressed >> (7 - k) & 1
    return out


def test_scan_roundtrip_byte_exact(tmp_path: Path) -> None:
    scan = _rng().normal(size=(1000, 4)).astype(np.float32)
    p = tmp_path / "000000.bin"
    kitti.write_scan(p, scan)
    assert p.stat().st_size == 1000 * 16
    back = kitti.read_scan(p)
    assert back.dtype == np.float32 and back.shape == (1000, 4)
    assert back.tobytes() == scan.tobytes()
    # the semantic-kitti-api reader: np.fromfile(float32).reshape(-1, 4)
    np.testing.assert_array_equal(np.fromfile(p, dtype="<f4").reshape(-1, 4), scan)
    kitti.write_scan(tmp_path / "again.bin", back)
    assert (tmp_path / "again.bin").read_bytes() == p.read_bytes()


def test_label_roundtrip_and_bits(tmp_path: Path) -> None:
    sem = np.array([0, 10, 40, 252, 65535], np.uint16)
    inst = np.array([0, 1, 0, 7, 65535], np.uint16)
    p = tmp_path / "000000.label"
    kitti.write_label(p, sem, inst)
    api = np.fromfile(p, dtype="<u4")  # the semantic-kitti-api reader: lower 16 bits semantic
    np.testing.assert_array_equal(api & 0xFFFF, sem)
    np.testing.assert_array_equal(api >> 16, inst)
    assert api[3] == 7 * 65536 + 252
    raw = kitti.read_label(p, num_points=5)
    assert raw.dtype == np.uint32
    np.testing.assert_array_equal(raw, api)
    s2, i2 = kitti.split_label(raw)
    np.testing.assert_array_equal(s2, sem)
    np.testing.assert_array_equal(i2, inst)
    kitti.write_label(tmp_path / "b.label", s2, i2)
    assert (tmp_path / "b.label").read_bytes() == p.read_bytes()


def test_poses_calib_times_roundtrip(tmp_path: Path) -> None:
    rng = _rng()
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    write_poses(tmp_path / "poses.txt", poses)
    back = read_poses(tmp_path / "poses.txt")
    np.testing.assert_allclose(back, poses, atol=1e-9)
    write_poses(tmp_path / "poses2.txt", back)
    assert (tmp_path / "poses2.txt").read_bytes() == (tmp_path / "poses.txt").read_bytes()
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    tr[:3, 3] = [0.1, -0.05, -0.3]
    write_calib(tmp_path / "calib.txt", {"P0": np.eye(4)[:3], "Tr": tr})
    np.testing.assert_allclose(read_tr(tmp_path / "calib.txt"), tr, atol=1e-12)
    lidar = camera_to_lidar_poses(lidar_to_camera_poses(poses, tr), tr)
    np.testing.assert_allclose(lidar, poses, atol=1e-12)
    write_times(tmp_path / "times.txt", np.arange(5) * 0.1)
    np.testing.assert_allclose(read_times(tmp_path / "times.txt"), np.arange(5) * 0.1)


def test_poses_and_calib_follow_kitti_text_layout(tmp_path: Path) -> None:
    """poses.txt / calib.txt written by hand in the KITTI layout (3x4 row-major per line), and
    the LiDAR pose ``inv(Tr) @ P @ Tr`` of semantic-kitti-api ``parse_poses``: a camera moving
    1 m forward (camera +z) is a LiDAR moving 1 m forward (LiDAR +x)."""
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n0 -1 0 1 1 0 0 2 0 0 1 3\n")
    poses = read_poses(tmp_path / "poses.txt")
    np.testing.assert_array_equal(poses[1], [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    np.testing.assert_array_equal(poses[0], np.eye(4))
    # velodyne -> camera: x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo (KITTI's axes)
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0.1 0 0 -1 -0.05 1 0 0 -0.3\n")
    tr = read_tr(tmp_path / "calib.txt")
    np.testing.assert_array_equal(tr, [[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, -0.3], [0, 0, 0, 1]])
    forward_cam = np.eye(4)
    forward_cam[2, 3] = 1.0
    lidar = camera_to_lidar_poses(forward_cam[None], tr)[0]
    np.testing.assert_allclose(lidar[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(lidar[:3, 3], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(lidar_to_camera_poses(lidar[None], tr)[0], forward_cam, atol=1e-12)


@pytest.mark.parametrize("volume", [V_KITTI, V_PANO])
def test_voxel_files_sizes_and_roundtrip(tmp_path: Path, volume: ssc.Volume) -> None:
    """Sizes, round-trips, and the semantic-kitti-api ``pack`` / ``unpack`` / uint16 readers."""
    rng = _rng()
    bits = rng.random(volume.shape) < 0.1
    labels = rng.integers(0, 260, volume.shape).astype(np.uint16)
    ssc.write_voxel_bits(tmp_path / "a.invalid", bits)
    ssc.write_voxel_label(tmp_path / "a.label", labels)
    assert (tmp_path / "a.invalid").stat().st_size == volume.num_voxels // 8
    assert (tmp_path / "a.label").stat().st_size == volume.num_voxels * 2
    np.testing.assert_array_equal(ssc.read_voxel_bits(tmp_path / "a.invalid", volume), bits)
    np.testing.assert_array_equal(ssc.read_voxel_label(tmp_path / "a.label", volume), labels)
    raw = np.fromfile(tmp_path / "a.invalid", dtype=np.uint8)
    np.testing.assert_array_equal(raw, _api_pack(bits))
    np.testing.assert_array_equal(_api_unpack(raw).reshape(volume.shape), bits)
    np.testing.assert_array_equal(np.fromfile(tmp_path / "a.label", dtype="<u2").reshape(volume.shape), labels)
    other = rng.integers(0, 256, volume.num_voxels // 8).astype(np.uint8)  # bytes the API wrote
    other.tofile(tmp_path / "b.invalid")
    np.testing.assert_array_equal(ssc.read_voxel_bits(tmp_path / "b.invalid", volume),
                                  _api_unpack(other).reshape(volume.shape).astype(bool))


def test_voxel_bit_order_msb_first_z_fastest(tmp_path: Path) -> None:
    assert V_KITTI.num_voxels // 8 == 256 * 256 * 32 // 8 == 262144
    g = np.zeros(V_KITTI.shape, bool)
    g[0, 0, 0] = True
    ssc.write_voxel_bits(tmp_path / "a.bin", g)
    data = np.frombuffer((tmp_path / "a.bin").read_bytes(), np.uint8)
    assert data[0] == 0b1000_0000 and data[1:].sum() == 0
    g[:] = False
    g[0, 0, 1] = True  # z fastest: the next bit of byte 0
    ssc.write_voxel_bits(tmp_path / "b.bin", g)
    assert np.frombuffer((tmp_path / "b.bin").read_bytes(), np.uint8)[0] == 0b0100_0000
    g[:] = False
    g[0, 1, 0] = True  # y next: 32 voxels later = byte 4
    ssc.write_voxel_bits(tmp_path / "c.bin", g)
    assert np.frombuffer((tmp_path / "c.bin").read_bytes(), np.uint8)[4] == 0b1000_0000
    # identical to the semantic-kitti-api unpack (>> 7 & 1 first)
    packed = np.array([0b1010_0001], np.uint8)
    np.testing.assert_array_equal(ssc.unpack_bits(packed, (8,)).astype(int), [1, 0, 1, 0, 0, 0, 0, 1])


@pytest.mark.parametrize("label_type", ["ushort", "uint"])
def test_ply_roundtrip(tmp_path: Path, label_type: str) -> None:
    rng = _rng()
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (100, 3)).astype(np.uint8)
    labs = rng.integers(0, 20, 100)
    p = tmp_path / "a.ply"
    ply.write_ply(p, pts, cols, labs, label_type=label_type)
    d = ply.read_ply(p)
    assert d["points"].tobytes() == pts.tobytes()
    np.testing.assert_array_equal(d["colors"], cols)
    np.testing.assert_array_equal(d["label"], labs)
    assert d["label"].dtype == (np.uint16 if label_type == "ushort" else np.uint32)
    # the PLY spec: an ASCII header, then packed little-endian vertex records
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"property {label_type} label\nend_header\n").encode()
    data = p.read_bytes()
    assert data.startswith(header)
    lab_dtype = "<u2" if label_type == "ushort" else "<u4"
    rec = np.frombuffer(data[len(header):], dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3), ("label", lab_dtype)])
    assert rec.shape == (100,)
    np.testing.assert_array_equal(rec["xyz"], pts)
    np.testing.assert_array_equal(rec["rgb"], cols)
    np.testing.assert_array_equal(rec["label"], labs)
    ply.write_ply(tmp_path / "b.ply", d["points"], d["colors"], d["label"], label_type)
    assert (tmp_path / "b.ply").read_bytes() == p.read_bytes()
    ply.write_ply(tmp_path / "c.ply", pts)  # points only
    assert ply.read_ply(tmp_path / "c.ply")["points"].shape == (100, 3)


def test_npz_roundtrip(tmp_path: Path) -> None:
    pts = _rng().normal(size=(10, 3)).astype(np.float32)
    npz.write_npz(tmp_path / "a.npz", points=pts, labels=np.arange(10, dtype=np.uint8))
    d = npz.read_npz(tmp_path / "a.npz", required=("points", "labels"))
    assert d["points"].tobytes() == pts.tobytes()
    with np.load(tmp_path / "a.npz") as z:  # numpy's own reader
        assert sorted(z.files) == ["labels", "points"] and z["points"].tobytes() == pts.tobytes()
    npz.write_npz(tmp_path / "b.npz", **d)
    assert (tmp_path / "b.npz").read_bytes() == (tmp_path / "a.npz").read_bytes()


def test_volumes_match_design() -> None:
    assert V_KITTI.origin == (0.0, -25.6, -2.0) and V_KITTI.shape == (256, 256, 32)
    assert V_PANO.origin == (-51.2, -25.6, -2.0) and V_PANO.shape == (512, 256, 32)
    np.testing.assert_allclose(V_KITTI.upper, (51.2, 25.6, 4.4))
    np.testing.assert_allclose(V_PANO.upper, (51.2, 25.6, 4.4))
    assert ssc.Volume.from_dict(V_PANO.to_dict()) == V_PANO
    ijk, inside = V_KITTI.voxel_indices(np.array([[0.1, -25.5, -1.9], [-0.1, 0, 0], [51.19, 25.59, 4.39]]))
    np.testing.assert_array_equal(ijk[0], [0, 0, 0])
    np.testing.assert_array_equal(inside, [True, False, True])
    np.testing.assert_array_equal(ijk[2], [255, 255, 31])


def test_voxelize_majority_and_tie_break() -> None:
    vol = ssc.Volume("t", (0.0, 0.0, 0.0), (2, 2, 8), 1.0)
    pts = np.array([[0.5, 0.5, 0.5]] * 3 + [[1.5, 0.5, 0.5]] * 2 + [[0.5, 1.5, 0.5]] * 3 + [[9, 9, 9]])
    lab = np.array([40, 10, 10, 50, 48, 0, 0, 70, 10])
    grid, occ = ssc.voxelize_labels(pts, lab, vol)
    assert grid[0, 0, 0] == 10  # majority
    assert grid[1, 0, 0] == 48  # tie -> smallest id
    assert grid[0, 1, 0] == 70  # unlabeled (0) votes last
    assert occ.sum() == 3 and grid.sum() == 10 + 48 + 70
    perm = np.random.default_rng(1).permutation(len(pts))
    grid2, _ = ssc.voxelize_labels(pts[perm], lab[perm], vol)
    np.testing.assert_array_equal(grid, grid2)  # order-independent


PAPER_RGB = {  # the paper's \definecolor lines (docs/paper.md)
    "car": (100, 150, 245), "bicycle": (100, 230, 245), "motorcycle": (30, 60, 150),
    "truck": (80, 30, 180), "other-vehicle": (0, 0, 255), "person": (255, 30, 30),
    "bicyclist": (255, 40, 200), "motorcyclist": (150, 30, 90), "road": (255, 0, 255),
    "parking": (255, 150, 255), "sidewalk": (75, 0, 75), "other-ground": (175, 0, 75),
    "building": (255, 200, 0), "fence": (255, 120, 50), "vegetation": (0, 175, 0),
    "trunk": (135, 60, 0), "terrain": (150, 240, 80), "pole": (255, 240, 150),
    "traffic-sign": (255, 0, 0),
}


def test_class_tables() -> None:
    assert classes.NUM_CLASSES == 20 and len(classes.CLASS_NAMES) == 20
    for name, rgb in PAPER_RGB.items():
        c = classes.CLASS_NAMES.index(name)
        assert tuple(classes.colors_rgb(np.array([c]))[0]) == rgb, name
    raw = np.array([0, 1, 52, 99, 10, 60, 252, 253, 254, 255, 256, 257, 258, 259, 81, 7], np.uint16)
    np.testing.assert_array_equal(classes.learning_map(raw), [0, 0, 0, 0, 1, 9, 1, 7, 6, 8, 5, 5, 4, 5, 19, 0])
    np.testing.assert_array_equal(classes.ssc_map(raw)[:4], [0, 255, 255, 255])
    assert classes.ssc_map(np.array([7]))[0] == 255  # unknown raw id -> ignore, as the API
    np.testing.assert_array_equal(classes.learning_map(classes.to_raw(np.arange(20))), np.arange(20))
    # uint32 .label values: instance bits are dropped
    assert classes.learning_map(np.array([(5 << 16) | 10], np.uint32))[0] == 1
    assert classes.is_moving(np.array([251, 252, 259, 260])).tolist() == [False, True, True, False]
    assert len(classes.KITTI360_CLASS_NAMES) == classes.KITTI360_NUM_CLASSES == 19
    np.testing.assert_array_equal(classes.kitti360_learning_map(np.array([40, 52, 99, 31, 71])), [7, 17, 18, 0, 0])
    assert classes.kitti360_ssc_map(np.array([0, 31]))[1] == 255
    with pytest.raises(ValueError):
        classes.LEARNING_MAP_LUT[0] = 3  # read-only tables


def test_real_files_read_as_the_api_does(kitti_sample: Path) -> None:
    """The real 50-point SemanticKITTI sample: ``read_scan`` / ``split_label`` agree with the
    semantic-kitti-api readers and with the raw ids listed in the data's README."""
    d = kitti_sample / "sequences" / "00"
    scan = kitti.read_scan(d / "velodyne" / "000000.bin")
    np.testing.assert_array_equal(scan, np.fromfile(d / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4))
    assert 0.0 <= scan[:, 3].min() and scan[:, 3].max() <= 1.0  # column 3 is the remission
    raw = np.fromfile(d / "labels" / "000000.label", dtype=np.uint32)
    sem, inst = kitti.split_label(kitti.read_label(d / "labels" / "000000.label", len(scan)))
    np.testing.assert_array_equal(sem, raw & 0xFFFF)
    np.testing.assert_array_equal(inst, raw >> 16)
    ids, counts = np.unique(sem, return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist())) == {0: 2, 50: 25, 52: 1, 70: 17, 71: 3, 80: 2}


def test_rotation_rpy_is_a_proper_rotation_and_broadcasts():
    from diffssc_runtime.io.poses import rotation_rpy

    r = rotation_rpy(np.array([0.1, -0.2]), 0.05, np.array([0.0, 1.0]))  # [2, 3, 3]
    assert r.shape == (2, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    a = 0.3
    np.testing.assert_allclose(rotation_rpy(0.0, 0.0, a), [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_rpy(a, 0.0, 0.0) @ [0, 1, 0], [0, np.cos(a), np.sin(a)])  # roll about x
