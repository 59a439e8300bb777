"""`diffssc verify MODEL_DIR --checkpoints DIR`: export-and-verify (docs/design.md, habit 7).

1. Per graph: torch vs onnxruntime (2 threads) on random inputs (the spec's dummy builder) and
   on a real scan (the shared SemanticKITTI scan, else a synthetic one), max abs / rel diff per
   output; bar: ``spec.atol`` (1e-4).
2. Full-loop parity: the torch reference sampler (``diffssc.diffusion.reference_sample``) and
   the runtime pipeline (``Pipeline.diffuse``) fed the same anchor, condition and noise, for
   DDPM, DDIM and DPM-Solver++ at S in {1, 10, 50}:
   * teacher-forced: every step's ``y_t`` of the runtime loop is also given to the torch
     denoiser; bar: per step, all but 1e-5 of the eps entries within numpy.allclose's
     |eps_ort - eps_torch| <= 1e-4 + 1e-4 |eps_torch|, and none beyond 1e-3;
   * free-running: both loops run independently; bar: >= 98 % of points within 1e-3 m, >= 99.9 %
     within one denoiser voxel, and argmax classes agreeing on >= 99.9 % of points. The max and
     the number of diverging points are reported (a point crossing a voxel boundary may
     legitimately diverge, and the sampler amplifies it over the steps; how far depends on the
     CPU's float kernels: ``NEAR_FRACTION``).

A reduced-precision variant (``--precision int8|fp16``, ``diffssc_export.precision``) is held
to the float32 torch model with the bars of ``VARIANT_BARS`` instead: per graph the RMS of the
difference relative to the RMS of the torch output; teacher-forced, the same relative RMS of
each step's eps; free-running, the share of points within ``point_m`` of the torch loop and the
class agreement.

All failures are collected and raised together as one ``VerifyError`` naming each graph or loop
and its max difference.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffssc_runtime.errors import DiffsscError
from diffssc_runtime.model.folder import DIFFSSC_KINDS, model_folder
from diffssc_runtime.sampling.samplers import SAMPLER_NAMES

#: what ``verify`` says of a folder it cannot check (``model_folder``)
VERIFY_NEEDS = ("`diffssc verify` holds a diffssc export equal to the torch checkpoints it was exported from "
                "(--checkpoints); imported folders are checked at import (`diffssc import lidiff`: the checkpoint's "
                "key table and shapes, onnx.checker on every graph) and the nets' parity with MinkowskiEngine by "
                "tests/test_lidiff_minkowski.py (docs/lidiff.md)")
LOOP_STEPS = (1, 10, 50)
EPS_ATOL = 1e-4
#: teacher-forced eps bar, elementwise as numpy.allclose: |eps_ort - eps_torch| <= EPS_ATOL + EPS_RTOL |eps_torch|
#: (float32 rounding grows with the magnitude of eps, up to ~6 in the semantic channels, and
#: with the number of points: 48k points x 23 channels of the shipped model reach 1.9e-4 abs)
EPS_RTOL = 1e-4
#: ... for all but this fraction of the eps entries of a step (a point whose y_t lies within
#: float32 rounding of a voxel boundary may take another voxel on one side), and never beyond
EPS_OUTLIER_FRACTION = 1e-5
EPS_MAX_ABS = 1e-3
POINT_TOL_M = 1e-3
#: free-running: the share of points within POINT_TOL_M of the torch loop. Two chains that round
#: differently drift apart point by point, and how many points cross a voxel boundary in 50 steps
#: depends on the CPU's kernels: the shipped model's DDIM 50 loop had >= 99.9 % of its points
#: within 1 mm on the CPUs it was first verified on, and 99.29 % on an AVX-512 Xeon (339 of 48k
#: points beyond 1 mm, the farthest 0.12 m, inside one 0.2 m voxel; classes agreeing on 100 %),
#: with the same code and weights; the share depends on the chain too: with the 1.2 segmenter's
#: condition the same diffusion weights' DDPM 50 loop kept 98.53 % there (705 of 48k points beyond
#: 1 mm, the farthest 0.18 m, every point inside one voxel, classes agreeing on 100 %). Every
#: point must also stay near: AGREE_FRACTION of them within one denoiser voxel.
NEAR_FRACTION = 0.98
AGREE_FRACTION = 0.999


@dataclass(frozen=True)
class VariantBars:
    """What a reduced-precision variant must meet against the float32 torch model."""

    graph_rel_rms: float  # per graph: ||ort - torch|| / ||torch||
    eps_rel_rms: float  # teacher-forced, every step: the same for eps
    point_voxels: float  # free-running: a point "agrees" within this many denoiser voxels of the torch loop's
    agree_fraction: float  # ... for at least this share of points, and as many argmax classes


#: Bars per precision. Measured on the shipped model, random and real-scan inputs (`diffssc
#: verify --precision P`, docs/export.md): int8 graphs 0.05-1.3 % relative RMS, teacher-forced eps
#: <= 0.46 %, free-running 98.95-99.68 % of the points within one voxel (0.2 m); fp16 graphs
#: 0.01-0.14 %, eps <= 0.09 %, 99.07-99.64 % within a voxel; classes agree on 100 % in every loop.
#: Two free-running chains that round differently drift apart point by point (the sampler
#: amplifies it; at 50 steps 96 % of the int8 points are within 5 cm), hence a voxel, not 1 mm.
VARIANT_BARS = {
    "int8": VariantBars(graph_rel_rms=0.05, eps_rel_rms=0.02, point_voxels=1.0, agree_fraction=0.97),
    "fp16": VariantBars(graph_rel_rms=0.01, eps_rel_rms=0.005, point_voxels=1.0, agree_fraction=0.97),
}


class VerifyError(DiffsscError):
    """Parity failures of an exported model; the message lists every failing check."""


@dataclass
class Report:
    graphs: list[dict[str, Any]] = field(default_factory=list)
    loops: list[dict[str, Any]] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"graphs": self.graphs, "loops": self.loops, "failures": self.failures, "passed": not self.failures}


def _diff(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    scale = max(float(np.abs(b).max()), 1e-12)
    return float(d.max()), float(d.max() / scale)


def _rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    """``||a - b|| / ||b||`` in float64."""
    b64 = np.asarray(b, np.float64)
    return float(np.linalg.norm(np.asarray(a, np.float64) - b64) / max(float(np.linalg.norm(b64)), 1e-30))


def _torch_graph(module, leading: int, feed: dict[str, np.ndarray], names: list[str]) -> np.ndarray:  # noqa: ANN001
    tensors = [torch.from_numpy(np.ascontiguousarray(feed[n])) for n in names]
    with torch.no_grad():
        return module(*tensors[:leading], dict(zip(names[leading:], tensors[leading:]))).numpy()


def verify_graphs(pipe, graphs: dict, scan: np.ndarray, report: Report,  # noqa: ANN001
                  bars: VariantBars | None = None) -> None:
    """Step 1 of the module docstring (``bars``: a variant's, else the fp32 ``spec.atol``)."""
    real = pipe.graph_feeds(scan)
    for name, g in graphs.items():
        spec, module, leading = g.spec, g.module, g.leading
        for source, feed in (("random", spec.dummy(1)), ("real scan", real[name])):
            ort_out = pipe.sessions[name].run(feed)[spec.outputs[0]]
            ref = _torch_graph(module, leading, feed, spec.inputs)
            abs_d, rel_d = _diff(ort_out, ref)
            rel_rms = _rel_rms(ort_out, ref)
            ok = abs_d <= spec.atol if bars is None else rel_rms <= bars.graph_rel_rms
            report.graphs.append({"graph": name, "inputs": source, "output": spec.outputs[0], "rows": int(ref.shape[0]),
                                  "max_abs": abs_d, "max_rel": rel_d, "rel_rms": rel_rms, "atol": spec.atol, "ok": ok})
            if ok:
                continue
            if bars is None:
                report.failures.append(f"graph {name} ({source}): output {spec.outputs[0]} max abs diff {abs_d:.3g} > {spec.atol}")
            else:
                report.failures.append(f"graph {name} ({source}): output {spec.outputs[0]} relative RMS diff "
                                       f"{rel_rms:.3g} > {bars.graph_rel_rms} ({pipe.precision})")


@dataclass
class _LoopInputs:
    """What every loop on one scan shares: anchor, condition (ORT and torch), noise seed, and the
    torch reference's free-running results by ``(sampler, steps)`` (they depend on neither the
    graphs' precision nor the runtime, so the precisions verified in one run compute them once)."""

    anchor: np.ndarray  # [N*, 3 + C] float64
    cond_x: np.ndarray  # [M_c, 3 + C] the condition points
    ort_rows: np.ndarray  # [S, M_c + 1, H]
    cond: Any  # ConditionIndex
    adapter: Any  # DenoiserAdapter of the torch model
    seed: int
    references: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)

    def for_pipeline(self, pipe) -> "_LoopInputs":  # noqa: ANN001
        """The same inputs with ``pipe``'s condition rows (another precision's condition graph;
        the fp32 pipeline's are the ones these inputs were made with)."""
        if pipe.precision == "fp32":
            return self
        ort_rows, _ = pipe.encode_condition(self.cond_x)
        return replace(self, ort_rows=ort_rows)


def _loop_inputs(pipe, trained: dict, scan: np.ndarray, seed: int) -> _LoopInputs:  # noqa: ANN001
    """The loops' inputs from the fp32 pipeline ``pipe``: its segmenter labels the anchor and the
    condition points of every precision's loops (a variant's segmenter is held per graph)."""
    from diffssc.models.denoiser import DenoiserAdapter, maps_to_torch

    diff_model, _ = trained["diffusion"]
    scan, _ = pipe.prepare_scan(scan, seed)
    anchor, cond_x = pipe.diffusion_inputs(scan, pipe.segment(scan), seed)
    ort_rows, cond = pipe.encode_condition(cond_x)
    with torch.no_grad():
        t_rows = diff_model.encode(torch.from_numpy(cond_x), maps_to_torch(cond.pyramid.tensors))
    layout = replace(pipe.layouts["denoiser"], parts=1)  # the torch reference evaluates each plan in one part
    adapter = DenoiserAdapter(diff_model.denoiser, t_rows, cond, layout, 1.0)
    return _LoopInputs(anchor.astype(np.float64), cond_x, ort_rows, cond, adapter, seed)


def _teacher_forced(pipe, inp: _LoopInputs, name: str, steps: int) -> tuple[np.ndarray, float, float, float]:  # noqa: ANN001
    """The runtime loop, each step's ``y_t`` also given to torch: ``(y_0, max abs, outlier
    fraction, relative RMS)`` of the worst step."""
    from diffssc_runtime.sampling.loop import residual_sample, seeded_noise

    seen: list[tuple[np.ndarray, int, np.ndarray]] = []
    raw = pipe.raw_denoiser(inp.ort_rows, inp.cond)

    def recording(y_t: np.ndarray, t: int) -> np.ndarray:
        eps = raw(y_t, t)
        seen.append((y_t.copy(), t, eps))
        return eps

    start, step_noise = seeded_noise(inp.seed)  # the noise of Pipeline.diffuse and seeded_reference_sample
    y_ort = residual_sample(recording, inp.anchor, start(inp.anchor.shape), pipe.sampler(name, steps), pipe.w_diag,
                            step_noise)
    step_max, step_outliers, step_rms = 0.0, 0.0, 0.0  # outliers: worst step's share beyond the allclose bar
    for y_t, t, eps in seen:
        e_t = inp.adapter(torch.from_numpy(y_t), t).numpy()
        d = np.abs(np.asarray(eps, np.float64) - e_t)
        step_max = max(step_max, float(d.max()))
        step_outliers = max(step_outliers, float((d > EPS_ATOL + EPS_RTOL * np.abs(e_t)).mean()))
        step_rms = max(step_rms, _rel_rms(eps, e_t))
    return y_ort, step_max, step_outliers, step_rms


def _check_loop(pipe, inp: _LoopInputs, name: str, steps: int, final: bool, report: Report,  # noqa: ANN001
                bars: VariantBars | None = None) -> None:
    """One sampler at one step count: teacher-forced bar always, free-running bar when ``final``
    (``bars``: a variant's, module docstring)."""
    from diffssc.diffusion import seeded_reference_sample

    y_ort, step_max, step_outliers, step_rms = _teacher_forced(pipe, inp, name, steps)
    if (name, steps) not in inp.references:
        inp.references[(name, steps)] = seeded_reference_sample(inp.adapter, inp.anchor, pipe.sampler(name, steps),
                                                                pipe.w_diag, inp.seed)
    y_ref = inp.references[(name, steps)]
    dist = np.linalg.norm(y_ort[:, :3] - y_ref[:, :3], axis=1)
    tol = POINT_TOL_M if bars is None else bars.point_voxels * pipe.layouts["denoiser"].voxel_size
    within = float((dist <= tol).mean())
    agree = float((y_ort[:, 3:].argmax(1) == y_ref[:, 3:].argmax(1)).mean())
    row = {"sampler": name, "steps": steps, "teacher_forced_eps_max_abs": step_max,
           "teacher_forced_outlier_fraction": step_outliers, "teacher_forced_eps_rel_rms": step_rms,
           "free_points_within_tol": within, "point_tol_m": tol, "free_max_dist_m": float(dist.max()),
           "free_points_diverged": int((dist > tol).sum()), "free_class_agreement": agree,
           "points": int(inp.anchor.shape[0])}
    report.loops.append(row)
    if bars is not None:
        _check_variant_loop(row, bars, pipe.precision, final, report)
        return
    if step_outliers > EPS_OUTLIER_FRACTION or step_max > EPS_MAX_ABS:
        report.failures.append(f"loop {name} S={steps} teacher-forced: {step_outliers:.3g} of the eps entries of a step "
                               f"beyond {EPS_ATOL} + {EPS_RTOL} |eps| (bar {EPS_OUTLIER_FRACTION}), max abs diff "
                               f"{step_max:.3g} (bar {EPS_MAX_ABS})")
    voxel = pipe.layouts["denoiser"].voxel_size
    in_voxel = float((dist <= voxel).mean())
    if final and (within < NEAR_FRACTION or in_voxel < AGREE_FRACTION or agree < AGREE_FRACTION):
        report.failures.append(
            f"loop {name} S={steps} free-running: {within:.4%} of points within {POINT_TOL_M} m (bar "
            f"{NEAR_FRACTION:.0%}), {in_voxel:.4%} within one voxel ({voxel:g} m, bar {AGREE_FRACTION:.1%}), "
            f"{agree:.4%} classes agree (max {dist.max():.3g} m, {row['free_points_diverged']} diverged)"
        )


def _check_variant_loop(row: dict[str, Any], bars: VariantBars, precision: str, final: bool, report: Report) -> None:
    where = f"loop {row['sampler']} S={row['steps']} ({precision})"
    if row["teacher_forced_eps_rel_rms"] > bars.eps_rel_rms:
        report.failures.append(f"{where} teacher-forced: eps relative RMS diff {row['teacher_forced_eps_rel_rms']:.3g} "
                               f"> {bars.eps_rel_rms}")
    if final and min(row["free_points_within_tol"], row["free_class_agreement"]) < bars.agree_fraction:
        report.failures.append(f"{where} free-running: {row['free_points_within_tol']:.4%} of points within "
                               f"{row['point_tol_m']:g} m, {row['free_class_agreement']:.4%} classes agree (bar "
                               f"{bars.agree_fraction:.0%})")


def verify_loops(pipe, inp: _LoopInputs, report: Report, steps: tuple[int, ...] = LOOP_STEPS,  # noqa: ANN001
                 samplers: tuple[str, ...] = SAMPLER_NAMES, bars: VariantBars | None = None) -> None:
    """Step 2 of the module docstring, for every sampler and step count (``inp``: ``_loop_inputs``)."""
    inp = inp.for_pipeline(pipe)
    for name in samplers:
        for s in steps:
            _check_loop(pipe, inp, name, s, s == max(steps), report, bars)


def borrowed_checkpoints(model_dir: str | Path) -> dict[str, Path]:
    """The torch weights of the graphs a student runs from its base folder: ``{net: BASE/checkpoints}``."""
    from diffssc_runtime.model.manifest import base_folder, read_manifest

    manifest = read_manifest(model_dir)
    base = base_folder(manifest, model_dir)
    return {} if base is None else {net: base[0] / "checkpoints" for net in manifest["base_graphs"]}


def verify_model(model_dir: str | Path, checkpoints: str | Path, scan: np.ndarray | None = None,
                 steps: tuple[int, ...] = LOOP_STEPS, threads: int = 2, provider: str = "cpu",
                 precision: str = "fp32", cpu_arena: str = "shared") -> Report:
    """Run every check on the ``precision`` graphs (fp32 or a variant, with its ``VARIANT_BARS``);
    raises ``VerifyError`` listing all failures, else returns the report."""
    return verify_precisions(model_dir, checkpoints, (precision,), scan, steps, threads, provider, cpu_arena)[precision]


def verify_precisions(model_dir: str | Path, checkpoints: str | Path, precisions: tuple[str, ...] = ("fp32",),
                      scan: np.ndarray | None = None, steps: tuple[int, ...] = LOOP_STEPS, threads: int = 2,
                      provider: str = "cpu", cpu_arena: str = "shared") -> dict[str, Report]:
    """:func:`verify_model` for each of ``precisions`` in one run: the torch weights, their graphs,
    the loops' inputs (on the fp32 pipeline) and the torch reference's free-running loops are made
    once and held against every precision's graphs. Raises ``VerifyError`` listing the failures of
    every precision, else returns the reports by precision."""
    from diffssc.config import NETS
    from diffssc_runtime.benchmarks import reference_scan
    from diffssc_runtime.pipeline import Pipeline

    from .checkpoint_set import check_export_configs, source_mismatch
    from .graphs import build_graphs
    from .onnx_export import load_trained, weights_sha256

    torch.set_num_threads(threads)
    model_folder(model_dir, DIFFSSC_KINDS, needs=VERIFY_NEEDS)
    pipes = {p: Pipeline.from_dir(model_dir, threads, provider, precision=p, cpu_arena=cpu_arena)
             for p in dict.fromkeys(("fp32", *precisions))}
    manifest = pipes["fp32"].manifest
    trained = load_trained(checkpoints, borrowed_checkpoints(model_dir))
    check_export_configs(manifest, {net: cfg for net, (_, cfg) in trained.items()}, checkpoints)
    mismatch = source_mismatch(manifest, weights_sha256([trained[n][0] for n in NETS]), checkpoints)
    distilled = manifest.get("distilled")
    if distilled is not None:  # a student: its loops at the step count it was distilled for
        steps = (int(distilled["steps"]),)
    graphs = build_graphs(trained)
    if scan is None:
        scan = reference_scan()[0]
    inp = None if mismatch is not None else _loop_inputs(pipes["fp32"], trained, scan, 0)
    reports, failures = {}, []
    for precision in precisions:
        report = reports[precision] = Report()
        bars = VARIANT_BARS.get(precision)
        verify_graphs(pipes[precision], graphs, scan, report, bars)
        if inp is None:
            report.failures.append(str(mismatch))
        else:
            verify_loops(pipes[precision], inp, report, steps, bars=bars)
        failures += [f"{f} [{precision}]" if len(precisions) > 1 else f for f in report.failures]
    if failures:
        raise VerifyError(f"{model_dir}: {len(failures)} parity check(s) failed:\n  " + "\n  ".join(failures))
    return reports


def format_report(report: Report) -> str:
    lines = ["graph      inputs     output     rows     max_abs    max_rel    rel_rms    ok"]
    for r in report.graphs:
        lines.append(f"{r['graph']:<10} {r['inputs']:<10} {r['output']:<10} {r['rows']:<8} {r['max_abs']:<10.3g} "
                     f"{r['max_rel']:<10.3g} {r['rel_rms']:<10.3g} {'yes' if r['ok'] else 'NO'}")
    lines.append("sampler      S    eps_max(teacher)  eps_rel_rms  within_tol (m)     max_dist_m  diverged  class_agree")
    for r in report.loops:
        within = f"{r['free_points_within_tol']:.4%} ({r['point_tol_m']:g})"
        lines.append(f"{r['sampler']:<12} {r['steps']:<4} {r['teacher_forced_eps_max_abs']:<17.3g} "
                     f"{r['teacher_forced_eps_rel_rms']:<12.3g} {within:<18} {r['free_max_dist_m']:<11.3g} "
                     f"{r['free_points_diverged']:<9} {r['free_class_agreement']:.4%}")
    return "\n".join(lines)


def verify_main(args: argparse.Namespace) -> int:
    precisions = tuple(dict.fromkeys(args.precision))  # one or more; repeats dropped
    reports = verify_precisions(args.model_dir, args.checkpoints, precisions, provider=args.provider,
                                cpu_arena=args.cpu_arena)
    if args.json:
        out = {p: r.to_dict() for p, r in reports.items()}
        print(json.dumps(out[precisions[0]] if len(precisions) == 1 else out))
        return 0
    for p, report in reports.items():
        if len(reports) > 1:
            print(f"== {p}")
        print(format_report(report))
    print(f"verify: all parity checks passed ({', '.join(precisions)})")
    return 0
