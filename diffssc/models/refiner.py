"""Refinement net (paper Sec. Refinement; after Lyu et al. / LiDiff's refinement stage).

A sparse UNet over the completed points predicts ``k`` offsets ``b_k`` per point, bounded as
``r tanh(.)`` metres; each offset point inherits its source point's class probabilities
(semantics are propagated). Trained with the symmetric Chamfer distance to the GT points.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from diffssc.config import RefinerConfig
from diffssc.sparse import Maps

from .blocks import PointVoxelNet

__all__ = ["Refiner", "squared_chamfer_distance", "nearest_sq_dist"]


class Refiner(nn.Module):
    """``[N, 3 + C]`` (xyz metres, class probabilities) -> offsets ``[N, k, 3]`` in ``(-r, r)``."""

    def __init__(self, config: RefinerConfig, num_classes: int) -> None:
        super().__init__()
        self.k, self.max_offset = int(config.k), float(config.max_offset)
        self.num_classes = num_classes
        self.levels = config.unet.levels
        self.net = PointVoxelNet(
            num_classes, 3 * self.k, config.unet.enc, config.unet.dec, config.voxel_size, config.point_hidden, config.xyz_scale
        )

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        """``x``: ``[N, 3 + C]`` float32; ``maps``: ``build_pyramid(x, voxel_size, levels)``
        tensors (``p2v_*`` and every conv plan) -> ``[N, k, 3]`` float32 offsets (metres)."""
        raw = self.net(x[:, 3:], x[:, :3], maps)  # [N, 3 k]
        return self.max_offset * torch.tanh(raw).reshape(-1, self.k, 3)  # [N, k, 3]


def _nearest_rows(a: Tensor, b: Tensor, chunk: int) -> Tensor:
    """Row of the nearest point of ``b`` for each row of ``a`` (no autograd): a KD-tree
    (``diffssc_runtime.sparse.neighbours.NearestIndex``) for CPU tensors, chunked ``torch.cdist`` on a GPU."""
    if a.device.type == "cpu":
        from diffssc_runtime.sparse.neighbours import NearestIndex

        idx, _ = NearestIndex(b.detach().double().numpy()).query(a.detach().double().numpy())
        return torch.from_numpy(idx)
    return torch.cat([torch.cdist(a[i : i + chunk].detach(), b.detach()).argmin(dim=1) for i in range(0, a.shape[0], chunk)])


def nearest_sq_dist(a: Tensor, b: Tensor, chunk: int = 2048) -> Tensor:
    """Squared distance ``[N]`` from each row of ``a [N, 3]`` to its nearest row of ``b [M, 3]``.

    Exact: the nearest rows are found without autograd (:func:`_nearest_rows`; on the CPU a
    KD-tree, 14x faster than the brute force at 10k x 60k points on one core), then the distance is
    recomputed on the gathered pairs, which gives the same value and the same gradient as
    ``min`` (w.r.t. both ``a`` and ``b``) at O(N) graph memory."""
    with torch.no_grad():
        nn_idx = _nearest_rows(a, b, chunk)  # [N]
    d = a - b.index_select(0, nn_idx)  # [N, 3]
    return (d * d).sum(dim=1)  # [N]


def squared_chamfer_distance(a: Tensor, b: Tensor, chunk: int = 2048) -> Tensor:
    """Symmetric Chamfer distance of SQUARED distances, ``mean_a min_b |a-b|^2 + mean_b min_a
    |a-b|^2`` (m^2; pytorch3d's default reduction, without pytorch3d): the refiner's training
    loss. Not the evaluation metric ``diffssc_runtime.scoring.metrics.chamfer_distance`` (LiDiff's
    ``0.5 (mean_a min_b |a-b| + mean_b min_a |a-b|)``, metres), hence the name."""
    return nearest_sq_dist(a, b, chunk).mean() + nearest_sq_dist(b, a, chunk).mean()
