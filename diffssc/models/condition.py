"""Condition encoder: the partial semantic scan X -> condition features C (paper Sec. Denoiser
Architecture: "the raw semantic point cloud X is encoded as a conditional input C").

It runs once per scan at inference; its output rows are the stride-1 voxels of its own pyramid
(``diffssc_runtime.sparse.denoiser_inputs.condition_inputs``), at the denoiser's base voxel size.
"""

from __future__ import annotations

from torch import Tensor, nn

from diffssc.config import ConditionConfig, DenoiserConfig
from diffssc.sparse import Maps

from .blocks import PointVoxelNet

__all__ = ["ConditionEncoder"]


class ConditionEncoder(nn.Module):
    """Sparse UNet over ``[xyz, semantic logits or probabilities]`` -> ``[M_c, D]``.

    Args:
        config: encoder widths.  denoiser: gives the voxel size, ``cond_width`` D, ``xyz_scale``.
        num_classes: C.
    """

    def __init__(self, config: ConditionConfig, denoiser: DenoiserConfig, num_classes: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.levels = config.unet.levels
        self.net = PointVoxelNet(  # voxel features only: no point head
            num_classes, None, config.unet.enc, config.unet.dec, denoiser.voxel_size, config.point_hidden, denoiser.xyz_scale
        )
        self.out = nn.Sequential(nn.Linear(self.net.unet.out_channels, denoiser.cond_width), nn.LayerNorm(denoiser.cond_width))

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        """``x``: ``[N_c, 3 + C]`` float32 (xyz metres, semantics); ``maps``: the condition
        pyramid (``p2v_order``, ``p2v_offsets`` and every conv plan) -> ``[M_c, D]``."""
        h = self.net.embed(x[:, 3:], x[:, :3])  # [N_c, H]
        v = self.net.voxel_features(h, maps)  # [M_c, C_unet]
        return self.out(v)  # [M_c, D]
