"""DiffSSC diffusion loss: local L2 + global noise regularisation, Eq. (regularization).

``L = L2 + lambda_p (L_p,mean + L_p,var) + lambda_s (L_s,mean + L_s,var + L_s,skew)``

Parametrisation (a documented reparametrisation of Eq. (local loss)): the denoiser predicts the
UNIT noise ``eps`` (as LiDiff does), not ``sqrt(1 - abar_t) W eps`` as Eq. (local loss) writes
inside the norm. Both carry the same information (the scale is a known function of t), but only
the unit noise has the statistics the global regularisers enforce (mean 0, std 1, skew 0): the
scaled noise has std ``sigma_t sigma_{p|s}``, so "std = 1" would be wrong for it. Hence
``L2 = mean((eps_theta - eps)^2)`` over all points and all 3 + C channels (mean, not sum, so the
loss scale does not depend on N or C). Eq. (local loss) as written is this loss with each
channel's error weighted by ``(sqrt(1 - abar_t) W)^2``.

Global statistics (per batch, global): ``eps_p`` = all point channels (first 3) of ALL points in
the batch pooled into one population; ``eps_s`` = all semantic channels (the remaining C) of all
points pooled likewise. Mean, population std (divide by n) and population skewness
``E[(e - mean)^3] / std^3`` of each pool.

Variable names -> paper notation (docs/paper.md, Eq. (regularization)):

=============  ===================================  ===========================================
code           paper                                meaning
=============  ===================================  ===========================================
``l2``         ``L_2``                              mean squared noise error
``p_mean``     ``L_p,mean = mean(eps_p)^2``         spatial mean regulariser
``p_var``      ``L_p,var = (std(eps_p) - 1)^2``     spatial std regulariser
``s_mean``     ``L_s,mean = mean(eps_s)^2``         semantic mean regulariser
``s_var``      ``L_s,var = (std(eps_s) - 1)^2``     semantic std regulariser
``s_skew``     ``L_s,skew = skew(eps_s)^2``         semantic skewness regulariser
``lambda_p``   ``lambda_p``                         5.0
``lambda_s``   ``lambda_s``                         4.0
=============  ===================================  ===========================================
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from diffssc_runtime.config_base import ConfigSection
from diffssc_runtime.errors import InputError

__all__ = ["LossConfig", "LossTerms", "moments", "diffusion_loss"]

_STD_FLOOR = 1e-12  # guards skew = m3 / std^3 for a constant prediction


@dataclass(frozen=True)
class LossConfig(ConfigSection):
    """Loss weights (Sec. Experiments). The W of Eq. (local diffusion) is the diffusion
    section's (``DiffusionConfig.sigma_p`` / ``sigma_s``); the unit-noise loss does not use it.

    Args:
        lambda_p: weight of the spatial regularisers (5.0).
        lambda_s: weight of the semantic regularisers (4.0).
    """

    lambda_p: float = 5.0
    lambda_s: float = 4.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or v < 0:
                raise InputError(f"LossConfig.{f.name} must be a float >= 0, got {v!r}")


@dataclass
class LossTerms:
    """Every term of Eq. (regularization) separately (0-d tensors), for logging."""

    l2: torch.Tensor
    p_mean: torch.Tensor
    p_var: torch.Tensor
    s_mean: torch.Tensor
    s_var: torch.Tensor
    s_skew: torch.Tensor
    total: torch.Tensor

    def to_floats(self) -> dict[str, float]:
        """Detached Python floats keyed by term name."""
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def moments(e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Population mean, std and skewness of all entries of ``e`` (one pooled sample)."""
    flat = e.reshape(-1)
    mean = flat.mean()
    centred = flat - mean
    var = (centred * centred).mean()
    std = torch.sqrt(var)
    skew = (centred**3).mean() / torch.clamp(std, min=_STD_FLOOR) ** 3
    return mean, std, skew


def _check(eps_pred: torch.Tensor, eps: torch.Tensor) -> None:
    if eps_pred.shape != eps.shape or eps_pred.dim() < 2 or eps_pred.shape[-1] < 4:
        raise InputError(
            f"loss expects predicted and true noise of one shape [..., 3 + C] with C >= 1, got "
            f"{tuple(eps_pred.shape)} and {tuple(eps.shape)}"
        )


def diffusion_loss(
    eps_pred: torch.Tensor, eps: torch.Tensor, config: LossConfig | None = None
) -> LossTerms:
    """Eq. (regularization) on predicted vs true unit noise.

    Args:
        eps_pred: predicted unit noise ``eps_theta`` [N, 3 + C] or [B, N, 3 + C] (valid points
            only; drop padding before calling).
        eps: the true unit noise used in Eq. (local diffusion), same shape.
        config: weights (paper defaults).
    """
    cfg = config if config is not None else LossConfig()
    _check(eps_pred, eps)
    diff = eps_pred - eps
    l2 = (diff * diff).mean()
    p_mu, p_std, _ = moments(eps_pred[..., :3])  # spatial pool  [.., 3]
    s_mu, s_std, s_sk = moments(eps_pred[..., 3:])  # semantic pool [.., C]
    p_mean, p_var = p_mu**2, (p_std - 1.0) ** 2
    s_mean, s_var, s_skew = s_mu**2, (s_std - 1.0) ** 2, s_sk**2
    total = l2 + cfg.lambda_p * (p_mean + p_var) + cfg.lambda_s * (s_mean + s_var + s_skew)
    return LossTerms(l2, p_mean, p_var, s_mean, s_var, s_skew, total)
