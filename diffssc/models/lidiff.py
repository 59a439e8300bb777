"""The LiDiff-family nets on the toolkit's sparse convs: the partial-scan encoder
(``MinkGlobalEnc``), the denoiser (``MinkUNetDiff``) and the refinement MinkUNet of LiDiff
("Scaling Diffusion Models to Real-World 3D LiDAR Scene Completion", Nunes et al., CVPR 2024;
docs/lidiff.md), layer for layer as the published MinkowskiEngine architecture, so that their
weights load unchanged and run in onnxruntime.

Module and parameter names follow the checkpoints' state-dict keys (``stem.0.kernel``,
``stage1.1.net.3.kernel``, ``up2.1.0.downsample.1.bn.running_var``, ``latemp_up1.2.weight``):
``diffssc_export.lidiff_checkpoint`` maps a checkpoint onto them by name. A MinkowskiEngine
conv ``kernel`` is ``[K, C_in, C_out]`` like ours, with its offsets in MinkowskiEngine's order
(first axis fastest); the import permutes them into ours (``ME_TO_OURS``). BatchNorm runs in
eval mode and folds into the conv before export (:func:`fold_batchnorm`).

Widths: ``cs = [32, 32, 64, 128, 256, 256, 128, 96, 96]`` scaled by ``out_dim / 96`` (LiDiff's
rule, ``max(1, int(c * ratio))``); the denoiser's time embedding has ``cs[-1]`` channels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from diffssc.sparse import Maps, conv_with_plan, voxel_mean
from diffssc_runtime.sparse.keys import OFFSETS_2, OFFSETS_3

__all__ = ["BASE_WIDTHS", "LidiffDenoiser", "LidiffEncoder", "LidiffRefiner", "ME_TO_OURS", "fold_batchnorm",
           "lidiff_widths", "timestep_embedding"]

BASE_WIDTHS = (32, 32, 64, 128, 256, 256, 128, 96, 96)


def _me_order(offsets: np.ndarray, low: int) -> np.ndarray:
    """Our offset index of each MinkowskiEngine kernel index (ME enumerates the first axis
    fastest, ours the last: ``OFFSETS_3`` / ``OFFSETS_2``)."""
    span = int(offsets.max() - low + 1)
    ours = {tuple(o): i for i, o in enumerate(offsets.tolist())}
    out = []
    for k in range(offsets.shape[0]):
        d = (k % span + low, (k // span) % span + low, k // (span * span) + low)
        out.append(ours[d])
    return np.asarray(out, dtype=np.int64)


#: Kernel volume -> our offset index of MinkowskiEngine kernel row ``k`` (27: 3x3x3 offsets
#: -1..1; 8: the 2x2x2 stride-2 conv and its transpose, offsets 0..1).
ME_TO_OURS = {27: _me_order(OFFSETS_3, -1), 8: _me_order(OFFSETS_2, 0)}


def lidiff_widths(out_dim: int | None = None, cr: float = 1.0) -> list[int]:
    """LiDiff's nine stage widths: ``BASE_WIDTHS`` scaled to ``out_dim`` output channels, or
    by ``cr`` when ``out_dim`` is None (the refinement net)."""
    if out_dim is not None:
        ratio = out_dim / BASE_WIDTHS[-1]
        return [max(1, int(c * ratio)) for c in BASE_WIDTHS]
    return [int(cr * c) for c in BASE_WIDTHS]


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """LiDiff's sinusoidal embedding ``[B, dim]`` of timesteps ``t`` ``[B]``: ``sin`` then ``cos``
    of ``t * 10000^(-i / (dim/2 - 1))``, zero-padded to odd ``dim``."""
    half = dim // 2
    freqs = torch.from_numpy(np.exp(np.arange(half) * -(np.log(10000) / (half - 1)))).float()  # [half]
    emb = t.to(torch.float32)[:, None] * freqs.to(t.device)[None, :]  # [B, half]
    emb = torch.cat([torch.sin(emb), torch.cos(emb)], dim=1)  # [B, 2 half]
    return nn.functional.pad(emb, (0, 1)) if dim % 2 else emb


class MinkConv(nn.Module):
    """A MinkowskiEngine convolution (no bias): ``kernel`` ``[K, C_in, C_out]`` over the conv
    plan ``plan`` of the maps (``subm_s{s}`` K = 27, ``down_s{a}s{b}`` / ``up_s{b}s{a}`` K = 8),
    or ``[C_in, C_out]`` for a 1x1x1 conv (``plan`` None). ``bias`` is set by BatchNorm folding."""

    sparse = True

    def __init__(self, cin: int, cout: int, plan: str | None) -> None:
        super().__init__()
        self.plan = plan
        volume = 1 if plan is None else (27 if plan.startswith("subm_") else 8)
        shape = (cin, cout) if volume == 1 else (volume, cin, cout)
        bound = 1.0 / math.sqrt(volume * cin)
        self.kernel = nn.Parameter(torch.empty(shape).uniform_(-bound, bound))
        self.register_buffer("bias", None)

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        y = x @ self.kernel if self.plan is None else conv_with_plan(x, self.kernel, maps, self.plan)  # [M, C_out]
        return y if self.bias is None else y + self.bias


class MinkBatchNorm(nn.Module):
    """MinkowskiEngine's BatchNorm: ``nn.BatchNorm1d`` on the features (key prefix ``bn.``)."""

    sparse = True

    def __init__(self, c: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(c)

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        return self.bn(x)


class SparseSeq(nn.ModuleList):
    """``nn.Sequential`` over sparse features: members marked ``sparse`` get the maps too.
    Empty = identity."""

    sparse = True

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        for module in self:
            x = module(x, maps) if getattr(module, "sparse", False) else module(x)
        return x


def conv_bn_relu(cin: int, cout: int, plan: str) -> SparseSeq:
    """conv -> BatchNorm -> ReLU."""
    return SparseSeq([MinkConv(cin, cout, plan), MinkBatchNorm(cout), nn.ReLU()])


class ConvBlock(nn.Module):
    """``BasicConvolutionBlock`` / ``BasicDeconvolutionBlock``: ``net`` = conv, BN, ReLU."""

    sparse = True

    def __init__(self, cin: int, cout: int, plan: str) -> None:
        super().__init__()
        self.net = conv_bn_relu(cin, cout, plan)

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        return self.net(x, maps)


class ResidualBlock(nn.Module):
    """conv3-BN-ReLU-conv3-BN plus the input (through a 1x1x1 conv + BN when the width
    changes), then ReLU; both 3x3x3 convs at the stride ``s``."""

    sparse = True

    def __init__(self, cin: int, cout: int, s: int) -> None:
        super().__init__()
        plan = f"subm_s{s}"
        self.net = SparseSeq([MinkConv(cin, cout, plan), MinkBatchNorm(cout), nn.ReLU(),
                              MinkConv(cout, cout, plan), MinkBatchNorm(cout)])
        self.downsample = SparseSeq([] if cin == cout else [MinkConv(cin, cout, None), MinkBatchNorm(cout)])
        self.relu = nn.ReLU()

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        return self.relu(self.net(x, maps) + self.downsample(x, maps))


def _stem(cin: int, c: int) -> SparseSeq:
    return SparseSeq([*conv_bn_relu(cin, c, "subm_s1"), *conv_bn_relu(c, c, "subm_s1")])


def _down_stage(cin: int, cout: int, fine: int) -> SparseSeq:
    """Stride-2 conv block then two residual blocks at the coarse stride."""
    coarse = 2 * fine
    return SparseSeq([ConvBlock(cin, cin, f"down_s{fine}s{coarse}"), ResidualBlock(cin, cout, coarse),
                      ResidualBlock(cout, cout, coarse)])


def _up_stage(cin: int, cout: int, skip: int, fine: int) -> nn.ModuleList:
    """Transposed conv block, then (after concatenating the skip) two residual blocks."""
    return nn.ModuleList([ConvBlock(cin, cout, f"up_s{2 * fine}s{fine}"),
                          SparseSeq([ResidualBlock(cout + skip, cout, fine), ResidualBlock(cout, cout, fine)])])


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.LeakyReLU(0.1), nn.Linear(hidden, cout))


class _Trunk(nn.Module):
    """Stem and the four stride-2 stages (``stem``, ``stage1..4``), with the four up stages
    (``up1..4``) unless ``encoder_only``. ``forward`` applies an optional ``modulate(i, h)``
    before stage ``i`` (0-3 down, 4-7 up) and returns the stride-1 features."""

    def __init__(self, cin: int, cs: list[int], encoder_only: bool = False) -> None:
        super().__init__()
        self.cs = cs
        self.stem = _stem(cin, cs[0])
        self.stage1 = _down_stage(cs[0], cs[1], 1)
        self.stage2 = _down_stage(cs[1], cs[2], 2)
        self.stage3 = _down_stage(cs[2], cs[3], 4)
        self.stage4 = _down_stage(cs[3], cs[4], 8)
        if not encoder_only:
            self.up1 = _up_stage(cs[4], cs[5], cs[3], 8)
            self.up2 = _up_stage(cs[5], cs[6], cs[2], 4)
            self.up3 = _up_stage(cs[6], cs[7], cs[1], 2)
            self.up4 = _up_stage(cs[7], cs[8], cs[0], 1)

    def encode(self, feats: Tensor, maps: Maps, modulate=None) -> list[Tensor]:  # noqa: ANN001
        """Voxel mean of the point features, stem and stages: ``[x0 .. x4]`` (strides 1-16)."""
        mod = modulate or (lambda i, h: h)
        h = self.stem(voxel_mean(feats, maps["p2v_order"], maps["p2v_offsets"]), maps)  # [M_1, cs0]
        xs = [h]
        for i, stage in enumerate((self.stage1, self.stage2, self.stage3, self.stage4)):
            xs.append(stage(mod(i, xs[-1]), maps))  # [M_s, cs_i]
        return xs

    def forward(self, feats: Tensor, maps: Maps, modulate=None) -> Tensor:  # noqa: ANN001
        mod = modulate or (lambda i, h: h)
        xs = self.encode(feats, maps, mod)
        y = xs[-1]
        for j, up in enumerate((self.up1, self.up2, self.up3, self.up4)):
            y = up[0](mod(4 + j, y), maps)  # [M_fine, cs_{5+j}]
            y = up[1](torch.cat([y, xs[3 - j]], dim=1), maps)  # [M_fine, cs_{5+j}]
        return y  # [M_1, cs8]


class LidiffEncoder(_Trunk):
    """``MinkGlobalEnc``: points ``[N, C_in]`` (xyz) + its pyramid -> stride-16 voxel features
    ``[M_16, cs4]``."""

    def __init__(self, in_channels: int = 3, out_dim: int = 96) -> None:
        super().__init__(in_channels, lidiff_widths(out_dim), encoder_only=True)

    def forward(self, feats: Tensor, maps: Maps) -> Tensor:  # type: ignore[override]
        return self.encode(feats, maps)[-1]


#: Stride of the features each of the eight modulated stages sees (down 1-8, up 16-2).
STAGE_STRIDES = (1, 2, 4, 8, 16, 8, 4, 2)
_STAGE_NAMES = ("stage1", "stage2", "stage3", "stage4", "up1", "up2", "up3", "up4")


class LidiffDenoiser(_Trunk):
    """``MinkUNetDiff``: the noise ``[N, 3]`` of the noisy points ``x`` ``[N, 3]`` at timestep
    ``t`` ``[1]`` given the partial encoder's rows ``part`` ``[R, cs4]``.

    Before stage ``i`` the features ``h`` are multiplied by
    ``latemp_i(cat(latent_i(part[match]), temp_i(emb(t))))`` (the time part first at ``up1``,
    as published), where ``match`` is the graph input ``match_s{s}`` of the stage's stride
    (``diffssc_runtime.lidiff.inputs``). Output: ``last`` on the stride-1 features sliced to
    the points (``p2v_index``).
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 96) -> None:
        cs = lidiff_widths(out_dim)
        super().__init__(in_channels, cs)
        self.embed_dim = cs[-1]
        outs = (cs[0], cs[1], cs[2], cs[3], cs[4], cs[5], cs[6], cs[7])
        for i, (name, cout) in enumerate(zip(_STAGE_NAMES, outs)):
            hidden = cs[4] if i < 5 else cout  # the up2..up4 MLPs are narrower
            setattr(self, f"latent_{name}", _mlp(cs[4], cs[4], cs[4]))
            setattr(self, f"latemp_{name}", _mlp(2 * cs[4], hidden, cout))
            setattr(self, f"{name}_temp", _mlp(self.embed_dim, self.embed_dim, cs[4]))
        self.last = _mlp(cs[8], 20, 3)

    def forward(self, x: Tensor, t: Tensor, part: Tensor, maps: Maps) -> Tensor:  # type: ignore[override]
        temb = timestep_embedding(t, self.embed_dim)  # [1, E]

        def modulate(i: int, h: Tensor) -> Tensor:
            name = _STAGE_NAMES[i]
            p = getattr(self, f"latent_{name}")(part.index_select(0, maps[f"match_s{STAGE_STRIDES[i]}"]))  # [M, cs4]
            tt = getattr(self, f"{name}_temp")(temb).expand(h.shape[0], -1)  # [M, cs4]
            pair = (tt, p) if name == "up1" else (p, tt)
            return h * getattr(self, f"latemp_{name}")(torch.cat(pair, dim=1))  # [M, C]

        y = super().forward(x, maps, modulate)  # [M_1, cs8]
        return self.last(y.index_select(0, maps["p2v_index"]))  # [N, 3]


class LidiffRefiner(_Trunk):
    """``MinkUNet`` of LiDiff's refinement: points ``[N, 3]`` -> ``tanh`` offsets ``[N, 3 k]``
    (k = ``up_factor`` points per input point, 6 in LiDiff; widths ``cr`` x the base, 1 in LiDiff)."""

    def __init__(self, in_channels: int = 3, out_channels: int = 18, cr: float = 1.0) -> None:
        cs = lidiff_widths(None, cr)
        super().__init__(in_channels, cs)
        self.last = nn.Sequential(nn.Linear(cs[8], 20), nn.LeakyReLU(0.1), nn.Linear(20, out_channels), nn.Tanh())

    def forward(self, x: Tensor, maps: Maps) -> Tensor:  # type: ignore[override]
        y = super().forward(x, maps)  # [M_1, cs8]
        return self.last(y.index_select(0, maps["p2v_index"]))  # [N, 3 k]


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm into the conv before it (in place): ``kernel *= scale``,
    ``bias = shift`` per output channel; the BatchNorm becomes an identity. Returns ``net``."""
    for seq in [m for m in net.modules() if isinstance(m, SparseSeq)]:
        for i in range(1, len(seq)):
            conv, bn = seq[i - 1], seq[i]
            if not (isinstance(bn, MinkBatchNorm) and isinstance(conv, MinkConv)):
                continue
            b = bn.bn
            scale = b.weight.detach() / torch.sqrt(b.running_var + b.eps)  # [C_out]
            shift = b.bias.detach() - b.running_mean * scale  # [C_out]
            with torch.no_grad():
                conv.kernel.mul_(scale)
            bias = shift if conv.bias is None else conv.bias * scale + shift
            conv.bias = bias.detach().clone()
            seq[i] = SparseSeq([])
    return net

