"""Noise schedules (beta tables) for DiffSSC, in numpy only (never imports torch).

All schedule math lives here once; the torch side (`diffssc.diffusion`) builds its tensors from
these tables, so there is no second formula.

Index convention (diffusers): a timestep is an integer ``t`` in ``{0, ..., T-1}`` and every table
is indexed by it. Table index ``t`` is the paper's step ``t + 1``: ``betas[t]`` is the paper's
``beta_{t+1}`` and ``alphas_cumprod[t] = prod_{k=0..t} alphas[k]`` is the paper's
``abar_{t+1} = prod_{i=1..t+1} alpha_i`` (Eq. diffusion). There is no table entry for the clean
sample; samplers treat "one step past t = 0" as ``sigma = 0`` (diffusers' ``set_alpha_to_one``).

Variable names -> paper notation (docs/paper.md):

=====================  ===========================  ==========================================
code                   paper                        meaning
=====================  ===========================  ==========================================
``num_train_timesteps``  ``T``                      number of diffusion steps (1000)
``beta_start``         ``beta_0``                   3.5e-5
``beta_end``           ``beta_T``                   0.007
``betas[t]``           ``beta_{t+1}``               per-step noise intensity
``alphas[t]``          ``alpha_{t+1} = 1 - beta``   Eq. (diffusion)
``alphas_cumprod[t]``  ``abar_{t+1}``               Eq. (diffusion), Eq. (local diffusion)
``sigmas[t]``          ``sqrt(1 - abar_{t+1})``     noise std of Eq. (local diffusion) before W
=====================  ===========================  ==========================================

Schedules (``ScheduleConfig.name``):

- ``linear``: ``betas = linspace(beta_0, beta_T, T)`` (DDPM / diffusers ``linear``), so
  ``betas[0] = beta_0`` and ``betas[T-1] = beta_T`` exactly.
- ``cosine``: the paper's Eq. (cosine) EXACTLY AS WRITTEN,
  ``beta_t = beta_0 + 0.5 (1 + cos(pi t / T)) (beta_T - beta_0)`` evaluated at the paper's step
  ``t = index + 1`` (1..T). WARNING: this schedule DECREASES with t: ``betas[0] ~= beta_T`` (the
  largest noise increment first) and ``betas[T-1] = beta_0`` exactly (t = T gives cos(pi) = -1).
  This is the opposite of Nichol & Dhariwal's cosine (whose betas increase). We implement the
  paper's equation verbatim because the paper's results use it; ``abar`` is still strictly
  decreasing (all betas > 0), so it is a valid schedule, just front-loaded.
- ``sigmoid``: ``beta_0 + (beta_T - beta_0) * sigmoid(linspace(-6, 6, T))`` (diffusers' /
  GeoDiff's ``sigmoid`` choice; the paper cites Kingma et al. without giving a formula).
- ``cosine_nichol``: Nichol & Dhariwal's alpha-bar cosine (diffusers ``squaredcos_cap_v2``):
  ``abar(u) = cos^2((u + 0.008) / 1.008 * pi / 2)``, ``betas[t] = min(1 - abar((t+1)/T) /
  abar(t/T), 0.999)``. Increasing betas; it ignores ``beta_start`` / ``beta_end``.

Truncation (``ScheduleConfig.truncation = K``, 0 = off): keep only the first K timesteps of the
T-step table (betas, abar and sigmas of those steps are unchanged), so training draws
``t ~ U{0..K-1}`` and sampling starts from ``y_K = anchor + sigma_{K-1} W z`` instead of the
near-unit noise of step T (truncated diffusion, Zheng et al. 2022, "Truncated Diffusion
Probabilistic Models"). It fits DiffSSC's local diffusion because the residual origin (the
upsampled partial scan) is already a coarse sample: with the paper's front-loaded cosine,
sigma reaches 0.544 at K = 50 and 0.97 at step 500, so the full schedule spends most training
steps on noise far larger than the gaps it has to fill. Every sampler works unchanged on the
truncated table (it is just a schedule with K steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..config_base import ConfigSection, is_integer
from ..errors import InputError

__all__ = ["SCHEDULE_NAMES", "ScheduleConfig", "NoiseSchedule", "make_betas"]


def _linear(cfg: "ScheduleConfig") -> np.ndarray:
    return np.linspace(cfg.beta_start, cfg.beta_end, cfg.num_train_timesteps, dtype=np.float64)


def _cosine_paper(cfg: "ScheduleConfig") -> np.ndarray:
    """Eq. (cosine) as written, at the paper's step t = 1..T (decreasing in t)."""
    T = cfg.num_train_timesteps
    t = np.arange(1, T + 1, dtype=np.float64)  # paper step t for table index t - 1
    return cfg.beta_start + 0.5 * (1.0 + np.cos(np.pi * t / T)) * (cfg.beta_end - cfg.beta_start)


def _sigmoid(cfg: "ScheduleConfig") -> np.ndarray:
    u = np.linspace(-6.0, 6.0, cfg.num_train_timesteps, dtype=np.float64)
    return cfg.beta_start + (cfg.beta_end - cfg.beta_start) / (1.0 + np.exp(-u))


def _cosine_nichol(cfg: "ScheduleConfig") -> np.ndarray:
    T = cfg.num_train_timesteps

    def abar(u: np.ndarray) -> np.ndarray:
        return np.cos((u + 0.008) / 1.008 * np.pi / 2.0) ** 2

    i = np.arange(T, dtype=np.float64)
    return np.minimum(1.0 - abar((i + 1.0) / T) / abar(i / T), 0.999)


_BUILDERS: dict[str, Callable[["ScheduleConfig"], np.ndarray]] = {
    "linear": _linear,
    "cosine": _cosine_paper,
    "sigmoid": _sigmoid,
    "cosine_nichol": _cosine_nichol,
}
SCHEDULE_NAMES: tuple[str, ...] = tuple(_BUILDERS)


@dataclass(frozen=True)
class ScheduleConfig(ConfigSection):
    """Typed, JSON-serialisable schedule configuration (paper Sec. Experiments defaults).

    Args:
        name: one of ``linear``, ``cosine`` (the paper's Eq. (cosine), decreasing betas),
            ``sigmoid``, ``cosine_nichol``.
        num_train_timesteps: ``T`` (1000).
        beta_start: ``beta_0`` (3.5e-5).
        beta_end: ``beta_T`` (0.007).
        truncation: K > 0 keeps the first K of the T timesteps (see the module docstring);
            0 (default) keeps all T, the paper's setting.
    """

    name: str = "cosine"
    num_train_timesteps: int = 1000
    beta_start: float = 3.5e-5
    beta_end: float = 0.007
    truncation: int = 0

    @property
    def num_timesteps(self) -> int:
        """Timesteps in the table: ``truncation`` if set, else ``num_train_timesteps``."""
        return int(self.truncation) if self.truncation else int(self.num_train_timesteps)

    def __post_init__(self) -> None:
        if self.name not in _BUILDERS:
            raise InputError(
                f"unknown noise schedule {self.name!r}; choose one of {', '.join(SCHEDULE_NAMES)}"
            )
        if not is_integer(self.num_train_timesteps) or self.num_train_timesteps < 1:
            raise InputError(
                f"num_train_timesteps must be an integer >= 1, got {self.num_train_timesteps!r}"
            )
        for key in ("beta_start", "beta_end"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and 0.0 < float(value) < 1.0):
                raise InputError(f"{key} must be a float in (0, 1), got {value!r}")
        if not is_integer(self.truncation) or not 0 <= self.truncation <= self.num_train_timesteps:
            raise InputError(
                f"schedule truncation must be an integer in [0, num_train_timesteps = "
                f"{self.num_train_timesteps}] (0 = no truncation), got {self.truncation!r}"
            )


def make_betas(config: ScheduleConfig) -> np.ndarray:
    """``betas[t]`` for t = 0..K-1 (float64, shape [K], K = ``config.num_timesteps``) of the
    named T-step schedule, truncated to its first K steps when ``truncation`` is set."""
    return _BUILDERS[config.name](config).astype(np.float64)[: config.num_timesteps]


class NoiseSchedule:
    """Beta / alpha / abar / sigma tables of one schedule, built once in ``__init__``.

    ``num_timesteps`` is the table length K (= T unless the config truncates; the config's
    ``num_train_timesteps`` is T).

    Attributes (all float64 numpy arrays of shape [K], read-only):
        betas: ``beta_{t+1}``; alphas: ``1 - beta``; alphas_cumprod: ``abar_{t+1}``;
        sigmas: ``sqrt(1 - abar_{t+1})``, the std of the local noise of Eq. (local diffusion)
        before the anisotropic scale W.
    """

    def __init__(self, config: ScheduleConfig | None = None) -> None:
        self.config: ScheduleConfig = config if config is not None else ScheduleConfig()
        self.num_timesteps: int = self.config.num_timesteps
        betas = make_betas(self.config)  # [T]
        alphas = 1.0 - betas  # [T]
        alphas_cumprod = np.cumprod(alphas)  # [T]
        sigmas = np.sqrt(1.0 - alphas_cumprod)  # [T]
        for arr in (betas, alphas, alphas_cumprod, sigmas):
            arr.flags.writeable = False
        self.betas: np.ndarray = betas
        self.alphas: np.ndarray = alphas
        self.alphas_cumprod: np.ndarray = alphas_cumprod
        self.sigmas: np.ndarray = sigmas

    def sigma(self, t: int) -> float:
        """``sqrt(1 - abar_t)`` at integer timestep ``t`` in ``[0, T-1]`` as a Python float."""
        t = int(t)
        if not 0 <= t < self.num_timesteps:
            raise InputError(f"timestep {t} out of range [0, {self.num_timesteps - 1}]")
        return float(self.sigmas[t])

    def add_noise(self, y: Any, t: Any, eps: Any, w_diag: Any) -> Any:
        """Eq. (local diffusion): ``y_t = y + sqrt(1 - abar_t) W eps`` (diffusers' ``add_noise``).

        The one forward-noise function: training examples, verify and the benchmarks call it.

        Args:
            y: clean samples [..., 3 + C] (xyz, semantic logits), numpy or torch.
            t: an integer timestep, or a numpy int array of per-point timesteps of shape
                ``y.shape[:-1]`` (numpy ``y`` only).
            eps: unit Gaussian noise, shape of ``y``.
            w_diag: diagonal of W, [3 + C], same array type as ``y``.
        """
        if np.ndim(t) == 0:
            sigma: Any = self.sigma(int(t))
        else:
            t_arr = np.asarray(t, dtype=np.int64)
            if t_arr.min() < 0 or t_arr.max() >= self.num_timesteps:
                raise InputError(f"timesteps out of range [0, {self.num_timesteps - 1}]")
            sigma = self.sigmas[t_arr][..., None]  # [..., 1]
        return y + sigma * (w_diag * eps)  # [..., 3 + C]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "NoiseSchedule":
        """Build from :meth:`ScheduleConfig.to_dict` output."""
        return cls(ScheduleConfig.from_dict(data))

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain-JSON dict."""
        return self.config.to_dict()

    def __repr__(self) -> str:
        c = self.config
        return (
            f"NoiseSchedule(name={c.name!r}, T={c.num_train_timesteps}, K={c.num_timesteps}, "
            f"beta_start={c.beta_start}, beta_end={c.beta_end}, "
            f"sigma_max={math.sqrt(1.0 - float(self.alphas_cumprod[-1])):.4f})"
        )
