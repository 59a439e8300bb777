"""``diffssc evaluate --pred DIR --gt DIR``: SSC scores of point or voxel predictions."""

from __future__ import annotations

import argparse
import json

from diffssc_runtime.scoring.evaluate import evaluate


def format_table(result: dict[str, object]) -> str:
    """Human-readable per-class table (percentages)."""
    lines = [f"SSC evaluation, volume {result['volume']}, {result['frames']} frames (percent)",
             f"{'class':<16}{'IoU':>8}"]
    for name, v in result["per_class"].items():  # type: ignore[union-attr]
        lines.append(f"{name:<16}{v:8.2f}")
    lines += ["-" * 24, f"{'mIoU':<16}{result['miou']:8.2f}", f"{'IoU (completion)':<16}"
              f"{result['iou']:8.2f}", f"{'precision':<16}{result['precision']:8.2f}",
              f"{'recall':<16}{result['recall']:8.2f}"]
    cd = result["chamfer"]
    lines.append(f"{'Chamfer (m)':<16}{'n/a' if cd is None else f'{cd:8.4f}':>8}")
    return "\n".join(lines)


def evaluate_main(args: argparse.Namespace) -> int:
    """Entry point of `diffssc evaluate`."""
    result = evaluate(args.pred, args.gt, args.volume)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result))
    return 0


def evaluate_segmenter_main(args: argparse.Namespace) -> int:
    """``diffssc evaluate-segmenter ROOT --model MODEL [--scans N] [--json]``."""
    from pathlib import Path

    from diffssc_runtime.model.folder import DIFFSSC_KINDS, EXAMPLE, model_folder
    from diffssc_runtime.pipeline import Pipeline
    from diffssc_runtime.scoring.segmenter import format_scores, score_segmenter

    model_folder(args.model, DIFFSSC_KINDS, "--model",
                 f"`diffssc evaluate-segmenter` scores the segmenter of a diffssc model folder: name one, e.g. {EXAMPLE} "
                 "(an imported folder's segmenter is a copy of one, the same weights: score that folder)")
    pipe = Pipeline.from_dir(args.model, args.threads)
    result = score_segmenter(pipe, Path(args.root), args.scans or 0)  # --scans: a positive count; absent = all (0)
    print(json.dumps(result) if args.json else format_scores(result))
    return 0
