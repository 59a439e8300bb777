"""Building blocks shared by the four DiffSSC nets (all export-safe: Linear, LayerNorm, SiLU,
Floor, Gather, Concat; no scatter, no in-place ops)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from diffssc.sparse import Maps, SparseUNet, voxel_mean, voxel_to_points

__all__ = ["mlp", "point_features", "POINT_GEOM", "PointVoxelNet"]

#: Geometric channels of :func:`point_features`: scaled xyz (3) + offset inside the voxel (3).
POINT_GEOM = 6


def mlp(cin: int, hidden: int, cout: int, norm: bool = True) -> nn.Sequential:
    """Linear -> [LayerNorm] -> SiLU -> Linear (row-local, batch independent)."""
    layers: list[nn.Module] = [nn.Linear(cin, hidden)]
    if norm:
        layers.append(nn.LayerNorm(hidden))
    layers += [nn.SiLU(), nn.Linear(hidden, cout)]
    return nn.Sequential(*layers)


def point_features(xyz: Tensor, voxel_size: float, xyz_scale: float) -> Tensor:
    """Per-point geometry ``[N, 6]``: ``xyz / xyz_scale`` and the position inside its base voxel
    in [-0.5, 0.5) (the voxel mean loses it; LiDiff/MinkUNet keep it through point branches)."""
    g = xyz / voxel_size  # [N, 3]
    frac = g - torch.floor(g) - 0.5  # [N, 3]
    return torch.cat([xyz / xyz_scale, frac], dim=1)  # [N, 6]


class PointVoxelNet(nn.Module):
    """point MLP -> voxel mean (s1) -> :class:`SparseUNet` -> slice to points -> point head
    (an MLP on the concat of the point's input features, its embedding and its voxel features,
    plus a linear skip from the input features).

    ``forward(feats, xyz, maps, modulate)``: ``feats`` ``[N, C_in]`` extra per-point channels
    (logits, remission, ...), ``xyz`` ``[N, 3]`` metres -> ``[N, C_out]``. Reads the map tensors
    ``p2v_order``, ``p2v_offsets``, ``p2v_index`` and every conv plan of the UNet. With
    ``cout=None`` the net has no point head (an encoder of voxel features: :meth:`voxel_features`).
    """

    def __init__(
        self,
        cin: int,
        cout: int | None,
        enc: list[int],
        dec: list[int],
        voxel_size: float,
        point_hidden: int,
        xyz_scale: float,
    ) -> None:
        super().__init__()
        self.voxel_size, self.xyz_scale = float(voxel_size), float(xyz_scale)
        self.point_in = mlp(cin + POINT_GEOM, point_hidden, point_hidden)
        self.unet = SparseUNet(point_hidden, enc, dec)
        if cout is not None:
            self.head = mlp(cin + POINT_GEOM + point_hidden + self.unet.out_channels, point_hidden, cout)
            self.skip = nn.Linear(cin + POINT_GEOM, cout)  # linear path from the point's inputs

    def point_inputs(self, feats: Tensor, xyz: Tensor) -> Tensor:
        """The point's input features ``[N, 6 + C_in]`` (geometry + extra channels)."""
        return torch.cat([point_features(xyz, self.voxel_size, self.xyz_scale), feats], dim=1)

    def embed(self, feats: Tensor, xyz: Tensor) -> Tensor:
        """Per-point embedding ``[N, point_hidden]``."""
        return self.point_in(self.point_inputs(feats, xyz))  # [N, H]

    def voxel_features(self, h_points: Tensor, maps: Maps, modulate=None) -> Tensor:  # noqa: ANN001
        """UNet features per stride-1 voxel ``[M_s1, C_unet]``."""
        v = voxel_mean(h_points, maps["p2v_order"], maps["p2v_offsets"])  # [M_s1, H]
        return self.unet(v, maps, modulate)  # [M_s1, C_unet]

    def forward(self, feats: Tensor, xyz: Tensor, maps: Maps, modulate=None) -> Tensor:  # noqa: ANN001
        p = self.point_inputs(feats, xyz)  # [N, 6 + C_in]
        h = self.point_in(p)  # [N, H]
        v = self.voxel_features(h, maps, modulate)  # [M_s1, C_unet]
        vp = voxel_to_points(v, maps["p2v_index"])  # [N, C_unet]
        return self.head(torch.cat([p, h, vp], dim=1)) + self.skip(p)  # [N, C_out]
