"""Training tests on a tiny synthetic dataset: resume bit-for-bit, CLI entry, metrics, validation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import small_config, synth_root

from diffssc.checkpoint import latest_checkpoint, load_checkpoint
from diffssc.config import Config
from diffssc.train import TrainOptions, train, train_main, with_overrides


@pytest.fixture(scope="session")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_root(tmp_path_factory.getbasetemp())


@pytest.mark.slow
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
                            device=None, precision=None, workers=None, init=None)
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
    assert res["step"] == 4 and res["last"]["chamfer_sq"] > 0 and "iou" in res["val"]


def _cli_args(net: str, cfg: Config, path: Path, data_root: Path, out: Path, **kw: object) -> argparse.Namespace:
    path.write_text(cfg.to_json())
    base = dict(net=net, config=str(path), data=str(data_root), out=str(out), resume=False, max_steps=None,
                device=None, precision=None, workers=None, init=None)
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.mark.slow
def test_workers_and_resume_give_the_same_weights(data_root: Path, tmp_path: Path) -> None:
    """`--device cpu --workers 2` (DataLoader worker processes building the batches), stopped
    at step 3 and resumed, equals one in-process run: the batches depend on the step alone."""
    cfg = small_config("diffusion", steps=6, batch=2)
    train("diffusion", cfg, data_root, tmp_path / "plain", TrainOptions(progress=False))
    ns = _cli_args("diffusion", cfg, tmp_path / "cfg.json", data_root, tmp_path / "workers", device="cpu", workers=2, max_steps=3)
    assert train_main(ns) == 0
    ns.resume, ns.max_steps = True, None
    assert train_main(ns) == 0
    a = load_checkpoint(latest_checkpoint(tmp_path / "plain")).weights
    b = load_checkpoint(latest_checkpoint(tmp_path / "workers")).weights
    for k in a:
        assert torch.equal(a[k], b[k]), k
    saved = Config.from_json((tmp_path / "workers" / "config.json").read_text()).training.diffusion
    assert (saved.device, saved.workers) == ("cpu", 2)
    recs = [json.loads(line) for line in (tmp_path / "workers" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 7))
    for r in recs:
        assert r["build_s"] > 0 and 0 <= r["data_s"] <= r["step_s"] and 0 <= r["data_share"] <= 1


def test_unavailable_device_and_cpu_bf16_are_refused(data_root: Path, tmp_path: Path) -> None:
    from diffssc.cli import main

    cfg = small_config("diffusion", steps=1)
    path = tmp_path / "cfg.json"
    path.write_text(cfg.to_json())
    common = ["train", "diffusion", "--config", str(path), "--data", str(data_root)]
    if not torch.cuda.is_available():
        assert main(common + ["--out", str(tmp_path / "a"), "--device", "cuda"]) == 2
    assert main(common + ["--out", str(tmp_path / "b"), "--device", "tpu"]) == 2
    assert main(common + ["--out", str(tmp_path / "c"), "--device", "cpu", "--precision", "bf16"]) == 2
    assert not (tmp_path / "c" / "checkpoints").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_training_checkpoints_resume_on_cpu(precision: str, data_root: Path, tmp_path: Path) -> None:
    """`--device cuda` trains on the GPU (workers, pinned memory), saves device-free checkpoints
    that load and resume on the CPU, and its loss follows the CPU run's."""
    cfg = small_config("diffusion", steps=4, batch=2)
    ns = _cli_args("diffusion", cfg, tmp_path / "cfg.json", data_root, tmp_path / "gpu", device="cuda",
                   precision=precision, workers=1, max_steps=2)
    assert train_main(ns) == 0
    ck = load_checkpoint(latest_checkpoint(tmp_path / "gpu"))
    assert all(v.device.type == "cpu" for v in ck.weights.values())
    resumed = Config.from_dict({**cfg.to_dict()})
    res = train("diffusion", with_overrides(resumed, "diffusion", device="cpu"), data_root, tmp_path / "gpu",
                TrainOptions(resume=True, progress=False))
    assert res["step"] == 4 and res["device"] == "cpu"
    cpu = train("diffusion", cfg, data_root, tmp_path / "cpu", TrainOptions(max_steps=2, progress=False))
    gpu_first = [json.loads(line) for line in (tmp_path / "gpu" / "metrics.jsonl").read_text().splitlines()][0]
    assert abs(gpu_first["total"] - json.loads((tmp_path / "cpu" / "metrics.jsonl").read_text().splitlines()[0])["total"]) < 0.05 * abs(gpu_first["total"])
    assert cpu["step"] == 2


def test_crops_keep_the_scene_density_inside_the_box(data_root: Path) -> None:
    """data.crop_size: the diffusion target keeps exactly the scene-density draw inside the box
    around a condition point, the condition keeps the box + margin, the refiner its own box."""
    from diffssc.data import KittiFrames, diffusion_example, refiner_batch
    from diffssc.diffusion import LocalAnisotropicDiffusion

    base = small_config("diffusion")
    d = base.to_dict()
    d["data"].update({"crop_size": 6.0, "crop_margin": 1.0})
    d["upsample"] = {"num_points": 2000, "repeats": 2}
    cropped = Config.from_dict(d)
    diff = LocalAnisotropicDiffusion(cropped.diffusion)
    item = KittiFrames(data_root, ["00"])[0]
    full = diffusion_example(item, np.random.default_rng(3), base, diff)
    ex = diffusion_example(item, np.random.default_rng(3), cropped, diff)
    assert full["y"].shape[0] == base.upsample.total and ex["y"].shape[0] < cropped.upsample.total
    centre = None
    for c in ex["cond_x"][:, :2]:  # the centre is a condition point: y within 3 m, cond within 4 m
        if np.all(np.abs(ex["y"][:, :2] - c) <= 3.0 + 1e-6) and np.all(np.abs(ex["cond_x"][:, :2] - c) <= 4.0 + 1e-6):
            centre = c
            break
    assert centre is not None
    assert ex["y"].shape[0] > 0.5 * cropped.upsample.total * np.mean(np.all(np.abs(item["gt_points"][:, :2] - centre) <= 3.0, 1))
    rb = refiner_batch([item], [np.random.default_rng(4)], cropped)
    x, tgt = rb["x"][:, :2], rb["targets"][0][:, :2]
    assert np.ptp(x, axis=0).max() <= 6.0 + 1.0 and np.ptp(tgt, axis=0).max() <= 6.0 + 1e-6
    assert tgt.shape[0] > 3 * x.shape[0]  # k = 6 times the input density, same box
