"""Datasets over a SemanticKITTI-layout root and the per-net batch builders.

``ROOT/sequences/SS/velodyne/FFFFFF.bin`` (scan), ``labels/FFFFFF.label`` (raw ids -> learning
map), ``gt_points/FFFFFF.npz`` (``points`` [M, 3], ``labels`` [M] learning classes; written by
``diffssc data gt`` / ``data synth`` for every 5th frame) and ``voxels/FFFFFF.{label,invalid}``.
Scans and GT points are cropped to V_sphere (radius ``DataConfig.max_range``, paper 60 m).

Determinism (resume bit-for-bit, DDP == single process): the global batch of step ``g`` is the
positions ``[g GB, (g + 1) GB)`` of the stream of per-epoch permutations
``default_rng([seed, epoch]).permutation(n)`` (:func:`global_batch_indices`), and every random
draw of a sample (subsampling, t, eps, CFG drop, corruption) comes from
``default_rng([seed, g, j])`` for its position ``j`` in the global batch
(:func:`sample_rng`). Rank ``r`` of ``W`` takes positions ``[r B, (r + 1) B)``. Nothing depends
on the process layout or on RNG state carried across steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffssc_runtime.errors import InputError
from diffssc_runtime.io import classes, kitti, npz, ssc
from diffssc_runtime.logits import labels_to_logits, softmax
from diffssc_runtime.sparse.pyramid import build_pyramid
from diffssc_runtime.upsample import subsample, subsample_indices

from .augment import augment_scan
from .config import Config
from .diffusion import LocalAnisotropicDiffusion
from .sparse import training_maps

__all__ = [
    "FrameRef",
    "KittiFrames",
    "global_batch_indices",
    "sample_rng",
    "segmenter_batch",
    "diffusion_batch",
    "refiner_batch",
    "diffusion_example",
    "training_condition",
    "batch_ids",
    "cropped_indices",
]


@dataclass(frozen=True)
class FrameRef:
    """One frame: ``seq_dir/velodyne/{frame}.bin`` etc."""

    seq_dir: Path
    frame: str

    @property
    def name(self) -> str:
        return f"{self.seq_dir.name}/{self.frame}"


class KittiFrames(torch.utils.data.Dataset):
    """Frames of ``sequences`` under ``root`` (only frames with GT points when ``require_gt``).

    Items are dicts of numpy arrays: ``scan`` [N, 4] float32, ``labels`` [N] int64 (learning
    classes), ``gt_points`` [M, 3] float32, ``gt_labels`` [M] int64 (absent without GT), all
    cropped to V_sphere, and ``name`` ("SS/FFFFFF"). Loaded frames are cached in the instance.
    """

    def __init__(self, root: str | Path, sequences: list[str], max_range: float = ssc.V_SPHERE_RADIUS, require_gt: bool = True,
                 cache: bool = True) -> None:
        self.root, self.max_range, self.require_gt = Path(root), float(max_range), require_gt
        self.frames: list[FrameRef] = []
        for seq in sequences:
            seq_dir = kitti.sequence_dir(self.root, seq)
            for frame in kitti.list_frames(seq_dir):
                if require_gt and not (seq_dir / "gt_points" / f"{frame}.npz").is_file():
                    continue
                self.frames.append(FrameRef(seq_dir, frame))
        if not self.frames:
            what = "frames with gt_points/*.npz (run `diffssc data gt`)" if require_gt else "frames"
            raise InputError(f"no {what} in {self.root} sequences {sequences}")
        self._cache: dict[int, dict[str, Any]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        ref = self.frames[i]
        scan = kitti.read_scan(ref.seq_dir / "velodyne" / f"{ref.frame}.bin")  # [N, 4]
        label_path = ref.seq_dir / "labels" / f"{ref.frame}.label"
        if label_path.is_file():
            sem, _ = kitti.split_label(kitti.read_label(label_path, scan.shape[0]))
            labels = classes.learning_map(sem).astype(np.int64)  # [N]
        else:
            labels = np.zeros(scan.shape[0], np.int64)
        keep = ssc.in_v_sphere(scan, self.max_range)
        item: dict[str, Any] = {"name": ref.name, "scan": scan[keep].astype(np.float32), "labels": labels[keep]}
        gt_path = ref.seq_dir / "gt_points" / f"{ref.frame}.npz"
        if gt_path.is_file():
            gt = npz.read_npz(gt_path, required=("points", "labels"))
            pts = np.asarray(gt["points"], np.float32)[:, :3]
            keep_gt = ssc.in_v_sphere(pts, self.max_range)
            item["gt_points"] = pts[keep_gt]
            item["gt_labels"] = np.asarray(gt["labels"], np.int64)[keep_gt]
        elif self.require_gt:
            raise InputError(f"missing ground truth {gt_path}")
        if self._cache is not None:
            self._cache[i] = item
        return item

    def label_counts(self, num_classes: int) -> np.ndarray:
        """Per-class point counts ``[C]`` of the scans' labels (for the segmenter's weights)."""
        counts = np.zeros(num_classes, np.int64)
        for i in range(len(self)):
            counts += np.bincount(self[i]["labels"], minlength=num_classes)[:num_classes]
        return counts


def global_batch_indices(n: int, global_batch: int, step: int, seed: int) -> list[int]:
    """Dataset indices of the global batch of optimiser step ``step`` (see module doc)."""
    if n < 1:
        raise InputError("empty dataset")
    out: list[int] = []
    start = step * global_batch
    for pos in range(start, start + global_batch):
        epoch, j = divmod(pos, n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.append(int(perm[j]))
    return out


def sample_rng(seed: int, step: int, position: int) -> np.random.Generator:
    """The generator of the sample at ``position`` of step ``step``'s global batch."""
    return np.random.default_rng([seed, step, position])


def batch_ids(sizes: list[int]) -> np.ndarray:
    """The scan id of every row of scans of ``sizes`` rows stacked in order: ``[sum(sizes)]``."""
    return np.concatenate([np.full(s, b, np.int64) for b, s in enumerate(sizes)])


def segmenter_batch(items: list[dict[str, Any]], rngs: list[np.random.Generator], config: Config) -> dict[str, Any]:
    """Batched scans for the segmenter: ``scan`` [N, 4], ``labels`` [N], ``batch`` [N],
    ``maps`` (pyramid tensors, numpy). Each scan is augmented (``training.segmenter.augment``),
    then subsampled to ``segmenter.max_points``."""
    scans, labels = [], []
    for item, rng in zip(items, rngs):
        scan, lab = augment_scan(item["scan"], item["labels"], config.training.segmenter.augment, rng)  # [N', 4], [N']
        n = scan.shape[0]
        idx = subsample_indices(n, min(n, config.segmenter.max_points), rng)
        scans.append(scan[idx])
        labels.append(lab[idx])
    batch = batch_ids([s.shape[0] for s in scans])
    scan = np.concatenate(scans).astype(np.float32)
    levels = config.segmenter.unet.levels
    pyr = build_pyramid(scan, config.segmenter.voxel_size, levels, batch=batch)
    return {"scan": scan, "labels": np.concatenate(labels), "batch": batch, "maps": training_maps(pyr.tensors, levels),
            "sizes": [s.shape[0] for s in scans]}


#: A crop with fewer points than this falls back to the whole scene.
MIN_CROP_POINTS = 16


def crop_centre(scan_xyz: np.ndarray, config: Config, rng: np.random.Generator) -> np.ndarray | None:
    """xy centre ``[2]`` of a training crop (a random condition point), or None without cropping.
    Draws from ``rng`` only when ``data.crop_size > 0`` (uncropped runs keep their bytes)."""
    if config.data.crop_size <= 0:
        return None
    return np.asarray(scan_xyz[int(rng.integers(scan_xyz.shape[0])), :2], dtype=np.float64)


def in_crop(xyz: np.ndarray, centre: np.ndarray | None, half: float) -> np.ndarray:
    """Rows of ``xyz`` inside the square xy box of half side ``half`` around ``centre``."""
    if centre is None:
        return np.ones(xyz.shape[0], dtype=bool)
    return (np.abs(xyz[:, :2] - centre) <= half).all(axis=1)


def cropped_indices(idx: np.ndarray, xyz: np.ndarray, centre: np.ndarray | None, half: float) -> np.ndarray:
    """The rows ``idx`` of ``xyz`` inside the crop box, or all of them when fewer than
    ``MIN_CROP_POINTS`` fall inside."""
    keep = idx[in_crop(xyz[idx], centre, half)]
    return keep if keep.shape[0] >= MIN_CROP_POINTS else idx


def training_condition(item: dict[str, Any], rng: np.random.Generator, config: Config) -> tuple[np.ndarray, np.ndarray | None]:
    """The training condition ``cond_x`` [N_c, 3 + C] and the crop centre (None uncropped): the
    scan subsampled to ``condition.max_points``, cropped to the box + ``data.crop_margin``, with
    logits = logit map of its GT labels + N(0, ``cond_logit_noise``^2)."""
    c, lm, dc = config.num_classes, config.diffusion.logit_map, config.data
    n_scan = item["scan"].shape[0]
    scan_idx = subsample_indices(n_scan, min(n_scan, config.condition.max_points), rng)
    centre = crop_centre(item["scan"][scan_idx], config, rng)
    scan_idx = cropped_indices(scan_idx, item["scan"], centre, dc.crop_size / 2 + dc.crop_margin)
    cond_logits = labels_to_logits(item["labels"][scan_idx], c, lm.smoothing, lm.center)
    cond_logits = cond_logits + rng.normal(0.0, config.guidance.cond_logit_noise, cond_logits.shape)
    return np.concatenate([item["scan"][scan_idx, :3], cond_logits], axis=1).astype(np.float32), centre


def diffusion_example(item: dict[str, Any], rng: np.random.Generator, config: Config,
                      diffusion: LocalAnisotropicDiffusion, t: int | None = None) -> dict[str, np.ndarray]:
    """One training example of the diffusion model (Eq. local diffusion), all numpy:

    - condition ``cond_x`` [num_points, 3 + C]: the scan subsampled to ``condition.max_points``
      with logits = logit map of its GT labels + N(0, ``cond_logit_noise``^2) (``gt_noisy``,
      a fast stand-in for the segmenter's logits).
    - ``y`` [num_points * repeats, 3 + C]: the GT points resampled to the diffusion count, with
      the logit map of their labels; with ``data.crop_size`` both are then cropped to a box
      around a random condition point (:func:`crop_centre`); ``t`` ~ U{0..T-1}; ``eps`` ~ N(0, I); ``y_t = y + sigma_t W eps``.
    - ``drop``: classifier-free guidance, True with probability ``guidance.drop_prob``.
    """
    c, lm, dc = config.num_classes, config.diffusion.logit_map, config.data
    cond_x, centre = training_condition(item, rng, config)
    gt_idx = subsample_indices(item["gt_points"].shape[0], config.upsample.total, rng)
    gt_idx = cropped_indices(gt_idx, item["gt_points"], centre, dc.crop_size / 2)
    y = np.concatenate(
        [item["gt_points"][gt_idx], labels_to_logits(item["gt_labels"][gt_idx], c, lm.smoothing, lm.center)], axis=1
    ).astype(np.float32)  # [N*, 3 + C]
    t_draw = int(rng.integers(0, diffusion.num_timesteps))
    t = t_draw if t is None else int(t)
    eps = rng.standard_normal(y.shape).astype(np.float32)  # [N*, 3 + C]
    drop = bool(rng.random() < config.guidance.drop_prob)
    y_t = diffusion.schedule.add_noise(y, t, eps, diffusion.w_diag.astype(np.float32)).astype(np.float32)  # [N*, 3 + C]
    return {"cond_x": cond_x, "y": y, "y_t": y_t, "eps": eps, "t": np.int64(t), "drop": np.bool_(drop)}


def diffusion_batch(items: list[dict[str, Any]], rngs: list[np.random.Generator], config: Config,
                    diffusion: LocalAnisotropicDiffusion, t: int | None = None) -> dict[str, Any]:
    """Batched diffusion examples with every index input (``cond_maps``: condition encoder,
    ``maps``: denoiser incl. ``cond_idx_s*`` / ``batch_s*``), built by
    ``diffssc_runtime.sparse.denoiser_inputs`` exactly as at inference."""
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs

    ex = [diffusion_example(it, rng, config, diffusion, t) for it, rng in zip(items, rngs)]
    cond_x = np.concatenate([e["cond_x"] for e in ex])
    cond_batch = batch_ids([e["cond_x"].shape[0] for e in ex])
    y_t = np.concatenate([e["y_t"] for e in ex])
    batch = batch_ids([e["y_t"].shape[0] for e in ex])
    cond = condition_inputs(cond_x, config.layout("condition", parts=1), batch=cond_batch)
    drop = np.array([bool(e["drop"]) for e in ex])
    maps = denoiser_inputs(y_t, cond, config.layout("denoiser", parts=1), batch=batch, drop=drop)
    return {
        "cond_x": cond_x, "cond_maps": training_maps(cond.pyramid.tensors, config.condition.unet.levels),
        "y_t": y_t, "eps": np.concatenate([e["eps"] for e in ex]),
        "t": np.array([e["t"] for e in ex], np.int64), "drop": drop, "batch": batch,
        "maps": training_maps(maps, config.denoiser.unet.levels),
        "sizes": [e["y_t"].shape[0] for e in ex],
    }


def refiner_batch(items: list[dict[str, Any]], rngs: list[np.random.Generator], config: Config) -> dict[str, Any]:
    """Refiner training input: GT points "corrupted like a diffusion output" (fast stand-in for
    real diffusion outputs): ``refiner.num_points`` GT points (cropped runs: ``upsample.total``
    per scene, then the crop box, the density of a completion) + N(0, ``input_noise``^2) metres,
    probabilities = softmax(logit map + N(0, ``logit_noise``^2)). Target: ``num_points * k``
    GT points (Chamfer). Returns ``x`` [N, 3 + C], ``batch``, ``maps``, ``targets`` (list)."""
    rc, c, lm = config.refiner, config.num_classes, config.diffusion.logit_map
    half = config.data.crop_size / 2
    count = config.upsample.total if half > 0 else rc.num_points  # cropped: the inference density
    xs, targets = [], []
    for item, rng in zip(items, rngs):
        gt, gl = item["gt_points"], item["gt_labels"]
        centre = crop_centre(item["scan"][:, :3], config, rng)
        idx = cropped_indices(subsample_indices(gt.shape[0], count, rng), gt, centre, half)
        centre = centre if idx.shape[0] < count else None  # fell back to the whole scene
        xyz = gt[idx] + rng.normal(0.0, rc.input_noise, (idx.shape[0], 3))
        logits = labels_to_logits(gl[idx], c, lm.smoothing, lm.center) + rng.normal(0.0, rc.logit_noise, (idx.shape[0], c))
        probs = softmax(logits)  # [N, C]
        xs.append(np.concatenate([xyz, probs], axis=1).astype(np.float32))
        tgt = subsample(gt, count * rc.k, rng)
        targets.append(tgt[in_crop(tgt, centre, half)].astype(np.float32))
    batch = batch_ids([x.shape[0] for x in xs])
    x = np.concatenate(xs)
    pyr = build_pyramid(x, rc.voxel_size, rc.unet.levels, batch=batch)
    return {"x": x, "batch": batch, "maps": training_maps(pyr.tensors, rc.unet.levels), "targets": targets, "sizes": [v.shape[0] for v in xs]}
