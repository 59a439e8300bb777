"""Training tests on a tiny synthetic dataset: resume bit-for-bit, CLI entry, metrics, validation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from diffssc.checkpoint import latest_checkpoint, load_checkpoint
from diffssc.config import Config, load_config
from diffssc.train import train, train_main


def synth_root(base: Path) -> Path:
    """Two 6-frame synthetic sequences (GT points for frames 0 and 5), generated once."""
    from diffssc_runtime.groundtruth import GroundTruthConfig, build_ground_truth
    from diffssc_runtime.synth.lidar import LidarConfig
    from diffssc_runtime.synth.sequence import SynthConfig, write_sequence

    root = base / "diffssc_synth"
    if not (root / "done").exists():
        for k, seq in enumerate(("00", "01")):
            write_sequence(root, seq, SynthConfig(seed=k, frames=6, lidar=LidarConfig(beams=16, azimuth_steps=400)))
            build_ground_truth(root, seq, GroundTruthConfig(volumes=("kitti",)))
        (root / "done").write_text("ok")
    return root


@pytest.fixture(scope="session")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_root(tmp_path_factory.getbasetemp())


def small_config(net: str, steps: int = 40, batch: int = 1) -> Config:
    cfg = load_config("tiny")
    d = cfg.to_dict()
    d["upsample"] = {"num_points": 200, "repeats": 2}
    d["refiner"]["num_points"] = 150
    d["segmenter"]["max_points"] = 800
    tc = d["training"][net]
    tc.update({"max_steps": steps, "batch_size": batch, "ckpt_interval": 10, "val_interval": 0, "lr_schedule": "cosine"})
    return Config.from_dict(d)


@pytest.mark.parametrize("net", ["diffusion", "segmenter"])
def test_resume_is_bit_for_bit(net: str, data_root: Path, tmp_path: Path) -> None:
    cfg = small_config(net, steps=40)
    full, part = tmp_path / "full", tmp_path / "part"
    train(net, cfg, data_root, full, progress=False)
    train(net, cfg, data_root, part, max_steps=20, progress=False)  # "killed" after step 20
    assert load_checkpoint(latest_checkpoint(part)).step == 20
    train(net, cfg, data_root, part, resume=True, progress=False)
    a = load_checkpoint(latest_checkpoint(full)).weights
    b = load_checkpoint(latest_checkpoint(part)).weights
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    recs = [json.loads(line) for line in (part / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 41))


def test_cli_entry_metrics_and_validation(data_root: Path, tmp_path: Path) -> None:
    cfg = small_config("diffusion", steps=3)
    d = cfg.to_dict()
    d["training"]["diffusion"]["val_interval"] = 3
    d["training"]["diffusion"]["val_sampler_steps"] = 2
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "run"
    ns = argparse.Namespace(net="diffusion", config=str(path), data=str(data_root), out=str(out), resume=False, max_steps=None)
    assert train_main(ns) == 0
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    for key in ("l2", "p_mean", "p_var", "s_mean", "s_var", "s_skew", "total", "lr", "step_s"):
        assert key in recs[0]
    val = [r for r in recs if "val_iou" in r]
    assert val and 0.0 <= val[0]["val_iou"] <= 1.0 and "val_chamfer" in val[0]
    assert Config.from_json((out / "config.json").read_text()).to_dict() == d


def test_refiner_trains_and_validates(data_root: Path, tmp_path: Path) -> None:
    cfg = small_config("refiner", steps=4)
    d = cfg.to_dict()
    d["training"]["refiner"]["val_interval"] = 4
    res = train("refiner", Config.from_dict(d), data_root, tmp_path / "ref", progress=False)
    assert res["step"] == 4 and res["last"]["chamfer"] > 0 and "iou" in res["val"]
