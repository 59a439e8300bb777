"""LiDiff's sampler in numpy: variance-preserving multistep DPM-Solver++ (order 1 or 2, ODE or
SDE) with the semantics of diffusers' ``DPMSolverMultistepScheduler`` as LiDiff and ScoreLiDAR
configure it (``beta_schedule="linear"``, ``algorithm_type="sde-dpmsolver++"``,
``solver_order=2``, every other argument at its default: ``timestep_spacing="linspace"``,
``final_sigmas_type="zero"``, epsilon prediction). A test holds it equal to diffusers.

Not the toolkit's own samplers (``diffssc_runtime.sampling.samplers``), which invert DiffSSC's local
variance-exploding process. LiDiff trains on ``x_t = x_0 + sqrt(1 - abar_t) eps`` but samples by
applying these VP steps to the offset ``x_t - x_init`` from the repeated partial scan
(docs/lidiff.md); the imported weights are run exactly that way.

Math (DPM-Solver++, Lu et al. 2022, data prediction): with ``alpha_t = sqrt(abar_t)``,
``sigma_t = sqrt(1 - abar_t)``, ``lambda_t = log(alpha_t / sigma_t)``, ``h = lambda_t - lambda_s``
and ``x0 = (x - sigma_s eps) / alpha_s``, the first-order SDE step is
``x_t = sigma_t / sigma_s e^-h x + alpha_t (1 - e^-2h) x0 + sigma_t sqrt(1 - e^-2h) z`` and the
second order adds ``0.5 alpha_t (1 - e^-2h) D1`` with ``D1 = (x0_s - x0_prev) h / h_prev``; the ODE
variant is ``sigma_t / sigma_s x - alpha_t (e^-h - 1) (x0 + 0.5 D1)``. The tables are computed in
float32 as diffusers does (``linspace`` betas, cumulative product), the steps in float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config_base import is_integer
from ..errors import InputError

__all__ = ["VPSolverConfig", "VPDPMSolver", "linspace_timesteps"]

ALGORITHMS = ("sde-dpmsolver++", "dpmsolver++")


def linspace_timesteps(num_train_timesteps: int, steps: int) -> np.ndarray:
    """diffusers' DPM-Solver ``linspace`` spacing: ``round(linspace(0, T - 1, S + 1))``
    reversed, without the final 0 (S = 50 of T = 1000: 999, 979, ..., 20)."""
    if not is_integer(steps) or not 1 <= steps <= num_train_timesteps:
        raise InputError(f"steps must be an integer in [1, T = {num_train_timesteps}], got {steps!r}")
    ts = np.linspace(0, num_train_timesteps - 1, steps + 1).round()[::-1][:-1]
    return ts.astype(np.int64)


@dataclass(frozen=True)
class VPSolverConfig:
    """The schedule and solver of an imported LiDiff-family model (its checkpoint's ``diff``
    hyper-parameters).

    Args:
        num_train_timesteps: T (``diff.t_steps``).
        beta_start, beta_end: the linear betas' ends (``diff.beta_start`` / ``beta_end``).
        steps: S, the solver steps (``diff.s_steps``; 8 for ScoreLiDAR's student).
        algorithm: ``sde-dpmsolver++`` (LiDiff) or ``dpmsolver++`` (ODE).
        solver_order: 1 or 2.
    """

    num_train_timesteps: int = 1000
    beta_start: float = 3.5e-5
    beta_end: float = 0.007
    steps: int = 50
    algorithm: str = "sde-dpmsolver++"
    solver_order: int = 2

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise InputError(f"unknown DPM-Solver algorithm {self.algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
        if self.solver_order not in (1, 2):
            raise InputError(f"solver_order must be 1 or 2, got {self.solver_order!r}")
        if not 0.0 < float(self.beta_start) <= float(self.beta_end) < 1.0:
            raise InputError(f"need 0 < beta_start <= beta_end < 1, got {self.beta_start}, {self.beta_end}")
        linspace_timesteps(int(self.num_train_timesteps), self.steps)

    @property
    def stochastic(self) -> bool:
        return self.algorithm.startswith("sde")

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class VPDPMSolver:
    """One sampling run: ``timesteps``, then ``step(eps, x, noise)`` once per timestep in order.

    Attributes:
        config: the schedule and solver.
        timesteps: ``[S]`` int64, decreasing.
        sigmas: ``[S + 1]`` VE sigmas ``sqrt((1 - abar) / abar)`` at the timesteps, then 0.
    """

    config: VPSolverConfig
    timesteps: np.ndarray = field(init=False)
    sigmas: np.ndarray = field(init=False)
    _index: int = field(init=False, default=0)
    _previous_x0: np.ndarray | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        cfg = self.config
        betas = np.linspace(cfg.beta_start, cfg.beta_end, cfg.num_train_timesteps, dtype=np.float32)  # [T]
        abar = np.cumprod(np.float32(1.0) - betas, dtype=np.float32)  # [T]
        self.timesteps = linspace_timesteps(cfg.num_train_timesteps, cfg.steps)
        sig = ((1 - abar) / abar) ** 0.5  # [T] float32
        self.sigmas = np.append(sig[self.timesteps], 0.0).astype(np.float32).astype(np.float64)  # [S + 1]

    @staticmethod
    def _alpha_sigma(sigma: float) -> tuple[float, float, float]:
        alpha = 1.0 / np.sqrt(sigma * sigma + 1.0)
        s = sigma * alpha
        lam = np.log(alpha) - np.log(s) if s > 0 else np.inf
        return alpha, s, lam

    def needs_noise(self) -> bool:
        """Whether the next ``step`` draws noise (SDE steps before the final one)."""
        return self.config.stochastic and self._index < len(self.timesteps) - 1

    def step(self, eps: np.ndarray, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """The sample at the next timestep from ``x`` at the current one and the net's ``eps``;
        ``noise`` (standard normal, ``x``'s shape) is required where :meth:`needs_noise`."""
        i = self._index
        if i >= len(self.timesteps):
            raise InputError(f"all {len(self.timesteps)} solver steps are done")
        if self.needs_noise() and (noise is None or np.shape(noise) != np.shape(x)):
            raise InputError(f"the SDE step {i} needs noise of shape {np.shape(x)}")
        a_s, s_s, lam_s = self._alpha_sigma(float(self.sigmas[i]))
        a_t, s_t, lam_t = self._alpha_sigma(float(self.sigmas[i + 1]))
        x = np.asarray(x, dtype=np.float64)
        x0 = (x - s_s * np.asarray(eps, dtype=np.float64)) / a_s  # data prediction
        h = lam_t - lam_s
        first = self.config.solver_order == 1 or self._previous_x0 is None or i == len(self.timesteps) - 1
        d1 = 0.0
        if not first:
            _, _, lam_prev = self._alpha_sigma(float(self.sigmas[i - 1]))
            d1 = (x0 - self._previous_x0) * (h / (lam_s - lam_prev))
        e_h = np.exp(-h)
        if self.config.stochastic:
            out = (s_t / s_s * e_h) * x + a_t * (1 - e_h * e_h) * (x0 + 0.5 * d1)
            if s_t > 0:
                out = out + s_t * np.sqrt(1.0 - e_h * e_h) * np.asarray(noise, dtype=np.float64)
        else:
            out = (s_t / s_s) * x - a_t * (e_h - 1.0) * (x0 + 0.5 * d1)
        self._previous_x0 = x0
        self._index = i + 1
        return out
