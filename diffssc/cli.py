"""The `diffssc` console script.

Torch-free: each command imports its implementation only when it runs, so the runtime
commands work on the base install (numpy + onnxruntime) and the training/export commands
name the extra to install when torch or onnx is missing.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable, Sequence

from diffssc_runtime.lidiff.manifest import LAYOUTS as LIDIFF_LAYOUTS
from diffssc_runtime.options import SEMANTICS, STAGES

# command -> (module, function, extra that provides its dependencies or None)
_TARGETS: dict[str, tuple[str, str, str | None]] = {
    "data synth": ("diffssc_commands.data", "synth_main", None),
    "data gt": ("diffssc_commands.data", "gt_main", None),
    "data compare": ("diffssc_commands.data", "compare_main", None),
    "train": ("diffssc.train", "train_main", "train"),
    "export": ("diffssc_export.onnx_export", "export_main", "export"),
    "import lidiff": ("diffssc_export.lidiff_export", "import_main", "export"),
    "verify": ("diffssc_export.verify", "verify_main", "export"),
    "complete": ("diffssc_commands.complete", "complete_main", None),
    "evaluate": ("diffssc_commands.evaluate", "evaluate_main", None),
    "evaluate-segmenter": ("diffssc_commands.evaluate", "evaluate_segmenter_main", None),
    "calibrate": ("diffssc_commands.calibrate", "calibrate_main", None),
    "ros2": ("diffssc_commands.ros2", "ros2_main", None),
    "bench sparse": ("diffssc_export.bench", "bench_main", "export"),
    "bench step": ("diffssc_export.bench", "bench_main", "export"),
    "bench pipeline": ("diffssc_commands.bench_pipeline", "bench_pipeline_main", None),
    "bench train": ("diffssc.bench_train", "bench_train_main", "train"),
    "bench batch": ("diffssc_commands.bench_batch", "bench_batch_main", "cluster"),
    "bench bag": ("diffssc_commands.bench_bag", "bench_bag_main", None),
    "info": ("diffssc_commands.info", "info_main", None),
    "results": ("diffssc_commands.results", "results_main", None),
    "demo": ("diffssc_commands.demo", "demo_main", None),
    "view": ("diffssc_commands.view", "view_main", None),
}


class CliError(Exception):
    """An error the user can fix; printed without a traceback, exit code 2."""


def _resolve(name: str) -> Callable[[argparse.Namespace], int | None]:
    module, func, extra = _TARGETS[name]
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing in {"torch", "onnx", "onnxscript", "safetensors", "tqdm", "spconv", "ray"} and extra:
            raise CliError(
                f"`diffssc {name}` needs the '{extra}' extra ({missing} is not installed): "
                f"pip install 'diffssc[{extra}]'  (or, from a checkout: pip install '.[{extra}]')"
            ) from exc
        raise
    return getattr(mod, func)


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``low``, refused naming the flag otherwise (argparse
    prefixes ``argument --FLAG:``). Counts are positive (``int_at_least(1)``): "all" or the
    default is the flag's absence, never 0 or a negative number."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r} (leave the flag out for "
                                             "its default)")
        return value

    return parse


_nonneg_int = int_at_least(0)
_count = int_at_least(1)


def provider_names() -> tuple[str, ...]:
    """The runtime's ``--provider`` names (``diffssc_runtime.model.sessions.PROVIDERS``)."""
    from diffssc_runtime.model.sessions import PROVIDERS

    return tuple(PROVIDERS)


def _add_session_flags(parser: argparse.ArgumentParser, precisions: bool = False) -> None:
    """``--provider``, ``--precision`` and ``--cpu-arena``: how a command's onnxruntime sessions run
    (``precisions``: ``--precision`` takes one or more, a list)."""
    from diffssc_runtime.model.manifest import PRECISIONS
    from diffssc_runtime.model.sessions import CPU_ARENAS

    parser.add_argument("--provider", choices=list(provider_names()), default="cpu",
                        help="onnxruntime execution provider (refused when this onnxruntime lacks it)")
    parser.add_argument("--precision", choices=list(PRECISIONS), default=["fp32"] if precisions else "fp32",
                        nargs="+" if precisions else None,
                        help="graph files: fp32, or a variant written by `diffssc export --precision` "
                             "(int8: the CPU one; fp16: for GPU providers)"
                             + ("; several are verified in one run, sharing the torch reference" if precisions else ""))
    parser.add_argument("--cpu-arena", choices=list(CPU_ARENAS), default="shared",
                        help="onnxruntime's CPU memory arena: shared (one for all sessions, default), session "
                             "(one per session) or off (least memory, slower; docs/benchmarks.md)")


def _add_sensor_flags(parser: argparse.ArgumentParser) -> None:
    """``--extrinsics`` / ``--sensor-height``, ``--output-frame`` and ``--intensity-scale``: how a
    sensor's scans map into the model's frame and remission (``diffssc_runtime.sensor_frame``)."""
    from diffssc_runtime.sensor_frame import KITTI_SENSOR_HEIGHT, OUTPUT_FRAMES

    parser.add_argument("--extrinsics", default=None, metavar="M",
                        help="the sensor's frame -> the model's (KITTI velodyne: x forward, z up, the sensor "
                             f"{KITTI_SENSOR_HEIGHT} m above the road), p_model = R p + t: 16 numbers (4x4 row by "
                             "row), 12 ([R|t]), 6 (x,y,z,roll,pitch,yaw; metres, radians, REP 103: R = Rz Ry Rx) or "
                             "a file holding them; a first number below 0 needs the = form: --extrinsics=-0.1,0,...")
    parser.add_argument("--sensor-height", default=None, metavar="H",
                        help=f"instead of --extrinsics: a level sensor H m above the road (z shifted by H - "
                             f"{KITTI_SENSOR_HEIGHT} into the model's frame)")
    parser.add_argument("--output-frame", choices=list(OUTPUT_FRAMES), default="input",
                        help="the frame of the point outputs (NPZ, PLY, PCD, bag): the input's (default) or the "
                             "model's; the SSC voxels are always the model's grid")
    parser.add_argument("--intensity-scale", default="auto", metavar="auto|F",
                        help="remission = intensity x F; auto (default) reads the stored type and range (uint8 / 255, "
                             "uint16 / 65535, floats in [0, 1] kept, up to 255 / 255) and says what it chose")


def volume_names() -> list[str]:
    """The runtime's SSC volume names (``diffssc_runtime.io.ssc.VOLUMES``)."""
    from diffssc_runtime.io.ssc import VOLUMES

    return list(VOLUMES)


def output_formats() -> tuple[str, ...]:
    """The output kinds written only when asked for (``diffssc_runtime.outputs.ON_REQUEST``)."""
    from diffssc_runtime.outputs import ON_REQUEST

    return ON_REQUEST


def sampler_names() -> tuple[str, ...]:
    """The runtime's sampler names (imported when the parser is built)."""
    from diffssc_runtime.sampling.samplers import SAMPLER_NAMES

    return SAMPLER_NAMES


def _add_data(sub: argparse._SubParsersAction) -> None:
    """`diffssc data synth|gt|compare`."""
    data = sub.add_parser("data", help="synthetic data and ground truth in SemanticKITTI layout")
    dsub = data.add_subparsers(dest="data_command", required=True)
    s = dsub.add_parser("synth", help="procedural street sequences, simulated HDL-64E, SemanticKITTI layout")
    s.add_argument("--out", required=True, help="dataset root to write (sequences/SS/...)")
    s.add_argument("--sequences", type=int, default=1, help="number of sequences")
    s.add_argument("--frames", type=int, default=100, help="frames per sequence")
    s.add_argument("--seed", type=int, default=0, help="seed of the first sequence")
    s.add_argument("--first-sequence", type=int, default=0, help="id of the first sequence folder")
    s.add_argument("--beams", type=int, default=64)
    s.add_argument("--azimuth-steps", type=int, default=2000)
    s.add_argument("--no-gt", action="store_true", help="skip ground-truth generation")
    s.add_argument("--world", default=None, metavar="JSON",
                   help="overrides of the sensor and street generator, e.g. {\"lidar\": {\"layout\": \"hdl64e\"}, "
                        "\"scene\": {\"curb_height\": 0.12}} (docs/data.md)")
    s.set_defaults(target="data synth")
    g = dsub.add_parser("gt", help="ground truth by aggregating labelled sweeps (paper: panoramic settings)")
    g.add_argument("--root", required=True, help="dataset root holding sequences/SS")
    g.add_argument("--sequence", required=True, help="sequence id, e.g. 00")
    g.add_argument("--volume", choices=[*volume_names(), "both"], default="both")
    g.add_argument("--every", type=int, default=5, help="write SSC voxel files for every Nth frame")
    g.set_defaults(target="data gt")
    c = dsub.add_parser("compare", help="statistics of a synthetic set against a real one (table + plot)")
    c.add_argument("synth", help="synthetic dataset root (sequences/SS/velodyne, labels)")
    c.add_argument("real", help="real dataset root (e.g. SemanticKITTI; labels used where present)")
    c.add_argument("--out", required=True, help="folder for compare.json, compare.md, compare.png")
    c.add_argument("--scans", type=_count, default=30,
                   help="scans per root, evenly spaced (default 30; a count above a root's scans takes every scan)")
    c.add_argument("--no-png", action="store_true")
    c.set_defaults(target="data compare")


def _add_train(sub: argparse._SubParsersAction) -> None:
    """`diffssc train NET`."""
    t = sub.add_parser("train", help="train one net, or distil a few-step student (resumable)")
    t.add_argument("net", choices=["segmenter", "diffusion", "refiner", "distill"],
                   help="distill: a few-step student of the config's distill.teacher (docs/training.md)")
    t.add_argument("--config", required=True, help="config name (tiny, cpu, paper) or JSON file")
    t.add_argument("--data", required=True, help="dataset root (SemanticKITTI layout)")
    t.add_argument("--out", required=True, help="run folder: checkpoints, config, metrics.jsonl")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    t.add_argument("--max-steps", type=_count, default=None, help="stop after this many optimiser steps")
    t.add_argument("--init", default=None, metavar="DIR",
                   help="fine-tune: start from these weights (checkpoint, run folder, or MODEL_DIR/checkpoints)")
    t.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N (default: the config's, auto)")
    t.add_argument("--precision", choices=["fp32", "bf16"], default=None, help="bf16 autocast (CUDA only); default: the config's")
    t.add_argument("--workers", type=_nonneg_int, default=None, help="DataLoader workers building batches (default: the config's)")
    t.set_defaults(target="train")


def _add_export(sub: argparse._SubParsersAction) -> None:
    """`diffssc export`."""
    from diffssc_runtime.model.manifest import VARIANT_PRECISIONS

    e = sub.add_parser("export", help="export the four ONNX graphs + manifest (and int8 / fp16 variants)")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoints", help="folder with segmenter/ diffusion/ refiner/ runs (writes --out)")
    src.add_argument("--model", help="an exported model folder: only add the --precision variants to it")
    e.add_argument("--out", default=None, help="model folder to write (with --checkpoints)")
    e.add_argument("--base", default=None, metavar="MODEL_DIR",
                   help="a distilled student (CHECKPOINTS/diffusion from `diffssc train distill`): write only its "
                        "condition and denoiser graphs, running beside this teacher folder's segmenter and refiner")
    e.add_argument("--precision", nargs="+", choices=list(VARIANT_PRECISIONS), default=[],
                   help="also write these variants beside the fp32 graphs")
    e.add_argument("--allow-mixed", action="store_true",
                   help="export checkpoints trained with configs that disagree (refused by default, naming them)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace the --out model folder whole (needed when it holds another kind of model: an "
                        "imported LiDiff model, a student); without it a re-export into a model folder of the same kind "
                        "replaces the export's files and keeps the folder's others")
    e.set_defaults(target="export")


def _add_import(sub: argparse._SubParsersAction) -> None:
    """`diffssc import lidiff`."""
    imp = sub.add_parser("import", help="import weights of other implementations (LiDiff, ScoreLiDAR)")
    isub = imp.add_subparsers(dest="import_command", required=True)
    li = isub.add_parser("lidiff", help="LiDiff / ScoreLiDAR Lightning checkpoints -> ONNX model folder (docs/lidiff.md)")
    li.add_argument("--diffusion", required=True, metavar="CKPT", help="diff_net.ckpt (LiDiff, or ScoreLiDAR's student)")
    li.add_argument("--refine", default=None, metavar="CKPT", help="refine_net.ckpt (LiDiff's refinement MinkUNet)")
    li.add_argument("--out", required=True, metavar="MODEL_DIR", help="model folder to write")
    li.add_argument("--layout", choices=["auto", *LIDIFF_LAYOUTS], default="auto",
                    help="state-dict layout (auto: scorelidar when generator.* keys are present)")
    li.add_argument("--steps", type=int, default=None, help="DPM-Solver++ steps (default: the checkpoint's s_steps; 8 "
                                                             "for ScoreLiDAR)")
    li.add_argument("--guidance", type=float, default=None, help="classifier-free guidance weight (default: the "
                                                                  "checkpoint's train.uncond_w; 2 for ScoreLiDAR)")
    li.add_argument("--segmenter", default=None, metavar="MODEL_DIR",
                    help="diffssc model whose segmenter labels the input points (default: the shipped model; "
                         "'none': output unlabeled)")
    li.add_argument("--plan-parts", type=int, default=8, metavar="N",
                    help="parts of every conv plan (default 8: 180k points with guidance in 7 GB; 1: 8x smaller "
                         "graphs that load in seconds, for small clouds)")
    li.add_argument("--overwrite", action="store_true", help="replace an existing MODEL_DIR")
    li.set_defaults(target="import lidiff")


def _add_verify(sub: argparse._SubParsersAction) -> None:
    """`diffssc verify MODEL`."""
    v = sub.add_parser("verify", help="export-and-verify: per-graph and full-loop parity torch vs ORT")
    v.add_argument("model_dir")
    v.add_argument("--checkpoints", required=True)
    v.add_argument("--json", action="store_true")
    _add_session_flags(v, precisions=True)
    v.set_defaults(target="verify")


def _add_completion_flags(parser: argparse.ArgumentParser, support_gate: bool) -> None:
    """The settings of one completion, shared by ``complete`` and ``ros2``: sampler, steps,
    guidance, seed, threads, stages, what is kept (generated only, carving, gate), semantics, the
    anchor size, and the sensor's frame and intensity (``support_gate``: also ``--support-gate``)."""
    parser.add_argument("--steps", type=int, default=None, help="sampler steps S (1..T); default from manifest")
    parser.add_argument("--sampler", choices=list(sampler_names()), default=None)
    parser.add_argument("--guidance", type=float, default=None,
                        help="classifier-free guidance weight in [0, 100] (1 = off)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (an integer >= 0)")
    parser.add_argument("--threads", type=int, default=None,
                        help="onnxruntime intra-op threads (per Ray actor with complete --ray)")
    parser.add_argument("--stages", choices=list(STAGES), default="full",
                        help="ablations: no-diffusion = segmentation + refinement (paper B), no-refine = "
                             "diffusion without refinement (C), input = the segmented input scan only")
    parser.add_argument("--generated-only", action="store_true",
                        help="output the generated points only (default: the completed scene = observed "
                             "scan points with segmenter labels + generated points)")
    parser.add_argument("--no-carve", action="store_true",
                        help="keep generated points that lie in space the scan saw as free "
                             "(default: visibility carving drops them)")
    parser.add_argument("--semantics", choices=list(SEMANTICS), default="diffusion",
                        help="class of a generated point: its sampled semantic channels (default) or the "
                             "segmenter class of the closest observed point")
    gate_group = parser.add_mutually_exclusive_group()
    gate_group.add_argument("--no-gate", action="store_true",
                            help="keep generated points however far from the observation (default: the model's "
                                 "calibrated per-class support gate, support_gate.json, drops them)")
    if support_gate:
        gate_group.add_argument("--support-gate", default=None, metavar="JSON",
                                help="use this support gate (from `diffssc calibrate --out`) instead of the model's")
    parser.add_argument("--points", type=int, default=None, help="points kept before upsampling (default: manifest)")
    parser.add_argument("--repeats", type=int, default=None, help="upsampling repeats (default: manifest)")
    _add_sensor_flags(parser)


def _add_complete(sub: argparse._SubParsersAction) -> None:
    """`diffssc complete SCAN`."""
    c = sub.add_parser("complete", help="scan completion: PLY, NPZ, SSC voxels, PNG (a scan, folder or dataset)")
    c.add_argument("scan", help="a scan (.bin, .pcd.bin, .npy, .npz, .ply, .pcd, .las, .laz: README 'Scan "
                                "formats'), a folder of them, a dataset root (sequences/SS/velodyne/), or a bag of "
                                "PointCloud2 messages (.bag, .mcap, .db3, a ROS 2 bag folder)")
    c.add_argument("--model", required=True, help="exported model folder")
    _add_session_flags(c)
    _add_completion_flags(c, support_gate=True)
    c.add_argument("--labels", default=None, help="external per-point labels/logits instead of the segmenter")
    c.add_argument("--no-png", action="store_true",
                   help="write no PNG (the slowest output: rendering 300k points takes seconds; the PLY, NPZ and "
                        "SSC voxels are written as always)")
    c.add_argument("--every", type=int, default=1, help="folder input: complete every Nth scan (GT frames: 5)")
    c.add_argument("--sequences", nargs="+", default=None, help="dataset root: only these sequences, e.g. 11 12")
    c.add_argument("--topic", default=None, help="bag input: its PointCloud2 topic (default: the only one)")
    c.add_argument("--out-bag", default=None, metavar="BAG",
                   help="bag input: also write one completed PointCloud2 per message (x y z label rgb prob generated; "
                        "the input on its topic, the completion on TOPIC/completed) as BAG: .mcap, .db3, .bag (ROS 1) "
                        "or a ROS 2 bag folder (no suffix)")
    c.add_argument("--format", nargs="+", choices=list(output_formats()), default=None,
                   help="also write these outputs: pcd = predictions/FFFFFF.pcd with x y z label rgb prob generated")
    c.add_argument("--shard", default=None, metavar="I/N",
                   help="complete every N-th scan from the I-th (0 <= I < N), e.g. an array job's task I of N")
    c.add_argument("--overwrite", action="store_true",
                   help="redo the scans of an --out made with other settings (default: refuse)")
    c.add_argument("--fail-fast", action="store_true",
                   help="folder runs: stop at the first scan that fails (default: record it and go on)")
    c.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="complete on Ray actors: a local instance, or the cluster at ADDRESS ('auto', "
                        "'ray://head:10001'); needs the 'cluster' extra")
    c.add_argument("--actors", type=int, default=None, help="--ray: actor count (default: CPUs / --threads)")
    c.add_argument("--out", required=True)
    c.add_argument("--rrd", default=None, metavar="FILE",
                   help="also write a Rerun recording of the run's completed scans (done before included) at the end "
                        "(`diffssc view`; needs the 'viewer' extra)")
    c.set_defaults(target="complete")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    """`diffssc evaluate`."""
    ev = sub.add_parser("evaluate", help="SSC IoU, precision, recall, per-class IoU, mIoU, Chamfer")
    ev.add_argument("--pred", required=True)
    ev.add_argument("--gt", required=True)
    ev.add_argument("--volume", choices=volume_names(), default="kitti")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(target="evaluate")
    es = sub.add_parser("evaluate-segmenter", help="point accuracy and per-class IoU of the model's segmenter on "
                                                   "labelled scans (e.g. real SemanticKITTI)")
    es.add_argument("root", help="dataset root with sequences/SS/velodyne and labels/")
    es.add_argument("--model", required=True)
    es.add_argument("--scans", type=_count, default=None, help="at most this many scans, evenly spaced (default: all)")
    es.add_argument("--threads", type=int, default=None)
    es.add_argument("--json", action="store_true")
    es.set_defaults(target="evaluate-segmenter")


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    """`diffssc calibrate MODEL`."""
    cal = sub.add_parser("calibrate", help="fit the per-class support gate on training ground truth")
    cal.add_argument("model_dir")
    cal.add_argument("--data", required=True, help="dataset root with sequences/SS/velodyne and voxels_pano/")
    cal.add_argument("--sequences", nargs="+", required=True, help="calibration (training) sequences, e.g. 00 01")
    cal.add_argument("--volume", choices=volume_names(), default="pano")
    # the input stage generates no point for a gate to judge
    cal.add_argument("--stages", choices=[st for st in STAGES if st != "input"], default="full")
    cal.add_argument("--steps", type=int, default=None)
    cal.add_argument("--sampler", choices=list(sampler_names()), default=None)
    cal.add_argument("--seed", type=int, default=0)
    cal.add_argument("--threads", type=int, default=None)
    cal.add_argument("--out", default=None, help="gate JSON to write (default: MODEL_DIR/support_gate.json)")
    cal.set_defaults(target="calibrate")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """`diffssc bench sparse|step|pipeline|train|batch`: one subparser per benchmark."""
    b = sub.add_parser("bench", help="benchmarks; ratios measured in one run")
    what = b.add_subparsers(dest="what", required=True, metavar="{sparse,step,pipeline,train,batch,bag}")
    config_help = "a model of this config (tiny, cpu, paper or JSON) with seeded random weights"
    sp = what.add_parser("sparse", help="one sparse conv: our plan in onnxruntime against torch (and spconv)")
    st = what.add_parser("step", help="one denoiser step: onnxruntime, its numpy inputs and torch")
    pl = what.add_parser("pipeline", help="one completion of the benchmark scan in a fresh process")
    tr = what.add_parser("train", help="training steps per second")
    ba = what.add_parser("batch", help="a dataset run: local against Ray")
    for p in (sp, st, tr):
        p.add_argument("--repeats", type=_count, default=None)
    for p in (sp, st, pl, tr, ba):
        p.add_argument("--json", action="store_true")
    for p in (st, pl, ba):
        p.add_argument("--model", default=None, help="model folder (default: the shipped model)")
    for p in (st, pl):
        _add_session_flags(p)
    st.add_argument("--config", default=None, help=config_help)
    st.add_argument("--points", type=_count, default=None, help="denoiser points (default: the model's anchor)")
    st.add_argument("--profile", action="store_true", help="add onnxruntime's profile of the denoiser (time by op type)")
    pl.add_argument("--config", default=None,
                    help=config_help + "; also lidiff / scorelidar (the imported architecture, random weights)")
    pl.add_argument("--sampler", choices=list(sampler_names()), default=None, help="sampler (default: the model's)")
    pl.add_argument("--guidance", type=float, default=None,
                    help="classifier-free guidance weight (default: the model's; 1 = off, one denoiser copy)")
    for p in (pl, ba):
        p.add_argument("--steps", type=int, default=None,
                       help="sampler steps (default: the model's; DDIM 20 for the shipped teacher)")
    tr.add_argument("--config", default=None, help="the training config (default: cpu)")
    tr.add_argument("--data", default=None, help="dataset root (default: a synthetic sequence made on the spot)")
    tr.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N (default: cpu)")
    tr.add_argument("--threads", type=int, default=None, help="torch threads (default 2)")
    tr.add_argument("--curve", type=_nonneg_int, default=None, help="also N training steps along both paths")
    ba.add_argument("--scans", type=_count, default=4, help="synthetic scans per run (default 4)")
    bg = what.add_parser("bag", help="reading and decoding a bag's message against a student completion of it")
    bg.add_argument("--bag", default=None, help="a bag (default: the benchmark scan in an Ouster layout, as MCAP and "
                                                "as ROS 2 sqlite3)")
    bg.add_argument("--topic", default=None, help="--bag: its PointCloud2 topic (default: the only one)")
    bg.add_argument("--model", default=None, help="model folder (default: the shipped student, students/s2)")
    bg.add_argument("--messages", type=_count, default=10, help="messages of the synthetic bag (default 10)")
    bg.add_argument("--repeats", type=_count, default=None, help="alternated rounds (default 3)")
    bg.add_argument("--json", action="store_true")
    b.set_defaults(target="bench")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    """`diffssc demo`."""
    d = sub.add_parser("demo", help="synthesize a scan, complete it with the shipped model, score it (no torch)")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--model", default=None, help="model folder (default: the shipped model; $DIFFSSC_MODEL overrides)")
    d.add_argument("--frames", type=int, default=10, help="frames of the synthetic sequence (GT aggregates them)")
    d.add_argument("--steps", type=int, default=None)
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(target="demo")


def _add_ros2(sub: argparse._SubParsersAction) -> None:
    """`diffssc ros2`: a ROS 2 node completing PointCloud2 messages (rclpy from a ROS 2 install)."""
    r = sub.add_parser("ros2", help="a ROS 2 node: PointCloud2 in, its completion out (needs a sourced ROS 2 install)")
    r.add_argument("--model", required=True, help="exported model folder (a student, e.g. "
                                                  "models/diffssc-synth-cpu/students/s2, keeps up best)")
    r.add_argument("--input-topic", default="/points", help="sensor_msgs/PointCloud2 topic to complete (default /points)")
    r.add_argument("--output-topic", default="/points_completed",
                   help="topic of the completions, published with the input's header (default /points_completed)")
    r.add_argument("--node-name", default="diffssc_completion", help="the node's name (default diffssc_completion)")
    _add_session_flags(r)
    _add_completion_flags(r, support_gate=False)
    r.set_defaults(target="ros2")


def _add_results(sub: argparse._SubParsersAction) -> None:
    """`diffssc results OUT`."""
    r = sub.add_parser("results", help="the README's results tables from an evaluation folder (evaluate.sh)")
    r.add_argument("out", help="evaluate.sh's output folder")
    r.add_argument("--plot", default=None, metavar="PNG", help="also draw IoU / mIoU / seconds against the steps")
    r.set_defaults(target="results")


def _add_view(sub: argparse._SubParsersAction) -> None:
    """`diffssc view OUT`."""
    v = sub.add_parser("view", help="a Rerun recording of a completion folder: input, generated and completed points "
                                    "by class, one timeline entry per scan (headless: writes the .rrd)")
    v.add_argument("out", help="the --out folder of `diffssc complete` (its sequences/SS/predictions/FFFFFF.npz)")
    v.add_argument("--rrd", default=None, metavar="FILE", help="the recording to write (default: OUT/completion.rrd)")
    opener = v.add_mutually_exclusive_group()
    opener.add_argument("--spawn", action="store_true", help="then open it in Rerun's native viewer (needs a display)")
    opener.add_argument("--serve-web", action="store_true",
                        help="then serve it to a browser with Rerun's web viewer on --port (Ctrl-C stops)")
    v.add_argument("--port", type=int, default=9090, help="--serve-web: the web viewer's HTTP port (default 9090)")
    v.set_defaults(target="view")


def _add_info(sub: argparse._SubParsersAction) -> None:
    """`diffssc info MODEL`."""
    i = sub.add_parser("info", help="print a model folder's manifest")
    i.add_argument("model_dir")
    i.set_defaults(target="info")


def build_parser() -> argparse.ArgumentParser:
    """The whole command line; one function a command."""
    p = argparse.ArgumentParser(prog="diffssc", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_data, _add_train, _add_export, _add_import, _add_verify, _add_complete, _add_evaluate, _add_calibrate,
                _add_bench, _add_demo, _add_ros2, _add_info, _add_results, _add_view):
        add(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    target = f"bench {args.what}" if args.target == "bench" else args.target
    try:
        rc = _resolve(target)(args)
    except KeyboardInterrupt:
        print("diffssc: interrupted; files written so far are complete (no partial file is left) - "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    except CliError as exc:
        print(f"diffssc: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # typed user-facing errors from the runtime
        from diffssc_runtime.errors import DiffsscError

        if isinstance(exc, DiffsscError):
            print(f"diffssc: error: {exc}", file=sys.stderr)
            return 2
        raise
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
