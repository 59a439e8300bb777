"""The faults a long dataset run meets, one test per defect: a second run into a held journal,
full disks, ``--out`` inside the input, journals edited into the wrong shape, settings and memory
refused before the first scan, damaged weights and scans, and a corpus of bad inputs over which
no output holds a traceback. The kill -9 loops and the Ray cases are in ``test_faults_slow.py``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import journal_records, output_bytes, refused, scan_folder, small_scan

from diffssc.cli import main
from diffssc_runtime.io import kitti
from diffssc_runtime.io.files import check_writable_dir
from diffssc_runtime.runs.journal import Journal
from diffssc_runtime.runs.lock import RunLock


def _args(model: Path, src: Path, out: Path, *extra: str) -> list[str]:
    return ["complete", str(src), "--model", str(model), "--steps", "2", "--seed", "5", "--out", str(out),
            "--no-png", *extra]


@pytest.fixture(scope="module")
def reference(tiny_model, tmp_path_factory) -> dict:
    """Three scans completed in one uninterrupted run: the bytes every other run must give."""
    base = tmp_path_factory.mktemp("faults")
    src = scan_folder(base / "data", 3)
    assert main(_args(tiny_model["model"], src, base / "out")) == 0
    return {"src": src, "out": base / "out", "files": output_bytes(base / "out"), "model": tiny_model["model"],
            "checkpoints": tiny_model["checkpoints"]}


# -- 1. one run per journal ------------------------------------------------------------------


@pytest.mark.slow
def test_a_second_run_into_a_held_journal_is_refused_naming_the_holder(reference, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    held = RunLock.acquire(out / "journal.jsonl")  # another run (its own open file: flock conflicts)
    try:
        refused(_args(reference["model"], reference["src"], out), capsys, "another run", f"pid {os.getpid()}")
        assert not (out / "sequences").exists()
        # another shard has its own journal and lock: it runs beside the holder
        assert main(_args(reference["model"], reference["src"], out, "--shard", "1/2")) == 0
    finally:
        held.release()
    assert main(_args(reference["model"], reference["src"], out)) == 0  # the lock is free again
    assert output_bytes(out) == reference["files"]


def test_runs_probing_one_out_at_once_never_call_it_unwritable(tmp_path):
    # Two runs started at once into one --out: each proves the folder writable before the lock
    # decides who runs; a probe shared by name let one run delete the other's and exit "not writable".
    errors: list[Exception] = []

    def probe() -> None:
        for _ in range(200):
            try:
                check_writable_dir(tmp_path / "out", "--out")
            except Exception as exc:  # noqa: BLE001 - any failure is the defect
                errors.append(exc)

    threads = [threading.Thread(target=probe) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.slow
def test_cleanup_removes_only_temporaries_of_dead_writers(reference, tmp_path):
    out = tmp_path / "out"
    pred = out / "sequences" / "00" / "predictions"
    pred.mkdir(parents=True)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        mine_alive = pred / f".000001.ply.{live.pid}-0123456789ab.tmp"  # another live run writing
        dead = pred / ".000001.npz.999999999-0123456789ab.tmp"  # a killed writer
        for p in (mine_alive, dead):
            p.write_bytes(b"x")
        assert main(_args(reference["model"], reference["src"], out)) == 0
        assert mine_alive.exists() and not dead.exists()
    finally:
        live.kill()
        live.wait()


# -- 2. disk full ----------------------------------------------------------------------------


def _can_mount_tmpfs() -> str | None:
    if shutil.which("unshare") is None:
        return "unshare is not installed"
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m none /mnt"],
                           capture_output=True, text=True)
    return None if probe.returncode == 0 else f"cannot mount a tmpfs here ({probe.stderr.strip()[:80]})"


def _in_small_disk(tmp_path: Path, size_mb: int, commands: list[list[str]], keep: Path) -> list[tuple[int, str]]:
    """Run ``commands`` (diffssc argv, ``DISK`` standing for the tmpfs) on a tmpfs of ``size_mb``,
    each after a remount to its size (``["remount", MB]`` entries); copy ``DISK/out`` to ``keep``."""
    disk = tmp_path / "disk"
    disk.mkdir()
    script, rcs = [f"mount -t tmpfs -o size={size_mb}m none {disk}"], []
    for i, cmd in enumerate(commands):
        if cmd[0] == "remount":
            script.append(f"mount -o remount,size={cmd[1]}m {disk}")
            continue
        argv = " ".join(f"'{a.replace('DISK', str(disk))}'" for a in cmd)
        script.append(f"{sys.executable} -m diffssc.cli {argv} > {tmp_path}/o{i} 2>&1; echo $? > {tmp_path}/rc{i}")
        rcs.append(i)
    script.append(f"[ -d {disk}/out ] && cp -a {disk}/out {keep}; true")
    subprocess.run(["unshare", "-rm", "sh", "-c", " && ".join(script[:1]) + "; " + "; ".join(script[1:])], check=True)
    return [(int((tmp_path / f"rc{i}").read_text()), (tmp_path / f"o{i}").read_text()) for i in rcs]


@pytest.mark.slow
def test_disk_full_at_start_is_one_message_and_no_journal(reference, tmp_path):
    if (why := _can_mount_tmpfs()) is not None:
        pytest.skip(why)
    keep = tmp_path / "kept"
    [(rc, text)] = _in_small_disk(tmp_path, 4, [_args(reference["model"], reference["src"], Path("DISK/out"))], keep)
    assert rc == 2 and "Traceback" not in text
    assert "free" in text and "one scan's outputs needs about" in text, text
    assert not (keep / "journal.jsonl").exists() or (keep / "journal.jsonl").stat().st_size > 0


@pytest.mark.slow
def test_disk_full_mid_run_stops_at_once_and_the_rerun_completes_the_same_bytes(reference, tmp_path):
    """Each scan writes about 12.5 MB (two SSC volumes, NPZ, PLY): 40 MB holds three, not four."""
    if (why := _can_mount_tmpfs()) is not None:
        pytest.skip(why)
    src = scan_folder(tmp_path / "data", 4)
    keep = tmp_path / "kept"
    argv = _args(reference["model"], src, Path("DISK/out"))
    (rc, text), (rc2, text2) = _in_small_disk(tmp_path, 40, [argv, ["remount", 80], argv], keep)
    assert rc == 2 and "Traceback" not in text and "No space left on device" in text and "free there" in text, text
    assert "000003" in text  # the file that did not fit is named
    assert text.count("FAILED") == 0  # the run stopped: no scan was recorded as bad
    assert rc2 == 0 and "completed 1 scan(s), skipped 3" in text2, text2
    ref = tmp_path / "ref"
    assert main(_args(reference["model"], src, ref)) == 0
    assert output_bytes(keep) == output_bytes(ref)
    assert not [p for p in keep.rglob("*.tmp")]


def test_a_full_disk_on_a_journal_append_names_the_journal(tmp_path, monkeypatch):
    import errno

    journal = Journal.open(tmp_path, {"model": {}, "settings": {}})

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    from diffssc_runtime.io.disk import DiskFullError

    with pytest.raises(DiskFullError, match="journal.jsonl: No space left on device"):
        journal.record_failed("00/000000", tmp_path / "x.bin", "bad")
    journal.close()


# -- 3. --out inside the input ---------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("where", ["folder", "velodyne"])
def test_out_equal_to_the_input_folder_isrefused(reference, tmp_path, capsys, where):
    src = scan_folder(tmp_path / "data", 1)
    out = src if where == "folder" else src / "velodyne"
    refused(_args(reference["model"], src, out), capsys, "is the input folder")
    assert not (src / "sequences").exists() and not (src / "velodyne" / "sequences").exists()


# -- 4. the journal ------------------------------------------------------------------------


@pytest.mark.slow
def test_a_journal_without_its_header_is_refused_as_damaged(reference, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(reference["out"], out)
    lines = (out / "journal.jsonl").read_text().splitlines()
    (out / "journal.jsonl").write_text("\n".join(lines[1:]) + "\n")
    refused(_args(reference["model"], reference["src"], out), capsys, "not the run header", "journal.jsonl")
    assert main(_args(reference["model"], reference["src"], out, "--overwrite")) == 0
    assert output_bytes(out) == reference["files"]


@pytest.mark.slow
def test_journal_records_of_the_wrong_types_are_redone_not_a_traceback(reference, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(reference["out"], out)
    header, first, second, third = journal_records(out)
    first["input"], second["outputs"] = "x", [1]
    (out / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in (header, first, second, third)))
    capsys.readouterr()
    assert main(_args(reference["model"], reference["src"], out)) == 0
    assert "completed 2 scan(s), skipped 1" in capsys.readouterr().out
    assert output_bytes(out) == reference["files"]


@pytest.mark.slow
def test_a_scan_that_fails_on_overwrite_keeps_no_outputs_of_the_older_run(reference, tmp_path, capsys):
    src = tmp_path / "data"
    shutil.copytree(reference["src"], src)
    out = tmp_path / "out"
    assert main(_args(reference["model"], src, out, "--seed", "1")) == 0
    (src / "velodyne" / "000001.bin").write_bytes(b"\x00" * 7)  # now a damaged scan
    assert main(_args(reference["model"], src, out, "--overwrite")) == 1
    assert [p.name for p in (out / "sequences" / "00").rglob("000001.*")] == []  # evaluate cannot score them
    assert len(list((out / "sequences" / "00").rglob("00000[02].*"))) == 2 * 4


# -- 5. settings before the first scan -------------------------------------------------------


@pytest.mark.slow
def test_steps_beyond_the_schedule_are_refused_before_the_first_scan(reference, tmp_path, capsys):
    out = tmp_path / "out"
    refused(_args(reference["model"], reference["src"], out, "--steps", "100000"), capsys, "steps")
    assert not (out / "journal.jsonl").exists()
    assert main(_args(reference["model"], reference["src"], out)) == 0  # the corrected rerun is not locked out
    assert output_bytes(out) == reference["files"]


@pytest.mark.slow
def test_a_journal_without_a_done_scan_locks_nothing(reference, tmp_path, capsys):
    src = tmp_path / "data" / "sequences" / "00" / "velodyne"
    src.mkdir(parents=True)
    (src / "000000.bin").write_bytes(b"\x00" * 7)
    out = tmp_path / "out"
    assert main(_args(reference["model"], src, out, "--seed", "1")) == 1  # every scan failed
    assert main(_args(reference["model"], src, out, "--seed", "2")) == 1  # other settings: not refused
    assert journal_records(out)[0]["settings"]["seed"] == 2


@pytest.mark.slow
def test_actors_without_ray_or_below_one_are_refused_up_front(reference, tmp_path, capsys):
    refused(_args(reference["model"], reference["src"], tmp_path / "o", "--actors", "2"), capsys, "--actors needs --ray")
    refused(_args(reference["model"], reference["src"], tmp_path / "o", "--ray", "--actors", "0"), capsys,
             "--actors must be")


# -- 6. memory -------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("extra", [["--points", "100000000"], ["--repeats", "1000000"]])
def test_an_anchor_beyond_the_memory_is_refused_naming_the_flags(reference, tmp_path, capsys, extra):
    out = tmp_path / "out"
    err = refused(_args(reference["model"], reference["src"], out, *extra), capsys, "--points x --repeats",
                   "of memory per scan")
    assert "GiB" in err or "TiB" in err
    assert not (out / "sequences").exists()


def test_the_memory_estimate_covers_the_measured_peak():
    """docs/benchmarks.md "Peak memory against the anchor size": 674 / 914 / 1314 MB at 48k / 96k /
    192k anchor points."""
    from diffssc_runtime.budget import scan_budget
    from diffssc_runtime.model.manifest import read_manifest

    manifest = read_manifest(Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu")
    for points, measured in ((12000, 674e6), (24000, 914e6), (48000, 1314e6)):
        est = scan_budget(manifest, points, 4).peak_bytes
        assert measured <= est <= 1.5 * measured, (points, est)


# -- 8. weights ------------------------------------------------------------------------------


def _copy_checkpoints(reference, tmp_path: Path) -> Path:
    ck = tmp_path / "ck"
    shutil.copytree(reference["checkpoints"], ck)
    return ck


@pytest.mark.slow
def test_a_truncated_safetensors_is_named_by_export_and_verify(reference, tmp_path, capsys):
    from diffssc.checkpoint import latest_checkpoint

    ck = _copy_checkpoints(reference, tmp_path)
    weights = latest_checkpoint(ck / "refiner") / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    refused(["export", "--checkpoints", str(ck), "--out", str(tmp_path / "m")], capsys, str(weights), "truncated")
    refused(["verify", str(reference["model"]), "--checkpoints", str(ck)], capsys, str(weights))


def _retrained_segmenter(reference, tmp_path: Path, **segmenter: object) -> Path:
    """A copy of the tiny checkpoints whose segmenter is another 1-step run (``segmenter``:
    config fields changed)."""
    from helpers import small_config

    from diffssc.config import Config
    from diffssc.train import TrainOptions, train

    ck = _copy_checkpoints(reference, tmp_path)
    shutil.rmtree(ck / "segmenter")
    cfg = small_config("segmenter", steps=1).to_dict()
    cfg["segmenter"].update(segmenter)
    train("segmenter", Config.from_dict(cfg), reference_data(reference), ck / "segmenter", TrainOptions(progress=False))
    return ck


@pytest.mark.slow
def test_verify_against_checkpoints_of_another_config_is_refused_at_once(reference, tmp_path, capsys):
    ck = _retrained_segmenter(reference, tmp_path, voxel_size=0.5)
    refused(["verify", str(reference["model"]), "--checkpoints", str(ck)], capsys,
             "trained with another config", "segmenter: segmenter.voxel_size")


@pytest.mark.slow
def test_verify_against_other_weights_skips_the_sampling_loops(reference, tmp_path, capsys):
    ck = _retrained_segmenter(reference, tmp_path)
    err = refused(["verify", str(reference["model"]), "--checkpoints", str(ck)], capsys,
                   "not the ones the model folder was exported from", "the sampling loops were not run")
    assert "graph segmenter" in err  # the per-graph checks ran and name where the weights differ


def reference_data(reference) -> Path:
    return Path(reference["checkpoints"]).parent / "diffssc_synth"


@pytest.mark.slow
def test_export_of_checkpoints_with_disagreeing_configs_isrefused(reference, tmp_path, capsys):
    ck = _retrained_segmenter(reference, tmp_path, voxel_size=0.5)
    refused(["export", "--checkpoints", str(ck), "--out", str(tmp_path / "m")], capsys, "different configs",
             "segmenter.voxel_size")
    assert not (tmp_path / "m" / "manifest.json").exists()
    assert main(["export", "--checkpoints", str(ck), "--out", str(tmp_path / "m"), "--allow-mixed"]) == 0


@pytest.mark.slow
def test_export_out_naming_a_file_isrefused(reference, tmp_path, capsys):
    target = tmp_path / "model.onnx"
    target.write_text("x")
    refused(["export", "--checkpoints", str(reference["checkpoints"]), "--out", str(target)], capsys, "is a file")


# -- 9. inputs: a corpus of bad scans --------------------------------------------------------


def _bad_corpus(folder: Path) -> dict[str, str]:
    """Bad scan files and the words their failure must name."""
    folder.mkdir(parents=True)
    good = small_scan(0)
    kitti.write_scan(folder / "000000.bin", good)
    full = folder / "full.npz"
    np.savez(full, points=good)
    (folder / "000001.npz").write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    full.unlink()
    kitti.write_scan(folder / "000002.bin", np.zeros((5000, 4), np.float32))
    kitti.write_scan(folder / "000003.bin", np.tile(good[:1], (5000, 1)))
    (folder / "000004.bin").symlink_to(folder / "missing.bin")
    (folder / "000005.bin").symlink_to(folder / "000005.bin")
    (folder / "000006.bin").write_bytes(b"\x01\x02\x03")
    (folder / "000007.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    (folder / "000008.npz").write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    return {"000001": "truncated or damaged", "000002": "distinct positions", "000003": "distinct positions",
            "000004": "does not resolve", "000005": "does not resolve", "000006": "000006.bin",
            "000007": "000007.ply", "000008": "000008.npz"}


@pytest.mark.slow
def test_every_bad_scan_of_a_folder_is_named_and_no_output_holds_a_traceback(reference, tmp_path):
    folder = tmp_path / "bad" / "velodyne"
    expected = _bad_corpus(folder)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "diffssc.cli", *_args(reference["model"], folder.parent, out)],
                          capture_output=True, text=True)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "Traceback" not in text, text
    assert f"completed 1 scan(s), skipped 0 (done before), failed {len(expected)}" in text
    failed = {line.split()[1]: line for line in text.splitlines() if line.startswith("  failed ")}
    for frame, words in expected.items():
        assert words in failed[f"00/{frame}:"], (frame, failed)
    for name in expected:
        assert not list((out / "sequences" / "00").rglob(f"{name}.*"))


@pytest.mark.slow
def test_a_truncated_prediction_is_named_by_evaluate(reference, tmp_path, capsys):
    from helpers import synth_root

    gt = synth_root(Path(reference["checkpoints"]).parent)
    out = tmp_path / "pred"
    src = gt / "sequences" / "00" / "velodyne" / "000000.bin"
    assert main(_args(reference["model"], src, out)) == 0
    pred = next((out / "sequences").rglob("000000.npz"))
    pred.write_bytes(pred.read_bytes()[:5000])
    err = refused(["evaluate", "--pred", str(out), "--gt", str(gt)], capsys, str(pred))
    assert "truncated" in err


# -- 7. training resume ----------------------------------------------------------------------


@pytest.fixture()
def stopped_run(reference, tmp_path) -> dict:
    """A segmenter run stopped at step 1 of 2 (its checkpoint and metrics written)."""
    from helpers import small_config

    from diffssc.train import TrainOptions, train

    cfg = small_config("segmenter", steps=2)
    d = cfg.to_dict()
    d["training"]["segmenter"]["log_interval"] = 1
    from diffssc.config import Config

    cfg = Config.from_dict(d)
    out = tmp_path / "run"
    train("segmenter", cfg, reference_data(reference), out, TrainOptions(progress=False, max_steps=1))
    return {"config": cfg, "out": out, "data": reference_data(reference)}


def _resume(run: dict, config=None):  # noqa: ANN001, ANN202
    from diffssc.train import TrainOptions, train

    return train("segmenter", config or run["config"], run["data"], run["out"], TrainOptions(progress=False, resume=True))


@pytest.mark.slow
def test_resume_survives_a_torn_metrics_line_an_empty_pointer_and_killed_temporaries(stopped_run):
    out = stopped_run["out"]
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"step": 2, "to')  # a kill mid-append
    (out / "checkpoints" / "latest.json").write_text("")
    stale = out / "checkpoints" / "step_00000001" / ".model.safetensors.999999999-0123456789ab.tmp"
    stale.write_bytes(b"half")
    with pytest.warns(UserWarning, match="latest.json is unreadable"):
        result = _resume(stopped_run)
    assert result["step"] == 2
    assert not stale.exists()
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("change,needle", [
    (("training", "segmenter", "lr", 0.5), "training.segmenter.lr"),
    (("training", "segmenter", "seed", 7), "training.segmenter.seed"),
    (("training", "segmenter", "batch_size", 2), "training.segmenter.batch_size"),
    (("segmenter", "point_hidden", 8), "segmenter.point_hidden"),
])
def test_resume_with_another_config_is_refused_listing_the_differences(stopped_run, change, needle):
    from diffssc.config import Config
    from diffssc_runtime.errors import InputError

    d = stopped_run["config"].to_dict()
    *keys, value = change
    target = d
    for k in keys[:-1]:
        target = target[k]
    target[keys[-1]] = value
    before = (stopped_run["out"] / "config.json").read_text()
    with pytest.raises(InputError, match=needle.replace(".", r"\.")):
        _resume(stopped_run, Config.from_dict(d))
    assert (stopped_run["out"] / "config.json").read_text() == before  # not overwritten


@pytest.mark.slow
def test_resume_may_change_how_it_runs(stopped_run):
    from diffssc.train import with_overrides

    assert _resume(stopped_run, with_overrides(stopped_run["config"], "segmenter", workers=1))["step"] == 2
