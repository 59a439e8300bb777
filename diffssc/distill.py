"""Step distillation of the diffusion net: the teacher's chain and the student's batches.

``diffssc train distill --config FILE --data DIR --out RUN`` (``diffssc.tasks.DistillTask``)
trains a student that reaches, in ``S`` DDIM steps, where the teacher's deterministic sampler
reaches in ``N = k S`` (docs/sampler_derivation.md, Sec. 7; the target math is
``diffssc_runtime.sampling.distillation``, shared with the tests). One training example is one cropped
scene as a completion sees it:

- the condition (the cropped partial scan with GT-noisy logits, as the teacher was trained) and
  the anchor (the whole scan upsampled to ``upsample.num_points`` and tiled ``repeats`` times,
  then cropped to the box: the density of a completion);
- the start ``x_T = sigma_{t_0} z``, exactly as a completion starts;
- the teacher's chain from there (guided with ``distill.teacher_guidance``), kept at the student's
  timesteps; every student step of the chain is one scan of the student's batch, with its
  target unit noise ``eps_target`` (Eq. D1).

So the student trains on the states its own deploy loop would see if it followed the teacher
exactly, and the first one is the deploy start itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffssc_runtime.errors import InputError
from diffssc_runtime.logits import labels_to_logits
from diffssc_runtime.sampling.distillation import (
    StudentGrid,
    step_weights,
    student_grid,
    student_targets,
    teacher_states,
)
from diffssc_runtime.sampling.loop import ResidualAdapter, initial_sample
from diffssc_runtime.sampling.samplers import Sampler
from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs
from diffssc_runtime.upsample import subsample_indices

from .checkpoint import find_checkpoint, load_checkpoint
from .config import Config
from .data import batch_ids, cropped_indices, training_condition
from .diffusion import LocalAnisotropicDiffusion
from .models import DiffusionModel
from .models.denoiser import DenoiserAdapter, maps_to_torch
from .sparse import training_maps

__all__ = ["Teacher", "load_teacher", "distill_example", "distill_batch"]


class Teacher:
    """The frozen teacher and its deterministic sampler (``distill.teacher_sampler``)."""

    def __init__(self, model: DiffusionModel, config: Config, student: Config) -> None:
        self.model, self.config = model.eval(), config
        self.diffusion = LocalAnisotropicDiffusion(config.diffusion)
        self.sampler: Sampler = self.diffusion.make_sampler(student.distill.teacher_sampler)
        scfg = student.sampler
        if scfg.name != "ddim" or float(scfg.eta) != 0.0:
            raise InputError(f"the student's sampler (config 'sampler') must be ddim with eta 0, got {scfg.to_dict()}")
        if scfg.timestep_spacing != self.sampler.config.timestep_spacing:
            raise InputError("the student's sampler must use the teacher's timestep_spacing "
                             f"({self.sampler.config.timestep_spacing}), got {scfg.timestep_spacing}")
        self.grid: StudentGrid = student_grid(self.sampler, scfg.steps)
        self.guidance = float(student.distill.teacher_guidance)  # folded into the student
        if float(student.guidance.weight) != 1.0:
            raise InputError(f"the student runs one pass per step (the teacher's guidance weight {self.guidance} is "
                             f"folded into it): set guidance.weight to 1.0 in its config, got {student.guidance.weight}")
        self.w_diag = torch.from_numpy(self.diffusion.w_diag.astype(np.float32))  # [3 + C]

    @torch.no_grad()
    def states(self, cond_x: np.ndarray, cond_batch: np.ndarray, anchor: np.ndarray, batch: np.ndarray,
               z: np.ndarray) -> list[Tensor]:
        """The teacher's chain over a batch of scenes, whitened, at the student's timesteps and
        at the end: ``S + 1`` tensors ``[N*, 3 + C]``."""
        cfg = self.config
        cond = condition_inputs(cond_x, cfg.layout("condition", parts=1), batch=cond_batch)
        cond_rows = self.model.encode(torch.from_numpy(cond_x), maps_to_torch(cond.pyramid.tensors))
        raw = DenoiserAdapter(self.model.denoiser, cond_rows, cond, cfg.layout("denoiser", parts=1), self.guidance, batch)
        adapter = ResidualAdapter(torch.from_numpy(anchor), self.w_diag)
        x_T = initial_sample(self.sampler.init_noise_sigma, torch.from_numpy(z))  # [N*, 3 + C]
        return teacher_states(adapter.wrap(raw), x_T, self.sampler, self.grid)


def load_teacher(config: Config) -> Teacher:
    """The teacher of ``config.distill.teacher``; refused when it is unset or another architecture."""
    if not config.distill.teacher:
        raise InputError("distill.teacher is not set: name the teacher's diffusion checkpoint in the config "
                         "(e.g. \"models/diffssc-synth-cpu/checkpoints\")")
    folder = find_checkpoint(config.distill.teacher, "diffusion")
    ck = load_checkpoint(folder, with_state=False)
    if ck.net and ck.net != "diffusion":
        raise InputError(f"distill.teacher: {folder} holds a {ck.net!r} checkpoint, not a diffusion net")
    for section in ("denoiser", "condition", "diffusion", "num_classes"):
        if getattr(ck.config, section) != getattr(config, section):
            raise InputError(f"distill.teacher: {folder} has another {section} section than this config; the "
                             "student is the teacher's architecture (copy the teacher's config as the base)")
    model = DiffusionModel(ck.config)
    model.load_state_dict(ck.weights)
    return Teacher(model, ck.config, config)


def distill_example(item: dict[str, Any], rng: np.random.Generator, config: Config) -> dict[str, np.ndarray]:
    """One cropped scene as a completion sees it: ``cond_x`` [N_c, 3 + C], the ``anchor``
    [N*, 3 + C] (the whole scan upsampled as ``diffssc_runtime.upsample.upsample_scan`` does,
    then cropped to the box) and the start noise ``z`` [N*, 3 + C]."""
    c, lm, dc = config.num_classes, config.diffusion.logit_map, config.data
    cond_x, centre = training_condition(item, rng, config)
    scan = item["scan"]
    idx = subsample_indices(scan.shape[0], config.upsample.num_points, rng)
    idx = cropped_indices(idx, scan, centre, dc.crop_size / 2)
    logits = labels_to_logits(item["labels"][idx], c, lm.smoothing, lm.center)
    logits = logits + rng.normal(0.0, config.guidance.cond_logit_noise, logits.shape)
    base = np.concatenate([scan[idx, :3], logits], axis=1).astype(np.float32)  # [n, 3 + C]
    anchor = np.tile(base, (config.upsample.repeats, 1))  # [n repeats, 3 + C]
    z = rng.standard_normal(anchor.shape).astype(np.float32)  # [N*, 3 + C]
    return {"cond_x": cond_x, "anchor": anchor, "z": z}


def distill_batch(items: list[dict[str, Any]], rngs: list[np.random.Generator], config: Config,
                  teacher: Teacher) -> dict[str, Any]:
    """The student's batch: every student step of every scene's teacher chain is one scan
    (scene-major), with ``y_t`` = the teacher's state in absolute coordinates, its timestep,
    ``eps`` = Eq. (D1)'s target and ``step_weight`` = its loss weight (``distill.step_weight``).
    The condition of a scene is repeated for each of its steps."""
    ex = [distill_example(it, rng, config) for it, rng in zip(items, rngs)]
    cat = np.concatenate
    cond_x, anchor, z = (cat([e[k] for e in ex]) for k in ("cond_x", "anchor", "z"))
    cond_sizes, sizes = [e["cond_x"].shape[0] for e in ex], [e["anchor"].shape[0] for e in ex]
    states = teacher.states(cond_x, batch_ids(cond_sizes), anchor, batch_ids(sizes), z)
    steps = student_targets(states, teacher.grid)  # [(t, x_t, eps)] over the batch
    w = teacher.w_diag.numpy()
    weights = step_weights(teacher.grid, config.distill.step_weight)  # [S]
    y_t, eps, ts, conds, scan_sizes, cond_scan_sizes = [], [], [], [], [], []
    starts = np.cumsum([0, *sizes])
    cstarts = np.cumsum([0, *cond_sizes])
    for b in range(len(ex)):
        rows = slice(int(starts[b]), int(starts[b + 1]))
        for t, x_t, target in steps:
            y_t.append(ex[b]["anchor"] + w * x_t[rows].numpy())  # [n_b, 3 + C]
            eps.append(target[rows].numpy())
            ts.append(t)
            conds.append(cond_x[int(cstarts[b]):int(cstarts[b + 1])])
            scan_sizes.append(sizes[b])
            cond_scan_sizes.append(cond_sizes[b])
    y_all = cat(y_t).astype(np.float32)  # [B S n, 3 + C]
    cond_all = cat(conds).astype(np.float32)  # [B S n_c, 3 + C]
    cond = condition_inputs(cond_all, config.layout("condition", parts=1), batch=batch_ids(cond_scan_sizes))
    batch = batch_ids(scan_sizes)
    drop = np.zeros(len(scan_sizes), dtype=bool)  # the student is conditioned: guidance is folded in
    maps = denoiser_inputs(y_all, cond, config.layout("denoiser", parts=1), batch=batch, drop=drop)
    return {
        "cond_x": cond_all, "cond_maps": training_maps(cond.pyramid.tensors, config.condition.unet.levels),
        "y_t": y_all, "eps": cat(eps).astype(np.float32), "t": np.asarray(ts, np.int64), "drop": drop,
        "batch": batch, "maps": training_maps(maps, config.denoiser.unet.levels), "sizes": scan_sizes,
        "step_weight": np.tile(weights, len(ex)).astype(np.float32),  # [B S], scene-major as the scans
    }
