"""The settings of one scan completion, validated before any work starts.

:class:`CompletionOptions` is what ``Pipeline.complete`` runs with, what ``diffssc complete``
builds from its flags and what a dataset run's journal records: one typed object, so a
completion, its NPZ ``settings`` and a resumed run all agree on what "the same settings" means.
Every bad value is refused here with the command-line flag that sets it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .config_base import ConfigSection, is_integer, is_number
from .errors import InputError
from .sampling.samplers import SAMPLER_NAMES

STAGES = ("full", "no-diffusion", "no-refine", "input")
#: How generated points get their class (``CompletionOptions.semantics``).
SEMANTICS = ("diffusion", "nearest-observed")
#: Classifier-free guidance weights above this are refused (the paper uses 1-3; larger values
#: extrapolate far outside the trained conditional / unconditional pair).
MAX_GUIDANCE = 100.0


def _check_int(value: Any, flag: str, low: int, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if not is_integer(value) or value < low:
        raise InputError(f"{flag} must be an integer >= {low}, got {value!r}")


def check_guidance(value: Any, name: str) -> None:
    """Refuse a classifier-free guidance weight outside ``[0, MAX_GUIDANCE]`` (or not finite),
    naming ``name`` (``--guidance``, ``distill.teacher_guidance``)."""
    if not is_number(value) or not math.isfinite(value) or not 0.0 <= value <= MAX_GUIDANCE:
        raise InputError(f"{name} must be a finite number in [0, {MAX_GUIDANCE:g}] (1 = no guidance), got {value!r}")


def _check_choice(value: Any, flag: str, choices: tuple[str, ...], allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value not in choices:
        raise InputError(f"unknown {flag} {value!r}; choose one of {', '.join(choices)}")


@dataclass(frozen=True)
class CompletionOptions(ConfigSection):
    """Settings of ``Pipeline.complete`` (``None``: the manifest's value, as trained).

    Attributes:
        steps: sampler steps S, ``1 <= S <= T`` (``--steps``).
        sampler: ``ddpm``, ``ddim`` or ``dpmsolver++`` (``--sampler``).
        guidance: classifier-free guidance weight ``w``, finite, ``0 <= w <= 100``; 1 = off.
        seed: noise seed, an integer >= 0 (same seed, same inputs -> same bytes).
        stages: ``full``; ``no-diffusion`` (segmentation + refinement, paper ablation B);
            ``no-refine`` (diffusion without refinement, C); ``input`` (the segmented scan).
        num_points / repeats: the anchor's size (upsampling; ``--points`` / ``--repeats``).
        merge_input: the completed scene = the observed scan points, then the generated ones;
            False keeps the generated points only (``--generated-only``).
        carve: drop generated points in space the scan saw as free (``--no-carve``).
        semantics: class of a generated point: ``diffusion`` (its sampled semantic channels)
            or ``nearest-observed`` (the segmenter class of the closest observed point).
        gate: apply the model's per-class support gate when it has one (``--no-gate``).
    """

    steps: int | None = None
    sampler: str | None = None
    guidance: float | None = None
    seed: int = 0
    stages: str = "full"
    num_points: int | None = None
    repeats: int | None = None
    merge_input: bool = True
    carve: bool = True
    semantics: str = "diffusion"
    gate: bool = True

    def __post_init__(self) -> None:
        _check_int(self.steps, "--steps", 1)
        _check_choice(self.sampler, "--sampler", SAMPLER_NAMES, allow_none=True)
        if self.guidance is not None:
            check_guidance(self.guidance, "--guidance")
        _check_int(self.seed, "--seed", 0, allow_none=False)
        _check_choice(self.stages, "--stages", STAGES)
        _check_int(self.num_points, "--points", 1)
        _check_int(self.repeats, "--repeats", 1)
        _check_choice(self.semantics, "--semantics", SEMANTICS)

    @property
    def diffusion(self) -> bool:
        """Whether the reverse process runs (stages ``full`` and ``no-refine``)."""
        return self.stages in ("full", "no-refine")

    @property
    def refine(self) -> bool:
        """Whether the refiner runs (stages ``full`` and ``no-diffusion``)."""
        return self.stages in ("full", "no-diffusion")
