"""`diffssc bench train`: one diffusion training step, today's trainer against the previous one,
on the same batch and the same weights, side by side in one run.

- ``step_s`` = ``forward_s`` (forward + loss) + ``backward_s`` + the AdamW step, with the
  training conv (``diffssc.sparse.sparse_conv_train``, one ``index_add_`` per conv);
- ``baseline_step_s``: the same batch without the ``*_slots`` index, i.e. every conv through
  the export plan (per-block gathers), which is how the previous trainer ran;
- ``data_s``: building the batch in numpy (what a ``DataLoader`` worker does; the previous
  trainer did it synchronously, so its step cost ``baseline_step_s + data_s``);
- ``loss`` / ``baseline_loss`` on the same weights (equal up to float summation order).

Medians over ``--repeats``, the two paths alternating. ``--curve N`` also trains N steps from one
initialisation along both paths on the same batches and reports both loss curves.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffssc_runtime.sparse.plan import ConvPlan

from .config import Config, load_config
from .data import sample_rng
from .devices import resolve_device
from .sparse import SLOTS
from .tasks import DiffusionTask, build_model
from .tensors import tensorize

__all__ = ["bench_train", "bench_train_main", "bench_data"]


def bench_data(base: Path) -> Path:
    """A one-sequence synthetic dataset (6 full-resolution frames, GT for frames 0 and 5)."""
    from diffssc_runtime.scoring.groundtruth import GroundTruthConfig, build_ground_truth
    from diffssc_runtime.synth.sequence import SynthConfig, write_sequence

    write_sequence(base, "00", SynthConfig(seed=0, frames=6))
    build_ground_truth(base, "00", GroundTruthConfig(volumes=("kitti",)))
    return base


def _plan_only(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch as the previous trainer saw it: no training-conv slot index."""
    out = dict(batch)
    for key in ("maps", "cond_maps"):
        out[key] = {k: v for k, v in batch[key].items() if ConvPlan.conv_of(k, SLOTS) is None}
    return out


def _timed_step(task: DiffusionTask, model: torch.nn.Module, opt: torch.optim.Optimizer, b: dict[str, Any],
                sync: Any) -> tuple[float, float, float, float]:
    """(forward_s, backward_s, step_s, loss) of one optimiser step."""
    t0 = time.perf_counter()
    loss, _ = task.loss(model, b)
    sync()
    t1 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    sync()
    t2 = time.perf_counter()
    opt.step()
    sync()
    return t1 - t0, t2 - t1, time.perf_counter() - t0, float(loss.detach())


def _twin_models(config: Config, device: torch.device) -> tuple[list[torch.nn.Module], list[torch.optim.Optimizer]]:
    """Two identical freshly initialised diffusion models (today's path, baseline) and their AdamW."""
    tc = config.training.diffusion
    torch.manual_seed(tc.seed)
    models = [build_model("diffusion", config).to(device)]
    models.append(copy.deepcopy(models[0]))
    return models, [torch.optim.AdamW(m.parameters(), lr=tc.lr, weight_decay=tc.weight_decay) for m in models]


def _curve(task: DiffusionTask, config: Config, steps: int, device: torch.device, sync: Any) -> dict[str, Any]:
    tc = config.training.diffusion
    models, opts = _twin_models(config, device)
    curves: list[list[float]] = [[], []]
    for g in range(steps):
        items = [task.train_set[(g * tc.batch_size + j) % len(task.train_set)] for j in range(tc.batch_size)]
        b = task.make_batch(items, [sample_rng(tc.seed, g, j) for j in range(tc.batch_size)])
        for k, batch in enumerate((b, _plan_only(b))):
            curves[k].append(_timed_step(task, models[k], opts[k], tensorize(batch, device), sync)[3])
    a, c = np.array(curves[0]), np.array(curves[1])
    return {"curve_loss": [round(x, 5) for x in a], "curve_baseline_loss": [round(x, 5) for x in c],
            "curve_max_rel_diff": float(np.max(np.abs(a - c) / np.maximum(np.abs(c), 1e-12)))}


def bench_train(config: Config, data_root: Path, repeats: int = 5, device_name: str = "cpu", threads: int = 2,
                curve: int = 0) -> dict[str, Any]:
    """Medians of the training step both ways on one batch (module doc); a JSON-ready dict."""
    torch.set_num_threads(threads)
    device = resolve_device(device_name)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    task = DiffusionTask(config, data_root)
    tc = config.training.diffusion
    items = [task.train_set[j % len(task.train_set)] for j in range(tc.batch_size)]
    rngs = lambda: [sample_rng(tc.seed, 0, j) for j in range(tc.batch_size)]  # noqa: E731
    task.make_batch(items, rngs())  # warm the frame cache
    data_times = []
    for _ in range(max(repeats // 2, 1)):
        t0 = time.perf_counter()
        batch = task.make_batch(items, rngs())
        data_times.append(time.perf_counter() - t0)
    models, opts = _twin_models(config, device)
    feeds = [tensorize(batch, device), tensorize(_plan_only(batch), device)]
    with torch.no_grad():
        losses = [float(task.loss(m, f)[0]) for m, f in zip(models, feeds)]
    times: list[list[tuple[float, ...]]] = [[], []]
    for r in range(repeats + 1):
        for k in (0, 1):
            t = _timed_step(task, models[k], opts[k], feeds[k], sync)
            if r:  # the first round warms up
                times[k].append(t)
    med = [np.median(np.array(ts), axis=0) for ts in times]
    out = {
        "step_s": round(float(med[0][2]), 4), "forward_s": round(float(med[0][0]), 4), "backward_s": round(float(med[0][1]), 4),
        "data_s": round(float(np.median(data_times)), 4),
        "baseline_step_s": round(float(med[1][2]), 4), "baseline_forward_s": round(float(med[1][0]), 4),
        "baseline_backward_s": round(float(med[1][1]), 4),
        "speedup": round(float(med[1][2] / med[0][2]), 2),
        "speedup_vs_synchronous_data": round(float((med[1][2] + np.median(data_times)) / med[0][2]), 2),
        "loss": losses[0], "baseline_loss": losses[1],
        "points": int(batch["y_t"].shape[0]), "cond_points": int(batch["cond_x"].shape[0]), "batch_size": tc.batch_size,
        "device": str(device), "threads": threads, "repeats": repeats, "config": config.name,
    }
    if curve:
        out.update(_curve(task, config, curve, device, sync))
    return out


def bench_train_main(args: argparse.Namespace) -> int:
    """Entry point of ``diffssc bench train``."""
    config = load_config(args.config or "cpu")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.data) if args.data else bench_data(Path(tmp))
        if not args.data:
            d = config.to_dict()
            d["data"].update({"train_sequences": ["00"], "val_sequences": []})
            config = Config.from_dict(d)
        result = bench_train(config, root, args.repeats or 5, args.device or "cpu", args.threads or 2, args.curve or 0)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0
