"""Training of the segmenter, the diffusion model (condition encoder + denoiser) and the refiner.

``diffssc train {segmenter,diffusion,refiner} --config NAME_OR_FILE --data DIR --out DIR
[--resume] [--max-steps N] [--device auto|cpu|cuda|cuda:N] [--precision fp32|bf16]
[--workers N]`` (docs/training.md). AdamW; checkpoints (``diffssc.checkpoint``) hold
device-free weights, config, optimizer and RNG state so ``--resume`` continues bit for bit on
the CPU; every loss term is logged to ``OUT/metrics.jsonl`` with ``step_s`` (wall time of the
step), ``data_s`` (time the step waited for its batch), ``data_share`` (their ratio) and
``build_s`` (time a worker spent building the batch). Multi-process with ``torchrun`` (DDP;
nccl on CUDA, gloo on the CPU): rank ``r`` of ``W`` takes a shard of ``batch_size`` scans of
the global batch of ``W * batch_size``; the loss is the MEAN OVER SCANS of a per-scan loss
(``diffssc.tasks``), so the DDP gradient average equals the single-process gradient of the
whole global batch (row-local LayerNorm makes the nets batch-independent).

Determinism: on the CPU a run, a resumed run, any ``--workers`` and DDP give the same weights
(``index_add_`` of the training conv accumulates in a fixed order on the CPU). On CUDA the
batches are the same (built in numpy), but ``index_add_`` and the index_select backward
accumulate with atomics, so two CUDA runs differ in the last float bits and drift apart
slowly; bf16 autocast adds its own rounding. Checkpoints still resume on any device.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from diffssc_runtime.config_base import differences
from diffssc_runtime.errors import DiffsscError, InputError
from diffssc_runtime.io.files import atomic_write_bytes, remove_stale_temporaries

from .checkpoint import find_checkpoint, latest_checkpoint, load_checkpoint, save_checkpoint, set_rng_state
from .config import TRAIN_TASKS, Config, TrainConfig, load_config
from .devices import autocast, ddp_backend, dist_env, resolve_device
from .loader import StepBatches, step_loader
from .tasks import NetTask, build_model, make_task
from .tensors import tensorize

__all__ = ["TrainOptions", "train_main", "train", "build_model", "lr_at", "total_steps", "with_overrides"]


@dataclass(frozen=True)
class TrainOptions:
    """How to run (not what to train: that is the config).

    Args:
        resume: continue from the last checkpoint in the run folder.
        max_steps: stop at this global step (the lr schedule still follows the config, so a
            stopped run resumed later equals an uninterrupted one).
        progress: a tqdm bar on stderr (rank 0).
        init_from: start a fresh run (step 0, new optimizer) from these weights: a checkpoint
            folder, a run folder, or a model folder's ``checkpoints`` (fine-tuning).
    """

    resume: bool = False
    max_steps: int | None = None
    progress: bool = True
    init_from: str | Path | None = None


def with_overrides(config: Config, net: str, **values: Any) -> Config:
    """``config`` with the given ``TrainConfig`` fields of ``net`` replaced (None = keep)."""
    changes = {k: v for k, v in values.items() if v is not None}
    if not changes:
        return config
    d = config.to_dict()
    d["training"][net].update(changes)
    return Config.from_dict(d)


def lr_at(step: int, tc: TrainConfig, total: int) -> float:
    """Learning rate of ``step``: linear warm-up, then constant or cosine to ``lr * min_lr_ratio``."""
    if tc.warmup_steps and step < tc.warmup_steps:
        return tc.lr * (step + 1) / tc.warmup_steps
    if tc.lr_schedule == "constant":
        return tc.lr
    span = max(total - tc.warmup_steps, 1)
    u = min(max(step - tc.warmup_steps, 0) / span, 1.0)
    return tc.lr * (tc.min_lr_ratio + (1 - tc.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * u)))


def total_steps(tc: TrainConfig, n_frames: int, world: int) -> int:
    """Optimiser steps of the run: ``max_steps`` or ``epochs`` over the global batch."""
    if tc.max_steps > 0:
        return tc.max_steps
    if tc.epochs > 0:
        return max(1, math.ceil(tc.epochs * n_frames / (tc.batch_size * world)))
    raise InputError("training needs max_steps > 0 or epochs > 0")


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _logged_step(line: str) -> int | None:
    """The step of one ``metrics.jsonl`` line; None for a line torn by a kill (or not a record)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:
        return None
    step = rec.get("step", 0) if isinstance(rec, dict) else None
    return step if isinstance(step, int) and not isinstance(step, bool) else None


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop records logged after the checkpoint we resume from (they will be redone) and any
    line a kill tore; the file is replaced atomically."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text(errors="replace").splitlines() if (s := _logged_step(ln)) is not None and s <= step]
    atomic_write_bytes(path, "".join(ln + "\n" for ln in keep).encode())


#: ``TrainConfig`` fields that say how a run executes, not what it computes: a resumed run may
#: change them (every other difference from the checkpoint's config is refused).
RUN_FIELDS = ("device", "workers", "prefetch", "log_interval", "ckpt_interval", "val_interval", "val_sampler_steps")


def resume_differences(saved: Config, config: Config, net: str) -> list[str]:
    """Where ``config`` differs from the config the checkpoint was trained with, ``RUN_FIELDS``
    of ``net`` left out."""
    a, b = saved.to_dict(), config.to_dict()
    for d in (a, b):
        for key in RUN_FIELDS:
            d["training"][net].pop(key, None)
    return differences(a, b)


def check_start(opts: TrainOptions, out: Path) -> Path | None:
    """How a run starts, checked before ``out`` is touched: ``--resume`` needs a checkpoint in
    ``out`` and continues it (its checkpoint folder is returned), ``--init`` starts a new run from
    other weights; the two never combine (``--resume`` would ignore ``--init``)."""
    if not opts.resume:
        return None
    ckpt = latest_checkpoint(out)
    if ckpt is None:
        start = f" from --init {opts.init_from}" if opts.init_from is not None else ""
        raise InputError(f"--resume: no checkpoint in {out / 'checkpoints'} to continue; drop --resume to start "
                         f"the run{start}")
    if opts.init_from is not None:
        raise InputError(f"--init {opts.init_from} with --resume: {out} has a checkpoint ({ckpt.name}), and --resume "
                         "continues it from its own weights, not --init's; drop --init to resume the run, or "
                         f"start a new --out to fine-tune from {opts.init_from}")
    return ckpt


def _first_missing(folder: Path) -> Path | None:
    """The outermost folder of ``folder``'s path that does not exist yet (what ``mkdir(parents=True)``
    would create), or None when ``folder`` exists."""
    missing = None
    for p in (folder, *folder.parents):
        if p.exists() or p.is_symlink():
            break
        missing = p
    return missing


#: the logged loss of each task, in the order the progress bar looks for it
LOSS_KEYS = ("total", "ce", "chamfer_sq", "distill_mse")


class _Run:
    """One training run: model, optimizer and loader on the resolved device."""

    def __init__(self, net: str, config: Config, data_root: str | Path, out_dir: str | Path, opts: TrainOptions) -> None:
        if net not in TRAIN_TASKS:
            raise InputError(f"unknown net {net!r}; choose one of {', '.join(TRAIN_TASKS)}")
        self.out = Path(out_dir)
        self.resume_from = check_start(opts, self.out)
        self.rank, self.world, local_rank = dist_env()
        self.tc: TrainConfig = getattr(config.training, net)
        self.device = resolve_device(self.tc.device, local_rank)
        autocast(self.device, self.tc.precision)  # refuse bf16 on the CPU before any work
        if self.world > 1 and not torch.distributed.is_initialized():
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            torch.distributed.init_process_group(ddp_backend(self.device))
        self.net, self.config, self.opts = net, config, opts
        self.metrics_path = self.out / "metrics.jsonl"
        # everything a refusal can name is read before --out is created: the data, the step count, --init
        self.task: NetTask = make_task(net, config, data_root)
        self.saved_net = self.task.saved_net
        self.total = total_steps(self.tc, len(self.task.train_set), self.world)
        self.stop = self.total if opts.max_steps is None else min(self.total, int(opts.max_steps))
        init = self._init_checkpoint(Path(opts.init_from)) if opts.init_from is not None else None
        self.out.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            remove_stale_temporaries(folder=self.out)  # what a killed checkpoint write left
        torch.manual_seed(self.tc.seed)
        self.model = build_model(net, config).to(self.device)  # initialised on the CPU RNG: same weights on any device
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=self.tc.lr, weight_decay=self.tc.weight_decay)
        if init is not None:
            self._init_weights(*init)
        elif not opts.resume and (start := self.task.initial_weights()) is not None:
            self.model.load_state_dict(start)  # a student starts from its teacher
        self.start = self._restore() if opts.resume else self._fresh()
        ids = [self.device.index] if self.device.type == "cuda" else None
        self.ddp: nn.Module = nn.parallel.DistributedDataParallel(self.model, device_ids=ids) if self.world > 1 else self.model

    def _init_checkpoint(self, source: Path) -> tuple[Path, dict[str, torch.Tensor]]:
        """The ``--init`` checkpoint's folder and weights; one of another net is refused by name."""
        folder = find_checkpoint(source, self.saved_net)
        ck = load_checkpoint(folder, with_state=False)
        if ck.net and ck.net != self.saved_net:
            raise InputError(f"--init: {folder} holds a {ck.net!r} checkpoint, not {self.saved_net!r}; pass a "
                             f"{self.saved_net} run (or its checkpoint folder) to fine-tune `train {self.net}` from")
        return folder, ck.weights

    def _init_weights(self, folder: Path, weights: dict[str, torch.Tensor]) -> None:
        try:
            self.model.load_state_dict(weights)
        except RuntimeError as exc:
            raise InputError(f"--init: {folder} does not fit the {self.net} net of this config ({exc})") from None

    def _fresh(self) -> int:
        if self.rank == 0:
            if self.metrics_path.exists():
                self.metrics_path.unlink()
            atomic_write_bytes(self.out / "config.json", self.config.to_json().encode())
        return 0

    def _restore(self) -> int:
        ckpt_dir = self.resume_from
        assert ckpt_dir is not None  # check_start refused a --resume without one
        ck = load_checkpoint(ckpt_dir)
        if ck.net != self.saved_net:
            raise InputError(f"--resume: {ckpt_dir} holds a {ck.net!r} checkpoint, not {self.saved_net!r}")
        diff = resume_differences(ck.config, self.config, self.net)
        if diff:
            raise InputError(f"--resume: {self.out} was trained with another config ({'; '.join(diff[:6])}"
                             f"{'; ...' if len(diff) > 6 else ''}); resume with the run's own config "
                             f"({self.out / 'config.json'}), or start a new --out (--init {self.out} fine-tunes from it)")
        try:
            self.model.load_state_dict(ck.weights)
        except RuntimeError as exc:
            raise InputError(f"--resume: {ckpt_dir} does not fit the {self.net} net of this config "
                             f"({str(exc).splitlines()[0]})") from None
        assert ck.state is not None
        self.opt.load_state_dict(ck.state["optimizer"])  # moves the state to the parameters' device
        set_rng_state(ck.state["rng"])
        start = int(ck.state["step"])
        if self.rank == 0:
            _truncate_metrics(self.metrics_path, start)
            atomic_write_bytes(self.out / "config.json", self.config.to_json().encode())
        return start

    def step(self, step: int, batch: dict[str, Any], wait_s: float) -> dict[str, Any]:
        """One optimiser step on ``batch``; returns its metrics record."""
        t0 = time.perf_counter()
        lr = lr_at(step, self.tc, self.total)
        for g in self.opt.param_groups:
            g["lr"] = lr
        build_s = float(batch.pop("build_s", 0.0))
        batch = tensorize(batch, self.device, non_blocking=True)
        self.model.train()
        with autocast(self.device, self.tc.precision):
            out = self.task.forward(self.ddp, batch)
        loss, terms = self.task.criterion(out.float(), batch)  # loss terms in fp32
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = self.model.parameters()
        gnorm = torch.nn.utils.clip_grad_norm_(params, self.tc.grad_clip) if self.tc.grad_clip > 0 else torch.zeros((), device=self.device)
        self.opt.step()
        vals = torch.stack([v.detach().float() for v in terms.values()] + [gnorm.detach().float().reshape(())])
        if self.world > 1:
            torch.distributed.all_reduce(vals)
            vals = vals / self.world
        step_s = wait_s + time.perf_counter() - t0
        return {"step": step + 1, "lr": lr, **dict(zip(list(terms) + ["grad_norm"], vals.tolist())),
                "step_s": round(step_s, 4), "data_s": round(wait_s, 4), "data_share": round(wait_s / max(step_s, 1e-9), 4),
                "build_s": round(build_s, 4)}

    def after_step(self, record: dict[str, Any]) -> dict[str, float]:
        """Log, validate and checkpoint as the config asks; returns the validation (or {})."""
        done, tc, val = record["step"], self.tc, {}
        if self.rank == 0 and tc.log_interval and (done % tc.log_interval == 0 or done == self.stop):
            _append_jsonl(self.metrics_path, record)
        if tc.val_interval and (done % tc.val_interval == 0 or done == self.stop):
            if self.rank == 0:
                self.model.eval()
                val = self.task.validate(self.model, self.device)
                if val:
                    _append_jsonl(self.metrics_path, {"step": done, **{f"val_{k}": v for k, v in val.items()}})
            if self.world > 1:
                torch.distributed.barrier()
        if self.rank == 0 and ((tc.ckpt_interval and done % tc.ckpt_interval == 0) or done == self.stop):
            save_checkpoint(self.out, self.saved_net, done, self.model, self.opt, self.config, self.task.extra)
        if self.world > 1:
            torch.distributed.barrier()
        return val

    def loop(self) -> dict[str, Any]:
        bar = None
        if self.opts.progress and self.rank == 0:
            from tqdm import tqdm

            bar = tqdm(total=self.stop, initial=self.start, desc=f"train {self.net}", unit="step", dynamic_ncols=True, file=sys.stderr)
        batches = step_loader(StepBatches(self.task, self.rank, self.world), self.start, self.stop, self.tc.workers,
                              self.tc.prefetch, pin_memory=self.device.type == "cuda")
        last: dict[str, Any] = {}
        val: dict[str, float] = {}
        for step in range(self.start, self.stop):
            t0 = time.perf_counter()
            batch = next(batches)
            assert batch.pop("step") == step
            last = self.step(step, batch, time.perf_counter() - t0)
            val = self.after_step(last) or val
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{next(iter(last[k] for k in LOSS_KEYS if k in last), 0.0):.4f}")
        if bar is not None:
            bar.close()
        return {"step": self.stop, "last": last, "val": val, "device": str(self.device)}


def train(net: str, config: Config, data_root: str | Path, out_dir: str | Path, options: TrainOptions | None = None) -> dict[str, Any]:
    """Train ``net``; returns {"step", "last": last logged record, "val": last validation, "device"}.

    A run refused (a ``DiffsscError``) before its first checkpoint leaves no ``out_dir`` it
    created (nor the parents it created); a folder that existed before is never removed."""
    created = _first_missing(Path(out_dir))
    try:
        return _Run(net, config, data_root, out_dir, options or TrainOptions()).loop()
    except DiffsscError:
        if created is not None and dist_env()[0] == 0 and latest_checkpoint(out_dir) is None:
            shutil.rmtree(created, ignore_errors=True)
        raise


def train_main(args: argparse.Namespace) -> int:
    """Entry point of ``diffssc train`` (argparse Namespace from ``diffssc.cli``)."""
    config = with_overrides(load_config(args.config), args.net, device=args.device, precision=args.precision,
                            workers=args.workers)
    opts = TrainOptions(resume=bool(args.resume), max_steps=args.max_steps, init_from=args.init)
    result = train(args.net, config, args.data, args.out, opts)
    if dist_env()[0] == 0:
        print(json.dumps({"net": args.net, **result}), file=sys.stderr)
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0
