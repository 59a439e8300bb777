"""Reverse-diffusion samplers for DiffSSC's local anisotropic process, in numpy only.

The samplers work in WHITENED RESIDUAL coordinates. The paper's forward process,
Eq. (local diffusion), ``y_t = y + sqrt(1 - abar_t) W eps``, never shrinks ``y``; with an anchor
``a`` (the upsampled partial scan; LiDiff steps on ``x_t - x_init``) and the change of variables
``x = W^{-1} (y - a)`` it becomes the variance-exploding (VE) process

    x_t = x_0 + sigma_t eps,   sigma_t = sqrt(1 - abar_t),   eps ~ N(0, I),

with identity covariance. Samplers therefore know nothing about ``W`` or anchors; the
:class:`ResidualAdapter` owns that map. Every sampler is derived from the marginals
``q(x_t | x_0) = N(x_0, sigma_t^2 I)``; see docs/sampler_derivation.md (which also explains why
the paper's VP reverse step, Eq. (denoising), does not apply to this process as is).

Variable names -> notation (docs/sampler_derivation.md, docs/paper.md):

=======================  ===================  ===============================================
code                     notation             meaning
=======================  ===================  ===============================================
``x``                    ``x_t``              whitened residual sample at timestep t
``eps``                  ``eps_theta``        predicted unit noise (denoiser output)
``x0_hat``               ``x0_hat``           ``x_t - sigma_t eps_theta`` (data prediction)
``sigma_t``/``sigma_s``  ``sigma_t, sigma_s`` noise std at the current / next (s < t) step
``lam``                  ``lambda``           ``-log sigma`` (DPM-Solver++ half log-SNR, alpha=1)
``eta``                  ``eta``              DDIM stochasticity (0: ODE, 1: DDPM posterior)
``w_diag``               ``W``                ``diag(sigma_p I_3, sigma_s I_C)``, Eq. (local diffusion)
``anchor``               ``x_init``           upsampled partial scan (LiDiff)
=======================  ===================  ===============================================

ARRAY-AGNOSTIC: every ``step`` computes its scalar coefficients in numpy float64 from the
schedule, converts them to Python floats and combines the arrays only with ``+``, ``-`` and
``*`` by those floats, so the same code drives numpy arrays and torch tensors. No ``np.*`` call
ever touches a sample. Samples are never clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Generic, Sequence, TypeVar

import numpy as np

from ..config_base import ConfigSection, is_integer
from ..errors import InputError
from .schedules import NoiseSchedule
from .timesteps import TIMESTEP_SPACINGS, check_steps, make_timesteps

__all__ = [
    "SAMPLER_NAMES", "DPM_ALGORITHMS", "SamplerConfig", "StepOutput", "Sampler", "DDPMSampler", "DDIMSampler",
    "DPMSolverPPSampler", "make_sampler",
]

DPM_ALGORITHMS: tuple[str, ...] = ("dpmsolver++", "sde-dpmsolver++")

A = TypeVar("A")  # a sample array type: numpy.ndarray or torch.Tensor (+, -, * by floats)


@dataclass(frozen=True)
class SamplerConfig(ConfigSection):
    """Deploy-time sampler choice, serialisable to/from a plain dict (STYLE #3).

    Args:
        name: ``ddpm`` (ancestral, Eq. (denoising) re-derived for the VE process), ``ddim``
            or ``dpmsolver++`` (multistep DPM-Solver++).
        steps: number of reverse steps S, 1 <= S <= T (checked against the schedule's T).
        eta: DDIM stochasticity (``ddim`` only); 0 = deterministic, 1 = DDPM posterior.
        timestep_spacing: ``leading`` | ``trailing`` | ``linspace`` (diffusers semantics).
            Default ``trailing``: it always starts at t = T-1, for any S (``leading`` and
            ``linspace`` with S = 1 pick t = 0, a useless single step).
        steps_offset: added to ``leading`` timesteps (diffusers ``steps_offset``).
        algorithm: ``dpmsolver++`` (ODE) or ``sde-dpmsolver++`` (stochastic, what LiDiff uses);
            ``dpmsolver++`` only.
        solver_order: 1 or 2 (``dpmsolver++`` only; 2 = "2M").
    """

    name: str = "ddim"
    steps: int = 50
    eta: float = 0.0
    timestep_spacing: str = "trailing"
    steps_offset: int = 0
    algorithm: str = "dpmsolver++"
    solver_order: int = 2

    def override(self, name: str | None = None, steps: int | None = None) -> "SamplerConfig":
        """This config with the deploy-time choices that are given (``--sampler``, ``--steps``),
        checked like any other."""
        changes: dict[str, Any] = {"name": name, "steps": None if steps is None else int(steps)}
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def __post_init__(self) -> None:
        if self.name not in SAMPLER_NAMES:
            raise InputError(
                f"unknown sampler {self.name!r}; choose one of {', '.join(SAMPLER_NAMES)}"
            )
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise InputError(
                f"unknown timestep_spacing {self.timestep_spacing!r}; choose one of "
                f"{', '.join(TIMESTEP_SPACINGS)}"
            )
        if self.algorithm not in DPM_ALGORITHMS:
            raise InputError(
                f"unknown DPM-Solver algorithm {self.algorithm!r}; choose one of "
                f"{', '.join(DPM_ALGORITHMS)}"
            )
        check_steps(self.steps, None)
        if not (isinstance(self.eta, (int, float)) and 0.0 <= float(self.eta) <= 1.0):
            raise InputError(f"eta must be a float in [0, 1], got {self.eta!r}")
        if self.solver_order not in (1, 2):
            raise InputError(f"solver_order must be 1 or 2, got {self.solver_order!r}")
        if not is_integer(self.steps_offset) or self.steps_offset < 0:
            raise InputError(f"steps_offset must be an integer >= 0, got {self.steps_offset!r}")


@dataclass
class StepOutput(Generic[A]):
    """Result of one reverse step (diffusers naming).

    Attributes:
        prev_sample: ``x_s`` at the next (smaller) timestep, or at sigma = 0 after the last step.
        pred_original_sample: ``x0_hat = x_t - sigma_t eps_theta``.
    """

    prev_sample: A
    pred_original_sample: A


def _lincomb(terms: Sequence[tuple[float, Any]]) -> Any:
    """``sum(c * a)`` over terms with c != 0, using only ``*`` by Python floats and ``+``."""
    out: Any = None
    for coef, arr in terms:
        if coef == 0.0:
            continue
        term = float(coef) * arr
        out = term if out is None else out + term
    if out is None:  # pragma: no cover - every step has a nonzero data coefficient
        raise RuntimeError("all step coefficients are zero")
    return out


class Sampler:
    """Base class: config + math (STYLE #2), tables from a :class:`NoiseSchedule`.

    ``set_timesteps(S)`` chooses the descending timesteps; ``step(eps, t, x, noise)`` maps
    ``x_t`` to ``x_s`` (s = next timestep, or sigma = 0 after the last one).
    """

    def __init__(self, schedule: NoiseSchedule, config: SamplerConfig) -> None:
        self.schedule: NoiseSchedule = schedule
        self.config: SamplerConfig = config
        self.timesteps: np.ndarray = np.zeros(0, dtype=np.int64)
        self._index: dict[int, int] = {}
        self.set_timesteps(config.steps)

    # -- timesteps ----------------------------------------------------------------------------
    def set_timesteps(self, steps: int) -> None:
        """Choose ``steps`` descending timesteps (spacing from the config) and reset state."""
        ts = make_timesteps(
            self.schedule.num_timesteps,
            steps,
            self.config.timestep_spacing,
            self.config.steps_offset,
        )
        if int(steps) != self.config.steps:  # keep the serialised config truthful
            self.config = replace(self.config, steps=int(steps))
        self.timesteps = ts  # [S] int64, descending
        # sigma per step, plus a terminal 0 (the clean sample): [S + 1]
        self.step_sigmas: np.ndarray = np.append(self.schedule.sigmas[ts], 0.0)
        self._index = {int(t): i for i, t in enumerate(ts)}
        self.reset()

    @property
    def num_steps(self) -> int:
        """S, the number of reverse steps."""
        return int(self.timesteps.size)

    @property
    def init_noise_sigma(self) -> float:
        """``sigma`` of the first timestep: ``x_T = init_noise_sigma * z`` (:func:`initial_sample`)."""
        return float(self.step_sigmas[0])

    def reset(self) -> None:
        """Forget multistep state (call before a new sampling loop)."""

    def step_index(self, t: Any) -> int:
        """Position of timestep ``t`` (int, numpy or 0-d torch integer) in :attr:`timesteps`."""
        key = int(t)
        if key not in self._index:
            raise InputError(
                f"timestep {key} is not one of this sampler's timesteps "
                f"{self.timesteps.tolist()[:6]}...; call set_timesteps() and iterate .timesteps"
            )
        return self._index[key]

    def _sigmas(self, t: Any) -> tuple[int, float, float]:
        i = self.step_index(t)
        return i, float(self.step_sigmas[i]), float(self.step_sigmas[i + 1])

    def needs_noise(self, t: Any) -> bool:
        """Whether ``step`` at timestep ``t`` consumes a noise array."""
        raise NotImplementedError

    def step(self, eps: A, t: Any, x: A, noise: A | None = None) -> StepOutput[A]:
        """One reverse step from ``x_t`` given the predicted unit noise ``eps``."""
        raise NotImplementedError

    @staticmethod
    def _check_noise(noise: Any, x: Any, name: str) -> None:
        if noise is None:
            raise InputError(
                f"{name} step needs a noise array of the sample's shape {tuple(x.shape)}; pass "
                "noise=... (sample_loop gets it from noise_fn)"
            )
        if tuple(noise.shape) != tuple(x.shape):
            raise InputError(
                f"noise shape {tuple(noise.shape)} does not match sample shape {tuple(x.shape)}"
            )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r}, schedule={self.schedule!r})"


def _ancestral_coefficients(sigma_t: float, sigma_s: float, eta: float) -> tuple[float, float]:
    """DDIM(eta) in VE form: ``x_s = x0_hat + d * eps + c * z``; returns (d, c).

    ``c^2 = eta^2 * sigma_s^2 (sigma_t^2 - sigma_s^2) / sigma_t^2`` (eta times the DDPM
    posterior std) and ``d = sqrt(sigma_s^2 - c^2)``. eta = 1 gives the DDPM posterior
    ``N(x_0 + (sigma_s^2 / sigma_t^2)(x_t - x_0), sigma_s^2 (sigma_t^2 - sigma_s^2)/sigma_t^2)``.
    """
    var_post = sigma_s**2 * (sigma_t**2 - sigma_s**2) / sigma_t**2
    c2 = (eta**2) * max(var_post, 0.0)
    return math.sqrt(max(sigma_s**2 - c2, 0.0)), math.sqrt(c2)


class DDIMSampler(Sampler):
    """DDIM with stochasticity ``eta`` for the VE process (docs/sampler_derivation.md, Sec. 3).

    ``x_s = x0_hat + sqrt(sigma_s^2 - c^2) eps + c z``,
    ``c = eta sigma_s sqrt(sigma_t^2 - sigma_s^2) / sigma_t``.
    """

    _eta_override: float | None = None

    @property
    def eta(self) -> float:
        return float(self.config.eta) if self._eta_override is None else self._eta_override

    def needs_noise(self, t: Any) -> bool:
        _, sigma_t, sigma_s = self._sigmas(t)
        return _ancestral_coefficients(sigma_t, sigma_s, self.eta)[1] > 0.0

    def step(self, eps: A, t: Any, x: A, noise: A | None = None) -> StepOutput[A]:
        _, sigma_t, sigma_s = self._sigmas(t)
        x0_hat = x - sigma_t * eps  # [..., D]  data prediction
        d, c = _ancestral_coefficients(sigma_t, sigma_s, self.eta)
        terms: list[tuple[float, Any]] = [(1.0, x0_hat), (d, eps)]
        if c > 0.0:
            self._check_noise(noise, x, self.config.name)
            terms.append((c, noise))
        return StepOutput(prev_sample=_lincomb(terms), pred_original_sample=x0_hat)


class DDPMSampler(DDIMSampler):
    """Ancestral DDPM = the exact posterior ``q(x_s | x_t, x0_hat)`` (eta = 1).

    This is Eq. (denoising) re-derived for the VE local process (docs Sec. 2). S = T is the full
    chain; S < T samples the posterior between the chosen (respaced) timesteps.
    """

    _eta_override = 1.0


class DPMSolverPPSampler(Sampler):
    """Multistep DPM-Solver++ (data prediction) for the VE process, alpha = 1,
    ``lambda = -log sigma`` (docs Sec. 4). Order 2 ("2M", midpoint form as diffusers' default);
    the first step is first order, and the final step to sigma = 0 is always first order
    (diffusers' ``lower_order_final`` / ``final_sigmas_type="zero"``), i.e. returns ``x0_hat``.

    ``algorithm="sde-dpmsolver++"`` is the stochastic variant (LiDiff's choice); its first-order
    step equals the DDPM posterior.
    """

    def reset(self) -> None:
        self._prev: tuple[int, Any] | None = None  # (step index, x0_hat) of the previous step

    @property
    def _sde(self) -> bool:
        return self.config.algorithm == "sde-dpmsolver++"

    def needs_noise(self, t: Any) -> bool:
        _, _, sigma_s = self._sigmas(t)
        return self._sde and sigma_s > 0.0

    def step(self, eps: A, t: Any, x: A, noise: A | None = None) -> StepOutput[A]:
        i, sigma_t, sigma_s = self._sigmas(t)
        x0_hat = x - sigma_t * eps  # [..., D]  data prediction D0
        prev = self._prev
        self._prev = (i, x0_hat)
        if sigma_s == 0.0:  # final step to the clean sample: first order -> x0_hat
            return StepOutput(prev_sample=1.0 * x0_hat, pred_original_sample=x0_hat)
        ratio = sigma_s / sigma_t  # e^{-h}, h = lambda_s - lambda_t = log(sigma_t / sigma_s)
        if self._sde:
            c_x = ratio * ratio  # sigma_s / sigma_t * e^{-h}
            b = 1.0 - ratio * ratio  # 1 - e^{-2h}
            c_z = sigma_s * math.sqrt(b)
        else:
            c_x = ratio
            b = 1.0 - ratio  # 1 - e^{-h}
            c_z = 0.0
        second = self.config.solver_order == 2 and prev is not None and prev[0] == i - 1
        if second:
            assert prev is not None
            sigma_prev = float(self.step_sigmas[i - 1])
            h = math.log(sigma_t / sigma_s)
            h_0 = math.log(sigma_prev / sigma_t)
            r0 = h_0 / h
            # D1 = (D0 - x0_prev) / r0; x_s = c_x x + b D0 + 0.5 b D1
            c_0 = b * (1.0 + 0.5 / r0)
            c_prev = -b * 0.5 / r0
            terms: list[tuple[float, Any]] = [(c_x, x), (c_0, x0_hat), (c_prev, prev[1])]
        else:
            terms = [(c_x, x), (b, x0_hat)]
        if c_z > 0.0:
            self._check_noise(noise, x, self.config.algorithm)
            terms.append((c_z, noise))
        return StepOutput(prev_sample=_lincomb(terms), pred_original_sample=x0_hat)


_SAMPLERS: dict[str, type[Sampler]] = {
    "ddpm": DDPMSampler,
    "ddim": DDIMSampler,
    "dpmsolver++": DPMSolverPPSampler,
}

SAMPLER_NAMES: tuple[str, ...] = tuple(_SAMPLERS)
"""The deploy-time samplers by name (``--sampler``), the one list every command uses."""


def make_sampler(schedule: NoiseSchedule, config: SamplerConfig | dict[str, Any]) -> Sampler:
    """Build the sampler named by ``config`` (a :class:`SamplerConfig` or its dict).

    Raises :class:`InputError` for unknown names / spacings or steps outside [1, T].
    """
    if isinstance(config, dict):
        config = SamplerConfig.from_dict(config)
    check_steps(config.steps, schedule.num_timesteps)
    return _SAMPLERS[config.name](schedule, config)
