"""The DiffSSC denoiser eps_theta(Y_t, X, t) (paper Fig. 3, Sec. Denoiser Architecture) and
the adapter that lets the torch reference sampler call it (docs/design.md, habit 1).

Input ``y_t [N, 3 + C]`` absolute (xyz metres, semantic logits) -> per-point features -> voxel
mean at stride 1 -> MinkUNet (:class:`diffssc.sparse.SparseUNet`) with a
:class:`~diffssc.models.fusion.FusionLayer` before every stage after the stem -> slice back to
points -> point head -> the UNIT noise ``eps [N, 3 + C]`` of Eq. (local diffusion) (the paper's
semantic channel included; see ``diffssc.losses`` for the unit-noise parametrisation).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from diffssc.config import Config, DenoiserConfig
from diffssc.diffusion import DiffusionConfig
from diffssc.sparse import Maps
from diffssc.tensors import tensorize
from diffssc_runtime.logits import logit_levels
from diffssc_runtime.sampling.guided import GuidedDenoiser
from diffssc_runtime.sampling.schedules import NoiseSchedule
from diffssc_runtime.sparse.denoiser_inputs import ConditionIndex, condition_inputs, fusion_strides
from diffssc_runtime.sparse.pyramid import PyramidLayout, level_strides

from .blocks import PointVoxelNet
from .condition import ConditionEncoder
from .fusion import FusionLayer, stage_condition_rows, timestep_embedding

__all__ = ["ConditionGraph", "Denoiser", "DiffusionModel", "DenoiserAdapter", "maps_to_torch", "stage_fusion_strides"]


def maps_to_torch(arrays: dict[str, np.ndarray], device: torch.device | str | None = None) -> Maps:
    """numpy int64 index arrays -> torch int64 tensors (``torch.from_numpy``, no copy on CPU)."""
    return tensorize(arrays, device)


def stage_fusion_strides(levels: int) -> list[int]:
    """Stride of the FEATURES each stage's fusion layer sees, in execution order."""
    strides = level_strides(levels)
    return strides[: levels - 1] + strides[1:][::-1]


#: Semantic preconditioning features are clamped to this range (Clip in the graph).
PRECOND_CLAMP = 6.0
#: Point -> closest condition voxel offsets (metres) are clamped to this range.
OFFSET_CLAMP = 3.0


class Denoiser(nn.Module):
    """MinkUNet denoiser with fusion layers (Fig. 3).

    Semantic input preconditioning (our choice, in the spirit of EDM's ``c_in``): besides the raw
    noised logits ``s_t`` each point gets ``u = (s_t - l_off) / (sigma_s sigma_t)`` and
    ``v = (s_t - l_on) / (sigma_s sigma_t)``, clamped to +-6, where ``l_on`` / ``l_off`` are the
    two values of the one-hot -> logit map and ``sigma_t = sqrt(1 - abar_t)`` is gathered from a
    constant schedule table by the point's scan (``batch_s1[p2v_index]``). For a clean one-hot
    target the true noise of each semantic channel is exactly ``u`` (off classes) or ``v`` (the
    on class), so the net only has to choose; without this the net must learn a t-dependent gain
    of up to ``1 / (sigma_s sigma_t)`` from inputs whose noise is 5x smaller than their offsets.

    Args:
        config: widths, voxel size, fusion widths.  num_classes: C.
        diffusion: the forward process (schedule table, sigma_s, logit map).
    """

    def __init__(self, config: DenoiserConfig, num_classes: int, diffusion: DiffusionConfig | None = None) -> None:
        super().__init__()
        diffusion = diffusion if diffusion is not None else DiffusionConfig(num_classes=num_classes)
        self.num_classes = num_classes
        self.levels = config.unet.levels
        self.time_dim = config.time_dim
        sched = NoiseSchedule(diffusion.schedule)
        self.register_buffer("sigmas", torch.tensor(np.asarray(sched.sigmas), dtype=torch.float32), persistent=False)  # [T]
        self.l_on, self.l_off = logit_levels(num_classes, diffusion.logit_map.smoothing, diffusion.logit_map.center)
        self.sigma_s = float(diffusion.sigma_s)
        self.sigma_p = float(diffusion.sigma_p)
        self.net = PointVoxelNet(
            3 * num_classes + 6, 3 + num_classes, config.unet.enc, config.unet.dec,
            config.voxel_size, config.point_hidden, config.xyz_scale,
        )
        stages = self.net.unet.stage_inputs()  # (name, stride label, input width)
        self.stage_names = [name for name, _, _ in stages]
        self.stage_strides = stage_fusion_strides(self.levels)
        assert sorted(set(self.stage_strides)) == fusion_strides(self.levels)
        self.fusion = nn.ModuleDict(
            {name: FusionLayer(config.cond_width, config.time_dim, config.fusion_hidden, width) for name, _, width in stages}
        )
        self.null_cond = nn.Parameter(torch.randn(1, config.cond_width) * 0.02)  # [1, D] CFG NULL row

    def condition_rows(self, cond_feats: Tensor) -> Tensor:
        """Every fusion stage's ``MLP_c`` of the condition rows and the NULL row,
        ``[S, M_c + 1, H]`` (stages in execution order): what :meth:`forward` reads. It depends
        on the condition alone, so a completion computes it once per scan (the exported condition
        graph ends with it) instead of at every denoiser step.

        Args:
            cond_feats: ``[M_c, D]`` float32 condition encoder output.
        """
        return stage_condition_rows(cond_feats, self.null_cond, self.cond_mlps())

    def cond_mlps(self) -> list[nn.Module]:
        """The fusion layers' condition MLPs, in stage execution order."""
        return [self.fusion[name].cond_mlp for name in self.stage_names]

    def forward(self, y_t: Tensor, t: Tensor, cond_rows: Tensor, maps: Maps) -> Tensor:
        """Predict the unit noise.

        Args:
            y_t: ``[N, 3 + C]`` float32 noised points (absolute xyz metres, logits).
            t: ``[B]`` int64 timestep of each scan (indexes the schedule table; the sinusoidal
                encoding uses it as float).
            cond_rows: ``[S, M_c + 1, H]`` float32 :meth:`condition_rows` of the condition.
            maps: int64 tensors from ``denoiser_inputs``: ``p2v_order``, ``p2v_offsets``,
                ``p2v_index``, every ``subm_s*`` / ``down_s*`` / ``up_s*`` plan, and
                ``cond_idx_s{s}``, ``batch_s{s}`` ``[M_s]`` for every level ``s``, and ``cond_offset``
                ``[N, 3]`` float32 (point minus closest condition voxel centre, metres).

        Returns:
            ``[N, 3 + C]`` float32 predicted unit noise ``eps_theta``.
        """
        tau = timestep_embedding(t, self.time_dim)  # [B, time_dim]

        def modulate(stage: int, feats: Tensor) -> Tensor:
            s = self.stage_strides[stage]
            layer = self.fusion[self.stage_names[stage]]
            return layer(feats, cond_rows[stage], maps[f"cond_idx_s{s}"], tau, maps[f"batch_s{s}"])  # [M_s, width]

        s_t = y_t[:, 3:]  # [N, C]
        sig_b = self.sigmas.index_select(0, t.to(torch.int64))  # [B]
        point_batch = maps["batch_s1"].index_select(0, maps["p2v_index"])  # [N]
        scale = (1.0 / (self.sigma_s * sig_b.index_select(0, point_batch))).unsqueeze(1)  # [N, 1]
        u = torch.clamp((s_t - self.l_off) * scale, -PRECOND_CLAMP, PRECOND_CLAMP)  # [N, C]
        v = torch.clamp((s_t - self.l_on) * scale, -PRECOND_CLAMP, PRECOND_CLAMP)  # [N, C]
        rel = torch.clamp(maps["cond_offset"], -OFFSET_CLAMP, OFFSET_CLAMP)  # [N, 3] m to closest cond voxel
        # the same preconditioning for xyz: a point displaced from an observed surface by noise
        # has eps ~ offset / (sigma_p sigma_t) along the surface normal
        rel_u = torch.clamp(rel * (scale * (self.sigma_s / self.sigma_p)), -PRECOND_CLAMP, PRECOND_CLAMP)  # [N, 3]
        feats = torch.cat([s_t, u, v, rel, rel_u], dim=1)  # [N, 3 C + 6]
        return self.net(feats, y_t[:, :3], maps, modulate)  # [N, 3 + C]


class DiffusionModel(nn.Module):
    """Condition encoder + denoiser, trained jointly (one module so DDP sees all parameters)."""

    def __init__(self, config: Config) -> None:
        super().__init__()
        self.condition = ConditionEncoder(config.condition, config.denoiser, config.num_classes)
        self.denoiser = Denoiser(config.denoiser, config.num_classes, config.diffusion)

    def encode(self, cond_x: Tensor, cond_maps: Maps) -> Tensor:
        """The condition as the denoiser reads it: ``cond_x [N_c, 3 + C]`` with its pyramid
        ``cond_maps`` -> ``[S, M_c + 1, H]`` (``Denoiser.condition_rows`` of the encoder's output)."""
        return self.denoiser.condition_rows(self.condition(cond_x, cond_maps))

    def forward(self, y_t: Tensor, t: Tensor, cond_x: Tensor, cond_maps: Maps, maps: Maps) -> Tensor:
        """``eps_theta(Y_t, X, t)``: ``cond_x [N_c, 3 + C]`` with its pyramid ``cond_maps``."""
        return self.denoiser(y_t, t, self.encode(cond_x, cond_maps), maps)  # [N, 3 + C]


class ConditionGraph(nn.Module):
    """What the exported condition graph computes, ``DiffusionModel.encode``: the condition
    encoder, then every fusion stage's ``MLP_c``. It holds only those parts of the model, so the
    graph carries no other weights."""

    def __init__(self, model: DiffusionModel) -> None:
        super().__init__()
        self.condition = model.condition
        self.null_cond = model.denoiser.null_cond
        self.cond_mlps = nn.ModuleList(model.denoiser.cond_mlps())

    def forward(self, cond_x: Tensor, cond_maps: Maps) -> Tensor:
        """``[N_c, 3 + C]`` + pyramid -> ``[S, M_c + 1, H]``."""
        return stage_condition_rows(self.condition(cond_x, cond_maps), self.null_cond, list(self.cond_mlps))


class DenoiserAdapter(GuidedDenoiser):
    """``raw_denoise(y_t, t) -> eps`` of the torch denoiser for
    :func:`diffssc.diffusion.reference_sample`: the runtime's ``GuidedDenoiser`` (the index
    inputs rebuilt from the current points, the cond and NULL copies as one batch, guidance as
    ``eps_u + w (eps_c - eps_u)``) around the torch module.

    Args:
        denoiser: the torch module.  cond_rows: ``[S, M_c + 1, H]`` (``DiffusionModel.encode``).
        cond: its index.
        layout: the denoiser's pyramid layout.  guidance: w.  batch: ``[N]`` scan ids or None.
    """

    def __init__(self, denoiser: Denoiser, cond_rows: Tensor, cond: ConditionIndex, layout: PyramidLayout,
                 guidance: float = 1.0, batch: np.ndarray | None = None) -> None:
        self.denoiser, self.cond_rows = denoiser, cond_rows
        self.num_scans = 1 if batch is None else int(np.max(batch)) + 1
        super().__init__(self._run, cond, layout, guidance, batch, to_numpy=lambda xyz: xyz.detach().cpu().numpy())

    @torch.no_grad()
    def _run(self, y_t: Tensor, t: int, copies: int, maps: dict[str, np.ndarray]) -> Tensor:
        device = self.cond_rows.device  # the net's device; the sampler's tensors may live elsewhere
        tt = torch.full((self.num_scans,), int(t), dtype=torch.int64, device=device)  # [B]
        y_in = y_t.to(device, torch.float32).repeat(copies, 1)  # [copies N, 3 + C]
        return self.denoiser(y_in, tt, self.cond_rows, maps_to_torch(maps, device))  # [copies N, 3 + C]

    @torch.no_grad()
    def __call__(self, y_t: Tensor, t: int) -> Tensor:
        return super().__call__(y_t, t).to(y_t.device, y_t.dtype)


def make_adapter(
    model: DiffusionModel, config: Config, cond_x: np.ndarray, guidance: float | None = None
) -> tuple[DenoiserAdapter, ConditionIndex]:
    """Encode the condition of one scan ``cond_x [N_c, 3 + C]`` and wrap the denoiser."""
    cond = condition_inputs(cond_x, config.layout("condition", parts=1))
    device = next(model.parameters()).device
    cond_rows = model.encode(torch.from_numpy(np.asarray(cond_x, np.float32)).to(device), maps_to_torch(cond.pyramid.tensors, device))
    w = config.guidance.weight if guidance is None else guidance
    return DenoiserAdapter(model.denoiser, cond_rows, cond, config.layout("denoiser", parts=1), w), cond


def complete_scan(
    model: DiffusionModel,
    config: Config,
    cond_x: np.ndarray,
    anchor: np.ndarray,
    steps: int | None = None,
    seed: int = 0,
    guidance: float | None = None,
) -> np.ndarray:
    """Reference completion of one scan: ``y_0 [N*, 3 + C]`` from the anchor (upsampled scan).

    Uses the configured sampler (``steps`` overrides its step count) through
    :func:`diffssc.diffusion.seeded_reference_sample` (the runtime's noise of ``seed``).
    """
    from diffssc.diffusion import LocalAnisotropicDiffusion, seeded_reference_sample

    diff = LocalAnisotropicDiffusion(config.diffusion)
    sampler = diff.make_sampler(config.sampler.override(steps=steps))
    with torch.no_grad():
        adapter, _ = make_adapter(model, config, cond_x, guidance)
        return seeded_reference_sample(adapter, anchor, sampler, diff.w_diag, seed)
