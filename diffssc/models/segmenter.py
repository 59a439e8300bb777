"""Segmenter: our trainable, exportable stand-in for Cylinder3D (paper Fig. 2, first stage).

Sparse UNet over the raw scan (xyz + remission) -> per-point logits over the 20 SemanticKITTI
classes; weighted cross-entropy (inverse sqrt class frequency, ignore 0 = unlabeled). External
labels (e.g. a user's Cylinder3D run) replace it at run time (``diffssc complete --labels``).
"""

from __future__ import annotations

import numpy as np
from torch import Tensor, nn

from diffssc.config import SegmenterConfig
from diffssc.sparse import Maps
from diffssc_runtime.io.classes import UNLABELED

from .blocks import PointVoxelNet

__all__ = ["Segmenter", "class_weights", "segmentation_loss"]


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
    present[UNLABELED] = False
    w[present] = 1.0 / np.sqrt(counts[present] / counts[present].sum())
    if present.any():
        w[present] /= w[present].mean()
    return w.astype(np.float32)


def segmentation_loss(logits: Tensor, labels: Tensor, weights: Tensor) -> Tensor:
    """Weighted cross-entropy ``[N, C]`` vs ``[N]`` int64, ignoring class 0 (weighted mean)."""
    if bool((labels != UNLABELED).any()):
        return nn.functional.cross_entropy(logits, labels, weight=weights, ignore_index=UNLABELED)
    return logits.sum() * 0.0

