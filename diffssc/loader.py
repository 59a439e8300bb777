"""The training input pipeline: a ``torch.utils.data`` Dataset whose item ``g`` is this rank's
shard of the global batch of optimiser step ``g``, loaded by ``DataLoader`` workers.

The workers do everything numpy: reading and cropping the frames, subsampling, the forward
noise, and every kernel map and conv plan of the condition and denoiser pyramids (and the
training conv's slot index). The main process only moves tensors to the device and runs
forward / backward / optimiser, so with ``workers >= 1`` the batch of step ``g + 1`` is built
while step ``g`` trains (``prefetch`` batches ahead per worker, pinned memory on CUDA).

A batch depends on the step alone (``diffssc.data`` module doc: per-epoch permutations and
per-sample generators ``default_rng([seed, g, j])``), so any number of workers, and a resume
that starts the loader at the checkpoint's step, give the same batches as one process.
"""

from __future__ import annotations

import time
from typing import Any, Iterator

import torch
from torch.utils.data import DataLoader, Dataset

from .data import global_batch_indices, sample_rng
from .tasks import Batch, NetTask
from .tensors import tensorize

__all__ = ["StepBatches", "step_loader"]


class StepBatches(Dataset):
    """Item ``step`` = the tensors of rank ``rank``'s ``batch_size`` scans of step ``step``'s
    global batch of ``batch_size * world`` scans, plus ``build_s`` (seconds the worker spent)."""

    def __init__(self, task: NetTask, rank: int = 0, world: int = 1) -> None:
        self.task, self.rank, self.world = task, rank, world

    def __getitem__(self, step: int) -> Batch:
        t0 = time.perf_counter()
        tc = self.task.train_config
        idx = global_batch_indices(len(self.task.train_set), tc.batch_size * self.world, step, tc.seed)
        mine = range(self.rank * tc.batch_size, (self.rank + 1) * tc.batch_size)
        batch = self.task.make_batch([self.task.train_set[idx[j]] for j in mine], [sample_rng(tc.seed, step, j) for j in mine])
        out = tensorize(batch)
        out["step"] = step
        out["build_s"] = time.perf_counter() - t0
        return out


def step_loader(batches: StepBatches, start: int, stop: int, workers: int = 0, prefetch: int = 2,
                pin_memory: bool = False) -> Iterator[Batch]:
    """Batches of steps ``start .. stop - 1`` in order (``workers`` processes, 0 = in-process)."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    loader: DataLoader[Any] = DataLoader(
        batches, batch_size=None, sampler=range(start, stop), num_workers=workers,
        prefetch_factor=prefetch if workers else None, pin_memory=pin_memory and torch.cuda.is_available(),
        persistent_workers=False,
    )
    return iter(loader)
