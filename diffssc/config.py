"""Typed configuration of the DiffSSC models and their training (docs/design.md, habits 3 and 10).

One :class:`Config` holds every section; ``Config.to_dict()`` is plain JSON and
``Config.from_dict`` is its exact inverse (unknown keys raise :class:`InputError`). The config a
run used is written next to its results (``OUT/config.json``) and inside every checkpoint.

Shipped configs (``diffssc/configs/*.json``, loaded by :func:`load_config`):

- ``tiny``: tests; trains in seconds (widths [8, 8, 16, 16] / [16, 8, 8], 0.4 m, ~2k points).
- ``cpu``: a useful model on 2 CPU cores within ~45 minutes per net on synthetic data.
- ``paper``: the paper / LiDiff setting (cosine schedule, 20 epochs, LiDiff MinkUNet widths
  [32, 32, 64, 128, 256] / [256, 128, 96, 96] at 0.05 m, 18k points x 10 = 180k, 5 levels).

A config file may name a ``base`` file and hold only the keys that differ (:func:`load_config`).
Keys removed from the schema that older configs and checkpoints still hold are listed, with their
one former value, in :data:`RETIRED_KEYS`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from diffssc_runtime.config_base import ConfigSection, is_integer, merge_config, to_plain
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.ssc import V_SPHERE_RADIUS
from diffssc_runtime.model.manifest import GRAPH_SECTIONS
from diffssc_runtime.options import check_guidance
from diffssc_runtime.sampling.distillation import CHANNEL_WEIGHTS, STEP_WEIGHTS
from diffssc_runtime.sampling.samplers import SamplerConfig
from diffssc_runtime.sparse.plan import MAX_PARTS
from diffssc_runtime.sparse.pyramid import PyramidLayout

from .augment import AugmentConfig
from .diffusion import DiffusionConfig
from .losses import LossConfig

__all__ = [
    "UNetConfig",
    "DenoiserConfig",
    "ConditionConfig",
    "RefinerConfig",
    "SegmenterConfig",
    "UpsampleConfig",
    "GuidanceConfig",
    "DataConfig",
    "TrainConfig",
    "TrainingConfig",
    "DistillConfig",
    "Config",
    "RETIRED_KEYS",
    "load_config",
    "merge_config",
    "config_names",
    "NETS",
    "TRAIN_TASKS",
]

NETS: tuple[str, ...] = ("segmenter", "diffusion", "refiner")
#: ``diffssc train`` tasks: the three nets, and ``distill`` (a few-step student of the diffusion
#: net, saved as a ``diffusion`` checkpoint; ``diffssc.distill``)
TRAIN_TASKS: tuple[str, ...] = (*NETS, "distill")
CONFIG_DIR = Path(__file__).resolve().parent / "configs"
#: top-level key of a config file naming the file it overrides (see :func:`load_config`)
BASE_KEY = "base"


_Section = ConfigSection


def _check_widths(name: str, enc: list[int], dec: list[int]) -> None:
    if len(enc) < 1 or len(dec) != len(enc) - 1 or min(enc + dec) < 1:
        raise InputError(f"{name}: need positive widths with len(dec) == len(enc) - 1, got enc={enc} dec={dec}")


@dataclass
class UNetConfig(_Section):
    """Widths of a :class:`diffssc.sparse.SparseUNet`: ``levels = len(enc)``.

    ``plan_parts``: the parts of every conv plan in the exported graph
    (``diffssc_runtime.sparse.plan.conv_plan``): a conv multiplies and reduces one part of its
    output rows at a time, so its intermediate buffers stay near ``PART_PAIRS`` pairs up to
    ``plan_parts x PART_PAIRS`` pairs. Only the graph's structure depends on it (the weights and
    the outputs do not): 1 for small clouds, 8 at the paper's 180k points, 16 there with
    classifier-free guidance (two copies per step; docs/benchmarks.md).
    """

    enc: list[int] = field(default_factory=lambda: [8, 8, 16, 16])
    dec: list[int] = field(default_factory=lambda: [16, 8, 8])
    plan_parts: int = 1

    def __post_init__(self) -> None:
        _check_widths("UNetConfig", self.enc, self.dec)
        if not is_integer(self.plan_parts) or not 1 <= self.plan_parts <= MAX_PARTS:
            raise InputError(f"UNetConfig: plan_parts must be an integer in [1, {MAX_PARTS}], got {self.plan_parts!r}")

    @property
    def levels(self) -> int:
        return len(self.enc)


@dataclass
class DenoiserConfig(_Section):
    """The MinkUNet denoiser of paper Fig. 3.

    Args:
        unet: widths; ``levels = len(unet.enc)``.
        voxel_size: base voxel edge (m) of the denoiser and of the condition voxels.
        cond_width: D, width of the condition features C (condition encoder output).
        time_dim: width of the sinusoidal timestep encoding tau.
        fusion_hidden: width of each fusion MLP (cond MLP, time MLP and W -> W').
        point_hidden: width of the per-point input embedding and point head.
        xyz_scale: absolute xyz (m) are divided by this before the point MLP.
    """

    unet: UNetConfig = field(default_factory=UNetConfig)
    voxel_size: float = 0.4
    cond_width: int = 16
    time_dim: int = 16
    fusion_hidden: int = 16
    point_hidden: int = 16
    xyz_scale: float = 20.0


@dataclass
class ConditionConfig(_Section):
    """The condition encoder: a small sparse UNet over the partial semantic scan, voxelized at
    the denoiser's ``voxel_size``; it outputs ``DenoiserConfig.cond_width`` features per voxel."""

    unet: UNetConfig = field(default_factory=lambda: UNetConfig([8, 16], [8]))
    point_hidden: int = 16
    #: the partial scan is subsampled (seeded) to at most this many points, in training and at
    #: inference alike (``Pipeline.condition_points``)
    max_points: int = 40000


@dataclass
class RefinerConfig(_Section):
    """Refinement net (paper Sec. Refinement): k tanh-bounded offsets per point.

    Args:
        unet: widths.  voxel_size: base voxel edge (m).  k: offsets per point (LiDiff 6).
        num_points: input points per scan in training (the target has ``num_points * k``).
        max_offset: r, offsets are ``r * tanh(.)`` metres.
        point_hidden: point embedding / head width.  xyz_scale: as in the denoiser.
        input_noise: std (m) of the Gaussian corruption of the GT points used as training input.
        logit_noise: std of the Gaussian noise on the GT logits of the training input.
    """

    unet: UNetConfig = field(default_factory=UNetConfig)
    voxel_size: float = 0.4
    num_points: int = 500
    k: int = 6
    max_offset: float = 0.5
    point_hidden: int = 16
    xyz_scale: float = 20.0
    input_noise: float = 0.05
    logit_noise: float = 0.5


@dataclass
class SegmenterConfig(_Section):
    """Our Cylinder3D replacement: sparse UNet over the raw scan (xyz + remission) -> 20 logits.

    Args:
        max_points: raw scans are subsampled (seeded) to at most this many points in training.
    """

    unet: UNetConfig = field(default_factory=UNetConfig)
    voxel_size: float = 0.4
    point_hidden: int = 16
    xyz_scale: float = 20.0
    max_points: int = 4000


@dataclass
class UpsampleConfig(_Section):
    """Upsampling of the semantic scan (LiDiff: 18k points x 10 = 180k)."""

    num_points: int = 500
    repeats: int = 4

    @property
    def total(self) -> int:
        return self.num_points * self.repeats


@dataclass
class GuidanceConfig(_Section):
    """Classifier-free guidance and the training condition. The training condition is the GT
    labels of the partial scan -> logit map + Gaussian noise (not the segmenter's logits).

    Args:
        drop_prob: probability a scan's condition is replaced by the NULL row (LiDiff 0.1).
        weight: default guidance weight w (LiDiff 6; 1.0 = no guidance, one pass).
        cond_logit_noise: std of the Gaussian noise on the condition logits.
    """

    drop_prob: float = 0.1
    weight: float = 1.0
    cond_logit_noise: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_prob <= 1.0:
            raise InputError(f"guidance drop_prob must be in [0, 1], got {self.drop_prob}")


@dataclass
class DataConfig(_Section):
    """Dataset settings. Sequence ids are SemanticKITTI folder names.

    Args:
        train_sequences / val_sequences: folders under ``ROOT/sequences``.
        max_range: V_sphere radius (m, paper 60).
        val_frames: validation frames scored per validation (0 = all).
        crop_size: side (m) of the square xy box, centred on a random condition point, that the
            diffusion and refiner examples are cropped to (0 = the whole scene). Points are
            drawn at the density of the whole scene first (``upsample.total`` per scene, as at
            inference), so a local net trains at the density it completes at for a fraction of
            the points.
        crop_margin: the condition (partial scan) keeps this many metres more around the box, so
            the closest condition voxel of a point near the box edge is the one of the scene.
    """

    train_sequences: list[str] = field(default_factory=lambda: ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"])
    val_sequences: list[str] = field(default_factory=lambda: ["08"])
    max_range: float = V_SPHERE_RADIUS
    val_frames: int = 2
    crop_size: float = 0.0
    crop_margin: float = 4.0

    def __post_init__(self) -> None:
        if self.crop_size < 0 or self.crop_margin < 0:
            raise InputError(f"crop_size and crop_margin must be >= 0 m, got {self.crop_size} and {self.crop_margin}")


@dataclass
class TrainConfig(_Section):
    """Optimisation of one net (AdamW, linear warm-up then cosine or constant lr).

    Args:
        batch_size: scans per process (global batch = world_size * batch_size).
        max_steps: optimiser steps (0 = derive from ``epochs``).
        epochs: used when ``max_steps == 0``.
        lr_schedule: ``constant`` or ``cosine`` (to ``lr * min_lr_ratio``).
        val_interval / ckpt_interval / log_interval: in steps (0 = never; final step always).
        val_sampler_steps: DDIM steps of the quick validation completion.
        device: ``auto`` (CUDA when present), ``cpu``, ``cuda`` or ``cuda:N`` (``diffssc.devices``).
        precision: ``fp32`` or ``bf16`` (autocast of the forward pass, CUDA only).
        workers: ``DataLoader`` worker processes building the batches (0 = in the training
            process); ``prefetch`` batches are built ahead by each worker.
        augment: training augmentations of the raw scan (``diffssc.augment``; segmenter only).
    """

    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 2
    max_steps: int = 40
    epochs: int = 0
    seed: int = 0
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    val_interval: int = 0
    ckpt_interval: int = 20
    log_interval: int = 1
    val_sampler_steps: int = 5
    device: str = "auto"
    precision: str = "fp32"
    workers: int = 0
    prefetch: int = 2
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16"):
            raise InputError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")
        if self.workers < 0 or self.prefetch < 1:
            raise InputError(f"need workers >= 0 and prefetch >= 1, got {self.workers} and {self.prefetch}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise InputError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {self.batch_size}")


@dataclass
class TrainingConfig(_Section):
    """One :class:`TrainConfig` per net."""

    segmenter: TrainConfig = field(default_factory=TrainConfig)
    diffusion: TrainConfig = field(default_factory=TrainConfig)
    refiner: TrainConfig = field(default_factory=TrainConfig)
    distill: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        for net in ("diffusion", "refiner", "distill"):
            if getattr(self, net).augment.active:
                raise InputError(f"training.{net}.augment: augmentations apply to the segmenter only "
                                 "(training.segmenter.augment)")


@dataclass
class DistillConfig(_Section):
    """Step distillation of the diffusion net (``diffssc train distill``, docs/sampler_derivation.md
    Sec. 7). The student is the config's diffusion net started from the teacher's weights; its
    deploy sampler is the config's ``sampler`` (DDIM, eta 0, S steps), whose timesteps must be
    every ``k``-th of the teacher's. Classifier-free guidance of ``guidance.weight`` runs in the
    teacher and is folded into the student: one student step is one net pass.

    Args:
        teacher: the teacher's diffusion checkpoint (a checkpoint folder, a run folder, or a
            model folder's ``checkpoints``), relative to the working folder; "" = no distillation.
        teacher_sampler: the deterministic teacher chain the student learns to shortcut.
        teacher_guidance: the guidance weight w the teacher's chain runs with (LiDiff 6; 1 = one
            conditioned pass); folded into the student, which runs with ``guidance.weight`` 1.
        step_weight: how the loss weighs the student's steps: ``noise`` (each step's unit-noise
            error alike) or ``landing`` (the error of the state each step lands on).
        channel_weight: how it weighs the channels: ``uniform`` (each of the 3 + C alike) or
            ``balanced`` (the 3 point channels and the C semantic channels one half each).
        all_scans: train on every scan of the training sequences, not only the frames with
            ground truth (the teacher makes the targets; the condition uses the point labels).
    """

    teacher: str = ""
    teacher_sampler: SamplerConfig = field(default_factory=lambda: SamplerConfig(name="ddim", steps=20))
    teacher_guidance: float = 1.0
    step_weight: str = "noise"
    channel_weight: str = "uniform"
    all_scans: bool = False

    def __post_init__(self) -> None:
        check_guidance(self.teacher_guidance, "distill.teacher_guidance")  # the range of --guidance
        if not isinstance(self.all_scans, bool):
            raise InputError(f"distill.all_scans must be true or false, got {self.all_scans!r}")
        for name, choices in (("step_weight", STEP_WEIGHTS), ("channel_weight", CHANNEL_WEIGHTS)):
            if getattr(self, name) not in choices:
                raise InputError(f"distill.{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")


#: Keys that older configs still hold (checkpoints, the shipped model's ``manifest.json``,
#: ``config_*.json`` and ONNX metadata), each mapped to its one former value as a function of
#: the loaded :class:`Config`. :meth:`Config.from_dict` accepts such a key only when it holds that
#: value and drops it; another value is refused, as is any other unknown key.
RETIRED_KEYS: dict[tuple[str, str], Callable[["Config"], Any]] = {
    ("guidance", "cond_source"): lambda c: "gt_noisy",  # the one condition source there was
    ("loss", "sigma_p"): lambda c: c.diffusion.sigma_p,  # a copy of the diffusion section's W
    ("loss", "sigma_s"): lambda c: c.diffusion.sigma_s,
}


def _split_retired(data: dict[str, Any]) -> tuple[dict[str, Any], dict[tuple[str, str], Any]]:
    """``data`` without the :data:`RETIRED_KEYS` it holds (copied, not changed), and those keys."""
    data, found = dict(data), {}
    for section, key in RETIRED_KEYS:
        sec = data.get(section)
        if isinstance(sec, dict) and key in sec:
            data[section] = {k: v for k, v in sec.items() if k != key}
            found[section, key] = sec[key]
    return data, found


@dataclass
class Config(_Section):
    """Every section of a DiffSSC run. ``num_classes`` must equal ``diffusion.num_classes``."""

    name: str = "tiny"
    num_classes: int = 20
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    condition: ConditionConfig = field(default_factory=ConditionConfig)
    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    sampler: SamplerConfig = field(default_factory=lambda: SamplerConfig(name="ddim", steps=10))
    upsample: UpsampleConfig = field(default_factory=UpsampleConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    data: DataConfig = field(default_factory=DataConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)

    def __post_init__(self) -> None:
        if self.num_classes != self.diffusion.num_classes:
            raise InputError(
                f"num_classes ({self.num_classes}) != diffusion.num_classes ({self.diffusion.num_classes})"
            )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """Strict inverse of ``to_dict``; :data:`RETIRED_KEYS` pass only with their former value."""
        data, retired = _split_retired(data)
        config = super().from_dict(data)
        for (section, key), value in retired.items():
            former = RETIRED_KEYS[section, key](config)
            if value != former or isinstance(value, bool):
                raise InputError(
                    f"retired key {section}.{key} = {value!r} is accepted only with its former value "
                    f"{former!r}; remove it from the config"
                )
        return config

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False) + "\n"

    @classmethod
    def from_json(cls, text: str) -> "Config":
        return cls.from_dict(json.loads(text))

    def layout(self, graph: str, parts: int | None = None) -> PyramidLayout:
        """The sparse layout of ``graph`` (``GRAPH_SECTIONS``): its base voxel, levels and conv
        plan parts (``parts`` overrides them: training evaluates plans in one part)."""
        voxel_section, unet_section = GRAPH_SECTIONS[graph]
        unet = getattr(self, unet_section).unet
        return PyramidLayout(getattr(self, voxel_section).voxel_size, unet.levels,
                             unet.plan_parts if parts is None else parts)

    def replace(self, **changes: Any) -> "Config":
        """A copy with top-level sections replaced (sections are copied via their dicts)."""
        d = self.to_dict()
        for k, v in changes.items():
            d[k] = to_plain(v)
        return Config.from_dict(d)


def config_names() -> list[str]:
    """Names of the shipped configs."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def load_config(name_or_path: str | Path) -> Config:
    """A shipped config by name (``tiny``, ``cpu``, ``paper``) or a JSON file path.

    A file may name another as ``"base": "other.json"`` (a path relative to the file) and hold
    only the keys that differ: its sections are deep-merged into the base's (:func:`merge_config`),
    then the result is validated strictly. The Config returned is the resolved one (no ``base``).
    """
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = CONFIG_DIR / f"{name_or_path}.json"
        if not path.is_file():
            raise InputError(f"unknown config {name_or_path!r}; shipped configs: {config_names()} (or pass a JSON file)")
    data = _read_config_file(path, ())
    try:
        return Config.from_dict(data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc


def _read_config_file(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """The JSON object of a config file with its ``base`` chain merged in."""
    if not path.is_file():
        raise InputError(f"config file not found: {path}" + (f" (the base of {chain[-1]})" if chain else ""))
    if path.resolve() in chain:
        raise InputError(f"{path}: config bases form a cycle: {' -> '.join(str(p) for p in (*chain, path.resolve()))}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: a config must be a JSON object, got {type(data).__name__}")
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise InputError(f"{path}: {BASE_KEY!r} must be a file path relative to {path.parent}, got {base!r}")
    return merge_config(_read_config_file(path.parent / base, (*chain, path.resolve())), data)
