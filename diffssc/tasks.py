"""What differs between the three trainable nets, one small class each (no branching on names).

A task owns: the net's constructor, its datasets, the numpy batch builder (run in the
``DataLoader`` workers, ``diffssc.loader``), the forward pass over a batch of tensors, the
per-scan loss and the validation. ``diffssc.train`` drives any of them the same way.

Per-scan losses (their mean over the scans of the global batch is the loss, so the DDP
gradient average equals the single-process gradient of the whole global batch):

- segmenter: weighted cross-entropy (inverse sqrt class frequency of the training scans, class 0
  ignored) over the scan's points.
- diffusion: :func:`diffssc.losses.diffusion_loss` (Eq. regularization) over the scan's points,
  i.e. the global moments are taken per scan (the scene), not over the pooled batch.
- refiner: symmetric Chamfer distance (sum of the two mean squared nearest distances,
  :func:`diffssc.models.refiner.squared_chamfer_distance`) between the ``k N`` refined points and the target.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from diffssc_runtime.errors import InputError
from diffssc_runtime.refinement import propagate
from diffssc_runtime.sampling.distillation import channel_weights
from diffssc_runtime.scoring import metrics

from .config import TRAIN_TASKS, Config, TrainConfig
from .data import KittiFrames, diffusion_batch, refiner_batch, segmenter_batch
from .diffusion import LocalAnisotropicDiffusion
from .losses import diffusion_loss
from .models import DiffusionModel, Refiner, Segmenter, class_weights, segmentation_loss, squared_chamfer_distance
from .tensors import tensorize

__all__ = ["NetTask", "SegmenterTask", "DiffusionTask", "RefinerTask", "DistillTask", "TASKS", "make_task", "build_model"]

Batch = dict[str, Any]


def _per_scan(x: Tensor, sizes: list[int]) -> list[Tensor]:
    return list(torch.split(x, sizes, dim=0))


def _ssc_scores(points: np.ndarray, labels: np.ndarray, item: dict[str, Any], root: Path) -> dict[str, float]:
    """Completion IoU / mIoU in V_kitti against the frame's SSC voxels (runtime/scoring/metrics.py) and
    the Chamfer distance to its GT points; {} when the frame has no voxel files."""
    from diffssc_runtime.io import classes, ssc

    seq, frame = item["name"].split("/")
    vdir = root / "sequences" / seq / ssc.VOXEL_DIRS["kitti"]
    lab, inv = vdir / f"{frame}.label", vdir / f"{frame}.invalid"
    out: dict[str, float] = {}
    if "gt_points" in item:
        out["chamfer"] = float(metrics.chamfer_distance(points[:, :3], item["gt_points"]))
    if lab.is_file() and inv.is_file():
        target = classes.ssc_map(ssc.read_voxel_label(lab, ssc.V_KITTI))
        invalid = ssc.read_voxel_bits(inv, ssc.V_KITTI)
        pred = ssc.voxelize_prediction(points[:, :3], labels, ssc.V_KITTI)
        s = metrics.ssc_scores(metrics.confusion_matrix(pred, target, invalid, num_classes=len(classes.CLASS_NAMES)))
        out.update({"iou": s.iou, "miou": s.miou})
    return out


def _mean_dicts(ds: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for d in ds for k in d})
    return {k: float(np.mean([d[k] for d in ds if k in d])) for k in keys}


class NetTask:
    """Base of the three tasks: datasets over ``data_root`` and the shared validation plumbing.

    Subclasses set ``net`` / ``needs_gt`` and implement ``build_model``, ``make_batch``,
    ``forward`` (model outputs, any dtype) and ``criterion`` (fp32 loss and its named terms).
    """

    net: ClassVar[str]
    needs_gt: ClassVar[bool] = True
    #: the net its checkpoints hold (``net`` unless the task trains another task's net)
    checkpoint_net: ClassVar[str] = ""

    def __init__(self, config: Config, data_root: str | Path) -> None:
        self.config, self.root = config, Path(data_root)
        dc = config.data
        self.train_set = KittiFrames(data_root, dc.train_sequences, dc.max_range, require_gt=self.trains_on_gt_frames())
        self.val_set: KittiFrames | None = None
        have = [s for s in dc.val_sequences if (self.root / "sequences" / s).is_dir()]
        if have:
            try:
                self.val_set = KittiFrames(data_root, have, dc.max_range, require_gt=self.needs_gt)
            except InputError:
                self.val_set = None
        self.extra: dict[str, Any] = {}

    def trains_on_gt_frames(self) -> bool:
        """Whether the training set is only the frames with ground truth (``needs_gt``)."""
        return self.needs_gt

    @property
    def train_config(self) -> TrainConfig:
        return getattr(self.config.training, self.net)

    @property
    def saved_net(self) -> str:
        """The net name its checkpoints carry."""
        return self.checkpoint_net or self.net

    def initial_weights(self) -> dict[str, Tensor] | None:
        """Weights a fresh run starts from (None: the seeded initialisation)."""
        return None

    @staticmethod
    def build_model(config: Config) -> nn.Module:
        raise NotImplementedError

    def make_batch(self, items: list[dict[str, Any]], rngs: list[np.random.Generator]) -> Batch:
        raise NotImplementedError

    def forward(self, model: nn.Module, b: Batch) -> Tensor:
        raise NotImplementedError

    def criterion(self, out: Tensor, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        raise NotImplementedError

    def loss(self, model: nn.Module, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """fp32 forward + criterion over a tensor batch (as the trainer runs it without autocast)."""
        return self.criterion(self.forward(model, b).float(), b)

    def val_items(self) -> list[dict[str, Any]]:
        if self.val_set is None:
            return []
        n = self.config.data.val_frames
        return [self.val_set[i] for i in range(len(self.val_set) if n <= 0 else min(n, len(self.val_set)))]

    def val_rng(self, j: int) -> np.random.Generator:
        return np.random.default_rng([self.train_config.seed, 7, j])

    def validate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        raise NotImplementedError


class SegmenterTask(NetTask):
    net = "segmenter"
    needs_gt = False

    def __init__(self, config: Config, data_root: str | Path) -> None:
        super().__init__(config, data_root)
        self.class_weights = torch.from_numpy(class_weights(self.train_set.label_counts(config.num_classes)))
        self.extra = {"class_weights": self.class_weights.tolist()}

    @staticmethod
    def build_model(config: Config) -> nn.Module:
        return Segmenter(config.segmenter, config.num_classes)

    def make_batch(self, items: list[dict[str, Any]], rngs: list[np.random.Generator]) -> Batch:
        return segmenter_batch(items, rngs, self.config)

    def forward(self, model: nn.Module, b: Batch) -> Tensor:
        return model(b["scan"], b["maps"])  # [N, C] logits

    def criterion(self, out: Tensor, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        w = self.class_weights.to(out.device)
        per = [segmentation_loss(lg, lb, w) for lg, lb in zip(_per_scan(out, b["sizes"]), _per_scan(b["labels"], b["sizes"]))]
        total = torch.stack(per).mean()
        return total, {"ce": total}

    @torch.no_grad()
    def validate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        items = self.val_items()
        if not items:
            return {}
        b = tensorize(self.make_batch(items, [self.val_rng(j) for j in range(len(items))]), device)
        pred = self.forward(model, b).argmax(1).cpu().numpy()
        return metrics.segmentation_scores(pred, b["labels"].cpu().numpy(), self.config.num_classes)


class DiffusionTask(NetTask):
    net = "diffusion"

    def __init__(self, config: Config, data_root: str | Path) -> None:
        super().__init__(config, data_root)
        self.diffusion = LocalAnisotropicDiffusion(config.diffusion)

    @staticmethod
    def build_model(config: Config) -> nn.Module:
        return DiffusionModel(config)

    def make_batch(self, items: list[dict[str, Any]], rngs: list[np.random.Generator]) -> Batch:
        return diffusion_batch(items, rngs, self.config, self.diffusion)

    def forward(self, model: nn.Module, b: Batch) -> Tensor:
        return model(b["y_t"], b["t"], b["cond_x"], b["cond_maps"], b["maps"])  # [N, 3 + C]

    def criterion(self, out: Tensor, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        terms = [diffusion_loss(p, e, self.config.loss) for p, e in zip(_per_scan(out, b["sizes"]), _per_scan(b["eps"], b["sizes"]))]
        names = ("l2", "p_mean", "p_var", "s_mean", "s_var", "s_skew", "total")
        mean = {n: torch.stack([getattr(t, n) for t in terms]).mean() for n in names}
        return mean["total"], mean

    @torch.no_grad()
    def validate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        from diffssc_runtime.upsample import upsample_scan

        from .data import diffusion_example
        from .models import complete_scan

        cfg, scores = self.config, []
        for j, item in enumerate(self.val_items()):
            ex = diffusion_example(item, self.val_rng(j), cfg, self.diffusion)
            anchor = upsample_scan(ex["cond_x"], cfg.upsample.num_points, cfg.upsample.repeats, seed=j)
            y0 = complete_scan(model, cfg, ex["cond_x"], anchor, steps=self.train_config.val_sampler_steps, seed=j)
            scores.append(_ssc_scores(y0[:, :3], y0[:, 3:].argmax(1), item, self.root))
        return _mean_dicts(scores)


class RefinerTask(NetTask):
    net = "refiner"

    @staticmethod
    def build_model(config: Config) -> nn.Module:
        return Refiner(config.refiner, config.num_classes)

    def make_batch(self, items: list[dict[str, Any]], rngs: list[np.random.Generator]) -> Batch:
        return refiner_batch(items, rngs, self.config)

    def forward(self, model: nn.Module, b: Batch) -> Tensor:
        return model(b["x"], b["maps"])  # [N, k, 3] offsets

    def criterion(self, out: Tensor, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        per = []
        for xs, off, tgt in zip(_per_scan(b["x"], b["sizes"]), _per_scan(out, b["sizes"]), b["targets"]):
            pts, _ = propagate(xs[:, :3], xs[:, 3:], off)  # [N k, 3]
            per.append(squared_chamfer_distance(pts, tgt))
        total = torch.stack(per).mean()
        return total, {"chamfer_sq": total}

    @torch.no_grad()
    def validate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        scores = []
        for j, item in enumerate(self.val_items()):
            b = tensorize(self.make_batch([item], [self.val_rng(j)]), device)
            pts, probs = propagate(b["x"][:, :3], b["x"][:, 3:], self.forward(model, b))
            scores.append(_ssc_scores(pts.cpu().numpy(), probs.argmax(1).cpu().numpy(), item, self.root))
        return _mean_dicts(scores)


class DistillTask(DiffusionTask):
    """A few-step student of the diffusion net (``diffssc.distill``; docs/sampler_derivation.md
    Sec. 7): the teacher's architecture started from the teacher's weights, saved as a
    ``diffusion`` checkpoint. Loss: the mean over the batch's student steps of the per-point
    squared error to Eq. (D1)'s target unit noise, over every channel (whitened coordinates).
    Each step's term is weighted by ``distill.step_weight`` and each channel by
    ``distill.channel_weight`` (``diffssc_runtime.sampling.distillation``; both 1 by default).
    Validation, as the diffusion net's, runs the student's own sampler (``sampler.steps``)."""

    net = "distill"
    checkpoint_net = "diffusion"

    def __init__(self, config: Config, data_root: str | Path) -> None:
        from .distill import load_teacher

        super().__init__(config, data_root)
        self.teacher = load_teacher(config)
        self.extra = {"teacher_sampler": self.teacher.sampler.config.to_dict(), "student": self.teacher.grid.to_dict(),
                      "teacher_guidance": self.teacher.guidance}
        #: the loss weight of each channel, [3 + C], mean 1 (``distill.channel_weight``)
        self.channel_weight = torch.from_numpy(channel_weights(config.num_classes, config.distill.channel_weight))

    def trains_on_gt_frames(self) -> bool:
        return not self.config.distill.all_scans  # the teacher makes the targets: any scan can serve

    def initial_weights(self) -> dict[str, Tensor]:
        return self.teacher.model.state_dict()

    def make_batch(self, items: list[dict[str, Any]], rngs: list[np.random.Generator]) -> Batch:
        from .distill import distill_batch

        return distill_batch(items, rngs, self.config, self.teacher)

    def criterion(self, out: Tensor, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        cw = self.channel_weight.to(out.device, out.dtype)  # [3 + C]
        per = [((p - e) ** 2 * cw).mean() for p, e in zip(_per_scan(out, b["sizes"]), _per_scan(b["eps"], b["sizes"]))]
        total = (torch.stack(per) * b["step_weight"].to(out.device, out.dtype)).mean()  # over the B S scans
        return total, {"distill_mse": total}

    @torch.no_grad()
    def validate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        tc = self.train_config
        if tc.val_sampler_steps != self.config.sampler.steps:
            raise InputError(f"training.distill.val_sampler_steps ({tc.val_sampler_steps}) must be the student's "
                             f"step count sampler.steps ({self.config.sampler.steps})")
        return super().validate(model, device)


TASKS: dict[str, type[NetTask]] = {t.net: t for t in (SegmenterTask, DiffusionTask, RefinerTask, DistillTask)}


def _task_class(net: str) -> type[NetTask]:
    if net not in TASKS:
        raise InputError(f"unknown net {net!r}; choose one of {', '.join(TRAIN_TASKS)}")
    return TASKS[net]


def make_task(net: str, config: Config, data_root: str | Path) -> NetTask:
    """The task of ``net`` over the dataset root."""
    return _task_class(net)(config, data_root)


def build_model(net: str, config: Config) -> nn.Module:
    """A freshly initialised net (``torch.manual_seed`` it first for reproducible weights)."""
    return _task_class(net).build_model(config)
