"""Training tests on a tiny synthetic dataset: resume bit-for-bit, CLI entry, metrics, validation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from diffssc.checkpoint import latest_checkpoint, load_checkpoint
from diffssc.config import Config
from diffssc.train import TrainOptions, train, train_main
from helpers import small_config, synth_root


@pytest.fixture(scope="session")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_root(tmp_path_factory.getbasetemp())


@pytest.mark.parametrize("net", ["diffusion", "segmenter"])
def test_resume_is_bit_for_bit(net: str, data_root: Path, tmp_path: Path) -> None:
    cfg = small_config(net, steps=40)
    full, part = tmp_path / "full", tmp_path / "part"
    train(net, cfg, data_root, full, TrainOptions(progress=False))
    train(net, cfg, data_root, part, TrainOptions(max_steps=20, progress=False))  # "killed" after step 20
    assert load_checkpoint(latest_checkpoint(part)).step == 20
    train(net, cfg, data_root, part, TrainOptions(resume=True, progress=False))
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
    ns = argparse.Namespace(net="diffusion", config=str(path), data=str(data_root), out=str(out), resume=False, max_steps=None,
                            device=None, precision=None, workers=None)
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
    res = train("refiner", Config.from_dict(d), data_root, tmp_path / "ref", TrainOptions(progress=False))
    assert res["step"] == 4 and res["last"]["chamfer"] > 0 and "iou" in res["val"]
