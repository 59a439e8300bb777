"""The DiffSSC scan-completion pipeline on numpy + onnxruntime (paper Fig. 2), no torch.

1. Segmentation: raw scan ``[N, 4]`` -> per-point logits (segmenter graph), or external
   labels / logits supplied by the caller (e.g. a Cylinder3D run).
2. Upsampling: the semantic scan ``[xyz, logits]`` is subsampled / duplicated to
   ``num_points * repeats`` points: the anchor of the reverse process.
3. Diffusion: the condition encoder runs once per scan; then the chosen sampler (DDPM, DDIM,
   DPM-Solver++; any step count) runs the denoiser graph, with kernel maps, voxelization and
   closest-condition queries rebuilt in numpy at every step because the points move.
   Classifier-free guidance runs the cond and uncond passes as ONE batch of two copies that
   share one kernel-map build.
4. Refinement: the refiner predicts ``k`` offsets per point; semantics propagate to the new
   points.
5. Output: visibility carving drops generated points in space the scan saw as free
   (:mod:`.visibility`); the per-class support gate drops generated points too far from the
   observation for their class (:mod:`.support_gate`, calibrated by ``diffssc calibrate``);
   the observed scan is merged in.

The sampler loop is ``diffssc_runtime.sampling.loop.residual_sample``, the same function the torch
reference runs.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .budget import ScanBudget, check_memory, scan_budget
from .errors import InputError
from .io.ssc import V_SPHERE_RADIUS, in_v_sphere
from .logits import labels_to_logits, softmax
from .model.bundle import ModelBundle
from .options import CompletionOptions
from .refinement import propagate
from .io.cloud import check_distinct, check_scan_array
from .sampling.distillation import off_distillation
from .sampling.guided import GuidedDenoiser
from .sampling.loop import residual_sample, seeded_noise
from .sparse.denoiser_inputs import ConditionIndex, condition_inputs, denoiser_inputs
from .sparse.neighbours import NearestIndex
from .stage_trace import StageTrace, timed
from .support_gate import support_mask
from .upsample import subsample_indices, upsample_scan
from .visibility import VisibilityConfig, free_space_mask

#: Scans with more points in range than this are subsampled (with a warning) before completion:
#: the segmenter needs about 8 KB per point (1M points: 8.2 GB peak), so this keeps a scan of
#: a 128-beam sensor whole and any larger cloud under about 2.5 GB.
MAX_INPUT_POINTS = 250_000


@dataclass
class Completion:
    """Result of one scan completion.

    Attributes:
        points: ``[M, 3]`` float32 completed points (refined when refinement ran).
        labels: ``[M]`` int64 learning classes (argmax of ``probs``).
        probs: ``[M, C]`` float32 class probabilities.
        input_points: ``[N, 3]`` the (cropped) input scan.  input_labels: ``[N]`` its labels.
        diffusion_points: ``[N*, 3]`` the sampler output before refinement (None if skipped).
        timings: seconds per stage.  settings: sampler, steps, guidance, seed.
        observed: how many leading rows of ``points`` are the observed (input) points; the rest
            were generated.
    """

    points: np.ndarray
    labels: np.ndarray
    probs: np.ndarray
    input_points: np.ndarray
    input_labels: np.ndarray
    diffusion_points: np.ndarray | None
    timings: dict[str, float] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    observed: int = 0

    def generated(self) -> np.ndarray:
        """``[M]`` bool: which completed points were generated (not observed)."""
        mask = np.ones(self.points.shape[0], bool)  # [M]
        mask[: self.observed] = False
        return mask


class Pipeline(ModelBundle):
    """Scan completion with an exported model folder (``diffssc export``): the loaded model
    (:class:`~diffssc_runtime.model.bundle.ModelBundle`, ``Pipeline.from_dir``) plus the stage
    runners below, each one graph or one numpy step of paper Fig. 2."""

    # -- stages --------------------------------------------------------------------------

    def prepare_scan(self, scan: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Validate a scan ``[N, >=3]`` and crop it to V_sphere; scans with more than
        ``MAX_INPUT_POINTS`` points in range are subsampled (with a warning) before any
        per-point work (the segmenter's memory grows with the points: about 8 KB each).

        Returns the scan ``[N', 4]`` float32 and the row of each kept point in the input ``[N']``."""
        scan = check_scan_array(scan)
        r = float(self.manifest.get("max_range", V_SPHERE_RADIUS))
        rows = np.flatnonzero(in_v_sphere(scan, r))  # [N']
        if rows.size == 0:
            far = float(np.linalg.norm(scan[:, :3], axis=1).min())
            raise InputError(f"no point of the scan lies within V_sphere ({r:g} m of the sensor; the closest is "
                             f"{far:.1f} m away): is it in the LiDAR frame, in metres?")
        check_distinct(scan[rows, :3])
        if rows.size > MAX_INPUT_POINTS:
            warnings.warn(
                f"scan has {rows.size} points within {r:g} m; subsampling to {MAX_INPUT_POINTS} "
                "(diffssc_runtime.pipeline.MAX_INPUT_POINTS)", stacklevel=2,
            )
            rows = rows[subsample_indices(rows.size, MAX_INPUT_POINTS, seed)]
        out = np.zeros((rows.size, 4), np.float32)  # [N', 4]; a scan without remission gets 0
        out[:, : min(scan.shape[1], 4)] = scan[rows, :4]
        return out, rows

    def segment(self, scan: np.ndarray) -> np.ndarray:
        """Segmenter graph: ``[N, 4]`` -> logits ``[N, C]``."""
        return self.sessions["segmenter"].run({"scan": scan, **self.pyramid("segmenter", scan)})["logits"]

    def external_logits(self, labels_or_logits: np.ndarray, n: int) -> np.ndarray:
        """Logits ``[N, C]`` from external per-point labels ``[N]`` or logits ``[N, C]``."""
        arr = np.asarray(labels_or_logits)
        if arr.shape[0] != n:
            raise InputError(f"external labels have {arr.shape[0]} rows, the scan has {n} points")
        if arr.ndim == 2:
            if arr.shape[1] != self.num_classes:
                raise InputError(f"external logits have {arr.shape[1]} classes, the model {self.num_classes}")
            return arr.astype(np.float32)
        return labels_to_logits(arr.astype(np.int64), self.num_classes, self.logit_map["smoothing"], self.logit_map["center"])

    def semantic_scan(self, scan: np.ndarray, logits: np.ndarray) -> np.ndarray:
        """The partial semantic scan ``[N, 3 + C]``: xyz + the one-hot of the segmenter's class
        scaled into the logit domain (paper Sec. Method; the configured logit map, as in
        training). Raw segmenter logits have another scale than the logit map the diffusion
        net was trained on, so both the condition and the anchor use the mapped one-hot."""
        labels = np.asarray(logits).argmax(axis=1).astype(np.int64)  # [N]
        mapped = labels_to_logits(labels, self.num_classes, self.logit_map["smoothing"], self.logit_map["center"])
        return np.concatenate([scan[:, :3], mapped], axis=1).astype(np.float32)  # [N, 3 + C]

    def condition_points(self, sem: np.ndarray, seed: int = 0) -> np.ndarray:
        """The partial semantic scan ``[N, 3 + C]`` subsampled to the trained condition size."""
        cond_max = int(self.manifest["configs"]["diffusion"]["condition"].get("max_points", sem.shape[0]))
        if sem.shape[0] <= cond_max:
            return sem
        return sem[subsample_indices(sem.shape[0], cond_max, seed)]

    def diffusion_inputs(
        self, scan: np.ndarray, logits: np.ndarray, seed: int = 0,
        num_points: int | None = None, repeats: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The anchor ``[N*, 3 + C]`` (the semantic scan upsampled, the residual origin of the
        reverse process) and the condition points ``[N_c, 3 + C]`` of a prepared scan with its
        segmenter logits; ``num_points`` / ``repeats`` default to the manifest's (as trained)."""
        sem = self.semantic_scan(scan, logits)  # [N, 3 + C]
        n, r = self.upsample_size(num_points, repeats)
        return upsample_scan(sem, n, r, seed), self.condition_points(sem, seed)

    def encode_condition(self, cond_x: np.ndarray) -> tuple[np.ndarray, ConditionIndex]:
        """Condition graph (once per scan): ``[N_c, 3 + C]`` -> the denoiser's condition rows
        ``[S, M_c + 1, H]`` (every fusion stage's condition MLP, NULL row last) + index."""
        cond = condition_inputs(cond_x, self.layouts["condition"], workers=self.threads)
        rows = self.sessions["condition"].run({"cond_x": cond_x, **cond.pyramid.tensors})["cond_rows"]
        return rows, cond

    def graph_feeds(self, scan: np.ndarray, seed: int = 0, num_points: int | None = None,
                    repeats: int | None = None) -> dict[str, dict[str, np.ndarray]]:
        """The inputs of each of the four graphs on one scan, exactly as a completion builds them
        (the denoiser's at a mid-schedule ``t`` on the noised anchor of ``num_points x repeats``
        points, default the manifest's; the refiner's on the anchor with softmax probabilities):
        what ``diffssc verify`` compares and ``bench step`` times."""
        scan, _ = self.prepare_scan(scan, seed)
        seg = {"scan": scan, **self.pyramid("segmenter", scan)}
        logits = self.sessions["segmenter"].run(seg)["logits"]
        anchor, cond_x = self.diffusion_inputs(scan, logits, seed, num_points, repeats)
        cond_rows, cond = self.encode_condition(cond_x)  # [S, M_c + 1, H]
        cnd = {"cond_x": cond_x, **cond.pyramid.tensors}
        t = self.schedule.num_timesteps // 2
        noise = np.random.default_rng(seed).standard_normal(anchor.shape)  # [N*, 3 + C]
        y_t = self.schedule.add_noise(anchor, t, noise, self.w_diag).astype(np.float32)  # [N*, 3 + C]
        den = {"y_t": y_t, "t": np.array([t], np.int64), "cond_rows": cond_rows,
               **denoiser_inputs(y_t, cond, self.layouts["denoiser"])}
        x = np.concatenate([anchor[:, :3], softmax(anchor[:, 3:])], axis=1).astype(np.float32)  # [N*, 3 + C]
        ref = {"x": x, **self.pyramid("refiner", x)}
        return {"segmenter": seg, "condition": cnd, "denoiser": den, "refiner": ref}

    def raw_denoiser(self, cond_rows: np.ndarray, cond: ConditionIndex, guidance: float = 1.0,
                     timer: dict[str, float] | None = None) -> GuidedDenoiser:
        """``raw_denoise(y_t, t) -> eps`` on absolute samples through the denoiser graph, with
        classifier-free guidance ``w`` (``GuidedDenoiser``: with ``w != 1`` one call runs the cond
        and NULL copies as one batch sharing one kernel-map build). The condition rows are the
        same at every step: with IOBinding (GPU providers) they stay on the device for the whole
        loop. ``timer`` gets ``numpy_s`` (index inputs) and ``ort_s`` (the graph)."""
        session = self.sessions["denoiser"]
        fixed = session.resident({"cond_rows": cond_rows})

        def run(y_t: np.ndarray, t: int, copies: int, maps: dict[str, np.ndarray]) -> np.ndarray:
            y32 = y_t.astype(np.float32)  # [N, 3 + C], a C-contiguous copy
            y_in = y32 if copies == 1 else np.tile(y32, (copies, 1))  # [copies N, 3 + C]
            feed = {"y_t": y_in, "t": np.array([t], np.int64), **maps}
            return session.run(feed, fixed)["eps"].astype(np.float64)  # [copies N, 3 + C]

        return GuidedDenoiser(run, cond, self.layouts["denoiser"], guidance, timer=timer, net_key="ort_s")

    def check_options(self, opts: CompletionOptions) -> ScanBudget:
        """The estimated cost of one completion; refuses, before any work (:mod:`.budget`), the
        sampler and step count this model cannot run and an anchor beyond the memory available."""
        if opts.diffusion:
            self.sampler(opts.sampler, opts.steps)
        w = self.guidance_weight(opts.guidance)
        copies = 2 if opts.diffusion and w != 1.0 else 1
        return check_memory(scan_budget(self.manifest, *self.upsample_size(opts.num_points, opts.repeats), copies))

    def diffuse(self, anchor: np.ndarray, cond_rows: np.ndarray, cond: ConditionIndex, sampler,  # noqa: ANN001
                guidance: float, seed: int, timer: dict[str, float] | None = None,
                progress: Callable[[int, int], None] | None = None) -> np.ndarray:
        """The reverse process around ``anchor`` ``[N*, 3 + C]`` -> ``y_0`` (float64)."""
        start, step_noise = seeded_noise(seed)
        raw = self.raw_denoiser(cond_rows, cond, guidance, timer)
        return residual_sample(raw, anchor.astype(np.float64), start(anchor.shape), sampler, self.w_diag, step_noise,
                               progress)

    def refine(self, xyz: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Refiner graph: k offsets per point; points ``[N k, 3]`` and propagated probs."""
        x = np.concatenate([xyz, probs], axis=1).astype(np.float32)  # [N, 3 + C]
        offsets = self.sessions["refiner"].run({"x": x, **self.pyramid("refiner", x)})["offsets"]  # [N, k, 3]
        pts, new_probs = propagate(xyz, probs, offsets)  # [N k, 3], [N k, C]
        return pts.astype(np.float32), new_probs

    # -- the whole pipeline --------------------------------------------------------------

    def complete(self, points: np.ndarray, options: CompletionOptions | None = None,
                 labels: np.ndarray | None = None, progress: Callable[[int, int], None] | None = None,
                 visibility: VisibilityConfig | None = None) -> Completion:
        """Complete one scan, stage by stage (paper Fig. 2).

        Args:
            points: ``[N, 4]`` (x, y, z, remission) or ``[N, 3]`` in the LiDAR frame, metres.
            options: the settings (:class:`CompletionOptions`; default: the manifest's).
            labels: external per-point labels ``[N]`` or logits ``[N, C]`` replacing the
                segmenter (rows must match ``points`` before cropping).
            progress: ``progress(step, total)`` after every denoiser call.
            visibility: range-image resolution and margin of the carving (defaults).
        """
        opts = options or CompletionOptions()
        self.check_options(opts)
        trace = StageTrace({}, {})
        timings, settings = trace.timings, trace.settings
        t0 = time.perf_counter()
        with timed(timings, "segmentation_s"):
            scan, logits = self._observe(points, labels, opts.seed)  # [N, 4], [N, C]
        input_labels = logits.argmax(axis=1).astype(np.int64)  # [N]
        input_probs = softmax(logits)  # [N, C]
        settings.update({"seed": opts.seed, "stages": opts.stages, "points_in": int(scan.shape[0])})
        if opts.stages == "input":
            timings["total_s"] = time.perf_counter() - t0
            return Completion(scan[:, :3].copy(), input_labels, input_probs, scan[:, :3], input_labels, None,
                              timings, settings, observed=int(scan.shape[0]))
        y0_xyz, y0_logits, diffusion_points = self._generate(scan, logits, opts, trace, progress)
        probs = softmax(y0_logits)  # [M, C]
        out_pts = y0_xyz.astype(np.float32)  # [M, 3]
        if opts.refine:
            with timed(timings, "refinement_s"):
                out_pts, probs = self.refine(out_pts, probs)  # [M k, 3], [M k, C]
        out_pts, probs = self._filter(scan, input_probs, out_pts, probs, opts, visibility, trace)
        settings["merge_input"] = bool(opts.merge_input)
        if opts.merge_input:
            out_pts = np.concatenate([scan[:, :3], out_pts]).astype(np.float32)  # [N + M, 3]
            probs = np.concatenate([input_probs, probs]).astype(np.float32)  # [N + M, C]
        timings["total_s"] = time.perf_counter() - t0
        return Completion(
            points=out_pts, labels=probs.argmax(axis=1).astype(np.int64), probs=probs,
            input_points=scan[:, :3], input_labels=input_labels,
            diffusion_points=diffusion_points, timings=timings, settings=settings,
            observed=int(scan.shape[0]) if opts.merge_input else 0,
        )

    def _observe(self, points: np.ndarray, labels: np.ndarray | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Stage 1: the prepared scan ``[N, 4]`` and its logits ``[N, C]`` (segmenter or external)."""
        raw = np.asarray(points)
        scan, rows = self.prepare_scan(raw, seed)
        if labels is None:
            return scan, self.segment(scan)
        labels = np.asarray(labels)
        if labels.shape[0] != raw.shape[0]:
            raise InputError(f"external labels have {labels.shape[0]} rows, the scan has {raw.shape[0]} points")
        return scan, self.external_logits(labels[rows], scan.shape[0])

    def _generate(self, scan: np.ndarray, logits: np.ndarray, opts: CompletionOptions, trace: "StageTrace",
                  progress: Callable[[int, int], None] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Stages 2-3: upsample to the anchor, then (unless skipped) encode the condition and run
        the reverse process. Returns xyz ``[N*, 3]``, logits ``[N*, C]`` and the diffusion points."""
        settings, timings = trace.settings, trace.timings
        num_points, repeats = self.upsample_size(opts.num_points, opts.repeats)
        anchor, cond_x = self.diffusion_inputs(scan, logits, opts.seed, num_points, repeats)  # [N*, 3 + C], [N_c, 3 + C]
        settings.update({"num_points": num_points, "repeats": repeats})
        if not opts.diffusion:
            return anchor[:, :3], anchor[:, 3:], None
        smp = self.sampler(opts.sampler, opts.steps)
        w = self.guidance_weight(opts.guidance)
        settings.update({"sampler": smp.config.name, "steps": smp.num_steps, "guidance": w})
        if (why := off_distillation(self.manifest, smp, w)) is not None:
            warnings.warn(why, stacklevel=2)
        with timed(timings, "condition_s"):
            cond_rows, cond = self.encode_condition(cond_x)
        with timed(timings, "diffusion_s"):
            y0 = self.diffuse(anchor, cond_rows, cond, smp, w, opts.seed, timings, progress)  # [N*, 3 + C]
        y0_xyz = y0[:, :3].astype(np.float32)
        return y0_xyz, y0[:, 3:], y0_xyz

    def _filter(self, scan: np.ndarray, input_probs: np.ndarray, out_pts: np.ndarray, probs: np.ndarray,
                opts: CompletionOptions, visibility: VisibilityConfig | None, trace: "StageTrace"
                ) -> tuple[np.ndarray, np.ndarray]:
        """Stage 5: visibility carving, then the generated points' semantics and support gate."""
        settings, timings = trace.settings, trace.timings
        settings["carve"] = bool(opts.carve)
        if opts.carve:
            with timed(timings, "carving_s"):
                keep = ~free_space_mask(scan[:, :3], out_pts, visibility)  # [M]
                out_pts, probs = out_pts[keep], probs[keep]
            settings["carved_points"] = int(keep.size - keep.sum())
        settings["semantics"] = opts.semantics
        use_gate = bool(opts.gate) and self.support_gate is not None
        settings["gate"] = use_gate
        t5 = time.perf_counter()
        if (opts.semantics == "nearest-observed" or use_gate) and out_pts.shape[0]:
            nearest, dist = NearestIndex(scan[:, :3], self.threads).query(out_pts)  # [M] closest observed point, m
            if opts.semantics == "nearest-observed":
                probs = input_probs[nearest]  # [M, C]
        if use_gate:
            keep = np.ones(0, bool)
            if out_pts.shape[0]:
                keep = support_mask(dist, probs.argmax(axis=1), self.support_gate)  # [M]
                out_pts, probs = out_pts[keep], probs[keep]
            settings["gated_points"] = int(keep.size - keep.sum())
            timings["gate_s"] = time.perf_counter() - t5
        return out_pts, probs
