"""Bad input: each case gives an InputError naming the file, leaves no partial output, and the CLI
exits with code 2."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from diffssc.cli import main as cli_main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import kitti, ply, ssc
from diffssc_runtime.synth.lidar import LidarConfig
from diffssc_runtime.synth.sequence import SynthConfig, write_sequence


@pytest.fixture()
def tiny_root(tmp_path: Path) -> Path:
    write_sequence(tmp_path, "00", SynthConfig(seed=1, frames=3, lidar=LidarConfig(azimuth_steps=300, beams=16)))
    return tmp_path


def _gt(root: Path, *extra: str) -> int:
    return cli_main(["data", "gt", "--root", str(root), "--sequence", "00", *extra])


def _no_outputs(root: Path) -> None:
    seq = root / "sequences" / "00"
    for d in ("voxels", "voxels_pano", "gt_points"):
        assert not (seq / d).exists() or not any((seq / d).iterdir()), d
    assert not list(seq.rglob("*.tmp"))


def test_bin_size_not_multiple_of_16(tmp_path: Path, tiny_root: Path, capsys: pytest.CaptureFixture) -> None:
    p = tmp_path / "bad.bin"
    p.write_bytes(b"\0" * 20)
    with pytest.raises(InputError, match=r"bad\.bin.*multiple of 16"):
        kitti.read_scan(p)
    scan = tiny_root / "sequences" / "00" / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-4])
    assert _gt(tiny_root) == 2
    assert "000001.bin" in capsys.readouterr().err
    _no_outputs(tiny_root)


def test_label_point_count_mismatch(tiny_root: Path, capsys: pytest.CaptureFixture) -> None:
    lab = tiny_root / "sequences" / "00" / "labels" / "000002.label"
    lab.write_bytes(lab.read_bytes()[:-8])
    with pytest.raises(InputError, match=r"000002\.label.*labels but the scan has"):
        kitti.read_label(lab, num_points=len(kitti.read_scan(lab.parent.parent / "velodyne" / "000002.bin")))
    assert _gt(tiny_root) == 2
    assert "000002.label" in capsys.readouterr().err
    _no_outputs(tiny_root)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_inf_coordinates(tmp_path: Path, bad: float) -> None:
    scan = np.zeros((10, 4), np.float32)
    scan[[2, 5], 1] = bad
    p = tmp_path / "000000.bin"
    p.write_bytes(scan.tobytes())
    with pytest.raises(InputError, match=r"000000\.bin: 2 of 10 points have NaN/Inf"):
        kitti.read_scan(p)
    with pytest.raises(InputError, match="NaN/Inf"):
        kitti.write_scan(tmp_path / "out.bin", scan)
    assert not (tmp_path / "out.bin").exists()


def test_poses_scan_count_mismatch(tiny_root: Path, capsys: pytest.CaptureFixture) -> None:
    poses = tiny_root / "sequences" / "00" / "poses.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:2]))
    with pytest.raises(InputError, match=r"poses\.txt: 2 poses but 3 scans"):
        kitti.load_sequence(tiny_root, "00")
    assert _gt(tiny_root) == 2
    assert "poses.txt" in capsys.readouterr().err
    _no_outputs(tiny_root)


def test_wrong_voxel_file_size(tmp_path: Path) -> None:
    p = tmp_path / "000000.label"
    p.write_bytes(b"\0" * (256 * 256 * 32 * 2 - 2))
    with pytest.raises(InputError, match=r"000000\.label.*must have 4194304 bytes"):
        ssc.read_voxel_label(p, ssc.V_KITTI)
    q = tmp_path / "000000.invalid"
    q.write_bytes(b"\0" * (256 * 256 * 32 // 8))
    with pytest.raises(InputError, match=r"000000\.invalid.*'pano'"):
        ssc.read_voxel_bits(q, ssc.V_PANO)  # a V_kitti file read as V_pano


def test_wrong_voxel_size_in_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    gt = tmp_path / "gt" / "sequences" / "08" / "voxels"
    ssc.write_voxel_label(gt / "000000.label", np.zeros(ssc.V_KITTI.shape, np.uint16))
    ssc.write_voxel_bits(gt / "000000.invalid", np.zeros(ssc.V_KITTI.shape, bool))
    pred = tmp_path / "pred" / "sequences" / "08" / "predictions"
    pred.mkdir(parents=True)
    (pred / "000000.label").write_bytes(b"\0" * 100)
    assert cli_main(["evaluate", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]) == 2
    assert "predictions/000000.label" in capsys.readouterr().err


def test_missing_sequence_folder(tiny_root: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(InputError, match=r"sequence folder missing: .*sequences/05"):
        kitti.load_sequence(tiny_root, "05")
    assert cli_main(["data", "gt", "--root", str(tiny_root), "--sequence", "05"]) == 2
    err = capsys.readouterr().err
    assert "sequences/05" in err and "found sequences ['00']" in err


def test_evaluate_bad_dirs_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["evaluate", "--pred", str(tmp_path), "--gt", str(tmp_path / "nope"), "--json"]) == 2
    assert "no sequences/ folder" in capsys.readouterr().err


def test_synth_bad_arguments_exit_2(tmp_path: Path) -> None:
    assert cli_main(["data", "synth", "--out", str(tmp_path), "--frames", "0"]) == 2
    assert not (tmp_path / "sequences").exists()


def test_failed_write_leaves_no_partial_file(tmp_path: Path) -> None:
    """An error while a file is being written leaves neither the file nor a temp file."""
    from diffssc_runtime.io.files import atomic_path

    target = tmp_path / "x.bin"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("boom")
    assert not target.exists() and not list(tmp_path.glob(".x.bin.*"))
    with pytest.raises(InputError):  # bad PLY input: validated before anything is written
        ply.write_ply(tmp_path / "p.ply", np.full((3, 3), np.nan))
    assert not list(tmp_path.iterdir())


def test_argparse_namespace_direct(tiny_root: Path) -> None:
    from diffssc_commands.data import gt_main

    with pytest.raises(InputError, match="--every must be >= 1"):
        gt_main(argparse.Namespace(root=str(tiny_root), sequence="00", volume="both", every=0))


@pytest.mark.parametrize("bad", ["nan", "inf", "1e30"])
def test_bad_pose_values_are_refused_by_line(tiny_root: Path, capsys: pytest.CaptureFixture, bad: str) -> None:
    """A NaN / Inf / absurd translation in poses.txt: named by file and line, exit 2, no output."""
    poses = tiny_root / "sequences" / "00" / "poses.txt"
    lines = poses.read_text().splitlines()
    values = lines[1].split()
    values[3] = bad  # the x translation of the second scan
    lines[1] = " ".join(values)
    poses.write_text("\n".join(lines) + "\n")
    assert _gt(tiny_root) == 2
    assert f"{poses}:2: pose with" in capsys.readouterr().err
    _no_outputs(tiny_root)
