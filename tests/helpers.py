"""Helpers shared by the test modules (not a test module): the tiny synthetic dataset and the
small training configs."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from diffssc.config import Config, load_config


def synth_root(base: Path) -> Path:
    """Two 6-frame synthetic sequences (GT points for frames 0 and 5), generated once."""
    from diffssc_runtime.scoring.groundtruth import GroundTruthConfig, build_ground_truth
    from diffssc_runtime.synth.lidar import LidarConfig
    from diffssc_runtime.synth.sequence import SynthConfig, write_sequence

    root = base / "diffssc_synth"
    if not (root / "done").exists():
        for k, seq in enumerate(("00", "01")):
            write_sequence(root, seq, SynthConfig(seed=k, frames=6, lidar=LidarConfig(beams=16, azimuth_steps=400)))
            build_ground_truth(root, seq, GroundTruthConfig(volumes=("kitti",)))
        (root / "done").write_text("ok")
    return root


def small_config(net: str, steps: int = 40, batch: int = 1) -> Config:
    cfg = load_config("tiny")
    d = cfg.to_dict()
    d["upsample"] = {"num_points": 200, "repeats": 2}
    d["refiner"]["num_points"] = 150
    d["segmenter"]["max_points"] = 800
    tc = d["training"][net]
    tc.update({"max_steps": steps, "batch_size": batch, "ckpt_interval": 10, "val_interval": 0, "lr_schedule": "cosine"})
    return Config.from_dict(d)


def small_scan(seed: int = 0) -> np.ndarray:
    """A small synthetic scan (16 beams x 400 azimuth steps, about 6k points) ``[N, 4]``."""
    from diffssc_runtime.synth.lidar import LidarConfig
    from diffssc_runtime.synth.sequence import SynthConfig, synthetic_scan

    return synthetic_scan(cfg=SynthConfig(seed=seed, frames=1, lidar=LidarConfig(beams=16, azimuth_steps=400)))[0]


def scan_folder(root: Path, n: int, seq: str = "00") -> Path:
    """``root/sequences/SEQ/velodyne/`` with ``n`` small scans; returns ``root/sequences/SEQ``."""
    from diffssc_runtime.io import kitti

    folder = root / "sequences" / seq / "velodyne"
    for i in range(n):
        kitti.write_scan(folder / f"{i:06d}.bin", small_scan(i))
    return folder.parent


def output_bytes(out: Path) -> dict[str, bytes]:
    """Every output file's bytes under ``out/sequences`` (the journal excluded: it records timings)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "sequences").rglob("*")) if p.is_file()}


def processes_with(*needles: bytes) -> dict[int, bytes]:
    """``{pid: command line}`` of the running processes whose command line holds any of ``needles``."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if any(n in cmd for n in needles):
                found[int(entry.name)] = cmd
    return found


def temporaries(out: Path) -> list[Path]:
    """Temporary files left anywhere under ``out``."""
    return [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def journal_records(out: Path, name: str = "journal.jsonl") -> list[dict]:
    """The records of a run's journal, header first."""
    import json

    return [json.loads(line) for line in (out / name).read_text().splitlines()]


class RecordingSession:
    """Stands in for a graph session (``run(feed) -> dict``) and records copies of every call's
    feed (only the ``inputs`` named, all when None) and outputs, so a test sees what the
    pipeline fed the graph and what came back."""

    def __init__(self, session: Any, inputs: tuple[str, ...] | None = None) -> None:
        self.session = session
        self.inputs = inputs
        self.calls: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]] = []

    def run(self, feed: dict[str, np.ndarray], resident: dict | None = None) -> dict[str, np.ndarray]:
        """Run the wrapped session and record the call (the resident inputs with the feed)."""
        out = self.session.run(feed, resident)
        given = {**feed, **{k: v for k, v in (resident or {}).items() if isinstance(v, np.ndarray)}}
        kept = {k: np.array(v) for k, v in given.items() if self.inputs is None or k in self.inputs}
        self.calls.append((kept, {k: np.array(v) for k, v in out.items()}))
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.session, name)


@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[None]:
    """``folder`` made unwritable (``chmod``; for root, which ignores modes, ``chattr +i``)."""
    import pytest

    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)
        return
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
        pytest.skip("running as root without chattr +i: cannot make a folder read-only")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=True)


def cli_rc(argv: list[str]) -> int:
    """``diffssc.cli.main(argv)``'s exit code; argparse refusals (a flag's type) exit through SystemExit."""
    from diffssc.cli import main

    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def refused(argv: list[str], capsys: Any, *needles: str) -> str:
    """Run ``diffssc argv`` in-process and assert the refusal: exit code 2, each of ``needles`` in
    stderr, no traceback; returns stderr."""
    rc = cli_rc(argv)
    err = capsys.readouterr().err
    assert rc == 2, (rc, err)
    for n in needles:
        assert n in err, (n, err)
    assert "Traceback" not in err
    return err
