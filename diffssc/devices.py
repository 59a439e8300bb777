"""Where training runs: device resolution, the DDP backend, bf16 autocast.

``--device auto|cpu|cuda|cuda:N`` (``TrainConfig.device``): ``auto`` takes CUDA when torch sees
a GPU, else the CPU. Under ``torchrun`` each rank takes ``cuda:LOCAL_RANK`` (``cuda`` / ``auto``)
and the process group uses nccl on CUDA, gloo on the CPU. ``--precision bf16`` runs the
forward pass under ``torch.autocast(bfloat16)`` on CUDA; the loss terms are taken in fp32
(``NetTask.criterion`` gets the output cast to float32) and the weights stay fp32, so export
is unchanged.
"""

from __future__ import annotations

import contextlib
import os
from typing import ContextManager

import torch

from diffssc_runtime.errors import InputError

__all__ = ["PRECISIONS", "resolve_device", "autocast", "ddp_backend", "dist_env"]

PRECISIONS: tuple[str, ...] = ("fp32", "bf16")


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from the ``torchrun`` environment (0, 1, 0 without)."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("LOCAL_RANK", "0"))


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device of ``name`` (``auto``, ``cpu``, ``cuda``, ``cuda:N``); an unavailable one
    is refused with what is available."""
    name = str(name).strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: this torch build sees no CUDA device (use --device cpu or auto)")
        index = local_rank if name == "cuda" else _cuda_index(name)
        if index >= torch.cuda.device_count():
            raise InputError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) visible (cuda:0..)")
        return torch.device("cuda", index)
    raise InputError(f"--device {name!r}: choose auto, cpu, cuda or cuda:N")


def _cuda_index(name: str) -> int:
    try:
        return int(name.split(":", 1)[1])
    except ValueError:
        raise InputError(f"--device {name!r}: the index after 'cuda:' must be an integer") from None


def autocast(device: torch.device, precision: str) -> ContextManager[object]:
    """The forward pass's autocast context: bf16 on CUDA, nothing for fp32."""
    if precision not in PRECISIONS:
        raise InputError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return contextlib.nullcontext()
    if device.type != "cuda":
        raise InputError("--precision bf16 is for CUDA devices; on the CPU train with --precision fp32")
    return torch.autocast(device_type="cuda", dtype=torch.bfloat16)


def ddp_backend(device: torch.device) -> str:
    """nccl for CUDA ranks, gloo for CPU ranks."""
    return "nccl" if device.type == "cuda" else "gloo"
