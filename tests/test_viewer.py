"""The Rerun recording of completed scans (``diffssc_runtime.viewer``): ``diffssc view OUT`` and
``complete --rrd FILE`` write an ``.rrd`` that rerun's own reader loads back with the input, the
observed and the generated points of every scan, their class ids, SemanticKITTI's annotation
context and one ``scan`` timeline entry per scan; bad input is refused naming the file and the fix,
before any work and without a partial recording."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from diffssc_commands import complete as complete_command
from diffssc_runtime import viewer
from diffssc_runtime.io import classes, kitti
from diffssc_runtime.outputs import OUTPUTS
from diffssc_runtime.pipeline import Completion
from diffssc_runtime.runs.dataset import RunSummary
from diffssc_runtime.runs.scans import ScanItem
from helpers import read_only, refused
from rerun.chunk import RrdReader

from diffssc.cli import main

#: (sequence, frame, input points, observed points merged in, generated points) of the folder.
SCANS = (("08", "000000", 40, 40, 25), ("08", "000005", 30, 0, 12), ("09", "000010", 55, 55, 0))


def _completion(n_in: int, n_obs: int, n_gen: int, seed: int) -> Completion:
    rng = np.random.default_rng(seed)
    inp = rng.normal(size=(n_in, 3)).astype(np.float32)  # [N, 3]
    inp_labels = rng.integers(0, classes.NUM_CLASSES, n_in)  # [N]
    gen = rng.normal(size=(n_gen, 3)).astype(np.float32) + 5  # [G, 3]
    points = np.concatenate([inp[:n_obs], gen])  # [M, 3]
    labels = np.concatenate([inp_labels[:n_obs], rng.integers(1, classes.NUM_CLASSES, n_gen)])  # [M]
    probs = np.eye(classes.NUM_CLASSES, dtype=np.float32)[labels]  # [M, C]
    return Completion(points, labels, probs, inp, inp_labels, None, settings={"sampler": "ddim", "steps": 8},
                      observed=n_obs)


def _write_folder(out: Path) -> dict[str, Completion]:
    """``out/sequences/SS/predictions/FFFFFF.npz`` of :data:`SCANS`, by the run's own NPZ writer."""
    made = {}
    for i, (seq, frame, n_in, n_obs, n_gen) in enumerate(SCANS):
        made[f"{seq}/{frame}"] = result = _completion(n_in, n_obs, n_gen, i)
        OUTPUTS["npz"].write(OUTPUTS["npz"].path(out, seq, frame), result)
    return made


@pytest.fixture
def folder(tmp_path: Path) -> tuple[Path, dict[str, Completion]]:
    out = tmp_path / "out"
    return out, _write_folder(out)


def _columns(rrd: Path) -> dict[str, dict[int, dict[str, list]]]:
    """``{entity: {scan timeline value: {column: value}}}`` of every temporal row, and
    ``{entity: {-1: ...}}`` of the static ones, read back with rerun's own reader."""
    rows: dict[str, dict[int, dict[str, list]]] = {}
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        table = {n: batch.column(n).to_pylist() for n in batch.schema.names if n != "log_time"}
        for r in range(chunk.num_rows):
            at = -1 if chunk.is_static else table[viewer.TIMELINE][r]
            rows.setdefault(chunk.entity_path, {})[at] = {k: v[r] for k, v in table.items()}
    return rows


def _cloud(row: dict[str, list]) -> tuple[np.ndarray, np.ndarray]:
    pts = np.array(row["Points3D:positions"], np.float32).reshape(-1, 3)  # [K, 3]
    ids = np.array(row.get("Points3D:class_ids") or [], np.int64)  # [K]
    return pts, ids


def _check_recording(rrd: Path, made: dict[str, Completion]) -> None:
    rows = _columns(rrd)
    for entity in (viewer.INPUT, viewer.OBSERVED, viewer.GENERATED, viewer.SCAN_LOG):
        assert sorted(rows[f"/{entity}"]) == list(range(len(made))), entity  # one timeline entry per scan
    for t, (key, result) in enumerate(made.items()):
        gen = result.generated()
        for entity, pts, labels in ((viewer.INPUT, result.input_points, result.input_labels),
                                    (viewer.OBSERVED, result.points[~gen], result.labels[~gen]),
                                    (viewer.GENERATED, result.points[gen], result.labels[gen])):
            got_pts, got_ids = _cloud(rows[f"/{entity}"][t])
            assert got_pts.shape == pts.shape, (key, entity)
            np.testing.assert_array_equal(got_pts, pts)
            np.testing.assert_array_equal(got_ids, labels)
        assert rows[f"/{viewer.SCAN_LOG}"][t]["TextLog:text"][0].startswith(f"{key}: {len(result.input_points)} input")


# -- diffssc view OUT ------------------------------------------------------------------------


def test_view_writes_a_recording_rerun_reads_back(folder, capsys):
    out, made = folder
    assert main(["view", str(out)]) == 0
    rrd = out / "completion.rrd"
    assert f"wrote {rrd}: 3 scan(s)" in capsys.readouterr().out
    _check_recording(rrd, made)
    assert [p.name for p in rrd.parent.iterdir() if p.name.endswith(".tmp")] == []
    assert len(RrdReader(rrd).blueprints()) == 1  # the default layout: input beside completion, the scans log


def test_annotation_context_holds_semantickitti_names_and_colours_in_kittis_frame(folder, tmp_path):
    out, _ = folder
    rrd = tmp_path / "v.rrd"
    assert main(["view", str(out), "--rrd", str(rrd)]) == 0
    (ctx,) = _columns(rrd)["/"][-1]["AnnotationContext:context"]  # one context of 20 classes
    infos = {c["class_id"]: c["class_description"]["info"] for c in ctx}
    assert sorted(infos) == list(range(classes.NUM_CLASSES))
    for i, info in infos.items():
        assert info["label"] == classes.CLASS_NAMES[i]
        r, g, b = (int(c) for c in classes.COLORS_RGB[i])
        assert info["color"] == (r << 24) | (g << 16) | (b << 8) | 0xFF  # rerun's RGBA u32
    # the world is KITTI's velodyne frame: x forward, y left, z up (rerun's ViewDir 5, 4, 1)
    assert _columns(rrd)["/world"][-1]["ViewCoordinates:xyz"] == [[5, 4, 1]]


def test_scans_are_in_sequence_then_frame_order_with_bag_stamps_in_time_order(tmp_path):
    out = tmp_path / "out"
    frames = ("1000.000000000", "999.500000000", "999.500000000-1")  # a bag's stamps; -1: a repeated stamp
    for seq in ("points", "a_topic"):
        for frame in frames:
            OUTPUTS["npz"].write(OUTPUTS["npz"].path(out, seq, frame), _completion(3, 3, 1, 0))
    assert [s.key for s in viewer.completed_scans(out)] == [
        f"{seq}/{f}" for seq in ("a_topic", "points") for f in ("999.500000000", "999.500000000-1", "1000.000000000")]


def test_spawn_opens_the_native_viewer_on_the_written_file(folder, monkeypatch):
    out, _ = folder
    monkeypatch.setenv("DISPLAY", ":0")
    opened: list[list[str]] = []
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: opened.append(cmd) or (out / "completion.rrd").is_file())
    assert main(["view", str(out), "--spawn"]) == 0
    assert opened == [[sys.executable, "-m", "rerun_cli", str(out / "completion.rrd")]]


def test_serve_web_serves_the_written_file_on_the_port(folder, monkeypatch, capsys):
    out, _ = folder
    served: list[list[str]] = []
    monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: served.append(cmd))
    assert main(["view", str(out), "--serve-web", "--port", "9123"]) == 0
    assert served == [[sys.executable, "-m", "rerun_cli", "--serve-web", "--web-viewer-port", "9123",
                       str(out / "completion.rrd")]]
    assert "http://127.0.0.1:9123" in capsys.readouterr().out


# -- bad input -------------------------------------------------------------------------------


def _no_recording(folder: Path) -> None:
    assert not list(folder.rglob("*.rrd")) and not list(folder.rglob("*.tmp"))


def test_spawn_without_a_display_is_refused_before_writing(folder, monkeypatch, capsys):
    out, _ = folder
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    refused(["view", str(out), "--spawn"], capsys, "--spawn: no display here", "leave --spawn out", "--serve-web")
    _no_recording(out)


@pytest.mark.parametrize("make", ["missing", "empty", "other files"])
def test_a_folder_without_completed_scans_is_refused(tmp_path, capsys, make):
    out = tmp_path / "out"
    if make != "missing":
        (out / "sequences" / "08" / "velodyne").mkdir(parents=True)
    if make == "other files":
        kitti.write_scan(out / "sequences" / "08" / "velodyne" / "000000.bin", np.zeros((3, 4), np.float32))
    needle = "not a folder" if make == "missing" else "no completed scans"
    refused(["view", str(out)], capsys, str(out), needle, "diffssc complete")
    assert not out.exists() or not list(out.rglob("*.rrd"))


def _damage(path: Path, how: str) -> None:
    if how == "truncated":
        path.write_bytes(path.read_bytes()[:200])
        return
    if how == "not a zip":
        path.write_bytes(b"\x93NUMPY garbage")
        return
    arrays = dict(np.load(path))
    if how == "no generated mask":
        del arrays["generated"]
    elif how == "label out of range":
        arrays["labels"] = arrays["labels"] + classes.NUM_CLASSES
    elif how == "NaN points":
        arrays["points"][0, 0] = np.nan
    elif how == "mask of another length":
        arrays["generated"] = arrays["generated"][:-1]
    elif how == "points [M, 4]":
        arrays["input_points"] = np.zeros((len(arrays["input_labels"]), 4), np.float32)
    np.savez(path, **arrays)


#: damage -> the cause the refusal names
DAMAGE = {"truncated": "truncated or damaged", "not a zip": "not an NPZ archive",
          "no generated mask": "missing arrays ['generated']", "label out of range": "labels outside the learning classes",
          "NaN points": "1 of 12 'points' have NaN/Inf coordinates", "mask of another length": "must be a bool mask [12]",
          "points [M, 4]": "'input_points' need points [K, 3]"}


@pytest.mark.parametrize("how", list(DAMAGE))
def test_a_damaged_npz_is_refused_by_name_and_cause_and_the_old_recording_stands(folder, capsys, how):
    out, _ = folder
    rrd = out / "completion.rrd"
    rrd.write_bytes(b"an older recording")
    bad = OUTPUTS["npz"].path(out, "08", "000005")  # the second scan (12 points): the first is logged already
    _damage(bad, how)
    err = refused(["view", str(out)], capsys, f"{bad}: ", DAMAGE[how], f"remove {bad} and run the same `diffssc complete`")
    assert "np.savez" not in err  # a completion is redone by `complete`, not written by hand
    assert rrd.read_bytes() == b"an older recording"
    assert not list(out.rglob("*.tmp"))


@pytest.mark.parametrize("case", ["wrong suffix", "a folder", "unwritable folder"])
def test_a_bad_rrd_path_is_refused_before_any_work(folder, tmp_path, capsys, case, monkeypatch):
    out, _ = folder
    target = {"wrong suffix": tmp_path / "view.png", "a folder": tmp_path / "dir.rrd",
              "unwritable folder": tmp_path / "ro" / "v.rrd"}[case]
    target.parent.mkdir(exist_ok=True)
    if case == "a folder":
        target.mkdir()
    needle = {"wrong suffix": "name it e.g. view.rrd", "a folder": "is a folder", "unwritable folder": ""}[case]
    monkeypatch.setattr(viewer, "read_clouds", lambda p: pytest.fail("read a scan before refusing --rrd"))
    if case == "unwritable folder":
        with read_only(target.parent):
            refused(["view", str(out), "--rrd", str(target)], capsys, f"--rrd {target.parent} is not writable",
                    "choose another --rrd")
    else:
        refused(["view", str(out), "--rrd", str(target)], capsys, f"--rrd {target}", needle)
    assert not target.is_file()


def test_a_port_out_of_range_is_refused(folder, capsys):
    out, _ = folder
    refused(["view", str(out), "--serve-web", "--port", "70000"], capsys, "--port 70000", "1..65535")
    _no_recording(out)


def test_without_rerun_the_pip_hint_names_the_file(folder, capsys, monkeypatch):
    out, _ = folder
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    refused(["view", str(out)], capsys, str(out / "completion.rrd"), "rerun-sdk is not installed",
            "pip install 'diffssc[viewer]'")
    _no_recording(out)


# -- complete --rrd ----------------------------------------------------------------------------


@pytest.fixture
def scans(tmp_path: Path) -> Path:
    """A dataset root with the scans of :data:`SCANS` (their contents are never read here)."""
    root = tmp_path / "data"
    for seq, frame, *_ in SCANS:
        kitti.write_scan(root / "sequences" / seq / "velodyne" / f"{frame}.bin", np.zeros((3, 4), np.float32))
    return root


def _complete(scans: Path, out: Path, *extra: str) -> list[str]:
    return ["complete", str(scans), "--model", str(scans.parent / "no-model"), "--out", str(out), *extra]


def _fake_run(made: dict[str, Completion], failed: set[str], write: bool):
    """A ``run_scans`` stand-in: writes the NPZ of each scan not in ``failed`` (``write``; else they
    are done before), records the others as failed."""

    def run(items: list[ScanItem], spec, *args, **kwargs) -> RunSummary:
        summary = RunSummary()
        for it in items:
            if it.key in failed:
                summary.failed.append((it, f"{it.path}: bad scan"))
            elif write:
                OUTPUTS["npz"].write(OUTPUTS["npz"].path(spec.out, it.sequence, it.frame), made[it.key])
                summary.completed += 1
            else:
                summary.skipped += 1
        return summary

    return run


def test_complete_rrd_records_the_runs_completed_scans_not_its_failed_ones(scans, tmp_path, monkeypatch, capsys):
    made = {f"{seq}/{frame}": _completion(n, o, g, i) for i, (seq, frame, n, o, g) in enumerate(SCANS)}
    monkeypatch.setattr(complete_command, "run_scans", _fake_run(made, {"08/000005"}, write=True))
    rrd = tmp_path / "run.rrd"
    assert main(_complete(scans, tmp_path / "out", "--rrd", str(rrd))) == 1  # one scan failed
    assert f"wrote {rrd}: 2 scan(s)" in capsys.readouterr().out
    _check_recording(rrd, {k: v for k, v in made.items() if k != "08/000005"})


def test_complete_rrd_on_a_rerun_records_the_scans_done_before(scans, tmp_path, monkeypatch):
    out = tmp_path / "out"
    made = _write_folder(out)  # a first run completed every scan
    monkeypatch.setattr(complete_command, "run_scans", _fake_run(made, set(), write=False))  # all skipped
    rrd = out / "run.rrd"
    assert main(_complete(scans, out, "--rrd", str(rrd))) == 0
    _check_recording(rrd, made)


def test_complete_rrd_with_no_scan_completed_writes_nothing(scans, tmp_path, monkeypatch, capsys):
    keys = {f"{seq}/{frame}" for seq, frame, *_ in SCANS}
    monkeypatch.setattr(complete_command, "run_scans", _fake_run({}, keys, write=True))
    rrd = tmp_path / "run.rrd"
    assert main(_complete(scans, tmp_path / "out", "--rrd", str(rrd))) == 1
    assert f"--rrd {rrd}: not written: no scan of this run completed" in capsys.readouterr().err
    assert not rrd.exists()


@pytest.mark.parametrize("case", ["wrong suffix", "unwritable folder", "rerun missing"])
def test_complete_refuses_a_bad_rrd_before_the_model_loads(scans, tmp_path, monkeypatch, capsys, case):
    monkeypatch.setattr(complete_command, "run_scans", lambda *a, **k: pytest.fail("the run started"))
    ro = tmp_path / "ro"
    ro.mkdir()
    rrd = {"wrong suffix": tmp_path / "run.mcap", "unwritable folder": ro / "run.rrd",
           "rerun missing": tmp_path / "run.rrd"}[case]
    needles = {"wrong suffix": (f"--rrd {rrd}", "is an .rrd file"), "unwritable folder": (f"--rrd {ro}", "not writable"),
               "rerun missing": (str(rrd), "pip install 'diffssc[viewer]'")}[case]
    if case == "rerun missing":
        monkeypatch.setitem(sys.modules, "rerun", None)
    if case == "unwritable folder":
        with read_only(ro):
            refused(_complete(scans, tmp_path / "out", "--rrd", str(rrd)), capsys, *needles)
    else:
        refused(_complete(scans, tmp_path / "out", "--rrd", str(rrd)), capsys, *needles)
    assert not rrd.exists()


def test_modules_import_without_rerun():
    script = ('import sys; sys.modules["rerun"] = None\n'
              "import diffssc_commands.complete, diffssc_commands.view, diffssc_runtime.viewer, diffssc.cli\n"
              'assert "rerun_bindings" not in sys.modules; print("ok")')
    run = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr
