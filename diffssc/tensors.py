"""numpy -> torch for batches and index maps (one conversion for training, reference sampler
and export checks)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["tensorize"]


def tensorize(obj: Any, device: torch.device | str | None = None, non_blocking: bool = False) -> Any:
    """numpy arrays -> torch tensors (no copy), recursively through dicts / lists / tuples; with
    ``device`` every tensor is moved there (``non_blocking`` for pinned host memory)."""
    if isinstance(obj, np.ndarray):
        obj = torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, Tensor):
        return obj if device is None else obj.to(device, non_blocking=non_blocking)
    if isinstance(obj, dict):
        return {k: tensorize(v, device, non_blocking) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(tensorize(v, device, non_blocking) for v in obj)
    return obj
