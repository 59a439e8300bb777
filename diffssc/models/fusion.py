"""The denoiser's information-fusion layer (paper Sec. Denoiser Architecture, Fig. 3, red area).

Given the features ``F`` of a MinkUNet stage, the condition features ``C`` aligned to the stage's
voxels by the closest condition voxel and the timestep encoding ``tau`` (sinusoidal):
``W = [MLP_c(C), MLP_t(tau)]``, ``W' = MLP(W)`` (to the stage width) and ``F' = F * W'``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .blocks import mlp

__all__ = ["timestep_embedding", "FusionLayer", "stage_condition_rows"]


def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal encoding ``tau`` of timesteps ``t`` ``[B]`` (int or float) -> ``[B, dim]``:
    ``[sin(t w_i), cos(t w_i)]`` with ``w_i = max_period^(-i / half)`` (Vaswani et al.)."""
    half = dim // 2
    i = torch.arange(half, dtype=torch.float32, device=t.device)  # [half]
    freqs = torch.exp(i * (-math.log(max_period) / max(half, 1)))  # [half]
    args = t.to(torch.float32).reshape(-1, 1) * freqs.reshape(1, -1)  # [B, half]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=1)  # [B, 2 half]
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=1)  # [B, dim]
    return emb


def stage_condition_rows(cond_feats: Tensor, null_cond: Tensor, cond_mlps: list[nn.Module]) -> Tensor:
    """``MLP_c`` of each fusion stage (``cond_mlps``, execution order) over the condition rows
    ``[M_c, D]`` and the NULL row ``[1, D]`` -> ``[S, M_c + 1, H]``."""
    rows = torch.cat([cond_feats, null_cond], dim=0)  # [M_c + 1, D]
    return torch.stack([m(rows) for m in cond_mlps])  # [S, M_c + 1, H]


class FusionLayer(nn.Module):
    """``F' = F * MLP([MLP_c(C)[cond_idx], MLP_t(tau)[batch]])`` for one stage (``MLP_c`` is
    row-local, so ``MLP_c(C)[cond_idx] = MLP_c(C[cond_idx])``).

    ``MLP_c(C)`` depends on the condition alone: :func:`stage_condition_rows` computes it once
    per scan (the exported condition graph ends with it) and :meth:`forward` takes its rows, so a
    denoiser step does not recompute it.

    Args:
        cond_width: D (condition feature width).  time_dim: width of ``tau``.
        hidden: width of the three MLPs.  width: the stage's feature width.
    """

    def __init__(self, cond_width: int, time_dim: int, hidden: int, width: int) -> None:
        super().__init__()
        self.cond_mlp = mlp(cond_width, hidden, hidden)
        self.time_mlp = mlp(time_dim, hidden, hidden)
        self.out_mlp = mlp(2 * hidden, hidden, width)

    def forward(
        self,
        feats: Tensor,  # [M_s, width]
        cond_rows: Tensor,  # [M_c + 1, hidden] MLP_c of the condition rows + NULL row
        cond_idx: Tensor,  # [M_s] int64 row of the closest condition voxel (M_c = NULL)
        tau: Tensor,  # [B, time_dim]
        batch: Tensor,  # [M_s] int64 scan of each voxel
    ) -> Tensor:
        # MLP_c ran on the condition rows once per scan, before they are spread to the stage's
        # voxels (fewer rows: M_c + 1 < M_s). This gather reads graph inputs only; onnxruntime runs
        # it right before its stage (checked in its node order, docs/benchmarks.md "One-pair
        # blocks..."), unlike the gathers of the raw rows an earlier graph made, which ran during
        # the encoder and were held until their stage ("Guidance, and the fusion layers' ...")
        c = cond_rows.index_select(0, cond_idx)  # [M_s, hidden]
        e = self.time_mlp(tau).index_select(0, batch)  # [M_s, hidden]
        w = self.out_mlp(torch.cat([c, e], dim=1))  # [M_s, width]
        return feats * w  # [M_s, width]
