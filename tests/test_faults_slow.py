"""The slow part of the fault suite (``make test-slow``, run by CI): loops of ``kill -9`` of a
completion run and of a training run, each run killed as soon as it reaches a stage seen in its
``--out`` (a journal record, an output's temporary, a checkpoint), then resumed to the bytes of
an uninterrupted run; and two runs started at once into one ``--out``.

The kills wait for events, not for a fraction of a reference run's duration: on a loaded machine
a timed kill lands after the run ended, and nothing is tested."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers import journal_records, output_bytes, processes_with, scan_folder, small_config

pytestmark = pytest.mark.slow

#: How often a killed run's ``--out`` is looked at for its stage (seconds).
POLL_S = 0.005


def _complete_argv(model: Path, src: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "diffssc.cli", "complete", str(src), "--model", str(model), "--steps", "2",
            "--seed", "5", "--out", str(out)]


def _run_killed_on(argv: list[str], reached: Callable[[], bool], log: Path) -> tuple[int, str]:
    """Run ``argv``, SIGKILL it as soon as ``reached()`` holds; its return code (``-SIGKILL``
    when it was killed) and its stderr."""
    with open(log, "wb") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        while proc.poll() is None:
            if reached():
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(POLL_S)
        rc = proc.wait()
    return rc, log.read_text(errors="replace")[-2000:]


def _kill_loop(stages: tuple[str, ...], argv: Callable[[], list[str]],
               event: Callable[[str], Callable[[], bool]], logs: Path) -> None:
    """One run per stage, each killed at its stage (``event(stage)``, made from the state the
    folder is in when the run starts); every run must really be killed."""
    runs = []
    for i, stage in enumerate(stages):
        rc, err = _run_killed_on(argv(), event(stage), logs / f"run{i}.err")
        runs.append((stage, rc, err))
    assert [rc for _, rc, _ in runs] == [-signal.SIGKILL] * len(stages), runs


def _inodes(folder: Path) -> dict[str, int]:
    """``{path: inode}`` of every file under ``folder`` (a file replaced by a rename gets a new inode)."""
    found = {}
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                found[os.path.join(root, name)] = os.stat(os.path.join(root, name)).st_ino
            except FileNotFoundError:
                continue  # renamed or removed between the listing and the stat
    return found


def _something_new(folder: Path) -> Callable[[], bool]:
    """Whether a file under ``folder`` (a temporary included) appeared or was replaced since this call."""
    before = _inodes(folder)
    return lambda: any(before.get(p) != ino for p, ino in _inodes(folder).items())


def _json_lines(path: Path) -> list[dict]:
    """The records of a JSON-lines file (a line torn mid-append skipped; none when missing)."""
    records = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _done_records(out: Path) -> int:
    return sum(r.get("kind") == "done" for r in _json_lines(out / "journal.jsonl"))


#: Where each killed completion run (4 scans) dies, in turn: once its journal's header is
#: written (the model loaded, the first scan under way), at the first new output or temporary of
#: a scan (its outputs half written, no record), once one more scan is recorded done (the next
#: under way). The last run resumes from there.
COMPLETION_STAGES = ("journal", "output", "record")


def _completion_event(out: Path, stage: str) -> Callable[[], bool]:
    if stage == "journal":
        return (out / "journal.jsonl").is_file
    if stage == "output":
        return _something_new(out / "sequences")
    done = _done_records(out)
    return lambda: _done_records(out) > done


def test_kill9_at_each_stage_of_a_completion_run_resumes_to_the_same_bytes(tiny_model, tmp_path):
    src = scan_folder(tmp_path / "data", 4)
    ref = tmp_path / "ref"
    assert subprocess.run(_complete_argv(tiny_model["model"], src, ref), capture_output=True).returncode == 0
    out = tmp_path / "out"
    _kill_loop(COMPLETION_STAGES, lambda: _complete_argv(tiny_model["model"], src, out),
               lambda stage: _completion_event(out, stage), tmp_path)
    final = subprocess.run(_complete_argv(tiny_model["model"], src, out), capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    assert output_bytes(out) == output_bytes(ref)
    assert not [p for p in out.rglob("*.tmp")]
    done = [r["scan"] for r in journal_records(out)[1:] if r["kind"] == "done"]
    assert sorted(set(done)) == ["00/000000", "00/000001", "00/000002", "00/000003"]


def _train_argv(cfg: Path, data: Path, out: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "diffssc.cli", "train", "segmenter", "--config", str(cfg), "--data", str(data),
            "--out", str(out), *(["--resume"] if resume else [])]


#: Where each killed training run (8 steps, a checkpoint after each) dies, in turn: at the first
#: new file (or temporary) of a checkpoint (written halfway, ``latest.json`` not yet moved: the
#: next run starts afresh), once ``latest.json`` names a newer checkpoint (the next run resumes),
#: once a step newer than any logged or saved is logged (trained, not yet saved). The last run
#: resumes from there.
TRAINING_STAGES = ("checkpoint", "latest", "logged")


def _latest_step(out: Path) -> int:
    records = _json_lines(out / "checkpoints" / "latest.json")
    return int(records[0]["step"]) if records else 0


def _training_event(out: Path, stage: str) -> Callable[[], bool]:
    if stage == "checkpoint":
        return _something_new(out / "checkpoints")
    if stage == "latest":
        saved = _latest_step(out)
        return lambda: _latest_step(out) > saved
    seen = max([_latest_step(out)] + [int(r.get("step", 0)) for r in _json_lines(out / "metrics.jsonl")])
    return lambda: any(int(r.get("step", 0)) > seen for r in _json_lines(out / "metrics.jsonl"))


def test_kill9_at_each_stage_of_a_training_run_resumes_to_the_same_weights(tiny_model, tmp_path):
    from diffssc.checkpoint import latest_checkpoint, load_checkpoint

    d = small_config("segmenter", steps=8).to_dict()
    d["training"]["segmenter"].update({"ckpt_interval": 1, "log_interval": 1})
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(d))
    data = tiny_model["data"]
    ref = tmp_path / "ref"
    assert subprocess.run(_train_argv(cfg, data, ref, False), capture_output=True).returncode == 0
    out = tmp_path / "out"
    _kill_loop(TRAINING_STAGES, lambda: _train_argv(cfg, data, out, latest_checkpoint(out) is not None),
               lambda stage: _training_event(out, stage), tmp_path)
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
