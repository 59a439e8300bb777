"""SSC metrics on hand-built grids with known IoU / mIoU, ignored voxels, absent classes; Chamfer."""

from __future__ import annotations

import numpy as np
import pytest

from diffssc_runtime.io import ssc
from diffssc_runtime.io.ssc import Volume
from diffssc_runtime.scoring import metrics


def test_known_iou_miou() -> None:
    # 10 voxels: target  [0 0 1 1 1 9 9 0 0 0], pred [0 1 1 1 0 9 13 0 0 0]
    target = np.array([0, 0, 1, 1, 1, 9, 9, 0, 0, 0])
    pred = np.array([0, 1, 1, 1, 0, 9, 13, 0, 0, 0])
    conf = metrics.confusion_matrix(pred, target)
    assert conf.sum() == 10 and conf[1, 0] == 1 and conf[0, 1] == 1 and conf[13, 9] == 1
    s = metrics.ssc_scores(conf)
    # occupancy: tp = pred occ & gt occ = 4 (idx 2,3,5,6); fp = 1 (idx 1); fn = 1 (idx 4)
    assert s.iou == pytest.approx(4 / 6)
    assert s.precision == pytest.approx(4 / 5)
    assert s.recall == pytest.approx(4 / 5)
    # car: tp 2, fp 1, fn 1 -> 0.5; road: tp 1, fn 1 -> 0.5; building: fp 1 -> 0
    assert s.per_class_iou[1] == pytest.approx(0.5)
    assert s.per_class_iou[9] == pytest.approx(0.5)
    assert s.per_class_iou[13] == pytest.approx(0.0)
    # absent classes count as 0 in the mean over 19 classes (semantic-kitti-api behaviour)
    assert s.miou == pytest.approx((0.5 + 0.5) / 19)
    assert s.per_class()["car"] == pytest.approx(0.5)
    assert len(s.per_class()) == 19


def test_ignored_voxels_invalid_and_255() -> None:
    target = np.array([1, 1, 255, 255, 0, 1])
    pred = np.array([1, 1, 1, 0, 1, 0])
    invalid = np.array([0, 0, 0, 0, 0, 1], bool)  # the last one (a miss) is not scored
    conf = metrics.confusion_matrix(pred, target, invalid)
    assert conf.sum() == 3  # two 255 + one invalid dropped
    s = metrics.ssc_scores(conf)
    assert s.iou == pytest.approx(2 / 3)  # one false positive on an empty voxel
    assert s.recall == pytest.approx(1.0)
    assert s.per_class_iou[1] == pytest.approx(2 / 3)


def test_prediction_255_counts_as_empty_and_grid_shapes() -> None:
    target = np.zeros((4, 4, 8), np.uint8)
    target[0, 0, 0] = 1
    pred = np.full_like(target, 255)
    conf = metrics.confusion_matrix(pred, target)
    assert conf[0, 0] == target.size - 1 and conf[0, 1] == 1
    s = metrics.ssc_scores(conf)
    assert s.iou == 0.0 and s.precision == 0.0 and s.recall == 0.0
    assert metrics.ssc_scores(metrics.confusion_matrix(target * 0, target * 0)).iou == 0.0  # 0/0 -> 0


def test_perfect_prediction() -> None:
    rng = np.random.default_rng(0)
    target = rng.integers(0, 20, (16, 16, 8))
    s = metrics.ssc_scores(metrics.confusion_matrix(target, target))
    assert s.iou == pytest.approx(1.0) and s.miou == pytest.approx(1.0)


def test_voxelize_prediction() -> None:
    vol = Volume("t", (0.0, 0.0, 0.0), (2, 2, 2), 1.0)
    pts = np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [0.7, 0.5, 0.5], [1.5, 1.5, 1.5], [5, 5, 5]])
    grid = ssc.voxelize_prediction(pts, np.array([9, 9, 1, 0, 3]), vol)
    assert grid[0, 0, 0] == 9 and grid[1, 1, 1] == 0 and grid.sum() == 9
    with pytest.raises(ValueError):
        ssc.voxelize_prediction(pts, np.array([9, 9, 1, 0, 20]), vol)


def test_chamfer_exact_against_brute_force() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(700, 3)) * 4
    b = rng.normal(size=(500, 3)) * 4
    b[:20] += 40  # far outliers exercise the growing cells
    d_ab = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1))
    np.testing.assert_allclose(metrics.nearest_distances(a, b), d_ab.min(1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(metrics.nearest_distances(b, a), d_ab.min(0), rtol=0, atol=1e-12)
    cd = metrics.chamfer_distance(a, b)
    assert cd == pytest.approx(0.5 * (d_ab.min(1).mean() + d_ab.min(0).mean()))
    assert metrics.chamfer_distance(a, a) == 0.0
    shifted = metrics.chamfer_distance(np.zeros((1, 3)), np.array([[0.0, 3.0, 4.0]]))
    assert shifted == pytest.approx(5.0)


def _write_gt(root, labels_raw, invalid, points=None):
    from diffssc_runtime.io import npz, ssc

    vdir = root / "sequences" / "08" / "voxels"
    ssc.write_voxel_label(vdir / "000000.label", labels_raw)
    ssc.write_voxel_bits(vdir / "000000.invalid", invalid)
    if points is not None:
        npz.write_npz(root / "sequences" / "08" / "gt_points" / "000000.npz", points=points,
                          labels=np.zeros(len(points), np.uint8))


def test_evaluate_cli_json_voxels_and_points(tmp_path, capsys) -> None:
    import json

    from diffssc.cli import main as cli_main
    from diffssc_runtime.io import classes, npz, ply, ssc
    from diffssc_runtime.io.ssc import V_KITTI

    lab = np.zeros(V_KITTI.shape, np.uint16)
    lab[10:20, 100:110, 5:8] = 10  # car
    lab[30:40, 100:110, 5:8] = 50  # building
    lab[50:52, 100:102, 5] = 52  # other-structure: ignored (255)
    inv = np.zeros(V_KITTI.shape, bool)
    inv[200:, :, :] = True
    ijk = np.argwhere(classes.ssc_map(lab) == 1)
    centers = (np.asarray(V_KITTI.origin) + (ijk + 0.5) * 0.2).astype(np.float32)
    _write_gt(tmp_path / "gt", lab, inv, points=centers)
    # 1. submission layout, raw ids: the car only -> building missed
    pred = np.where(lab == 10, 10, 0).astype(np.uint16)
    ssc.write_voxel_label(tmp_path / "sub" / "sequences" / "08" / "predictions" / "000000.label", pred)
    assert cli_main(["evaluate", "--pred", str(tmp_path / "sub"), "--gt", str(tmp_path / "gt"), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    r = json.loads(out[0])
    assert {"iou", "miou", "precision", "recall", "per_class", "chamfer", "frames"} <= r.keys()
    assert r["frames"] == 1 and r["chamfer"] is None
    assert r["iou"] == pytest.approx(50.0) and r["precision"] == pytest.approx(100.0)
    assert r["per_class"]["car"] == pytest.approx(100.0) and r["per_class"]["building"] == 0.0
    assert r["miou"] == pytest.approx(100.0 / 19)
    # 2. flat point predictions (voxel centres of the car) -> same scores + Chamfer vs gt_points
    npz.write_npz(tmp_path / "pts" / "000000.npz", points=centers, labels=np.ones(len(centers), np.uint8))
    assert cli_main(["evaluate", "--pred", str(tmp_path / "pts"), "--gt", str(tmp_path / "gt"), "--json"]) == 0
    r2 = json.loads(capsys.readouterr().out)
    assert r2["iou"] == pytest.approx(50.0) and r2["chamfer"] == pytest.approx(0.0)
    # 3. PLY predictions under sequences/SS/ and the human-readable table
    ply.write_ply(tmp_path / "ply" / "sequences" / "08" / "000000.ply", centers, labels=np.ones(len(centers)))
    assert cli_main(["evaluate", "--pred", str(tmp_path / "ply"), "--gt", str(tmp_path / "gt")]) == 0
    table = capsys.readouterr().out
    assert "car" in table and "100.00" in table and "mIoU" in table


def test_segmentation_scores_by_hand() -> None:
    """Unlabeled points are left out; mIoU averages the classes present in the target."""
    target = np.array([0, 1, 1, 2, 2, 2, 0])
    pred = np.array([5, 1, 2, 2, 2, 1, 1])
    s = metrics.segmentation_scores(pred, target, num_classes=6)
    # class 1: tp 1, fp 1 (pred 1 on a 2), fn 1 -> 1/3; class 2: tp 2, fp 1, fn 1 -> 2/4
    assert s["miou"] == pytest.approx((1 / 3 + 2 / 4) / 2)
    assert s["accuracy"] == pytest.approx(3 / 5)
    assert metrics.segmentation_scores(np.zeros(3, int), np.zeros(3, int), 6) == {"miou": 0.0, "accuracy": 0.0}

