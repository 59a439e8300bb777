"""Segmenter: our trainable, exportable stand-in for Cylinder3D (paper Fig. 2, first stage).

Sparse UNet over the raw scan (xyz + remission) -> per-point logits over the 20 SemanticKITTI
classes; weighted cross-entropy (inverse sqrt class frequency, ignore 0 = unlabeled). External
labels (e.g. a user's Cylinder3D run) replace it through :func:`external_logits`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from diffssc.config import SegmenterConfig
from diffssc.diffusion import LogitMapConfig
from diffssc.sparse import Maps
from diffssc_runtime.upsample import labels_to_logits

from .blocks import PointVoxelNet

__all__ = ["Segmenter", "class_weights", "segmentation_loss", "external_logits", "IGNORE_INDEX"]

IGNORE_INDEX = 0  # learning class 0 = unlabeled


class Segmenter(nn.Module):
    """``[N, 4]`` (x, y, z, remission) -> ``[N, C]`` logits."""

    def __init__(self, config: SegmenterConfig, num_classes: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.levels = config.unet.levels
        self.net = PointVoxelNet(1, num_classes, config.unet.enc, config.unet.dec, config.voxel_size, config.point_hidden, config.xyz_scale)

    def forward(self, scan: Tensor, maps: Maps) -> Tensor:
        """``scan``: ``[N, 4]`` float32; ``maps``: ``build_pyramid(scan, voxel_size, levels)``
        tensors (``p2v_*`` and every conv plan) -> ``[N, C]`` float32 logits."""
        return self.net(scan[:, 3:4], scan[:, :3], maps)  # [N, C]


def class_weights(counts: np.ndarray) -> np.ndarray:
    """Inverse-sqrt-frequency weights ``[C]`` float32 from per-class point counts; class 0 and
    absent classes get 0, present classes are scaled to mean 1."""
    counts = np.asarray(counts, dtype=np.float64)
    w = np.zeros_like(counts)
    present = counts > 0
    present[IGNORE_INDEX] = False
    w[present] = 1.0 / np.sqrt(counts[present] / counts[present].sum())
    if present.any():
        w[present] /= w[present].mean()
    return w.astype(np.float32)


def segmentation_loss(logits: Tensor, labels: Tensor, weights: Tensor) -> Tensor:
    """Weighted cross-entropy ``[N, C]`` vs ``[N]`` int64, ignoring class 0 (weighted mean)."""
    if bool((labels != IGNORE_INDEX).any()):
        return nn.functional.cross_entropy(logits, labels, weight=weights, ignore_index=IGNORE_INDEX)
    return logits.sum() * 0.0


def external_logits(labels: np.ndarray, num_classes: int, logit_map: LogitMapConfig | None = None) -> np.ndarray:
    """Per-point labels ``[N]`` (learning classes) -> logits ``[N, C]`` with the configured
    one-hot -> logit map (replaces the segmenter's output)."""
    m = logit_map or LogitMapConfig()
    return labels_to_logits(labels, num_classes, m.smoothing, m.center)


def predict_labels(logits: Tensor) -> Tensor:
    """Arg-max class ``[N]`` int64 of logits ``[N, C]``."""
    return torch.argmax(logits, dim=1)
