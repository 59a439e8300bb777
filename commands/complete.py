"""``diffssc complete SCAN|FOLDER|DATASET_ROOT --model MODEL_DIR --out DIR``.

Completes one scan, a folder of scans or a whole dataset root (``sequences/SS/velodyne/``) and
writes each scan's outputs (:mod:`diffssc_runtime.outputs`). Folder and dataset runs keep a
journal in ``--out`` (:mod:`diffssc_runtime.runs.journal`): a rerun resumes where a killed run
stopped, a rerun with other settings is refused (``--overwrite`` redoes it), and a scan that
fails is recorded and skipped so the others still complete (``--fail-fast`` stops instead); the
run ends with a summary and exit code 1 when any scan failed. ``--shard I/N`` completes every
N-th scan from the I-th (array jobs); ``--ray [ADDRESS]`` spreads the scans over Ray actors. A bag
(ROS 1, ROS 2, MCAP) is completed message by message (``--topic``); ``--out-bag`` writes the
completions as a bag (``runtime/runs/bag_output.py``), ``--format pcd`` each one as a PCD.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from diffssc_runtime.errors import InputError
from diffssc_runtime.io.bag_writer import check_out_bag
from diffssc_runtime.io.bags import is_bag
from diffssc_runtime.io.cloud import parse_intensity_scale
from diffssc_runtime.io.files import check_writable_dir
from diffssc_runtime.io.readers import check_libraries
from diffssc_runtime.model.sessions import SessionOptions
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.runs.dataset import RunSpec, RunSummary, run_scans
from diffssc_runtime.runs.scans import ScanItem, Shard, check_out_not_input, find_scans
from diffssc_runtime.sensor_frame import SensorFrame
from diffssc_runtime.viewer import RecordedScan, check_recording_path

from .view import record


def completion_options(args: argparse.Namespace) -> CompletionOptions:
    """The completion settings named by the command-line flags (validated)."""
    return CompletionOptions(
        steps=args.steps, sampler=args.sampler, guidance=args.guidance, seed=args.seed, stages=args.stages,
        num_points=args.points, repeats=args.repeats, merge_input=not args.generated_only,
        carve=not args.no_carve, semantics=args.semantics, gate=not args.no_gate,
    )


def _gate(args: argparse.Namespace) -> str:
    if args.no_gate:
        return "none"
    return args.support_gate or "model"


def _stop_on_sigterm() -> None:
    """SIGTERM (a scheduler ending the job) unwinds like Ctrl-C: temporaries are removed."""

    def handler(signum: int, frame: object) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, handler)


def write_run_recording(rrd: Path | None, out: Path, items: list[ScanItem], summary: RunSummary) -> None:
    """``--rrd``: the Rerun recording of the run's completed scans, those done before included
    (every item that did not fail: its outputs are in ``out``), written atomically."""
    if rrd is None:
        return
    failed = {item.key for item, _ in summary.failed}
    done = [RecordedScan.of(out, it.sequence, it.frame) for it in items if it.key not in failed]
    if not done:
        print(f"--rrd {rrd}: not written: no scan of this run completed", file=sys.stderr)
        return
    record(rrd, done)


def _out_bag(args: argparse.Namespace, src: Path, shard: Shard) -> Path | None:
    """``--out-bag``, refused before any work: it needs a bag as input and every message (no
    ``--shard``), and a path ``io.bag_writer`` can write."""
    if not args.out_bag:
        return None
    if not is_bag(src):
        raise InputError(f"--out-bag {args.out_bag}: the input {src} is not a bag (.bag, .mcap, .db3 or a ROS 2 bag "
                         "folder); --out-bag writes one completed PointCloud2 per input message (for scan files, "
                         "--format pcd writes each completion as a PCD)")
    if getattr(args, "output_frame", "input") != "input":
        raise InputError(f"--out-bag with --output-frame {args.output_frame}: the output bag's completions carry the input "
                         "messages' frame id, so they are written in the input's frame; leave --output-frame out (the "
                         "PCD / PLY / NPZ outputs of a run without --out-bag can be in the model's frame)")
    if shard.count > 1:
        raise InputError("--out-bag with --shard: a shard holds only some of the messages; complete the shards without "
                         "--out-bag, then rerun once without --shard and with --out-bag (the messages are done: it "
                         "only writes the bag)")
    check_out_bag(Path(args.out_bag), src)
    return Path(args.out_bag)


def write_out_bag(out_bag: Path | None, items: list[ScanItem], out: Path) -> None:
    """``--out-bag``: the run's output bag (``runs.bag_output``), assembled from ``out``."""
    if out_bag is None:
        return
    from diffssc_runtime.runs.bag_output import completed_topic, write_run_bag

    counts = write_run_bag(out_bag, items, out)
    topic = items[0].message.topic if items and items[0].message else ""
    failed = counts["inputs"] - counts["completed"]
    print(f"--out-bag {out_bag}: {counts['completed']} completed PointCloud2 on {completed_topic(topic)}, "
          f"{counts['inputs']} input clouds on {topic}"
          + (f"; {failed} message(s) failed and have no completion" if failed else ""))


def sensor_settings(args: argparse.Namespace) -> tuple[SensorFrame, float | None]:
    """The sensor's frame and intensity scale named by ``--extrinsics`` / ``--sensor-height``,
    ``--output-frame`` and ``--intensity-scale`` (validated; None: auto)."""
    frame = SensorFrame.from_flags(args.extrinsics, args.sensor_height, args.output_frame)
    return frame, parse_intensity_scale(args.intensity_scale)


def complete_main(args: argparse.Namespace) -> int:
    if not str(args.out).strip():
        raise InputError("--out is empty; name the folder to write the completions to")
    if args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    frame, intensity_scale = sensor_settings(args)
    src, out = Path(args.scan), Path(args.out)
    check_out_not_input(src, out)
    shard = Shard.parse(args.shard) if args.shard else Shard()
    out_bag = _out_bag(args, src, shard)
    items = shard.select(find_scans(src, tuple(args.sequences or ()), args.topic)[::args.every])
    if args.labels is not None and (not src.is_file() or is_bag(src)):
        raise InputError("--labels works with a single scan file, not a folder or a bag")
    check_libraries([it.path for it in items if it.message is None])  # a missing extra, once, before the model
    SessionOptions(args.threads, args.provider)  # refuse bad --threads / --provider before any work
    spec = RunSpec(model_dir=Path(args.model), out=out, options=completion_options(args), threads=args.threads,
                   provider=args.provider, precision=args.precision, cpu_arena=args.cpu_arena, gate=_gate(args),
                   labels=Path(args.labels) if args.labels else None,
                   progress=args.ray is None and sys.stderr.isatty(), png=not args.no_png,
                   formats=tuple(args.format or ()) + (("pcd",) if out_bag else ()), frame=frame,
                   intensity_scale=intensity_scale)
    check_writable_dir(out, "--out")
    rrd = check_recording_path(args.rrd, "--rrd") if args.rrd else None
    _stop_on_sigterm()
    outcomes = None
    if args.ray is not None:
        from diffssc_runtime.runs.ray_cluster import RayOptions, ray_outcomes

        outcomes = ray_outcomes(spec, RayOptions(address=args.ray or None, actors=args.actors))
    elif args.actors is not None:
        raise InputError("--actors needs --ray (the actors are Ray's); add --ray or leave --actors out")
    keep_going = (src.is_dir() or is_bag(src)) and not args.fail_fast
    summary = run_scans(items, spec, shard.name, args.overwrite, keep_going, outcomes)
    print(summary.report(), file=sys.stderr if summary.failed else sys.stdout)
    write_run_recording(rrd, out, items, summary)
    write_out_bag(out_bag, items, out)
    return 1 if summary.failed else 0

