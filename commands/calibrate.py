"""``diffssc calibrate MODEL_DIR --data DIR --sequences 00 01``: fit the per-class support gate."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from diffssc_runtime.calibrate import calibrate
from diffssc_runtime.io.files import check_writable_dir
from diffssc_runtime.model.folder import DIFFSSC_KINDS, EXAMPLE, model_folder
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.pipeline import Pipeline
from diffssc_runtime.support_gate import GATE_FILE, write_gate


def calibrate_main(args: argparse.Namespace) -> int:
    """Entry point of ``diffssc calibrate``."""
    model_folder(args.model_dir, DIFFSSC_KINDS, "MODEL_DIR",
                 "`diffssc calibrate` fits the support gate of a diffssc model folder (an imported LiDiff-family model "
                 f"has none: its pipeline keeps every generated point); name one, e.g. {EXAMPLE}")
    out = Path(args.out) if args.out else Path(args.model_dir) / GATE_FILE
    check_writable_dir(out.parent, "--out" if args.out else "MODEL_DIR")  # before the long run
    pipe = Pipeline.from_dir(args.model_dir, threads=args.threads, load_gate=False)  # it fits a new one
    options = CompletionOptions(stages=args.stages, steps=args.steps, sampler=args.sampler, seed=args.seed)
    gate = calibrate(pipe, args.data, list(args.sequences), args.volume, options)
    write_gate(out, gate)
    cal = gate.calibration
    print(json.dumps({"radii": gate.radii, "ungated": {k: cal["ungated"][k] for k in ("iou", "miou")},
                      "gated": {k: cal["gated"][k] for k in ("iou", "miou")}, "out": str(out)}))
    return 0
