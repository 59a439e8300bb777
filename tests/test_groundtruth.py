"""Ground truth by aggregation: layout, sizes, V_kitti = front half of V_pano, no smearing of
moving objects, observed-free vs invalid voxels, V_sphere points, the `diffssc data gt` CLI."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from diffssc.cli import main as cli_main
from diffssc_commands.data import synth_main
from diffssc_runtime.io import classes, kitti, npz, ssc
from diffssc_runtime.io.ssc import V_KITTI, V_PANO


@pytest.fixture(scope="module")
def gt_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("gt")
    args = argparse.Namespace(out=str(root), sequences=1, frames=10, seed=7, first_sequence=0,
                              beams=64, azimuth_steps=1000, no_gt=True, world=None)
    assert synth_main(args) == 0
    assert not (root / "sequences" / "00" / "voxels").exists()
    assert cli_main(["data", "gt", "--root", str(root), "--sequence", "00", "--every", "5"]) == 0
    return root


@pytest.mark.slow
def test_layout_and_sizes(gt_root: Path) -> None:
    seq = gt_root / "sequences" / "00"
    for vdir, vol in (("voxels", V_KITTI), ("voxels_pano", V_PANO)):
        names = sorted(p.name for p in (seq / vdir).iterdir())
        assert names == [f"{f}.{e}" for f in ("000000", "000005") for e in ("bin", "invalid", "label")]
        assert (seq / vdir / "000000.label").stat().st_size == vol.num_voxels * 2
        assert (seq / vdir / "000000.invalid").stat().st_size == vol.num_voxels // 8
    assert sorted(p.name for p in (seq / "gt_points").iterdir()) == ["000000.npz", "000005.npz"]
    assert (seq / "gt_config.json").is_file()


def test_kitti_is_front_half_of_pano(gt_root: Path) -> None:
    seq = gt_root / "sequences" / "00"
    for ext, reader in (("label", ssc.read_voxel_label), ("invalid", ssc.read_voxel_bits)):
        k = reader(seq / "voxels" / f"000005.{ext}", V_KITTI)
        p = reader(seq / "voxels_pano" / f"000005.{ext}", V_PANO)
        np.testing.assert_array_equal(k, p[256:])


def test_moving_objects_do_not_smear(gt_root: Path) -> None:
    sinfo = kitti.load_sequence(gt_root, "00")
    for f in ("000000", "000005"):
        lab = ssc.read_voxel_label(sinfo.path / "voxels_pano" / f"{f}.label", V_PANO)
        scan = sinfo.read_scan(f)
        sem, _ = sinfo.read_labels(f, len(scan))
        own = scan[classes.is_moving(sem), :3]
        assert len(own) > 50  # the car driving ahead is in view
        _, own_occ = ssc.voxelize_labels(own, np.ones(len(own)), V_PANO, None)
        gt_moving = classes.is_moving(lab)
        assert gt_moving.sum() > 10
        assert np.all(own_occ[gt_moving])  # moving labels only where this frame saw them


def test_free_space_and_invalid(gt_root: Path) -> None:
    seq = gt_root / "sequences" / "00"
    lab = ssc.read_voxel_label(seq / "voxels" / "000000.label", V_KITTI)
    inv = ssc.read_voxel_bits(seq / "voxels" / "000000.invalid", V_KITTI)
    assert not inv[lab > 0].any()  # labelled voxels are always scored
    assert 0.05 < inv.mean() < 0.99
    # the air 5-10 m ahead of the sensor, 0.5-1.5 m above the road, was observed free
    x = slice(int(5 / 0.2), int(10 / 0.2))
    z = slice(int((1.73 - 1.73 + 2.0 - 1.0) / 0.2), int((2.0 - 0.2) / 0.2))
    air = (lab[x, 120:136, z] == 0)
    assert air.mean() > 0.5 and (~inv[x, 120:136, z][air]).mean() > 0.95
    # under the road (z index 0 = 2 m below the sensor) nothing can be observed
    assert inv[x, 120:136, 0].all()


def test_sphere_points(gt_root: Path) -> None:
    d = npz.read_npz(gt_root / "sequences" / "00" / "gt_points" / "000000.npz",
                         required=("points", "labels", "raw_labels"))
    pts = d["points"]
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) > 10000
    assert np.linalg.norm(pts, axis=1).max() <= 60.0 + 1e-4
    np.testing.assert_array_equal(d["labels"], classes.learning_map(d["raw_labels"]))


@pytest.mark.slow
def test_volume_option(tmp_path: Path, gt_root: Path) -> None:
    import shutil

    src = gt_root / "sequences" / "00"
    dst = tmp_path / "sequences" / "00"
    dst.mkdir(parents=True)
    for name in ("velodyne", "labels"):
        shutil.copytree(src / name, dst / name)
    for name in ("calib.txt", "poses.txt", "times.txt"):
        shutil.copy(src / name, dst / name)
    assert cli_main(["data", "gt", "--root", str(tmp_path), "--sequence", "0", "--volume", "kitti",
                     "--every", "3"]) == 0
    assert sorted(p.stem for p in (dst / "voxels").glob("*.label")) == ["000000", "000003", "000006", "000009"]
    assert not (dst / "voxels_pano").exists()
