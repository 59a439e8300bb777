"""Fabricated LiDiff-family checkpoints: our nets with seeded random weights and BatchNorm
statistics, saved under the published state-dict keys with MinkowskiEngine's kernel order
(``diffssc_export.lidiff_checkpoint.write_checkpoint``)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from diffssc.models.lidiff import LidiffDenoiser, LidiffEncoder, LidiffRefiner
from diffssc_export.lidiff_checkpoint import write_checkpoint

HPARAMS = {
    "diff": {"beta_start": 3.5e-5, "beta_end": 0.007, "beta_func": "linear", "t_steps": 1000, "s_steps": 50},
    "train": {"uncond_w": 6.0}, "data": {"resolution": 0.05, "num_points": 180000, "max_range": 50.0},
}


def randomize_batchnorm(net: nn.Module, seed: int) -> nn.Module:
    """Non-trivial eval-mode BatchNorm statistics and affines (seeded)."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm1d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)
    return net.eval()


def fabricate(folder: Path, out_dim: int = 24, seed: int = 0, prefix: str = "model.", cr: float = 0.25) -> dict:
    """``diff_net.ckpt`` and ``refine_net.ckpt`` in ``folder`` (small widths: ``out_dim``, the
    refiner's ``cr``); returns the source nets."""
    torch.manual_seed(seed)
    nets = {"encoder": LidiffEncoder(3, out_dim), "denoiser": LidiffDenoiser(3, out_dim),
            "refiner": LidiffRefiner(3, 18, cr)}
    for i, net in enumerate(nets.values()):
        randomize_batchnorm(net, seed + i)
    write_checkpoint(folder / "diff_net.ckpt", {"partial_enc.": nets["encoder"], prefix: nets["denoiser"]},
                     {**HPARAMS, "model": {"out_dim": out_dim}})
    write_checkpoint(folder / "refine_net.ckpt", {"model_refine.": nets["refiner"]},
                     {"train": {"up_factor": 6}, "data": {"resolution": 0.05}})
    return nets
