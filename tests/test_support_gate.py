"""Per-class support gate: the mask, its config and file, the sparse calibration scorer (equal to
`diffssc evaluate`'s dense path), the radius fit, the pipeline hook and the `calibrate` CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from diffssc_runtime.calibrate import RADIUS_GRID, fit_radii, frame_confusion, gate_frame, gated_scores
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.classes import CLASS_NAMES, NUM_CLASSES
from diffssc_runtime.io import ssc
from diffssc_runtime.io.ssc import Volume
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.scoring import metrics
from diffssc_runtime.support_gate import GATE_FILE, SupportGateConfig, read_gate, support_mask, write_gate

CAR, ROAD, POLE = CLASS_NAMES.index("car"), CLASS_NAMES.index("road"), CLASS_NAMES.index("pole")
SMALL = Volume("test", (0.0, 0.0, 0.0), (12, 10, 4), 0.5)


def test_mask_follows_the_class_radius() -> None:
    gate = SupportGateConfig({"car": 0.0, "road": None, "pole": 0.3})
    dist = np.array([0.0, 0.2, 5.0, 0.29, 0.31, 9.0, 1.0])
    lab = np.array([CAR, CAR, ROAD, POLE, POLE, 0, CLASS_NAMES.index("building")])
    # car only at distance 0; road unlimited; pole <= 0.3; class 0 and unlisted classes unlimited
    assert support_mask(dist, lab, gate).tolist() == [True, False, True, True, False, True, True]
    with pytest.raises(InputError, match="learning classes"):
        support_mask(np.zeros(1), np.array([20]), gate)


@pytest.mark.parametrize("radii, match", [
    ({"kar": 1.0}, "unknown classes"), ({"car": -0.1}, ">= 0"), ({"car": float("nan")}, ">= 0"),
    ({"car": True}, ">= 0"), ({"car": "1"}, ">= 0"), ([1.0], "must be an object"),
])
def test_bad_config_is_refused(radii, match: str) -> None:
    with pytest.raises(InputError, match=match):
        SupportGateConfig(radii)


def test_table_round_trip_and_file(tmp_path: Path) -> None:
    table = np.full(NUM_CLASSES, np.inf)
    table[CAR], table[POLE] = 0.0, 0.2
    gate = SupportGateConfig.from_table(table, "abc", {"frames": 3})
    assert gate.radii["car"] == 0.0 and gate.radii["road"] is None
    np.testing.assert_array_equal(gate.radius_table(), table)
    path = tmp_path / GATE_FILE
    write_gate(path, gate)
    assert read_gate(path, "abc") == gate
    with pytest.raises(InputError, match="calibrated for another export"):
        read_gate(path, "xyz")
    path.write_text("{not json")
    with pytest.raises(InputError, match=str(path)):
        read_gate(path)
    path.write_text(json.dumps({"radii": {"car": -1}}))
    with pytest.raises(InputError, match=f"{path}.*>= 0"):
        read_gate(path)
    path.write_text(json.dumps({"radii": {}, "weights_sha256": 5}))
    with pytest.raises(InputError, match=f"{path}.*weights_sha256: expected str, got 5"):
        read_gate(path, "abc")
    path.write_text(json.dumps({"radii": {}, "calibration": [1]}))
    with pytest.raises(InputError, match="calibration must be an object"):
        read_gate(path)
    with pytest.raises(InputError, match="not found"):
        read_gate(tmp_path / "none.json")


def _random_frame(rng: np.random.Generator):
    """Random observed / generated points and a target grid with ignore and invalid voxels."""
    lo, hi = -0.5, np.array(SMALL.shape) * SMALL.voxel_size + 0.5  # some points fall outside
    obs = rng.uniform(lo, hi, (rng.integers(0, 60), 3)).astype(np.float32)  # may be empty
    gen = rng.uniform(lo, hi, (rng.integers(0, 120), 3)).astype(np.float32)
    k = int(rng.choice([3, NUM_CLASSES]))  # few classes (many ties and mixed voxels) or all 20
    obs_l = rng.integers(0, k, len(obs))
    gen_l = rng.integers(0, k, len(gen))
    target = rng.integers(0, k, SMALL.shape).astype(np.uint8)
    target[rng.random(SMALL.shape) < 0.5] = 0
    target[rng.random(SMALL.shape) < 0.1] = 255
    invalid = rng.random(SMALL.shape) < 0.1
    return obs, obs_l, gen, gen_l, target, invalid


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), radius=st.lists(st.sampled_from([0.0, 0.2, 0.6, np.inf]), min_size=NUM_CLASSES,
                                                  max_size=NUM_CLASSES))
def test_sparse_confusion_equals_dense_evaluation(seed: int, radius: list[float]) -> None:
    """The calibration scorer gives exactly the confusion matrix `diffssc evaluate` computes on
    the voxelized completed scene (observed + gated generated points)."""
    obs, obs_l, gen, gen_l, target, invalid = _random_frame(np.random.default_rng(seed))
    r = np.array(radius)
    frame = gate_frame(obs, obs_l, gen, gen_l, target, invalid, SMALL)
    dist = cKDTree(obs).query(gen)[0] if len(gen) and len(obs) else np.full(len(gen), np.inf)
    keep = dist <= r[gen_l]
    pred = ssc.voxelize_prediction(np.concatenate([obs, gen[keep]]), np.concatenate([obs_l, gen_l[keep]]), SMALL)
    np.testing.assert_array_equal(frame_confusion(frame, r), metrics.confusion_matrix(pred, target, invalid))


def test_fit_keeps_true_ground_and_drops_blurred_objects() -> None:
    """Generated road points far from the scan fill true road voxels; generated car points fill
    empty voxels except right at the observed car: road gets no limit, car a small radius."""
    target = np.zeros(SMALL.shape, np.uint8)
    target[:, 0, 0] = ROAD  # a road strip along x
    target[0, 5, 1:3] = CAR  # the observed car voxel and the one above it
    c = lambda i, j, k: (np.array([i, j, k]) + 0.5) * SMALL.voxel_size  # noqa: E731 - voxel centre
    obs = np.array([c(0, 0, 0), c(0, 5, 1)], np.float32)
    gen = np.array([c(i, 0, 0) for i in range(1, 12)]  # road, 0.5 .. 5.5 m away: all true
                   + [c(0, 5, 1) + [0, 0, 0.3], c(1, 5, 1), c(2, 5, 1), c(3, 5, 1)], np.float32)  # car: 1 true, 3 empty
    gen_l = np.array([ROAD] * 11 + [CAR] * 4)
    frame = gate_frame(obs, np.array([ROAD, CAR]), gen, gen_l, target, np.zeros(SMALL.shape, bool), SMALL)
    radius = fit_radii([frame])
    assert np.isinf(radius[ROAD])
    assert radius[CAR] == 0.3  # keeps the true car point 0.3 m above the scan, not the 0.5+ m blur
    # classes the frame cannot judge are not added (ties -> the smallest radius)
    assert radius[POLE] == 0.0
    s_all, s_fit = gated_scores([frame], np.full(NUM_CLASSES, np.inf)), gated_scores([frame], radius)
    assert s_fit.per_class_iou[CAR] == pytest.approx(1.0) and s_all.per_class_iou[CAR] == pytest.approx(2 / 5)
    assert s_fit.per_class_iou[ROAD] == pytest.approx(1.0)
    with pytest.raises(InputError, match="at least one"):
        fit_radii([])


@pytest.mark.slow
def test_pipeline_applies_the_gate(tiny_model: dict[str, Path]) -> None:
    from diffssc_runtime.io.kitti import read_scan
    from diffssc_runtime.pipeline import Pipeline

    pipe = Pipeline.from_dir(tiny_model["model"], threads=1)
    assert pipe.support_gate is None  # the export has no support_gate.json
    scan = read_scan(tiny_model["data"] / "sequences" / "00" / "velodyne" / "000000.bin")
    raw = pipe.complete(scan, CompletionOptions(steps=2, merge_input=False))
    assert raw.settings["gate"] is False
    pipe.support_gate = SupportGateConfig({name: 0.15 for name in CLASS_NAMES[1:]})
    gated = pipe.complete(scan, CompletionOptions(steps=2, merge_input=False))
    dist = cKDTree(raw.input_points).query(raw.points)[0]
    keep = (dist <= 0.15) | (raw.labels == 0)  # class 0 (unlabeled) is never gated
    np.testing.assert_array_equal(gated.points, raw.points[keep])
    np.testing.assert_array_equal(gated.labels, raw.labels[keep])
    assert gated.settings["gated_points"] == int((~keep).sum()) > 0
    assert pipe.complete(scan, CompletionOptions(steps=2, merge_input=False, gate=False)).points.shape == raw.points.shape
    merged = pipe.complete(scan, CompletionOptions(steps=2))  # observed points are never gated
    np.testing.assert_array_equal(merged.points[: len(raw.input_points)], raw.input_points)


def _calibrate(model: Path, data: Path, *extra: str) -> int:
    from diffssc.cli import main

    return main(["calibrate", str(model), "--data", str(data), "--volume", "kitti", *extra])


@pytest.fixture(scope="module")
def calibrated(tiny_model: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the tiny model with a gate calibrated on sequence 00 (2 frames, 2 steps)."""
    model = tmp_path_factory.mktemp("calibrated") / "model"
    shutil.copytree(tiny_model["model"], model)
    assert _calibrate(model, tiny_model["data"], "--sequences", "00", "--steps", "2", "--threads", "1") == 0
    return model


def _copy(model: Path, tmp_path: Path) -> Path:
    out = tmp_path / "model"
    shutil.copytree(model, out)
    return out


@pytest.mark.slow
def test_calibrate_cli_writes_a_gate_the_model_loads(calibrated: Path, tiny_model: dict[str, Path]) -> None:
    from diffssc_runtime.pipeline import Pipeline

    gate = read_gate(calibrated / GATE_FILE)
    cal = gate.calibration
    assert cal["frames"] == 2 and cal["sequences"] == ["00"] and cal["volume"] == "kitti"
    grid = {None if not np.isfinite(r) else r for r in RADIUS_GRID}
    assert set(gate.radii) == set(CLASS_NAMES[1:]) and set(gate.radii.values()) <= grid
    assert set(cal["gated"]) >= {"iou", "miou", "precision", "per_class"}
    assert Pipeline.from_dir(calibrated, threads=1).support_gate == gate


@pytest.mark.slow
def test_calibration_names_its_data_by_frames_and_hash_never_by_a_path(calibrated: Path,
                                                                        tiny_model: dict[str, Path]) -> None:
    cal = read_gate(calibrated / GATE_FILE).calibration
    assert cal["frame_list"] == ["00/000000", "00/000005"] and len(cal["data_sha256"]) == 64
    assert str(tiny_model["data"]) not in (calibrated / GATE_FILE).read_text() and "data_root" not in cal


@pytest.mark.slow
def test_a_gate_of_another_export_is_refused_naming_the_file(calibrated: Path, tmp_path: Path) -> None:
    from diffssc_runtime.pipeline import Pipeline

    model = _copy(calibrated, tmp_path)
    write_gate(model / GATE_FILE, SupportGateConfig(read_gate(model / GATE_FILE).radii, "0" * 64))
    with pytest.raises(InputError, match=f"{GATE_FILE}.*another export"):
        Pipeline.from_dir(model, threads=1)


@pytest.mark.slow
def test_a_stale_gate_leaves_no_gate_runs_and_calibrate_replaces_it(calibrated: Path, tiny_model: dict[str, Path],
                                                                    tmp_path: Path) -> None:
    from diffssc.cli import main
    from diffssc_runtime.pipeline import Pipeline

    model = _copy(calibrated, tmp_path)
    gate = read_gate(model / GATE_FILE)
    write_gate(model / GATE_FILE, SupportGateConfig(gate.radii, "0" * 64))
    scan = tiny_model["data"] / "sequences" / "00" / "velodyne" / "000000.bin"
    assert main(["complete", str(scan), "--model", str(model), "--steps", "1", "--no-gate",
                 "--out", str(tmp_path / "out")]) == 0
    assert _calibrate(model, tiny_model["data"], "--sequences", "00", "--steps", "2", "--threads", "1") == 0
    assert Pipeline.from_dir(model, threads=1).support_gate.radii == gate.radii


@pytest.mark.slow
def test_calibrate_refuses_sequences_without_ground_truth_and_an_out_below_a_file(
        calibrated: Path, tiny_model: dict[str, Path], tmp_path: Path) -> None:
    assert _calibrate(calibrated, tiny_model["data"], "--sequences", "07") == 2
    (tmp_path / "a_file").write_text("")  # refused before any completion runs
    assert _calibrate(calibrated, tiny_model["data"], "--sequences", "00", "--out", str(tmp_path / "a_file" / "gate.json")) == 2


def test_no_gate_and_support_gate_exclude_each_other() -> None:
    from diffssc.cli import main

    with pytest.raises(SystemExit):
        main(["complete", "scan.bin", "--model", "m", "--no-gate", "--support-gate", "g.json", "--out", "o"])


def test_shipped_gate_belongs_to_the_shipped_export() -> None:
    """The shipped model folder's gate was calibrated for its own export, on training sequences."""
    model = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"
    manifest = json.loads((model / "manifest.json").read_text())
    gate = read_gate(model / GATE_FILE, manifest["weights_sha256"])
    assert gate.calibration["sequences"] == ["00", "01"]  # training sequences, never val 08
    assert set(gate.radii) == set(CLASS_NAMES[1:])
