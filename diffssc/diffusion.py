"""Torch side of DiffSSC's local anisotropic diffusion (configs, forward process, reference sampler).

All schedule and sampler math comes from the numpy runtime (`diffssc_runtime.sampling.schedules`,
`diffssc_runtime.sampling.samplers`): the tensors here are built FROM :class:`NoiseSchedule` tables and
the reference sampler drives torch tensors through the SAME array-agnostic sampler classes.

Variable names -> paper notation (docs/paper.md):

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
from diffssc_runtime.sampling.loop import make_w_diag, residual_sample, seeded_noise
from diffssc_runtime.sampling.samplers import Sampler, SamplerConfig, make_sampler
from diffssc_runtime.sampling.schedules import NoiseSchedule, ScheduleConfig

__all__ = [
    "LogitMapConfig",
    "DiffusionConfig",
    "LocalAnisotropicDiffusion",
    "reference_sample",
    "seeded_reference_sample",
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


class LocalAnisotropicDiffusion:
    """The forward process of Eq. (local diffusion) as training configures it.

    ``y_t = y + sqrt(1 - abar_t) W eps`` with ``W = diag(sigma_p I_3, sigma_s I_C)``:
    ``schedule.add_noise(y, t, eps, w_diag)``; the reverse process runs the runtime samplers.
    """

    def __init__(self, config: DiffusionConfig | None = None) -> None:
        self.config: DiffusionConfig = config if config is not None else DiffusionConfig()
        self.schedule: NoiseSchedule = NoiseSchedule(self.config.schedule)
        self.num_timesteps: int = self.schedule.num_timesteps
        self.w_diag: np.ndarray = make_w_diag(self.config.num_classes, self.config.sigma_p, self.config.sigma_s)  # [3 + C]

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
        sampler: from :func:`diffssc_runtime.sampling.samplers.make_sampler` (reset here).
        w_diag: diagonal of W [3 + C].
        noise_fn: ``noise_fn(step_index, shape) -> tensor`` for stochastic samplers.

    Returns:
        ``y_0`` [..., 3 + C] (xyz, semantic logits; ``diffssc_runtime.logits.softmax`` gives probabilities).
    """
    w = torch.as_tensor(np.asarray(w_diag) if isinstance(w_diag, np.ndarray) else w_diag)
    w = w.to(dtype=anchor.dtype, device=anchor.device)
    return residual_sample(raw_denoise, anchor, z, sampler, w, noise_fn)


def seeded_reference_sample(
    raw_denoise: Callable[[torch.Tensor, int], torch.Tensor],
    anchor: np.ndarray,
    sampler: Sampler,
    w_diag: np.ndarray,
    seed: int,
) -> np.ndarray:
    """:func:`reference_sample` with a completion's noise (``samplers.seeded_noise(seed)``, the
    runtime's convention): ``y_0`` ``[N*, 3 + C]`` float64 from the anchor ``[N*, 3 + C]``."""
    start, step_noise = seeded_noise(seed)
    anchor64 = np.asarray(anchor, np.float64)  # [N*, 3 + C]
    z = torch.from_numpy(start(anchor64.shape))  # [N*, 3 + C] float64
    y0 = reference_sample(raw_denoise, torch.from_numpy(anchor64), z, sampler, w_diag,
                          lambda i, shape: torch.from_numpy(step_noise(i, shape)))
    return y0.numpy()
