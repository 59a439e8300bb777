"""The sensor's frame and intensity (``diffssc_runtime.sensor_frame``, ``io.cloud``): the
``--extrinsics`` forms and their REP 103 angle convention, ``--sensor-height``, the way back to
the input's frame, every bad value refused by its flag before any work, the intensity scale a run
chooses and says, and completions with the shipped student whose outputs sit in the frame asked
for (the SSC voxels in the model's)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import journal_records, refused, small_scan

from diffssc.cli import main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import kitti, npz, ply
from diffssc_runtime.io.cloud import NO_INTENSITY_COST, Scan, intensity_choice, parse_intensity_scale
from diffssc_runtime.sensor_frame import KITTI_SENSOR_HEIGHT, SensorFrame, model_points, parse_extrinsics

STUDENT = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu" / "students" / "s2"
#: Small completions: the student's DDIM 2 on a 6k-point scan with a 6k-point anchor (about 0.3 s).
FAST = ["--model", str(STUDENT), "--points", "3000", "--repeats", "2", "--no-png", "--threads", "2"]

#: Yaw +90 deg with exact entries: the sensor's x axis is the model's y axis (p_model = M p_input).
YAW90 = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)


def _rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), written out here (independent of the runtime's)."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


# -- the forms of --extrinsics --------------------------------------------------------------------


def test_extrinsics_as_16_12_or_6_numbers_or_a_file_give_one_matrix(tmp_path):
    x, y, z, roll, pitch, yaw = 0.5, -0.25, 0.3, 0.1, -0.2, 0.7
    want = np.eye(4)
    want[:3, :3], want[:3, 3] = _rpy(roll, pitch, yaw), (x, y, z)
    rows = ",".join(repr(v) for v in want.ravel().tolist())
    assert np.allclose(parse_extrinsics(rows), want, atol=1e-15)
    assert np.allclose(parse_extrinsics(" ".join(repr(v) for v in want[:3].ravel().tolist())), want, atol=1e-15)  # 3 x 4
    assert np.allclose(parse_extrinsics(f"{x},{y},{z},{roll},{pitch},{yaw}"), want, atol=1e-15)
    assert np.allclose(parse_extrinsics(f"[{x}, {y}, {z}, {roll}, {pitch}, {yaw}]"), want, atol=1e-15)
    f = tmp_path / "lidar_to_base.txt"
    f.write_text("# sensor -> model, row by row\n" + "\n".join(" ".join(repr(v) for v in r) for r in want.tolist()) + "\n")
    assert np.allclose(parse_extrinsics(str(f)), want, atol=1e-15)


def test_roll_pitch_yaw_follow_rep_103_applied_as_rz_ry_rx():
    def rotate(text: str, v: tuple[float, float, float]) -> np.ndarray:
        return np.round(SensorFrame.from_flags(text).to_model(np.array([v], np.float32))[0], 6)

    h = math.pi / 2
    assert rotate(f"0,0,0,0,0,{h}", (1, 0, 0)).tolist() == [0, 1, 0]  # yaw about z: x -> y
    assert rotate(f"0,0,0,0,{h},0", (1, 0, 0)).tolist() == [0, 0, -1]  # pitch about y: x -> -z
    assert rotate(f"0,0,0,{h},0,0", (0, 1, 0)).tolist() == [0, 0, 1]  # roll about x: y -> z
    # the order: roll first, then pitch, then yaw (fixed axes); Rx Ry Rz would send y to -x
    assert rotate(f"0,0,0,{h},0,{h}", (0, 1, 0)).tolist() == [0, 0, 1]
    assert rotate(f"0,0,0,{h},0,{h}", (1, 0, 0)).tolist() == [0, 1, 0]
    assert rotate(f"1,2,3,0,0,{h}", (1, 0, 0)).tolist() == [1, 3, 3]  # then the translation


def test_sensor_height_puts_the_road_at_kitti_height_of_the_synthetic_sensor():
    from diffssc_runtime.synth.lidar import LidarConfig
    from diffssc_runtime.synth.scene import EgoPath

    assert KITTI_SENSOR_HEIGHT == LidarConfig().height == EgoPath(0, 0, 1, 0, 1).height == 1.73
    road = np.array([[10.0, 2.0, -2.5, 0.4]], np.float32)  # a road point seen from 2.5 m up, remission 0.4
    frame = SensorFrame.from_flags(None, "2.5")
    got = frame.to_model(road)
    assert got.dtype == np.float32 and got.shape == (1, 4)
    assert np.allclose(got, [[10.0, 2.0, -KITTI_SENSOR_HEIGHT, 0.4]], atol=1e-6)
    assert np.allclose(frame.to_input(got[:, :3]), road[:, :3], atol=1e-6)


def test_to_input_inverts_to_model_and_the_identity_is_bit_exact():
    pts = small_scan(1)  # [N, 4]
    frame = SensorFrame.from_flags("0.3,-0.1,0.2,0.05,-0.04,2.5")
    there = frame.to_model(pts)
    assert np.array_equal(there[:, 3], pts[:, 3])  # remission rides along unchanged
    assert np.abs(frame.to_input(there[:, :3]) - pts[:, :3]).max() < 1e-4
    ident = SensorFrame.from_flags(None, None)
    assert ident.is_identity and ident.to_model(pts) is pts
    xyz = pts[:, :3]
    assert ident.to_input(xyz) is xyz
    assert SensorFrame.from_flags(None, str(KITTI_SENSOR_HEIGHT)).is_identity  # 1.73 m: no shift at all
    assert ident.settings() == {} and SensorFrame.from_flags("0,0,0,0,0,0").settings() == {}
    assert frame.settings()["output_frame"] == "input" and len(frame.settings()["extrinsics"]) == 16
    assert SensorFrame.from_flags(None, "2", "model").to_output(xyz) is xyz  # asked: left in the model's frame
    assert np.array_equal(SensorFrame.from_flags(None, "2").to_output(xyz), SensorFrame.from_flags(None, "2").to_input(xyz))


# -- bad values: refused by flag, before any work -------------------------------------------------

_REFUSED = {
    "count": (["--extrinsics", "1,2,3"], "--extrinsics", "3 numbers", "16", "x,y,z,roll,pitch,yaw"),
    "nan": (["--extrinsics", "0,0,0,0,0,nan"], "--extrinsics", "not finite"),
    "text": (["--extrinsics", "1,2,x,4,5,6"], "--extrinsics", "'x'", "no such file"),
    "missing_file": (["--extrinsics", "nowhere/extrinsics.txt"], "nowhere/extrinsics.txt", "no such file"),
    "scaled": (["--extrinsics", "2 0 0 0  0 2 0 0  0 0 2 0  0 0 0 1"], "--extrinsics", "not a rigid transform",
               "scale"),
    "bottom_row": (["--extrinsics", "1 0 0 0  0 1 0 0  0 0 1 0  0.1 0 0 1"], "--extrinsics", "bottom row",
                   "0 0 0 1"),
    "degrees": (["--extrinsics", "0,0,0,0,0,90"], "--extrinsics", "radians", "1.5708"),
    "far": (["--extrinsics", "120,0,0,0,0,0"], "--extrinsics", "120.0 m", "not a mounting"),
    "height_negative": (["--sensor-height", "-1.8"], "--sensor-height", "-1.8", "metres above the road"),
    "height_nan": (["--sensor-height", "nan"], "--sensor-height", "'nan'"),
    "height_text": (["--sensor-height", "tall"], "--sensor-height", "'tall'"),
    "height_mast": (["--sensor-height", "40"], "--sensor-height", "40", "10"),
    "both": (["--extrinsics", "0,0,0.2,0,0,0", "--sensor-height", "1.9"], "--sensor-height", "--extrinsics",
             "z = H - 1.73"),
    "scale_zero": (["--intensity-scale", "0"], "--intensity-scale", "auto", "> 0"),
    "scale_negative": (["--intensity-scale", "-0.5"], "--intensity-scale", "> 0"),
    "scale_inf": (["--intensity-scale", "inf"], "--intensity-scale", "finite"),
    "scale_text": (["--intensity-scale", "velodyne"], "--intensity-scale", "'velodyne'", "auto"),
}


@pytest.mark.parametrize("case", sorted(_REFUSED))
def test_bad_frame_and_intensity_flags_are_refused_by_name_before_any_work(case, tmp_path, capsys):
    flags, *needles = _REFUSED[case]
    scan = tmp_path / "000000.bin"
    kitti.write_scan(scan, small_scan(0))
    # a model folder that does not exist: the flag is refused before the model is looked at
    refused(["complete", str(scan), "--model", str(tmp_path / "no_model"), "--out", str(tmp_path / "out"), *flags],
            capsys, *needles)
    assert not (tmp_path / "out").exists()


def test_a_left_handed_sensor_frame_is_mirrored_with_a_warning():
    with pytest.warns(UserWarning, match=r"a reflection .*left-handed"):
        frame = SensorFrame.from_flags("1 0 0 0  0 -1 0 0  0 0 1 0  0 0 0 1")  # y to the right (CARLA)
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    assert frame.to_model(p).tolist() == [[1.0, -2.0, 3.0]] and frame.to_input(frame.to_model(p)).tolist() == p.tolist()


def test_an_extrinsics_file_with_a_wrong_count_is_named(tmp_path):
    f = tmp_path / "tf.txt"
    f.write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(InputError, match=r"tf.txt: 9 numbers"):
        parse_extrinsics(str(f))


# -- the intensity scale ---------------------------------------------------------------------------


def _scan(values: list[float] | None, stored: str | None) -> Scan:
    n = 4 if values is None else len(values)
    pts = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    return Scan(pts, None if values is None else np.array(values, np.float32), stored)


def test_auto_scale_reads_the_stored_type_and_range_and_says_what_it_chose():
    cases = [
        (_scan([0.2, 0.9], "remission"), 1.0, "remission as stored"),
        (_scan([0, 255], "uint8"), 1 / 255, "uint8 / 255"),
        (_scan([0, 900], "uint16"), 1 / 65535, "uint16 / 65535"),
        (_scan([0.0, 0.7], "float32"), 1.0, "float32 x 1, max 0.7"),
        (_scan([0.0, 200.0], "float32"), 1 / 255, "float32 / 255, max 200"),
        (_scan([0.0, 4000.0], "float32"), 1 / 4000, "float32 / its maximum, max 4000"),
        (_scan(None, None), None, "no intensity"),
    ]
    for scan, factor, text in cases:
        choice = intensity_choice(scan, None)
        assert choice.factor == factor and str(choice) == text, (choice, text)
    assert "Velodyne" in intensity_choice(_scan([1, 2], "uint8"), None).why
    assert "Ouster" in intensity_choice(_scan([1, 2], "uint16"), None).why
    fixed = intensity_choice(_scan([0, 900], "uint16"), 0.001)
    assert fixed.factor == 0.001 and str(fixed) == "uint16 x 0.001" and "--intensity-scale" in fixed.why


def test_intensity_scale_flag_values():
    assert parse_intensity_scale("auto") is None and parse_intensity_scale(None) is None
    assert parse_intensity_scale("0.00392156862745098") == 1 / 255
    with pytest.raises(InputError, match="--intensity-scale"):
        parse_intensity_scale("-1")


def test_model_points_scale_then_move_into_the_model_frame():
    scan = Scan(np.array([[1.0, 0.0, -1.93]], np.float32), np.array([128], np.float32), "uint8")
    points, choice = model_points(scan, SensorFrame.from_flags(None, "1.93"), None)
    assert np.allclose(points, [[1.0, 0.0, -1.73, 128 / 255]], atol=1e-6) and choice.rule == "uint8 / 255"
    bare, none = model_points(Scan(scan.points), SensorFrame(), 0.5)
    assert bare.shape == (1, 3) and none.factor is None


# -- through `diffssc complete` with the shipped student ------------------------------------------


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> dict:
    """One small scan completed in the model's own frame: what the framed runs must give back."""
    base = tmp_path_factory.mktemp("plain")
    scan = small_scan(0)  # [N, 4] in KITTI's frame
    kitti.write_scan(base / "000000.bin", scan)
    assert main(["complete", str(base / "000000.bin"), *FAST, "--out", str(base / "out")]) == 0
    pred = base / "out" / "sequences" / "00" / "predictions"
    return {"scan": scan, "npz": npz.read_npz(pred / "000000.npz"), "out": base / "out",
            "kitti": (pred / "000000.label").read_bytes(),
            "pano": (base / "out" / "sequences" / "00" / "predictions_pano" / "000000.label").read_bytes()}


def _rotated_scan(scan: np.ndarray, folder: Path) -> Path:
    """The scan as a sensor turned by YAW90 records it (p_input = M^T p_model, exact), as a .bin."""
    turned = scan.copy()
    turned[:, :3] = (scan[:, :3].astype(np.float64) @ YAW90[:3, :3]).astype(np.float32)  # rows: M^T p
    folder.mkdir(parents=True, exist_ok=True)
    kitti.write_scan(folder / "000000.bin", turned)
    return folder / "000000.bin"


def _outputs(out: Path) -> tuple[dict, bytes, bytes, dict]:
    pred = out / "sequences" / "00" / "predictions"
    return (npz.read_npz(pred / "000000.npz"), (pred / "000000.label").read_bytes(),
            (out / "sequences" / "00" / "predictions_pano" / "000000.label").read_bytes(), ply.read_ply(pred / "000000.ply"))


def test_a_turned_sensor_completes_as_the_model_frame_scan_with_points_back_in_its_frame(plain, tmp_path):
    src = _rotated_scan(plain["scan"], tmp_path / "in")
    matrix = " ".join(str(int(v)) for v in YAW90.ravel())
    assert main(["complete", str(src), *FAST, "--extrinsics", matrix, "--out", str(tmp_path / "out")]) == 0
    got, kitti_label, pano_label, cloud = _outputs(tmp_path / "out")
    # the SSC voxels are the model frame's grid: the very bytes of the unturned completion
    assert kitti_label == plain["kitti"] and pano_label == plain["pano"]
    # every output holding points is back in the sensor's frame: the plain completion turned by M^T
    def back(p: np.ndarray) -> np.ndarray:
        return (p.astype(np.float64) @ YAW90[:3, :3]).astype(np.float32)  # rows: M^T p

    assert np.array_equal(got["points"], back(plain["npz"]["points"]))
    assert np.array_equal(got["input_points"], back(plain["npz"]["input_points"]))
    assert np.array_equal(got["labels"], plain["npz"]["labels"])
    assert np.array_equal(cloud["points"], got["points"])
    settings = json.loads(str(got["settings"]))
    assert settings["output_frame"] == "input" and settings["extrinsics"] == YAW90.ravel().tolist()
    # --output-frame model: the points stay where the model made them
    assert main(["complete", str(src), *FAST, "--extrinsics", matrix, "--output-frame", "model",
                 "--out", str(tmp_path / "model")]) == 0
    as_model, k2, _, _ = _outputs(tmp_path / "model")
    assert k2 == plain["kitti"]
    for key in ("points", "input_points", "labels"):
        assert np.array_equal(as_model[key], plain["npz"][key])


def test_sensor_height_reaches_the_model(plain, tmp_path):
    raised = plain["scan"].copy()
    raised[:, 2] -= 0.25  # the same street seen from 1.98 m
    kitti.write_scan(tmp_path / "in" / "000000.bin", raised)
    flags = [*FAST, "--sensor-height", "1.98", "--output-frame", "model"]
    assert main(["complete", str(tmp_path / "in" / "000000.bin"), *flags, "--out", str(tmp_path / "m")]) == 0
    as_model = _outputs(tmp_path / "m")[0]
    assert np.abs(as_model["input_points"] - plain["npz"]["input_points"]).max() < 1e-5  # the model saw 1.73 m
    assert json.loads(str(as_model["settings"]))["extrinsics"][11] == pytest.approx(0.25)  # t_z = 1.98 - 1.73


def test_the_frame_and_scale_are_journaled_and_a_rerun_with_others_is_refused(plain, tmp_path, capsys):
    src = _rotated_scan(plain["scan"], tmp_path / "in" / "sequences" / "00" / "velodyne").parent
    flags = [*FAST, "--stages", "input", "--extrinsics", "0,0,0,0,0,1.5707963267948966", "--intensity-scale", "0.5"]
    out = tmp_path / "out"
    assert main(["complete", str(src), *flags, "--out", str(out)]) == 0
    header = journal_records(out)[0]["settings"]
    assert header["intensity_scale"] == 0.5 and header["output_frame"] == "input" and len(header["extrinsics"]) == 16
    capsys.readouterr()
    assert main(["complete", str(src), *flags, "--out", str(out)]) == 0  # the same settings: resumed
    assert "skipped 1" in capsys.readouterr().out
    refused(["complete", str(src), *flags, "--output-frame", "model", "--out", str(out)], capsys,
            "other settings", "output_frame: 'input' -> 'model'")


def test_a_rerun_in_another_frame_or_scale_is_refused_naming_it(plain, tmp_path, capsys):
    src = tmp_path / "000000.bin"
    kitti.write_scan(src, plain["scan"])
    before = (plain["out"] / "journal.jsonl").read_bytes()
    refused(["complete", str(src), *FAST, "--intensity-scale", "0.5", "--sensor-height", "1.9",
             "--out", str(plain["out"])], capsys, "other settings", "intensity_scale: None -> 0.5", "extrinsics")
    assert (plain["out"] / "journal.jsonl").read_bytes() == before


def test_a_fixed_intensity_scale_reaches_the_model(plain, tmp_path, capsys):
    doubled = plain["scan"].copy()
    doubled[:, 3] *= 2.0  # exact in float32; auto keeps a .npy's fourth column as remission
    np.save(tmp_path / "000000.npy", doubled)
    assert main(["complete", str(tmp_path / "000000.npy"), *FAST, "--stages", "input", "--intensity-scale", "0.5",
                 "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "intensity: --intensity-scale 0.5 chose remission x 0.5" in out and "(remission x 0.5)" in out
    # the segmenter saw the .bin's remission, bit for bit: its classes of the observed points
    assert np.array_equal(_outputs(tmp_path / "out")[0]["input_labels"], plain["npz"]["input_labels"])


def test_each_intensity_rule_is_said_once_per_run_and_in_each_scan_line(plain, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(2):  # two KITTI scans (remission as stored), then two without intensity
        kitti.write_scan(folder / f"{i:06d}.bin", plain["scan"] + np.float32(i * 0.01))
        np.save(folder / f"{i + 2:06d}.npy", plain["scan"][:, :3] + np.float32(i * 0.01))
    with pytest.warns(UserWarning, match="no intensity field") as caught:
        assert main(["complete", str(folder), *FAST, "--stages", "input", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert out.count("intensity: --intensity-scale auto chose remission as stored for 000000.bin") == 1
    assert out.count("intensity:") == 1 and out.count("(remission as stored)") == 2
    said = [str(w.message) for w in caught if "no intensity field" in str(w.message)]
    assert len(said) == 1 and "000002.npy" in said[0] and NO_INTENSITY_COST in said[0]
    assert "mIoU" in NO_INTENSITY_COST and "8.6" in NO_INTENSITY_COST
    assert out.count("(no intensity)") == 2  # and in each such scan's line
    text = (tmp_path / "out" / "journal.jsonl").read_text()
    assert "intensity_scale" not in text and "extrinsics" not in text  # defaults keep the header as it was
