"""The model's segmenter scored point by point on labelled scans (``diffssc evaluate-segmenter
ROOT --model MODEL``): how well the first stage, whose classes a completion inherits, labels
real SemanticKITTI scans. Each scan is cropped to V_sphere as a completion crops it; points
labelled unlabelled (class 0) are ignored. Per scan: point accuracy and the mIoU over the classes
present in that scan; over all scans: one confusion matrix, its accuracy and per-class IoU.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import classes, kitti
from . import metrics
from .scan_statistics import dataset_scans


def _scores(conf: np.ndarray) -> dict[str, Any]:
    accuracy, miou, iou = metrics.point_scores(conf)
    return {"accuracy": round(100 * accuracy, 2), "miou": round(100 * miou, 2),
            "per_class": {classes.CLASS_NAMES[c]: round(100 * v, 2) for c, v in iou.items()}}


def score_segmenter(pipe: Any, root: Path, max_scans: int = 0) -> dict[str, Any]:  # noqa: ANN401 - a Pipeline
    """Scores of ``pipe``'s segmenter on the labelled scans of the dataset ``root`` (percent)."""
    items = [(s, lab) for s, lab in dataset_scans(Path(root), max_scans) if lab is not None]
    if not items:
        raise InputError(f"{root}: no labelled scans (sequences/SS/velodyne/*.bin with labels/*.label)")
    c = pipe.num_classes
    total = np.zeros((c, c), np.int64)
    scans = []
    for scan_path, label_path in items:
        scan = kitti.read_scan(scan_path)
        target = classes.learning_map(kitti.read_label(label_path, len(scan))).astype(np.int64)  # [N]
        prepared, rows = pipe.prepare_scan(scan)
        pred = pipe.segment(prepared).argmax(axis=1).astype(np.int64)  # [N']
        conf = metrics.point_confusion(pred, target[rows], c)
        total += conf
        scans.append({"scan": f"{scan_path.parent.parent.name}/{scan_path.stem}", **_scores(conf)})
    return {"scans": scans, "all": _scores(total)}


def format_scores(result: dict[str, Any]) -> str:
    """A table: one row per scan, then per-class IoU over all scans (percent)."""
    lines = [f"{'scan':<12}{'accuracy':>10}{'mIoU':>8}"]
    lines += [f"{s['scan']:<12}{s['accuracy']:>10.1f}{s['miou']:>8.1f}" for s in result["scans"]]
    a = result["all"]
    lines += [f"{'all':<12}{a['accuracy']:>10.1f}{a['miou']:>8.1f}", "", "per-class IoU over all scans:"]
    lines += [f"  {name:<14}{v:6.1f}" for name, v in a["per_class"].items()]
    return "\n".join(lines)
