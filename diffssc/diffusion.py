"""Torch side of DiffSSC's local anisotropic diffusion (forward noise + reference sampler).

All schedule and sampler math comes from the numpy runtime (`diffssc_runtime.schedules`,
`diffssc_runtime.samplers`): the tensors here are built FROM :class:`NoiseSchedule` tables and
the reference sampler drives torch tensors through the SAME array-agnostic sampler classes.

Variable names -> paper notation (paper/diffssc.tex):

====================  =======================  ===============================================
code                  paper                    meaning
====================  =======================  ===============================================
``y``                 ``y^m``                  clean point: [xyz, semantic logits], [.., 3 + C]
``y_t``               ``y_t^m``                noised point, Eq. (local diffusion)
``sigmas[t]``         ``sqrt(1 - abar_t)``     noise std before W
``w_diag``            ``W``                    ``diag(sigma_p I_3, sigma_s I_C)``
``sigma_p, sigma_s``  ``sigma_p, sigma_s``     1.0, 0.2 (Sec. Experiments)
``eps``               ``epsilon``              unit Gaussian noise; the denoiser predicts it
``anchor``            (LiDiff ``x_init``)      upsampled partial scan, sampling residual origin
====================  =======================  ===============================================

One-hot -> logit map (the paper "scales the one-hot encoding into the logit domain" without a
formula). Our choice, a config value (:class:`LogitMapConfig`): the log of a label-smoothed
distribution, ``p = (1 - smoothing) onehot + smoothing / C``, ``logits = log p`` (optionally
centred by subtracting the per-point mean, which leaves the softmax unchanged). With
smoothing = 0.1 and C = 20 the true class gets log 0.905 ~= -0.10 and the others
log 0.005 ~= -5.30; ``softmax(logits) = p`` recovers the smoothed distribution exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from diffssc_runtime.config_base import ConfigSection
from diffssc_runtime.errors import InputError
from diffssc_runtime.samplers import (
    Sampler,
    SamplerConfig,
    make_sampler,
    make_w_diag,
    residual_sample,
)
from diffssc_runtime.schedules import NoiseSchedule, ScheduleConfig

__all__ = [
    "LogitMapConfig",
    "DiffusionConfig",
    "LocalAnisotropicDiffusion",
    "onehot_to_logits",
    "logits_to_probs",
    "reference_sample",
]


@dataclass(frozen=True)
class LogitMapConfig(ConfigSection):
    """One-hot -> logit map: ``log((1 - smoothing) onehot + smoothing / C)``.

    Args:
        smoothing: label smoothing in (0, 1]; must be > 0 so the log is finite (0.1).
        center: subtract the per-point mean logit (softmax-invariant) (False).
    """

    smoothing: float = 0.1
    center: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < float(self.smoothing) <= 1.0:
            raise InputError(f"logit smoothing must be in (0, 1], got {self.smoothing!r}")


@dataclass(frozen=True)
class DiffusionConfig(ConfigSection):
    """Typed config of the forward process (Eq. local diffusion), stored in checkpoints.

    Args:
        schedule: the noise schedule (paper: ``cosine``, T = 1000, 3.5e-5 .. 0.007).
        num_classes: C, semantic channels (20 for SemanticKITTI).
        sigma_p: spatial noise scale (1.0). sigma_s: semantic noise scale (0.2).
        logit_map: one-hot -> logit map.
    """

    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    num_classes: int = 20
    sigma_p: float = 1.0
    sigma_s: float = 0.2
    logit_map: LogitMapConfig = field(default_factory=LogitMapConfig)

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise InputError(f"num_classes must be >= 1, got {self.num_classes}")
        if self.sigma_p <= 0 or self.sigma_s <= 0:
            raise InputError(f"sigma_p, sigma_s must be > 0, got {self.sigma_p}, {self.sigma_s}")


def onehot_to_logits(
    labels: torch.Tensor,
    num_classes: int,
    smoothing: float = 0.1,
    center: bool = False,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Map integer labels [...] to logits [..., C]: ``log((1 - s) onehot + s / C)``.

    See the module docstring; ``softmax`` of the result is the label-smoothed distribution.
    """
    if not 0.0 < smoothing <= 1.0:
        raise InputError(f"logit smoothing must be in (0, 1], got {smoothing!r}")
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= num_classes):
        raise InputError(f"labels must lie in [0, {num_classes - 1}]")
    onehot = torch.nn.functional.one_hot(labels.long(), num_classes).to(torch.float64)  # [..., C]
    p = (1.0 - smoothing) * onehot + smoothing / num_classes  # [..., C]
    logits = torch.log(p)
    if center:
        logits = logits - logits.mean(dim=-1, keepdim=True)
    return logits.to(dtype)


def logits_to_probs(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the semantic channels [..., C] (the paper's final step)."""
    return torch.softmax(logits, dim=-1)


class LocalAnisotropicDiffusion:
    """Forward process of Eq. (local diffusion) in torch (nn-free helper).

    ``y_t = y + sqrt(1 - abar_t) W eps`` with ``W = diag(sigma_p I_3, sigma_s I_C)``. The tables
    are torch copies of :class:`NoiseSchedule` (float64 kept; cast on use).
    """

    def __init__(self, config: DiffusionConfig | None = None, device: torch.device | str | None = None) -> None:
        self.config: DiffusionConfig = config if config is not None else DiffusionConfig()
        self.schedule: NoiseSchedule = NoiseSchedule(self.config.schedule)
        self.num_train_timesteps: int = self.schedule.num_train_timesteps
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        as_t = lambda a: torch.as_tensor(np.array(a), dtype=torch.float64, device=self.device)  # noqa: E731
        self.betas: torch.Tensor = as_t(self.schedule.betas)  # [T]
        self.alphas_cumprod: torch.Tensor = as_t(self.schedule.alphas_cumprod)  # [T]
        self.sigmas: torch.Tensor = as_t(self.schedule.sigmas)  # [T]
        self.w_diag_np: np.ndarray = make_w_diag(
            self.config.num_classes, self.config.sigma_p, self.config.sigma_s
        )  # [3 + C]
        self.w_diag: torch.Tensor = as_t(self.w_diag_np)  # [3 + C]

    @property
    def dim(self) -> int:
        """3 + C."""
        return 3 + self.config.num_classes

    def sample_timesteps(
        self, shape: tuple[int, ...] | int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Uniform training timesteps in [0, T-1] (int64), e.g. shape (B,) or (N,)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        return torch.randint(
            0, self.num_train_timesteps, shape, generator=generator, device=self.device
        )

    def sigma_for(self, t: torch.Tensor | int, y: torch.Tensor) -> torch.Tensor:
        """``sqrt(1 - abar_t)`` broadcastable against ``y`` [..., 3 + C].

        ``t`` may be an int, a per-sample tensor [B] (``y`` [B, N, D]) or a per-point tensor of
        shape ``y.shape[:-1]``.
        """
        t_t = torch.as_tensor(t, device=self.sigmas.device, dtype=torch.long)
        if t_t.numel() and (int(t_t.min()) < 0 or int(t_t.max()) >= self.num_train_timesteps):
            raise InputError(f"timesteps out of range [0, {self.num_train_timesteps - 1}]")
        s = self.sigmas[t_t].to(y.dtype)
        if s.dim() == 0:
            return s
        if tuple(s.shape) == tuple(y.shape[:-1]):
            return s.unsqueeze(-1)  # per point: [..., 1]
        if y.dim() == 3 and tuple(s.shape) == (y.shape[0],):
            return s.view(-1, 1, 1)  # per sample: [B, 1, 1]
        raise InputError(
            f"timesteps of shape {tuple(s.shape)} do not fit samples of shape {tuple(y.shape)}: "
            "use [B] for [B, N, D] samples or the per-point shape y.shape[:-1]"
        )

    def q_sample(self, y: torch.Tensor, t: torch.Tensor | int, eps: torch.Tensor) -> torch.Tensor:
        """Eq. (local diffusion): ``y_t = y + sqrt(1 - abar_t) W eps``.

        Args:
            y: clean [N, 3 + C] or [B, N, 3 + C] (xyz, semantic logits).
            t: int, [B] per sample or ``y.shape[:-1]`` per point.
            eps: unit Gaussian noise, shape of ``y``.
        """
        if y.shape[-1] != self.dim or eps.shape != y.shape:
            raise InputError(
                f"q_sample expects y and eps of shape [..., {self.dim}], got {tuple(y.shape)} "
                f"and {tuple(eps.shape)}"
            )
        sigma = self.sigma_for(t, y)
        return y + sigma * (self.w_diag.to(y.dtype) * eps)  # [..., 3 + C]

    def onehot_to_logits(self, labels: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Config-driven :func:`onehot_to_logits`."""
        m = self.config.logit_map
        return onehot_to_logits(labels, self.config.num_classes, m.smoothing, m.center, dtype)

    def make_sampler(self, config: SamplerConfig | dict[str, Any]) -> Sampler:
        """A runtime sampler on this schedule."""
        return make_sampler(self.schedule, config)


@torch.no_grad()
def reference_sample(
    raw_denoise: Callable[[torch.Tensor, int], torch.Tensor],
    anchor: torch.Tensor,
    z: torch.Tensor,
    sampler: Sampler,
    w_diag: torch.Tensor | np.ndarray,
    noise_fn: Callable[[int, Any], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Reference reverse loop in torch through the SAME numpy sampler classes.

    Args:
        raw_denoise: ``raw_denoise(y_t, t) -> eps`` on absolute samples [..., 3 + C] (the torch
            model with its condition bound); returns the unit noise.
        anchor: residual origin [..., 3 + C] (upsampled partial scan with its logits).
        z: unit Gaussian start noise, shape of ``anchor``: ``y_T = anchor + sigma_max W z``.
        sampler: from :func:`diffssc_runtime.samplers.make_sampler` (reset here).
        w_diag: diagonal of W [3 + C].
        noise_fn: ``noise_fn(step_index, shape) -> tensor`` for stochastic samplers.

    Returns:
        ``y_0`` [..., 3 + C] (xyz, semantic logits; apply :func:`logits_to_probs`).
    """
    w = torch.as_tensor(np.asarray(w_diag) if isinstance(w_diag, np.ndarray) else w_diag)
    w = w.to(dtype=anchor.dtype, device=anchor.device)
    return residual_sample(raw_denoise, anchor, z, sampler, w, noise_fn)
