"""Step distillation targets in whitened residual coordinates (numpy only, array-agnostic).

A few-step student learns to land, in one of its steps, where the teacher's deterministic
sampler lands after ``k`` of its own (``k = 2``: progressive distillation, Salimans & Ho 2022).
Everything happens in the whitened residual coordinates ``x = W^{-1} (y - a)`` of
:mod:`diffssc_runtime.sampling.samplers`, where Eq. (local diffusion) is the VE process
``x_t = x_0 + sigma_t eps``; docs/sampler_derivation.md, Sec. 7 derives the targets.

The student runs DDIM (eta = 0) on a sub-grid of the teacher's timesteps. One student step from
``t`` to the next student timestep ``s`` (``sigma_s = 0`` after the last) is

    x_s = x_t - (sigma_t - sigma_s) eps_student,

so the unit noise that makes it land on the teacher's state ``x_s^T`` is

    eps_target = (x_t - x_s^T) / (sigma_t - sigma_s)                     (Sec. 7, Eq. D1)

per point and channel. A student that outputs ``eps_target`` reproduces the teacher's chain at
every student timestep exactly (the one-step oracle; ``tests/test_distillation.py``).

Samples are combined only with ``+``, ``-`` and ``*`` by Python floats, so the same functions
drive numpy arrays (tests) and torch tensors (``diffssc.distill``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, TypeVar

import numpy as np

from ..errors import InputError
from .samplers import Sampler
from .timesteps import make_timesteps

__all__ = ["StudentGrid", "student_grid", "teacher_states", "eps_target", "student_step", "student_targets",
           "STEP_WEIGHTS", "CHANNEL_WEIGHTS", "step_weights", "channel_weights", "off_distillation"]

#: How the distillation loss weighs the student's steps (:func:`step_weights`).
STEP_WEIGHTS = ("noise", "landing")
#: How it weighs the point and semantic channels (:func:`channel_weights`).
CHANNEL_WEIGHTS = ("uniform", "balanced")

A = TypeVar("A")  # numpy.ndarray or torch.Tensor


@dataclass(frozen=True)
class StudentGrid:
    """The student's timesteps on the teacher's grid.

    Attributes:
        timesteps: the student's descending timesteps ``[S]`` (each one of the teacher's).
        sigmas: ``sigma`` of each student timestep plus a terminal 0: ``[S + 1]``.
        teacher_index: position of each student timestep in the teacher's list, plus the
            teacher's step count for the terminal state: ``[S + 1]``.
    """

    timesteps: np.ndarray
    sigmas: np.ndarray
    teacher_index: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.timesteps.size)

    def to_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "timesteps": self.timesteps.tolist()}


def _check_deterministic(teacher: Sampler) -> None:
    cfg = teacher.config
    stochastic = (cfg.name == "ddpm" or (cfg.name == "ddim" and float(cfg.eta) > 0.0)
                  or (cfg.name == "dpmsolver++" and cfg.algorithm != "dpmsolver++"))
    if stochastic:
        raise InputError(f"distillation needs a deterministic teacher sampler (ddim with eta 0 or the "
                         f"dpmsolver++ ODE), got {cfg.name} ({cfg.to_dict()}); set distill.teacher_sampler")


def student_grid(teacher: Sampler, student_steps: int) -> StudentGrid:
    """Every ``k``-th timestep of the teacher's (``k = teacher steps / student steps``).

    The student's own sampler (DDIM, same spacing, ``student_steps``) must produce exactly these
    timesteps, so the distilled student runs with a plain ``--steps S``; refused otherwise, with
    the step counts that nest named.
    """
    n = teacher.num_steps
    s = int(student_steps)
    if s < 1 or n % s:
        raise InputError(f"student steps {s} must divide the teacher's {n} steps "
                         f"(divisors: {[d for d in range(1, n + 1) if n % d == 0]})")
    k = n // s
    idx = np.arange(0, n + 1, k, dtype=np.int64)  # [S + 1]
    ts = teacher.timesteps[idx[:-1]]  # [S]
    cfg = teacher.config
    own = make_timesteps(teacher.schedule.num_timesteps, s, cfg.timestep_spacing, cfg.steps_offset)
    if not np.array_equal(own, ts):
        raise InputError(f"a {s}-step {cfg.timestep_spacing} sampler picks timesteps {own.tolist()}, not the "
                         f"teacher's every-{k}th {ts.tolist()}; choose a step count whose grid nests in the "
                         f"teacher's (with trailing spacing: T / steps an integer multiple apart)")
    return StudentGrid(timesteps=ts, sigmas=teacher.step_sigmas[idx].astype(np.float64), teacher_index=idx)


def teacher_states(denoise: Callable[[A, int], A], x_T: A, teacher: Sampler, grid: StudentGrid) -> list[A]:
    """The teacher's chain from ``x_T`` (whitened), kept at the student's timesteps and at the end.

    Args:
        denoise: ``denoise(x_t, t) -> eps`` in whitened coordinates (guided if the teacher is).
        x_T: the start ``sigma_{t_0} z``, as a completion starts (``samplers.initial_sample``).
        teacher: a deterministic sampler (reset here).
        grid: from :func:`student_grid`.

    Returns:
        ``S + 1`` states: ``x`` at every student timestep, then the teacher's ``x_0``.
    """
    _check_deterministic(teacher)
    teacher.reset()
    keep = {int(i) for i in grid.teacher_index.tolist()}
    states: list[A] = []
    x = x_T
    for i, t in enumerate(teacher.timesteps.tolist()):
        if i in keep:
            states.append(x)
        x = teacher.step(denoise(x, int(t)), int(t), x).prev_sample
    states.append(x)
    return states


def eps_target(x_t: A, x_next: A, sigma_t: float, sigma_next: float) -> A:
    """Eq. (D1): the unit noise that takes one DDIM step from ``x_t`` (at ``sigma_t``) to
    ``x_next`` (at ``sigma_next < sigma_t``; 0 after the last step)."""
    gap = float(sigma_t) - float(sigma_next)
    if not gap > 0.0:
        raise InputError(f"a student step needs sigma_t > sigma_next, got {sigma_t} and {sigma_next}")
    return (1.0 / gap) * (x_t - x_next)  # type: ignore[operator]


def student_step(eps: A, x_t: A, sigma_t: float, sigma_next: float) -> A:
    """One student DDIM (eta = 0) step, ``x_s = x_t - (sigma_t - sigma_s) eps`` (the map Eq. D1 inverts)."""
    return x_t - (float(sigma_t) - float(sigma_next)) * eps  # type: ignore[operator]


def student_targets(states: list[A], grid: StudentGrid) -> list[tuple[int, A, A]]:
    """``(t, x_t, eps_target)`` of every student step along one teacher chain
    (:func:`teacher_states`): the student's training examples."""
    if len(states) != grid.steps + 1:
        raise InputError(f"need {grid.steps + 1} teacher states, got {len(states)}")
    return [(int(grid.timesteps[i]), states[i], eps_target(states[i], states[i + 1], grid.sigmas[i], grid.sigmas[i + 1]))
            for i in range(grid.steps)]


def step_weights(grid: StudentGrid, mode: str) -> np.ndarray:
    """The loss weight of each student step, ``[S]``, mean 1 (docs/sampler_derivation.md Sec. 7).

    - ``noise``: 1 each, the squared error of Eq. (D1)'s unit noise.
    - ``landing``: ``(sigma_i - sigma_{i+1})^2``: the squared error of where the step lands
      (``x_{i+1} = x_i - (sigma_i - sigma_{i+1}) eps``), so a step counts by its effect on the state.
    """
    if mode not in STEP_WEIGHTS:
        raise InputError(f"distill.step_weight must be one of {', '.join(STEP_WEIGHTS)}, got {mode!r}")
    if mode == "noise":
        return np.ones(grid.steps, dtype=np.float64)
    w = np.diff(grid.sigmas) ** 2  # [S]
    return w / w.mean()


def channel_weights(num_classes: int, mode: str) -> np.ndarray:
    """The loss weight of each of the ``3 + C`` channels, ``[3 + C]``, mean 1.

    - ``uniform``: 1 each (the 3 point channels count 3 / (3 + C) of the loss).
    - ``balanced``: the point channels and the C semantic channels count one half each.
    """
    if mode not in CHANNEL_WEIGHTS:
        raise InputError(f"distill.channel_weight must be one of {', '.join(CHANNEL_WEIGHTS)}, got {mode!r}")
    n = 3 + int(num_classes)
    if mode == "uniform":
        return np.ones(n, dtype=np.float64)
    return np.concatenate([np.full(3, n / 6.0), np.full(n - 3, n / (2.0 * (n - 3)))])


def off_distillation(manifest: dict[str, Any], sampler: Sampler, guidance: float) -> str | None:
    """Why a run of a distilled student (``manifest["distilled"]``) is outside what it was
    distilled for (another sampler, step count or guidance weight), naming what it was; None
    for a run on its own setting or a model that is not a student."""
    d = manifest.get("distilled")
    if not isinstance(d, dict):
        return None
    cfg = sampler.config
    own = (cfg.name == d.get("sampler") and sampler.timesteps.tolist() == d.get("timesteps")
           and (cfg.name != "ddim" or float(cfg.eta) == 0.0))
    if own and float(guidance) == 1.0:
        return None
    folded = f" with the teacher's guidance w = {d.get('teacher_guidance')} folded in" if d.get("guidance_folded") else ""
    return (f"this model is a student distilled for {d.get('sampler')} {d.get('steps')} steps (timesteps "
            f"{d.get('timesteps')}){folded}, the setting its quality was measured at; --sampler {cfg.name} --steps "
            f"{sampler.num_steps} --guidance {float(guidance):g} runs it outside that (for other step counts use the "
            "teacher, its base model folder)")
