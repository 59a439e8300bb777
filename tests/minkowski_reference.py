"""The LiDiff-family nets written with MinkowskiEngine's own modules, from the published layer
layout (LiDiff, CVPR 2024): the reference our ports in ``diffssc.models.lidiff`` are held equal
to. State-dict keys equal the published checkpoints' (``stem.0.kernel``, ``up1.1.0.net.3.kernel``,
...). Only imported where MinkowskiEngine is installed (``scripts/build_minkowski.sh``)."""

from __future__ import annotations

import MinkowskiEngine as ME
import numpy as np
import torch
from torch import nn

from diffssc.models.lidiff import lidiff_widths
from diffssc_runtime.sparse.denoiser_inputs import TIE_BREAK

D = 3


def conv(cin: int, cout: int, k: int, stride: int = 1) -> ME.MinkowskiConvolution:
    return ME.MinkowskiConvolution(cin, cout, kernel_size=k, stride=stride, dimension=D)


class Block(nn.Module):
    """conv (or transposed conv), BatchNorm, ReLU under ``net``."""

    def __init__(self, cin: int, cout: int, transpose: bool = False) -> None:
        super().__init__()
        first = (ME.MinkowskiConvolutionTranspose(cin, cout, kernel_size=2, stride=2, dimension=D) if transpose
                 else conv(cin, cout, 2, 2))
        self.net = nn.Sequential(first, ME.MinkowskiBatchNorm(cout), ME.MinkowskiReLU())

    def forward(self, x):  # noqa: ANN001, ANN201
        return self.net(x)


class Residual(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.net = nn.Sequential(conv(cin, cout, 3), ME.MinkowskiBatchNorm(cout), ME.MinkowskiReLU(),
                                 conv(cout, cout, 3), ME.MinkowskiBatchNorm(cout))
        self.downsample = nn.Sequential() if cin == cout else nn.Sequential(conv(cin, cout, 1), ME.MinkowskiBatchNorm(cout))
        self.relu = ME.MinkowskiReLU()

    def forward(self, x):  # noqa: ANN001, ANN201
        return self.relu(self.net(x) + self.downsample(x))


class Trunk(nn.Module):
    def __init__(self, cin: int, cs: list[int], encoder_only: bool) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv(cin, cs[0], 3), ME.MinkowskiBatchNorm(cs[0]), ME.MinkowskiReLU(),
                                  conv(cs[0], cs[0], 3), ME.MinkowskiBatchNorm(cs[0]), ME.MinkowskiReLU())
        for i in range(1, 5):
            setattr(self, f"stage{i}", nn.Sequential(Block(cs[i - 1], cs[i - 1]), Residual(cs[i - 1], cs[i]),
                                                     Residual(cs[i], cs[i])))
        if not encoder_only:
            skips = (cs[3], cs[2], cs[1], cs[0])
            for j in range(4):
                cin_j, cout = cs[4 + j], cs[5 + j]
                setattr(self, f"up{j + 1}", nn.ModuleList([
                    Block(cin_j, cout, transpose=True),
                    nn.Sequential(Residual(cout + skips[j], cout), Residual(cout, cout))]))

    def run(self, x_sparse, modulate=None):  # noqa: ANN001, ANN201
        mod = modulate or (lambda i, h: h)
        xs = [self.stem(x_sparse)]
        for i in range(4):
            xs.append(getattr(self, f"stage{i + 1}")(mod(i, xs[-1])))
        if not hasattr(self, "up1"):
            return xs
        y = xs[-1]
        for j in range(4):
            up = getattr(self, f"up{j + 1}")
            y = up[1](ME.cat(up[0](mod(4 + j, y)), xs[3 - j]))
        return y


class MEEncoder(Trunk):
    def __init__(self, out_dim: int) -> None:
        super().__init__(3, lidiff_widths(out_dim), encoder_only=True)

    def forward(self, field):  # noqa: ANN001, ANN201
        return self.run(field.sparse())[-1]


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.LeakyReLU(0.1), nn.Linear(hidden, cout))


NAMES = ("stage1", "stage2", "stage3", "stage4", "up1", "up2", "up3", "up4")


def nearest_rows(full_c: torch.Tensor, part_c: torch.Tensor) -> torch.Tensor:
    """The part voxel nearest to each full voxel by MinkowskiEngine coordinates (batch column
    dropped: one scan), ties broken by the runtime's fixed offset: brute force."""
    q = full_c[:, 1:].double() + torch.from_numpy(TIE_BREAK)
    t = part_c[:, 1:].double()
    out = []
    for chunk in torch.split(q, 4096):
        out.append(((chunk[:, None, :] - t[None]) ** 2).sum(-1).argmin(1))
    return torch.cat(out)


class MEDenoiser(Trunk):
    def __init__(self, out_dim: int) -> None:
        cs = lidiff_widths(out_dim)
        super().__init__(3, cs, encoder_only=False)
        self.embed_dim = cs[-1]
        outs = cs[:8]
        for i, name in enumerate(NAMES):
            hidden = cs[4] if i < 5 else outs[i]
            setattr(self, f"latent_{name}", _mlp(cs[4], cs[4], cs[4]))
            setattr(self, f"latemp_{name}", _mlp(2 * cs[4], hidden, outs[i]))
            setattr(self, f"{name}_temp", _mlp(self.embed_dim, self.embed_dim, cs[4]))
        self.last = _mlp(cs[8], 20, 3)

    def embedding(self, t: torch.Tensor) -> torch.Tensor:
        half = self.embed_dim // 2
        freq = torch.from_numpy(np.exp(np.arange(0, half) * -(np.log(10000) / (half - 1)))).float()
        e = t[:, None] * freq[None, :]
        return torch.cat([torch.sin(e), torch.cos(e)], dim=1)

    def forward(self, field, x_sparse, part, t):  # noqa: ANN001, ANN201
        temb = self.embedding(t)

        def modulate(i: int, h):  # noqa: ANN001, ANN202
            name = NAMES[i]
            p = getattr(self, f"latent_{name}")(part.F[nearest_rows(h.C, part.C)])
            tt = getattr(self, f"{name}_temp")(temb).repeat(h.F.shape[0], 1)
            w = getattr(self, f"latemp_{name}")(torch.cat((tt, p) if name == "up1" else (p, tt), -1))
            return h * w

        y = self.run(x_sparse, modulate)
        return self.last(y.slice(field).F)


class MERefiner(Trunk):
    def __init__(self, out_channels: int = 18) -> None:
        cs = lidiff_widths(None)
        super().__init__(3, cs, encoder_only=False)
        self.last = nn.Sequential(nn.Linear(cs[8], 20), nn.LeakyReLU(0.1), nn.Linear(20, out_channels), nn.Tanh())

    def forward(self, field):  # noqa: ANN001, ANN201
        return self.last(self.run(field.sparse()).slice(field).F)


def tensor_field(points: np.ndarray, resolution: float = 0.05) -> ME.TensorField:
    """LiDiff's ``points_to_tensor``: features = xyz, coordinates = ``round(p / r)`` (float32)."""
    feats = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
    coords = ME.utils.batched_coordinates([torch.round(feats / resolution)], dtype=torch.float32)
    return ME.TensorField(features=feats, coordinates=coords,
                          quantization_mode=ME.SparseTensorQuantizationMode.UNWEIGHTED_AVERAGE,
                          minkowski_algorithm=ME.MinkowskiAlgorithm.SPEED_OPTIMIZED)
