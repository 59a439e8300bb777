"""The one-hot -> logit map and its inverse, shared by training, export, verify and the runtime.

The paper "scales the one-hot encoding into the logit domain" without a formula; ours (a config
value, ``LogitMapConfig``) is the log of a label-smoothed distribution,
``logits = log((1 - s) onehot + s / C)``, optionally centred (the per-point mean subtracted,
which leaves the softmax unchanged). ``softmax(logits)`` recovers the smoothed distribution.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["labels_to_logits", "logit_levels", "softmax"]


def _logits64(labels: np.ndarray, num_classes: int, smoothing: float, center: bool) -> np.ndarray:
    """float64 logits ``[..., C]`` of integer labels ``[...]``."""
    labels = np.asarray(labels)
    if not 0.0 < smoothing <= 1.0:
        raise InputError(f"logit smoothing must be in (0, 1], got {smoothing!r}")
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise InputError(f"labels must lie in [0, {num_classes - 1}]")
    p = np.full(labels.shape + (num_classes,), smoothing / num_classes, dtype=np.float64)  # [..., C]
    np.put_along_axis(p, labels.astype(np.int64)[..., None], 1.0 - smoothing + smoothing / num_classes, axis=-1)
    logits = np.log(p)  # [..., C]
    if center:
        logits = logits - logits.mean(axis=-1, keepdims=True)
    return logits


def labels_to_logits(
    labels: np.ndarray, num_classes: int, smoothing: float = 0.1, center: bool = False
) -> np.ndarray:
    """Integer labels ``[N]`` -> float32 logits ``[N, C]``: ``log((1 - s) onehot + s / C)``."""
    return _logits64(labels, num_classes, smoothing, center).astype(np.float32)


def logit_levels(num_classes: int, smoothing: float = 0.1, center: bool = False) -> tuple[float, float]:
    """``(l_on, l_off)``: the two values the map takes (the true class, every other class)."""
    if num_classes < 2:
        raise InputError(f"the logit map needs at least 2 classes, got {num_classes}")
    row = _logits64(np.zeros(1, np.int64), num_classes, smoothing, center)[0]  # [C]
    return float(row[0]), float(row[1])


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over the last axis ``[..., C]`` -> probabilities (float32)."""
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=-1, keepdims=True)).astype(np.float32)
