"""Scan completion with an imported LiDiff-family model, on numpy + onnxruntime (no torch, no
MinkowskiEngine, no GPU): LiDiff's completion pipeline step by step (docs/lidiff.md).

1. Keep the points between ``min_range`` (3.5 m) and ``max_range`` (50 m) of the sensor; farthest
   point sampling to ``num_points / repeats`` points (18 000), repeated ``repeats`` (10) times:
   ``x_init`` ``[N*, 3]``.
2. Encode the partial scan (``x_init``) and the all-zero cloud of classifier-free guidance once.
3. ``x = x_init + z``; per DPM-Solver++ timestep: ``eps = eps_u + w (eps_c - eps_u)`` from one
   denoiser call over both copies, and ``x = x_init + step(eps, x - x_init)``
   (:mod:`.sampler`).
4. Keep the points within ``max_range`` and between ``mean(z) - 2 std(z)`` and ``max(z)`` of
   ``x_init``; the refinement net adds ``k`` (6) offset points per point.
5. Classes: the geometry-only nets have none. With a segmenter (copied at import from a diffssc
   model, ``--segmenter``) or ``--labels`` the input points are labelled and each output point
   takes the class of its nearest input point; otherwise every point is ``unlabeled``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..budget import ScanBudget, anchor_budget, check_memory
from ..errors import InputError
from ..io import classes
from ..logits import softmax
from ..model.manifest import graph_files
from ..model.sessions import GraphSession, SessionOptions
from ..options import CompletionOptions
from ..pipeline import Completion
from ..io.cloud import check_distinct, check_scan_array
from ..sampling.loop import seeded_noise
from ..sparse.pyramid import PyramidLayout, pyramid_plans
from .inputs import EncoderIndex, denoiser_inputs, encoder_inputs, lidiff_levels
from .manifest import read_lidiff_manifest
from .sampler import VPDPMSolver, VPSolverConfig

__all__ = ["LidiffPipeline", "farthest_point_sample"]

#: Points repeated per sampled partial point (LiDiff: ``scan.repeat(10, 1)``).
REPEATS = 10
#: Peak memory per anchor point and channel of the widest layer (256) per copy: the benchmark's
#: 6.9-7.0 GB at 180k points and two copies (docs/benchmarks.md), over ``budget.BASE_BYTES``.
LIDIFF_CHANNEL_BYTES = 71
#: Options with no meaning for LiDiff's pipeline: refused when set away from their defaults.
_FIXED = {"merge_input": "--generated-only", "carve": "--no-carve", "semantics": "--semantics", "gate": "--no-gate"}


def farthest_point_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Rows of ``count`` points of ``points`` ``[N, 3]`` by farthest point sampling from row 0
    (as Open3D's ``farthest_point_down_sample``). Each new point can only lower the distances
    of points closer to it than the current maximum, so only those (a KD-tree ball) are updated."""
    from scipy.spatial import cKDTree

    n = points.shape[0]
    if count >= n:
        return np.arange(n, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64)
    tree = cKDTree(pts)
    dist = np.full(n, np.inf)
    rows = np.empty(count, dtype=np.int64)
    row = 0
    for i in range(count):
        rows[i] = row
        radius = np.sqrt(dist[row]) if np.isfinite(dist[row]) else np.inf
        near = np.arange(n) if not np.isfinite(radius) else np.asarray(tree.query_ball_point(pts[row], radius), np.int64)
        d = ((pts[near] - pts[row]) ** 2).sum(axis=1)
        dist[near] = np.minimum(dist[near], d)
        row = int(np.argmax(dist))
    return rows


@dataclass(frozen=True)
class _Segmenter:
    """A diffssc segmenter graph copied into the model folder at import."""

    session: GraphSession
    graph: dict[str, Any]
    num_classes: int

    def logits(self, scan: np.ndarray) -> np.ndarray:
        pyr = PyramidLayout.from_manifest(self.graph).build(scan).tensors
        return self.session.run({"scan": scan, **pyr})["logits"]  # [N, C]


class LidiffPipeline:
    """An imported model folder (``diffssc import lidiff``) with the interface of
    ``diffssc_runtime.pipeline.Pipeline`` that dataset runs use (``complete``,
    ``check_options``, ``manifest``, ``precision``, ``support_gate``)."""

    support_gate = None

    def __init__(self, manifest: dict[str, Any], sessions: dict[str, GraphSession], segmenter: _Segmenter | None,
                 precision: str = "fp32") -> None:
        self.manifest, self.sessions, self.segmenter, self.precision = manifest, sessions, segmenter, precision
        self.resolution = float(manifest["resolution"])
        self.part_channels = int(manifest["widths"][4])
        self.parts = int(manifest["plan_parts"])  # of every conv plan, as exported

    @classmethod
    def from_dir(cls, model_dir: str | Path, threads: int | None = None, provider: str = "cpu",
                 load_gate: bool = True, precision: str = "fp32", cpu_arena: str = "shared",
                 io_binding: bool | None = None) -> "LidiffPipeline":
        """Load the folder's graphs at ``precision`` (fp32, or a variant written by ``diffssc
        export --model DIR --precision int8``; sha256, weight types and embedded manifest checked);
        ``load_gate`` is accepted for the interface (these models have no support gate)."""
        del load_gate
        model_dir = Path(model_dir)
        manifest = read_lidiff_manifest(model_dir)
        options = SessionOptions(threads, provider, cpu_arena, precision, io_binding)
        files = graph_files(manifest, model_dir, precision, tuple(manifest["graphs"]))
        sessions = {name: GraphSession(model_dir / f, manifest, options, precision) for name, f in files.items()}
        seg = None
        if manifest.get("segmenter"):
            from ..model.manifest import read_manifest

            folder = model_dir / manifest["segmenter"]["folder"]
            seg_manifest = read_manifest(folder)
            graph = seg_manifest["graphs"]["segmenter"]
            seg = _Segmenter(GraphSession(folder / graph["file"], seg_manifest, options), graph,
                             int(seg_manifest["num_classes"]))
        return cls(manifest, sessions, seg, precision)

    # -- settings ----------------------------------------------------------------------------

    def _check(self, opts: CompletionOptions) -> tuple[VPSolverConfig, float, int, int]:
        """The solver, guidance weight, anchor size and repeats of ``opts`` (refusing options
        these models do not have)."""
        defaults = CompletionOptions()
        for name, flag in _FIXED.items():
            if getattr(opts, name) != getattr(defaults, name):
                raise InputError(f"{flag} has no effect on an imported LiDiff model (its pipeline keeps the "
                                 "generated points only, labelled by the nearest input point); leave it out")
        if opts.sampler not in (None, "dpmsolver++"):
            raise InputError(f"--sampler {opts.sampler}: an imported LiDiff model samples with its DPM-Solver++ "
                             "(diffusers' multistep scheduler, as trained); leave --sampler out")
        if opts.stages == "no-diffusion":
            raise InputError("--stages no-diffusion: LiDiff's refinement net refines the diffusion output only; "
                             "choose full, no-refine or input")
        if opts.stages == "full" and "refiner" not in self.sessions:
            raise InputError("this imported model has no refinement net (import it with --refine); "
                             "use --stages no-refine")
        cfg = dict(self.manifest["solver"])
        if opts.steps is not None:
            cfg["steps"] = int(opts.steps)
        solver = VPSolverConfig(**cfg)
        w = float(self.manifest["guidance"] if opts.guidance is None else opts.guidance)
        repeats = int(opts.repeats or REPEATS)
        anchor = int(opts.num_points or self.manifest["num_points"])
        if anchor < repeats:
            raise InputError(f"--points {anchor} must be at least --repeats {repeats}")
        return solver, w, anchor, repeats

    def check_options(self, opts: CompletionOptions) -> ScanBudget:
        """The estimated cost of one completion; refuses bad options before any work."""
        _, w, anchor, _ = self._check(opts)
        k = int(self.manifest.get("up_factor", 1)) if opts.stages == "full" else 1
        copies = 1 if w == 1.0 else 2
        return check_memory(anchor_budget(anchor, self.part_channels, copies, k, classes.NUM_CLASSES,
                                          LIDIFF_CHANNEL_BYTES))

    # -- stages ------------------------------------------------------------------------------

    def prepare(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The scan ``[N', 4]`` float32 between ``min_range`` and ``max_range`` and its rows."""
        scan = check_scan_array(points)
        r = np.linalg.norm(scan[:, :3].astype(np.float64), axis=1)
        lo, hi = float(self.manifest["min_range"]), float(self.manifest["max_range"])
        rows = np.flatnonzero((r < hi) & (r > lo))
        if rows.size == 0:
            raise InputError(f"no point of the scan lies between {lo:g} and {hi:g} m of the sensor: is it in the "
                             "LiDAR frame, in metres?")
        check_distinct(scan[rows, :3])
        out = np.zeros((rows.size, 4), np.float32)
        out[:, : min(scan.shape[1], 4)] = scan[rows, :4]
        return out, rows

    def encode(self, points: np.ndarray) -> tuple[EncoderIndex, np.ndarray]:
        """The encoder graph over a condition cloud: its index and output rows ``[M_16, cs4]``."""
        enc = encoder_inputs(points, self.resolution, self.parts)
        return enc, self._run_on_points("encoder", points, enc.pyramid.tensors)["part_feats"]

    def _run_on_points(self, graph: str, points: np.ndarray, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run ``graph`` (encoder or refiner) on ``points`` and the pyramid tensors it takes."""
        session = self.sessions[graph]
        feed = {n: tensors[n] for n in session.input_names if n != "points"}
        return session.run({"points": points.astype(np.float32), **feed})

    def denoise(self, x_init: np.ndarray, solver: VPDPMSolver, w: float, seed: int,
                progress: Callable[[int, int], None] | None = None) -> np.ndarray:
        """The DPM-Solver++ loop around ``x_init`` ``[N*, 3]`` (float64 result)."""
        conds = [self.encode(x_init)]
        if w != 1.0:  # the unconditional cloud: all points at the origin, one voxel
            conds.append(self.encode(np.zeros((1, 3), np.float32)))
        encoders = [c[0] for c in conds]
        feats = np.concatenate([c[1] for c in conds]).astype(np.float32)  # [R, cs4]
        start, step_noise = seeded_noise(seed)
        n = x_init.shape[0]
        x0 = x_init.astype(np.float64)
        x = x0 + start(x0.shape)
        total = len(solver.timesteps)
        for i, t in enumerate(solver.timesteps):
            feed = denoiser_inputs(x, encoders, self.resolution, self.parts)
            xt = np.tile(x.astype(np.float32), (len(conds), 1))  # [copies N*, 3]
            eps = self.sessions["denoiser"].run({"x_t": xt, "t": np.array([t], np.int64), "part_feats": feats,
                                                 **feed})["eps"].astype(np.float64)
            eps = eps[:n] if len(conds) == 1 else eps[n:] + w * (eps[:n] - eps[n:])
            noise = step_noise(i, x.shape) if solver.needs_noise() else None
            x = x0 + solver.step(eps, x - x0, noise)
            if progress is not None:
                progress(i + 1, total)
        return x

    def postprocess(self, x: np.ndarray, x_init: np.ndarray) -> np.ndarray:
        """LiDiff's crop of the sampled points: within ``max_range``, z between
        ``mean - 2 std`` (unbiased) and the max of ``x_init``."""
        z = x_init[:, 2].astype(np.float64)
        keep = (np.linalg.norm(x, axis=1) < float(self.manifest["max_range"]))
        keep &= (x[:, 2] < z.max()) & (x[:, 2] > z.mean() - 2 * z.std(ddof=1))
        return x[keep].astype(np.float32)

    def refine(self, points: np.ndarray) -> np.ndarray:
        """The refinement graph: ``k`` points per point ``[M k, 3]``."""
        tensors = pyramid_plans(lidiff_levels(points, self.resolution), 1, self.parts).tensors
        offsets = self._run_on_points("refiner", points, tensors)["offsets"]
        k = int(self.manifest.get("up_factor", 6))
        return (points[:, None, :] + offsets.reshape(-1, k, 3)).reshape(-1, 3).astype(np.float32)

    def label(self, scan: np.ndarray, rows: np.ndarray, external: np.ndarray | None, n_raw: int) -> np.ndarray:
        """Class probabilities ``[N', C]`` of the prepared input points: external labels or
        logits of the raw scan, the segmenter, or ``unlabeled``."""
        c = classes.NUM_CLASSES
        if external is not None:
            arr = np.asarray(external)
            if arr.shape[0] != n_raw:
                raise InputError(f"--labels has {arr.shape[0]} rows, the scan has {n_raw} points")
            lab = arr[rows].argmax(axis=1) if arr.ndim == 2 else arr[rows].astype(np.int64)
            return np.eye(c, dtype=np.float32)[np.clip(lab, 0, c - 1)]
        if self.segmenter is not None:
            return softmax(self.segmenter.logits(scan)).astype(np.float32)
        return np.eye(c, dtype=np.float32)[np.zeros(scan.shape[0], np.int64)]

    # -- the whole pipeline ------------------------------------------------------------------

    def complete(self, points: np.ndarray, options: CompletionOptions | None = None,
                 labels: np.ndarray | None = None, progress: Callable[[int, int], None] | None = None) -> Completion:
        """Complete one raw scan ``[N, >=3]`` (see the module docstring)."""
        from scipy.spatial import cKDTree

        opts = options or CompletionOptions()
        cfg, w, anchor, repeats = self._check(opts)
        t0 = time.perf_counter()
        scan, rows = self.prepare(points)
        probs_in = self.label(scan, rows, labels, int(np.asarray(points).shape[0]))  # [N', C]
        timings: dict[str, float] = {"segment_s": time.perf_counter() - t0}
        diffusion_pts = None
        out = scan[:, :3].copy()
        if opts.stages != "input":
            t1 = time.perf_counter()
            sampled = scan[farthest_point_sample(scan[:, :3], anchor // repeats), :3]
            x_init = np.tile(sampled, (repeats, 1))  # [N*, 3]
            x = self.denoise(x_init, VPDPMSolver(cfg), w, opts.seed, progress)
            diffusion_pts = out = self.postprocess(x, x_init)
            timings["diffusion_s"] = time.perf_counter() - t1
            if opts.stages == "full":
                t2 = time.perf_counter()
                out = self.refine(out)
                timings["refine_s"] = time.perf_counter() - t2
        nearest = cKDTree(scan[:, :3]).query(out, k=1)[1]  # [M]
        probs = probs_in[nearest]
        timings["total_s"] = time.perf_counter() - t0
        settings = {"model": self.manifest["layout"], "sampler": f"dpmsolver++ {cfg.algorithm}", "steps": cfg.steps,
                    "guidance": w, "seed": opts.seed, "stages": opts.stages, "num_points": anchor, "repeats": repeats}
        return Completion(out.astype(np.float32), probs.argmax(axis=1).astype(np.int64), probs, scan[:, :3],
                          probs_in.argmax(axis=1).astype(np.int64), diffusion_pts, timings, settings)

