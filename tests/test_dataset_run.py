"""Dataset-scale completion: journal, resume after SIGKILL / Ctrl-C, keep-going, settings,
shards, same-stem inputs, and every bad input refused by name (exit 2, no output)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import journal_records as _journal
from helpers import output_bytes as _outputs
from helpers import scan_folder as _folder
from helpers import small_scan as _scan
from helpers import temporaries as _temporaries

from diffssc.cli import main
from diffssc_runtime.io import kitti, npz


def _args(model: Path, src: Path, out: Path, *extra: str) -> list[str]:
    return ["complete", str(src), "--model", str(model), "--steps", "2", "--seed", "5", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def reference(tiny_model, tmp_path_factory) -> dict:
    """Four scans completed in one uninterrupted run: the bytes every other run must give."""
    base = tmp_path_factory.mktemp("reference")
    src = _folder(base / "data", 4)
    assert main(_args(tiny_model["model"], src, base / "out")) == 0
    return {"src": src, "out": base / "out", "files": _outputs(base / "out"), "model": tiny_model["model"]}


@pytest.mark.slow
def test_same_seed_same_bytes_and_resume_skips_done_scans(reference, tmp_path, capsys):
    out = tmp_path / "b"
    assert main(_args(reference["model"], reference["src"], out)) == 0
    assert _outputs(out) == reference["files"]
    assert len(reference["files"]) == 4 * 5  # npz, ply, two SSC volumes, png
    header, *done = _journal(out)
    assert header["kind"] == "run" and header["settings"]["steps"] == 2 and header["settings"]["seed"] == 5
    assert [r["scan"] for r in done] == ["00/000000", "00/000001", "00/000002", "00/000003"]
    (out / "sequences" / "00" / "predictions" / "000001.png").unlink()  # a lost output is redone
    before = (out / "sequences" / "00" / "predictions" / "000000.ply").stat().st_mtime_ns
    capsys.readouterr()
    assert main(_args(reference["model"], reference["src"], out)) == 0
    assert "completed 1 scan(s), skipped 3" in capsys.readouterr().out
    assert _outputs(out) == reference["files"]
    assert (out / "sequences" / "00" / "predictions" / "000000.ply").stat().st_mtime_ns == before


def _as_foreground_job() -> None:
    """The child takes Ctrl-C as a terminal's foreground job does. A suite started in the
    background (``cmd &`` in a script) has SIGINT ignored, the child would inherit that, and
    Python keeps an inherited SIG_IGN."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _launch(model: Path, src: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "diffssc.cli", *_args(model, src, out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_foreground_job)


def _wait_for(proc: subprocess.Popen, ready, timeout: float = 120.0) -> bool:  # noqa: ANN001
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if ready():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.002)
    return False


@pytest.mark.slow
def test_sigkill_at_several_points_then_resume_gives_identical_bytes(reference, tmp_path):
    """Defect 1: a run killed mid-scan (even while the PNG is written) loses nothing."""
    out = tmp_path / "out"
    pred = out / "sequences" / "00" / "predictions"
    triggers = [
        lambda: (out / "journal.jsonl").is_file(),  # started, nothing done yet
        lambda: any(pred.glob(".*.png.*.tmp")),  # a PNG half-written
        lambda: (pred / "000002.npz").is_file(),  # a scan's first outputs written, its record not
        lambda: any(pred.glob(".*.ply.*.tmp")),
    ]
    killed = 0
    for ready in triggers:
        proc = _launch(reference["model"], reference["src"], out)
        if _wait_for(proc, ready):
            proc.send_signal(signal.SIGKILL)
            killed += 1
        proc.wait(timeout=120)
    assert killed >= 3
    assert main(_args(reference["model"], reference["src"], out)) == 0
    assert _outputs(out) == reference["files"]  # PNGs included
    assert _temporaries(out) == []


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_stop_cleanly(reference, tmp_path, sig):
    out = tmp_path / "out"
    pred = out / "sequences" / "00" / "predictions"
    proc = _launch(reference["model"], reference["src"], out)
    assert _wait_for(proc, lambda: any(pred.glob(".*.tmp")))
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert _temporaries(out) == []
    assert main(_args(reference["model"], reference["src"], out)) == 0
    assert _outputs(out) == reference["files"]


@pytest.mark.slow
def test_bad_scan_among_good_ones_is_recorded_and_the_run_goes_on(reference, tmp_path, capsys):
    """Defect 2 (and 8: the message names the file)."""
    src = _folder(tmp_path / "data", 4)
    bad = src / "velodyne" / "000001.bin"
    bad.write_bytes(b"")
    out = tmp_path / "out"
    assert main(_args(reference["model"], src, out)) == 1
    err = capsys.readouterr().err
    assert f"failed 00/000001: {bad}: empty scan" in err and "failed 1" in err
    for frame in ("000000", "000002", "000003"):
        ref = reference["files"][f"sequences/00/predictions/{frame}.npz"]
        assert (out / "sequences" / "00" / "predictions" / f"{frame}.npz").read_bytes() == ref
    assert not (out / "sequences" / "00" / "predictions" / "000001.npz").exists()
    assert [r["kind"] for r in _journal(out)[1:]] == ["done", "failed", "done", "done"]
    kitti.write_scan(bad, _scan(1))  # fixed: the rerun completes it alone
    assert main(_args(reference["model"], src, out)) == 0
    assert "completed 1 scan(s), skipped 3" in capsys.readouterr().out
    assert _outputs(out) == reference["files"]
    bad.write_bytes(b"")
    assert main(_args(reference["model"], src, tmp_path / "o2", "--fail-fast")) == 2
    assert not (tmp_path / "o2" / "sequences" / "00" / "predictions" / "000002.npz").exists()


@pytest.mark.slow
def test_rerun_with_other_settings_is_refused_unless_overwrite(reference, tmp_path, capsys):
    """Defect 3."""
    out = tmp_path / "out"
    assert main(_args(reference["model"], reference["src"], out)) == 0
    capsys.readouterr()
    for extra in (["--steps", "3"], ["--seed", "6"], ["--sampler", "ddpm"], ["--no-gate"], ["--generated-only"]):
        assert main(_args(reference["model"], reference["src"], out)[:-2] + ["--out", str(out), *extra]) == 2
        err = capsys.readouterr().err
        assert "other settings" in err and "--overwrite" in err
    assert _outputs(out) == reference["files"]
    args = _args(reference["model"], reference["src"], out) + ["--seed", "6", "--overwrite"]
    assert main(args) == 0
    assert "completed 4 scan(s), skipped 0" in capsys.readouterr().out
    assert _outputs(out) != reference["files"]
    assert _journal(out)[0]["settings"]["seed"] == 6


@pytest.mark.slow
def test_two_inputs_with_one_stem_are_refused(reference, tmp_path, capsys):
    """Defect 4."""
    folder = tmp_path / "scans"
    kitti.write_scan(folder / "x.bin", _scan(0))
    npz.write_npz(folder / "x.npz", points=_scan(1))
    assert main(_args(reference["model"], folder, tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert "x.bin" in err and "x.npz" in err and "more than once" in err
    assert not (tmp_path / "out" / "sequences").exists()


@pytest.mark.slow
def test_shards_partition_a_dataset_and_give_the_same_bytes(reference, tmp_path, capsys):
    root = tmp_path / "data"
    _folder(root, 2, "00")
    _folder(root, 3, "01")
    full, sharded = tmp_path / "full", tmp_path / "sharded"
    assert main(_args(reference["model"], root, full)) == 0
    for i in range(3):
        assert main(_args(reference["model"], root, sharded, "--shard", f"{i}/3")) == 0
    assert _outputs(sharded) == _outputs(full) and len(_outputs(full)) == 5 * 5
    keys = [r["scan"] for i in range(3) for r in _journal(sharded, f"journal.shard-{i}-of-3.jsonl")[1:]]
    assert sorted(keys) == ["00/000000", "00/000001", "01/000000", "01/000001", "01/000002"]
    capsys.readouterr()
    assert main(_args(reference["model"], root, sharded)) == 0  # the shards' records count as done
    assert "completed 0 scan(s), skipped 5" in capsys.readouterr().out
    for bad in ("3/3", "-1/2", "1", "a/b", "0/0"):
        assert main(_args(reference["model"], root, tmp_path / "x", f"--shard={bad}")) == 2
    assert main(_args(reference["model"], root, tmp_path / "x", "--sequences", "01")) == 0
    assert len(_outputs(tmp_path / "x")) == 3 * 5


def _fails(argv: list[str], capsys: pytest.CaptureFixture, *needles: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.slow
@pytest.mark.parametrize("extra,needle", [
    (["--seed", "-1"], "--seed"),
    (["--guidance", "nan"], "--guidance"), (["--guidance", "inf"], "--guidance"),
    (["--guidance", "1e30"], "--guidance"), (["--guidance", "-1"], "--guidance"),
    (["--threads", "-3"], "--threads"), (["--threads", "1000"], "--threads"), (["--threads", "0"], "--threads"),
    (["--points", "0"], "--points"), (["--repeats", "0"], "--repeats"), (["--steps", "0"], "--steps"),
    (["--labels", "/nonexistent/labels.npy"], "labels.npy"), (["--labels", "/nonexistent/x.label"], "x.label"),
])
def test_bad_options_are_refused_by_flag(reference, tmp_path, capsys, extra, needle):
    """Defects 5, 6 and 8: no traceback, the flag or file named, exit 2, no output."""
    scan = reference["src"] / "velodyne" / "000000.bin"
    out = tmp_path / "out"
    _fails(_args(reference["model"], scan, out, *extra), capsys, needle)
    assert not (out / "sequences").exists()


@pytest.mark.slow
def test_empty_out_is_refused(reference, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _fails(["complete", str(reference["src"]), "--model", str(reference["model"]), "--out", ""], capsys, "--out")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize("case", ["strings", "text", "npy", "empty", "remission_nan", "far"])
def test_bad_scan_files_are_named(reference, tmp_path, capsys, case):
    """Defects 5 and 8: each message names the scan file."""
    good = _scan(0)
    if case == "strings":
        path = tmp_path / "s.npz"
        np.savez(path, points=np.array([["a", "b", "c"]] * 10))
        needle = "numeric"
    elif case == "text":
        path = tmp_path / "s.npz"
        path.write_text("hello\n")
        needle = "named NPZ but its content does not start like one"
    elif case == "npy":
        path = tmp_path / "s.npz"
        with open(path, "wb") as f:
            np.save(f, good)
        needle = "(it looks like NPY); rename it"
    elif case == "empty":
        path = tmp_path / "s.bin"
        path.write_bytes(b"")
        needle = "empty scan"
    elif case == "remission_nan":
        good[3, 3] = np.nan
        path = tmp_path / "s.bin"
        path.write_bytes(good.astype("<f4").tobytes())
        needle = "remission"
    else:
        good[:, :3] += 500.0
        path = tmp_path / "s.bin"
        kitti.write_scan(path, good)
        needle = "V_sphere"
    _fails(_args(reference["model"], path, tmp_path / "out"), capsys, str(path), needle)
    assert not (tmp_path / "out" / "sequences").exists()


@pytest.mark.slow
def test_five_million_point_scan_is_subsampled_before_it_costs_memory(reference, tmp_path):
    """Defect 9: the peak RSS stays bounded (the segmenter needs about 8 KB per point)."""
    rng = np.random.default_rng(0)
    n = 5_000_000
    pts = np.concatenate([rng.uniform(-40, 40, (n, 2)), rng.uniform(-2, 2, (n, 1)), rng.uniform(0, 1, (n, 1))], 1)
    path = tmp_path / "huge.bin"
    path.write_bytes(pts.astype("<f4").tobytes())
    del pts
    script = ("import resource, sys\nfrom diffssc.cli import main\nrc = main(sys.argv[1:])\n"
              "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\nsys.exit(rc)")
    argv = ["complete", str(path), "--model", str(reference["model"]), "--stages", "input", "--out", str(tmp_path / "o")]
    res = subprocess.run([sys.executable, "-c", script, *argv], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "subsampling to 250000" in res.stderr
    peak_gb = int(res.stdout.split("PEAK")[1]) / 1e6
    assert peak_gb < 3.0, peak_gb


@pytest.mark.slow
def test_dataset_root_lists_every_sequence(reference, tmp_path):
    from diffssc_runtime.runs.scans import find_scans

    root = tmp_path / "data"
    _folder(root, 2, "00")
    _folder(root, 1, "05")
    items = find_scans(root)
    assert [it.key for it in items] == ["00/000000", "00/000001", "05/000000"]
    assert [it.key for it in find_scans(root, ("05",))] == ["05/000000"]
    assert os.fspath(items[2].path).endswith("sequences/05/velodyne/000000.bin")
