"""``diffssc data synth``, ``data gt`` and ``data compare``: synthetic sequences, aggregated ground
truth, and the statistics of a synthetic set against a real one.

``data synth``: sequence k uses seed S + k and folder ``sequences/{first_sequence + k:02d}``; the
ground truth (:mod:`diffssc_runtime.scoring.groundtruth`) is generated for each unless ``--no-gt``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from diffssc_runtime.config_base import merge_config
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.files import check_writable_dir
from diffssc_runtime.scoring.groundtruth import GroundTruthConfig, build_ground_truth
from diffssc_runtime.synth.lidar import LidarConfig
from diffssc_runtime.synth.sequence import SynthConfig, write_sequence


def synth_config(args: argparse.Namespace, seed: int) -> SynthConfig:
    """The sequence's config: the flags, then the ``--world`` JSON (``{"lidar": {...}, "scene":
    {...}}``, merged key by key) over them."""
    base = SynthConfig(seed=seed, frames=args.frames,
                       lidar=LidarConfig(beams=args.beams, azimuth_steps=args.azimuth_steps)).to_dict()
    if args.world is None:
        return SynthConfig.from_dict(base)
    path = Path(args.world)
    try:
        world = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"--world {path}: not a readable JSON file ({exc})") from None
    if not isinstance(world, dict) or set(world) - {"lidar", "scene", "frame_dt"}:
        raise InputError(f"--world {path}: a JSON object of 'lidar', 'scene' (and 'frame_dt') sections expected")
    try:
        return SynthConfig.from_dict(merge_config(base, world))
    except InputError as exc:
        raise InputError(f"--world {path}: {exc}") from None


def synth_main(args: argparse.Namespace) -> int:
    """Entry point of ``diffssc data synth``."""
    for name in ("sequences", "frames", "beams", "azimuth_steps"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.first_sequence < 0 or args.first_sequence + args.sequences > 100:
        raise InputError("sequence folders must be 00..99: check --first-sequence/--sequences")
    for k in range(args.sequences):
        t0 = time.perf_counter()
        seq = f"{args.first_sequence + k:02d}"
        cfg = synth_config(args, args.seed + k)
        write_sequence(args.out, seq, cfg)
        t1 = time.perf_counter()
        msg = f"synth: sequence {seq} (seed {cfg.seed}, {cfg.frames} frames) scans {t1 - t0:.1f} s"
        if not args.no_gt:
            build_ground_truth(args.out, seq, GroundTruthConfig())
            msg += f", ground truth {time.perf_counter() - t1:.1f} s"
        print(msg, file=sys.stderr)
    return 0


def gt_main(args: argparse.Namespace) -> int:
    """``diffssc data gt --root DIR --sequence SEQ [--volume pano|kitti|both] [--every N]``."""
    volumes = ("kitti", "pano") if args.volume == "both" else (args.volume,)
    cfg = GroundTruthConfig(every=int(args.every), volumes=volumes)
    summary = build_ground_truth(args.root, str(args.sequence), cfg)
    print(f"ground truth: sequence {summary['sequence']}, {len(summary['gt_frames'])} of "
          f"{summary['frames']} frames, {summary['map_points']} map points, "
          f"{summary['seconds']} s", file=sys.stderr)
    return 0


def compare_main(args: argparse.Namespace) -> int:
    """``diffssc data compare SYNTH_ROOT REAL_ROOT --out DIR [--scans N] [--no-png]``."""
    from diffssc_runtime.scoring.data_compare import compare_table, write_report
    from diffssc_runtime.scoring.scan_statistics import root_statistics

    check_writable_dir(args.out, "--out")  # an --out that cannot be written is refused before the scans are read
    synth = root_statistics(Path(args.synth), args.scans).summary()
    real = root_statistics(Path(args.real), args.scans).summary()
    written = write_report(Path(args.out), synth, real, png=not args.no_png)
    print(compare_table(synth, real))
    print(f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0
