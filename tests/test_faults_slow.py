"""The slow part of the fault suite (``make test-slow``, run by CI): seeded loops of ``kill -9`` at
random instants of a completion run and of a training run, each resumed to the bytes of an
uninterrupted run, and two runs started at once into one ``--out``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import journal_records, output_bytes, processes_with, scan_folder, small_config

pytestmark = pytest.mark.slow

KILLS = 6


def _complete_argv(model: Path, src: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "diffssc.cli", "complete", str(src), "--model", str(model), "--steps", "2",
            "--seed", "5", "--out", str(out)]


def _run_killed_at(argv: list[str], delay: float) -> int:
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    return proc.returncode


def test_kill9_at_random_instants_of_a_completion_run_resumes_to_the_same_bytes(tiny_model, tmp_path):
    src = scan_folder(tmp_path / "data", 4)
    ref = tmp_path / "ref"
    t0 = time.monotonic()
    assert subprocess.run(_complete_argv(tiny_model["model"], src, ref), capture_output=True).returncode == 0
    full = time.monotonic() - t0
    rng = np.random.default_rng(29)
    out = tmp_path / "out"
    codes = [_run_killed_at(_complete_argv(tiny_model["model"], src, out), float(rng.uniform(0.2, 1.0) * full))
             for _ in range(KILLS)]
    assert -signal.SIGKILL in codes  # at least one run was really killed
    final = subprocess.run(_complete_argv(tiny_model["model"], src, out), capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    assert output_bytes(out) == output_bytes(ref)
    assert not [p for p in out.rglob("*.tmp")]
    done = [r["scan"] for r in journal_records(out)[1:] if r["kind"] == "done"]
    assert sorted(set(done)) == ["00/000000", "00/000001", "00/000002", "00/000003"]


def _train_argv(cfg: Path, data: Path, out: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "diffssc.cli", "train", "segmenter", "--config", str(cfg), "--data", str(data),
            "--out", str(out), *(["--resume"] if resume else [])]


def test_kill9_at_random_instants_of_a_training_run_resumes_to_the_same_weights(tiny_model, tmp_path):
    from diffssc.checkpoint import latest_checkpoint, load_checkpoint

    d = small_config("segmenter", steps=8).to_dict()
    d["training"]["segmenter"].update({"ckpt_interval": 1, "log_interval": 1})
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(d))
    data = tiny_model["data"]
    ref = tmp_path / "ref"
    t0 = time.monotonic()
    assert subprocess.run(_train_argv(cfg, data, ref, False), capture_output=True).returncode == 0
    full = time.monotonic() - t0
    rng = np.random.default_rng(29)
    out = tmp_path / "out"
    codes = [_run_killed_at(_train_argv(cfg, data, out, latest_checkpoint(out) is not None),
                            float(rng.uniform(0.3, 1.0) * full)) for _ in range(KILLS)]
    assert -signal.SIGKILL in codes
    final = subprocess.run(_train_argv(cfg, data, out, latest_checkpoint(out) is not None), capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    a = load_checkpoint(latest_checkpoint(ref), with_state=False)
    b = load_checkpoint(latest_checkpoint(out), with_state=False)
    assert a.step == b.step == 8
    assert all(bool((a.weights[k] == b.weights[k]).all()) for k in a.weights)
    assert not [p for p in out.rglob("*.tmp")]
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] == 8


def test_two_runs_started_at_once_into_one_out_complete_each_scan_once(tiny_model, tmp_path):
    src = scan_folder(tmp_path / "data", 4)
    ref = tmp_path / "ref"
    assert subprocess.run(_complete_argv(tiny_model["model"], src, ref), capture_output=True).returncode == 0
    out = tmp_path / "out"
    procs = [subprocess.Popen(_complete_argv(tiny_model["model"], src, out), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert "another run is completing into this folder" in refused and "Traceback" not in refused
    assert output_bytes(out) == output_bytes(ref)
    done = [r["scan"] for r in journal_records(out)[1:] if r["kind"] == "done"]
    assert sorted(done) == ["00/000000", "00/000001", "00/000002", "00/000003"]
    assert os.path.exists(out / "journal.jsonl.lock")


#: What the processes of a local Ray instance have in their command lines.
RAY_PROCESSES = (b"ray::", b"raylet", b"gcs_server", b"dashboard")


def test_kill9_of_a_ray_driver_leaves_no_ray_process(tiny_model, tmp_path):
    pytest.importorskip("ray")
    src = scan_folder(tmp_path / "data", 4)
    before = set(processes_with(*RAY_PROCESSES))
    proc = subprocess.Popen([*_complete_argv(tiny_model["model"], src, tmp_path / "out"), "--ray", "--threads", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and not (set(processes_with(b"ray::ScanWorker")) - before):
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before a Ray worker started"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 20 and set(processes_with(*RAY_PROCESSES)) - before:
        time.sleep(0.5)
    assert not set(processes_with(*RAY_PROCESSES)) - before, "Ray processes outlived the killed driver"
