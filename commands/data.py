"""``diffssc data synth`` and ``diffssc data gt``: synthetic sequences and aggregated ground truth.

``data synth``: sequence k uses seed S + k and folder ``sequences/{first_sequence + k:02d}``; the
ground truth (:mod:`diffssc_runtime.groundtruth`) is generated for each unless ``--no-gt``.
"""

from __future__ import annotations

import argparse
import sys
import time

from diffssc_runtime.errors import InputError
from diffssc_runtime.groundtruth import GroundTruthConfig, build_ground_truth
from diffssc_runtime.synth.lidar import LidarConfig
from diffssc_runtime.synth.sequence import SynthConfig, write_sequence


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
        cfg = SynthConfig(seed=args.seed + k, frames=args.frames,
                          lidar=LidarConfig(beams=args.beams, azimuth_steps=args.azimuth_steps))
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
