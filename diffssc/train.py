"""Training of the segmenter, the diffusion model (condition encoder + denoiser) and the refiner.

``diffssc train {segmenter,diffusion,refiner} --config NAME_OR_FILE --data DIR --out DIR
[--resume] [--max-steps N]`` (docs/training.md). AdamW; checkpoints (``diffssc.checkpoint``)
hold weights, config, optimizer and RNG state so ``--resume`` continues bit for bit; every loss
term is logged to ``OUT/metrics.jsonl``. Multi-process with ``torchrun`` (DDP; gloo on CPU,
nccl on CUDA): rank ``r`` of ``W`` takes a shard of ``batch_size`` scans of the global batch of
``W * batch_size``; the loss is the MEAN OVER SCANS of a per-scan loss, so the DDP gradient
average equals the single-process gradient of the whole global batch (row-local LayerNorm makes
the nets batch-independent).

Per-scan losses:

- segmenter: weighted cross-entropy (inverse sqrt class frequency of the training scans, class 0
  ignored) over the scan's points.
- diffusion: :func:`diffssc.losses.diffusion_loss` (Eq. regularization) over the scan's points,
  i.e. the global moments are taken per scan (the scene), not over the pooled batch; needed for
  DDP == single process, and the natural reading of "global" (the whole generated scene).
- refiner: symmetric Chamfer distance between the scan's ``k N`` refined points and its target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from diffssc_runtime.errors import InputError

from .checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint, set_rng_state
from .config import NETS, Config, TrainConfig, load_config
from .data import KittiFrames, diffusion_batch, global_batch_indices, refiner_batch, sample_rng, segmenter_batch
from .diffusion import LocalAnisotropicDiffusion
from .losses import diffusion_loss
from .models import DiffusionModel, Refiner, Segmenter, chamfer_distance, class_weights, maps_to_torch, propagate, segmentation_loss

__all__ = ["train_main", "train", "build_model", "lr_at", "Task", "make_task"]


def build_model(net: str, config: Config) -> nn.Module:
    """A freshly initialised net (``torch.manual_seed`` it first for reproducible weights)."""
    if net == "segmenter":
        return Segmenter(config.segmenter, config.num_classes)
    if net == "diffusion":
        return DiffusionModel(config)
    if net == "refiner":
        return Refiner(config.refiner, config.num_classes)
    raise InputError(f"unknown net {net!r}; choose one of {', '.join(NETS)}")


def lr_at(step: int, tc: TrainConfig, total: int) -> float:
    """Learning rate of ``step``: linear warm-up, then constant or cosine to ``lr * min_lr_ratio``."""
    if tc.warmup_steps and step < tc.warmup_steps:
        return tc.lr * (step + 1) / tc.warmup_steps
    if tc.lr_schedule == "constant":
        return tc.lr
    span = max(total - tc.warmup_steps, 1)
    u = min(max(step - tc.warmup_steps, 0) / span, 1.0)
    return tc.lr * (tc.min_lr_ratio + (1 - tc.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * u)))


def _split(x: Tensor, sizes: list[int]) -> list[Tensor]:
    return list(torch.split(x, sizes, dim=0))


@dataclass
class Task:
    """What differs between the three nets: batch building, loss, validation."""

    net: str
    config: Config
    train_set: KittiFrames
    val_set: KittiFrames | None
    make_batch: Callable[[list[dict[str, Any]], list[np.random.Generator]], dict[str, Any]]
    loss: Callable[[nn.Module, dict[str, Any]], tuple[Tensor, dict[str, Tensor]]]
    validate: Callable[[nn.Module], dict[str, float]]
    extra: dict[str, Any]


def _seg_loss_fn(weights: Tensor) -> Callable[[nn.Module, dict[str, Any]], tuple[Tensor, dict[str, Tensor]]]:
    def loss(model: nn.Module, b: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        logits = model(torch.from_numpy(b["scan"]), maps_to_torch(b["maps"]))  # [N, C]
        labels = torch.from_numpy(b["labels"])
        per = [segmentation_loss(lg, lb, weights) for lg, lb in zip(_split(logits, b["sizes"]), _split(labels, b["sizes"]))]
        total = torch.stack(per).mean()
        return total, {"ce": total}

    return loss


def _diffusion_loss(config: Config) -> Callable[[nn.Module, dict[str, Any]], tuple[Tensor, dict[str, Tensor]]]:
    def loss(model: nn.Module, b: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        eps_pred = model(
            torch.from_numpy(b["y_t"]), torch.from_numpy(b["t"]), torch.from_numpy(b["cond_x"]),
            maps_to_torch(b["cond_maps"]), maps_to_torch(b["maps"]),
        )  # [N, 3 + C]
        eps = torch.from_numpy(b["eps"])
        terms = [diffusion_loss(p, e, config.loss) for p, e in zip(_split(eps_pred, b["sizes"]), _split(eps, b["sizes"]))]
        names = ("l2", "p_mean", "p_var", "s_mean", "s_var", "s_skew", "total")
        mean = {n: torch.stack([getattr(t, n) for t in terms]).mean() for n in names}
        return mean["total"], mean

    return loss


def _refiner_loss(config: Config) -> Callable[[nn.Module, dict[str, Any]], tuple[Tensor, dict[str, Tensor]]]:
    def loss(model: nn.Module, b: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        x = torch.from_numpy(b["x"])
        offsets = model(x, maps_to_torch(b["maps"]))  # [N, k, 3]
        per = []
        for xs, off, tgt in zip(_split(x, b["sizes"]), _split(offsets, b["sizes"]), b["targets"]):
            pts, _ = propagate(xs[:, :3], xs[:, 3:], off)  # [N k, 3]
            per.append(chamfer_distance(pts, torch.from_numpy(tgt)))
        total = torch.stack(per).mean()
        return total, {"chamfer": total}

    return loss


def _val_items(ds: KittiFrames | None, n: int) -> list[dict[str, Any]]:
    if ds is None:
        return []
    count = len(ds) if n <= 0 else min(n, len(ds))
    return [ds[i] for i in range(count)]


def _point_miou(pred: np.ndarray, target: np.ndarray, num_classes: int) -> dict[str, float]:
    mask = target != 0
    conf = np.bincount(pred[mask] * num_classes + target[mask], minlength=num_classes**2).reshape(num_classes, num_classes)
    tp = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - tp
    present = conf.sum(0)[1:] > 0
    iou = (tp / np.maximum(union, 1))[1:]
    return {"miou": float(iou[present].mean()) if present.any() else 0.0, "accuracy": float(tp.sum() / max(mask.sum(), 1))}


def _ssc_scores(points: np.ndarray, labels: np.ndarray, item: dict[str, Any], train_set: KittiFrames) -> dict[str, float]:
    """Completion IoU / mIoU in V_kitti against the frame's SSC voxels (runtime/metrics.py) and
    the Chamfer distance to its GT points; {} when the frame has no voxel files."""
    from diffssc_runtime import classes, formats, metrics

    seq, frame = item["name"].split("/")
    vdir = train_set.root / "sequences" / seq / "voxels"
    lab, inv = vdir / f"{frame}.label", vdir / f"{frame}.invalid"
    out: dict[str, float] = {}
    if "gt_points" in item:
        out["chamfer"] = float(metrics.chamfer_distance(points[:, :3], item["gt_points"]))
    if lab.is_file() and inv.is_file():
        target = classes.ssc_map(formats.read_voxel_label(lab, formats.V_KITTI))
        invalid = formats.read_voxel_bits(inv, formats.V_KITTI)
        pred = metrics.voxelize_prediction(points[:, :3], labels, formats.V_KITTI)
        s = metrics.ssc_scores(metrics.confusion_matrix(pred, target, invalid, num_classes=len(classes.CLASS_NAMES)))
        out.update({"iou": s.iou, "miou": s.miou})
    return out


def _mean_dicts(ds: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for d in ds for k in d})
    return {k: float(np.mean([d[k] for d in ds if k in d])) for k in keys}


def make_task(net: str, config: Config, data_root: str | Path) -> Task:
    """Datasets, batch builder, loss and validation of ``net``."""
    dc = config.data
    need_gt = net != "segmenter"
    train_set = KittiFrames(data_root, dc.train_sequences, dc.max_range, require_gt=need_gt)
    val_set = None
    have = [s for s in dc.val_sequences if (Path(data_root) / "sequences" / s).is_dir()]
    if have:
        try:
            val_set = KittiFrames(data_root, have, dc.max_range, require_gt=need_gt)
        except InputError:
            val_set = None
    c = config.num_classes
    if net == "segmenter":
        weights = torch.from_numpy(class_weights(train_set.label_counts(c)))

        def validate(model: nn.Module) -> dict[str, float]:
            items = _val_items(val_set, dc.val_frames)
            if not items:
                return {}
            b = segmenter_batch(items, [np.random.default_rng([config.training.segmenter.seed, 7, j]) for j in range(len(items))], config)
            with torch.no_grad():
                pred = model(torch.from_numpy(b["scan"]), maps_to_torch(b["maps"])).argmax(1).numpy()
            return _point_miou(pred, b["labels"], c)

        return Task(net, config, train_set, val_set, lambda it, r: segmenter_batch(it, r, config), _seg_loss_fn(weights),
                    validate, {"class_weights": weights.tolist()})
    if net == "diffusion":
        diff = LocalAnisotropicDiffusion(config.diffusion)

        def validate(model: nn.Module) -> dict[str, float]:
            from diffssc_runtime.upsample import upsample_scan

            from .data import diffusion_example
            from .models import complete_scan

            scores = []
            for j, item in enumerate(_val_items(val_set, dc.val_frames)):
                ex = diffusion_example(item, np.random.default_rng([config.training.diffusion.seed, 7, j]), config, diff)
                anchor = upsample_scan(ex["cond_x"], config.upsample.num_points, config.upsample.repeats, seed=j)
                y0 = complete_scan(model, config, ex["cond_x"], anchor, steps=config.training.diffusion.val_sampler_steps, seed=j)
                scores.append(_ssc_scores(y0[:, :3], y0[:, 3:].argmax(1), item, train_set))
            return _mean_dicts(scores)

        return Task(net, config, train_set, val_set, lambda it, r: diffusion_batch(it, r, config, diff), _diffusion_loss(config),
                    validate, {})
    if net == "refiner":

        def validate(model: nn.Module) -> dict[str, float]:
            scores = []
            for j, item in enumerate(_val_items(val_set, dc.val_frames)):
                b = refiner_batch([item], [np.random.default_rng([config.training.refiner.seed, 7, j])], config)
                x = torch.from_numpy(b["x"])
                with torch.no_grad():
                    pts, probs = propagate(x[:, :3], x[:, 3:], model(x, maps_to_torch(b["maps"])))
                scores.append(_ssc_scores(pts.numpy(), probs.argmax(1).numpy(), item, train_set))
            return _mean_dicts(scores)

        return Task(net, config, train_set, val_set, lambda it, r: refiner_batch(it, r, config), _refiner_loss(config), validate, {})
    raise InputError(f"unknown net {net!r}; choose one of {', '.join(NETS)}")


def _dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop records logged after the checkpoint we resume from (they will be redone)."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    path.write_text("".join(ln + "\n" for ln in keep))


def total_steps(tc: TrainConfig, n_frames: int, world: int) -> int:
    """Optimiser steps of the run: ``max_steps`` or ``epochs`` over the global batch."""
    if tc.max_steps > 0:
        return tc.max_steps
    if tc.epochs > 0:
        return max(1, math.ceil(tc.epochs * n_frames / (tc.batch_size * world)))
    raise InputError("training needs max_steps > 0 or epochs > 0")


def train(
    net: str,
    config: Config,
    data_root: str | Path,
    out_dir: str | Path,
    resume: bool = False,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``net``; returns {"step", "last": last logged record, "val": last validation}.

    ``max_steps`` stops early at that global step (the lr schedule still follows the config, so
    a stopped run resumed with ``resume=True`` equals an uninterrupted one bit for bit).
    """
    if net not in NETS:
        raise InputError(f"unknown net {net!r}; choose one of {', '.join(NETS)}")
    rank, world = _dist_env()
    distributed = world > 1
    if distributed and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    tc: TrainConfig = getattr(config.training, net)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    task = make_task(net, config, data_root)
    torch.manual_seed(tc.seed)
    model = build_model(net, config)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    start = 0
    metrics_path = out / "metrics.jsonl"
    if resume:
        ckpt_dir = latest_checkpoint(out)
        if ckpt_dir is None:
            raise InputError(f"--resume: no checkpoint in {out / 'checkpoints'} (start without --resume)")
        ck = load_checkpoint(ckpt_dir)
        if ck.net != net:
            raise InputError(f"--resume: {ckpt_dir} holds a {ck.net!r} checkpoint, not {net!r}")
        model.load_state_dict(ck.weights)
        assert ck.state is not None
        opt.load_state_dict(ck.state["optimizer"])
        set_rng_state(ck.state["rng"])
        start = int(ck.state["step"])
        if rank == 0:
            _truncate_metrics(metrics_path, start)
    elif rank == 0 and metrics_path.exists():
        metrics_path.unlink()
    if rank == 0:
        (out / "config.json").write_text(config.to_json())
    ddp_model: nn.Module = nn.parallel.DistributedDataParallel(model) if distributed else model
    total = total_steps(tc, len(task.train_set), world)
    stop = total if max_steps is None else min(total, int(max_steps))
    gb = tc.batch_size * world
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=stop, initial=start, desc=f"train {net}", unit="step", dynamic_ncols=True, file=sys.stderr)
    last: dict[str, Any] = {}
    val: dict[str, float] = {}
    for step in range(start, stop):
        t0 = time.perf_counter()
        lr = lr_at(step, tc, total)
        for g in opt.param_groups:
            g["lr"] = lr
        idx = global_batch_indices(len(task.train_set), gb, step, tc.seed)
        mine = range(rank * tc.batch_size, (rank + 1) * tc.batch_size)
        batch = task.make_batch([task.train_set[idx[j]] for j in mine], [sample_rng(tc.seed, step, j) for j in mine])
        t_data = time.perf_counter() - t0
        model.train()
        loss, terms = task.loss(ddp_model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip) if tc.grad_clip > 0 else torch.tensor(0.0)
        opt.step()
        vals = torch.stack([v.detach() for v in terms.values()] + [gnorm.detach().reshape(())])
        if distributed:
            torch.distributed.all_reduce(vals)
            vals = vals / world
        done = step + 1
        record = {"step": done, "lr": lr, **{k: float(v) for k, v in zip(list(terms) + ["grad_norm"], vals.tolist())},
                  "step_s": round(time.perf_counter() - t0, 4), "data_s": round(t_data, 4)}
        last = record
        if rank == 0 and tc.log_interval and (done % tc.log_interval == 0 or done == stop):
            _append_jsonl(metrics_path, record)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        if tc.val_interval and (done % tc.val_interval == 0 or done == stop):
            if rank == 0:
                model.eval()
                val = task.validate(model)
                if val:
                    _append_jsonl(metrics_path, {"step": done, **{f"val_{k}": v for k, v in val.items()}})
            if distributed:
                torch.distributed.barrier()
        if rank == 0 and ((tc.ckpt_interval and done % tc.ckpt_interval == 0) or done == stop):
            save_checkpoint(out, net, done, model, opt, config, task.extra)
        if distributed:
            torch.distributed.barrier()
    if bar is not None:
        bar.close()
    return {"step": stop, "last": last, "val": val}


def train_main(args: argparse.Namespace) -> int:
    """Entry point of ``diffssc train`` (argparse Namespace from ``diffssc.cli``)."""
    config = load_config(args.config)
    result = train(args.net, config, args.data, args.out, resume=bool(args.resume), max_steps=args.max_steps)
    if _dist_env()[0] == 0:
        print(json.dumps({"net": args.net, "step": result["step"], "last": result["last"], "val": result["val"]}), file=sys.stderr)
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0
