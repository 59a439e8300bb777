"""Synthetic data: determinism, class coverage, GT containment and true occlusion."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from diffssc_commands.data import synth_main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import classes, kitti, ssc
from diffssc_runtime.io.poses import lidar_to_camera_poses, write_calib, write_poses
from diffssc_runtime.scoring.groundtruth import GroundTruthConfig, build_ground_truth
from diffssc_runtime.synth import SPLIT_SEEDS
from diffssc_runtime.synth.lidar import LidarConfig, raycast, simulate_scan
from diffssc_runtime.synth.scene import RAW, SYNTH_CLASSES, SceneBuilder
from diffssc_runtime.synth.sequence import SynthConfig, build_sequence, synthetic_tr, write_sequence
from diffssc_runtime.synth.street import SceneConfig


def _args(out: Path, **kw: object) -> argparse.Namespace:
    d = dict(out=str(out), sequences=1, frames=20, seed=0, first_sequence=0, beams=64,
             azimuth_steps=1000, no_gt=False, world=None)
    d.update(kw)
    return argparse.Namespace(**d)


@pytest.fixture(scope="module")
def small_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    assert synth_main(_args(root)) == 0
    return root


@pytest.mark.slow
def test_layout_and_classes_short_sequence(small_root: Path) -> None:
    seq = kitti.load_sequence(small_root, "00")
    assert len(seq.frames) == 20 and seq.poses.shape == (20, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    assert seq.poses[-1, 0, 3] > 10  # drives forward along x
    assert abs(seq.poses[-1, 2, 3]) < 0.3  # flat road (+- the small roll/pitch wobble)
    seen: set[int] = set()
    for f in seq.frames:
        scan = seq.read_scan(f)
        sem, inst = seq.read_labels(f, len(scan))
        seen |= set(np.unique(classes.learning_map(sem)).tolist())
        assert 0 not in set(sem.tolist())  # every return is labelled
        assert inst[classes.learning_map(sem) == classes.CLASS_NAMES.index("car")].min() > 0
    names = {classes.CLASS_NAMES[c] for c in seen}
    missing = [c for c in SYNTH_CLASSES if c not in names]
    assert missing == [], missing  # the generator puts every class within the first 45 m
    cfg = SynthConfig.from_dict(__import__("json").loads((seq.path / "synth_config.json").read_text()))
    assert cfg.seed == 0 and cfg.lidar.azimuth_steps == 1000


def test_same_seed_identical_bytes(tmp_path: Path) -> None:
    cfg = SynthConfig(seed=3, frames=3, lidar=LidarConfig(azimuth_steps=400))
    a = write_sequence(tmp_path / "a", "00", cfg)
    b = write_sequence(tmp_path / "b", "00", cfg)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 3 * 2 + 4
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    c = write_sequence(tmp_path / "c", "00", SynthConfig(seed=4, frames=3, lidar=LidarConfig(azimuth_steps=400)))
    assert (c / "velodyne" / "000000.bin").read_bytes() != (a / "velodyne" / "000000.bin").read_bytes()


def test_scenes_vary_by_seed() -> None:
    s0 = build_sequence(SynthConfig(seed=0, frames=10))[0]
    s1 = build_sequence(SynthConfig(seed=1, frames=10))[0]
    assert len(s0.box_lo) != len(s1.box_lo) or not np.allclose(s0.box_lo, s1.box_lo)


def test_config_roundtrip() -> None:
    cfg = SynthConfig(seed=5, frames=7, lidar=LidarConfig(beams=32), scene=SceneConfig(moving_cars=1))
    assert SynthConfig.from_dict(cfg.to_dict()) == cfg
    g = GroundTruthConfig(every=3, volumes=("pano",))
    assert GroundTruthConfig.from_dict(g.to_dict()) == g
    assert GroundTruthConfig.from_dict({"volumes": ["kitti"]}).volumes == ("kitti",)
    assert SPLIT_SEEDS["val"] == {"08": 100} and SPLIT_SEEDS["test"] == {"11": 200}


@pytest.mark.parametrize("cls, data, match", [
    (GroundTruthConfig, {"evry": 5}, r"unknown GroundTruthConfig keys \['evry'\]; known keys: \[.*'every'"),
    (SynthConfig, {"frame": 3}, r"unknown SynthConfig keys \['frame'\]; known keys: \[.*'frames'"),
    (SynthConfig, {"lidar": {"beam": 3}}, r"SynthConfig.lidar: unknown LidarConfig keys \['beam'\]"),
    (SynthConfig, {"frames": "7"}, r"SynthConfig.frames: expected int, got '7'"),
    (GroundTruthConfig, {"volumes": ["kiti"]}, "kiti"),
    (GroundTruthConfig, {"every": 0}, "--every must be >= 1"),
    (GroundTruthConfig, {"write_points": 1}, "expected bool"),
])
def test_config_refuses_bad_keys(cls: type, data: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        cls.from_dict(data)


def test_gt_contains_input_scan_voxels(small_root: Path) -> None:
    vdir = small_root / "sequences" / "00" / "voxels_pano"
    for f in ("000000", "000005", "000015"):
        occ = ssc.read_voxel_bits(vdir / f"{f}.bin", ssc.V_PANO)
        lab = ssc.read_voxel_label(vdir / f"{f}.label", ssc.V_PANO)
        inv = ssc.read_voxel_bits(vdir / f"{f}.invalid", ssc.V_PANO)
        assert occ.sum() > 1000
        assert np.all(lab[occ] > 0)  # every input voxel is occupied in the aggregated GT
        assert not inv[occ].any()
        assert (lab > 0).sum() > 2 * occ.sum()  # aggregation completes the scene


def test_sensor_model_and_ray_hits() -> None:
    cfg = LidarConfig(azimuth_steps=360, beams=16)
    b = SceneBuilder()
    b.box((5.0, -1.0, 0.0), (6.0, 1.0, 3.0), RAW["building"])
    scene = b.build()
    pose = np.eye(4)
    pose[2, 3] = 1.73
    hits = raycast(scene, pose, cfg)
    el, az = cfg.elevations(), cfg.azimuths()
    assert el[0] == pytest.approx(np.deg2rad(2.0)) and el[-1] == pytest.approx(np.deg2rad(-24.8))
    fwd = np.argmin(np.abs(az))  # the ray straight ahead on the horizontal-most beam
    beam = int(np.argmin(np.abs(el)))
    r = hits.range[beam * cfg.azimuth_steps + fwd]
    assert r == pytest.approx(5.0 / (np.cos(el[beam]) * np.cos(az[fwd])), rel=1e-9)
    assert hits.raw[beam * cfg.azimuth_steps + fwd] == RAW["building"]
    scan, lab = simulate_scan(scene, pose, cfg, np.random.default_rng(0))
    assert np.all(np.linalg.norm(scan[:, :3], axis=1) <= cfg.max_range + 0.2)
    assert set(np.unique(lab & 0xFFFF).tolist()) == {RAW["building"], RAW["terrain"]}


def _occlusion_scene():
    b = SceneBuilder(ground_default=RAW["road"])
    b.box((6.0, -1.0, 0.0), (10.0, 1.0, 1.5), RAW["car"], inst=1)
    b.box((20.0, -15.0, 0.0), (20.4, 15.0, 4.0), RAW["building"])
    return b.build()


@pytest.mark.slow
def test_occlusion_is_real_and_gt_fills_shadow(tmp_path: Path) -> None:
    scene = _occlusion_scene()
    cfg = LidarConfig(azimuth_steps=1500, range_noise=0.0)
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, 2, 3] = 1.73
    poses[1, :2, 3] = (12.0, 6.0)  # frame 1 sees the wall behind the car from the side
    seq = tmp_path / "sequences" / "00"
    for i in range(2):
        scan, lab = simulate_scan(scene, poses[i], cfg, np.random.default_rng(i))
        kitti.write_scan(seq / "velodyne" / f"{i:06d}.bin", scan)
        kitti.write_label(seq / "labels" / f"{i:06d}.label", lab)
    tr = synthetic_tr()
    write_calib(seq / "calib.txt", {"Tr": tr})
    write_poses(seq / "poses.txt", lidar_to_camera_poses(poses, tr))
    # frame 0: no wall point in the car's shadow (|y| < 2, wall height < 1.5 m)
    scan0 = kitti.read_scan(seq / "velodyne" / "000000.bin")
    sem0 = kitti.split_label(kitti.read_label(seq / "labels" / "000000.label"))[0]
    wall = scan0[sem0 == RAW["building"]]
    world_z = wall[:, 2] + 1.73
    assert len(wall) > 100
    assert not np.any((np.abs(wall[:, 1]) < 2.0) & (world_z < 1.2))
    assert np.any((np.abs(wall[:, 1]) > 4.0) & (world_z < 1.2))  # but visible beside the shadow
    # the aggregated GT of frame 0 holds the wall inside the shadow, seen from frame 1
    build_ground_truth(tmp_path, "00", GroundTruthConfig(every=1, volumes=("pano",), ray_stride=2))
    lab = ssc.read_voxel_label(seq / "voxels_pano" / "000000.label", ssc.V_PANO)
    occ = ssc.read_voxel_bits(seq / "voxels_pano" / "000000.bin", ssc.V_PANO)
    ix = int((20.1 - ssc.V_PANO.origin[0]) / 0.2)
    iy = slice(int((-1.0 + 25.6) / 0.2), int((1.0 + 25.6) / 0.2))
    iz = slice(int((0.3 - 1.73 + 2.0) / 0.2), int((1.0 - 1.73 + 2.0) / 0.2))
    shadow = lab[ix - 1:ix + 2, iy, iz]
    assert not occ[ix - 1:ix + 2, iy, iz].any()  # absent from the frame's own scan ...
    assert (shadow == RAW["building"]).sum() >= 10  # ... but present in the ground truth


@pytest.mark.slow
def test_all_classes_in_100_frames(tmp_path: Path) -> None:
    assert synth_main(_args(tmp_path, frames=100, azimuth_steps=2000, no_gt=True)) == 0
    seq = kitti.load_sequence(tmp_path, "00")
    seen: set[int] = set()
    for f in seq.frames:
        scan = seq.read_scan(f)
        seen |= set(np.unique(classes.learning_map(seq.read_labels(f, len(scan))[0])).tolist())
    names = {classes.CLASS_NAMES[c] for c in seen}
    assert [c for c in SYNTH_CLASSES if c not in names] == []
