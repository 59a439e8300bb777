"""SSC scores exactly as semantic-kitti-api `evaluate_completion.py`, plus Chamfer distance.

Scoring (docs/design.md, "Data and evaluation facts"; semantic-kitti-api evaluate_completion.py and
auxiliary/np_ioueval.py):

- Both grids are mapped raw -> SSC classes (`classes.ssc_map`: 0 empty, 1..19, 255 ignore).
- A voxel is scored only where the target is not 255 and not invalid (`get_eval_mask`).
- Confusion matrix `conf[pred, target]` (rows = prediction, cols = ground truth), 20 x 20.
- per-class IoU_c = tp / (tp + fp + fn + 1e-15) (np_ioueval.getIoU with ignore = []): a class
  absent from both prediction and target has IoU 0 and still counts in the mean.
- mIoU = mean of IoU_1..IoU_19 (class_jaccard[1:].mean()).
- completion IoU = conf[1:, 1:].sum() / (conf.sum() - conf[0, 0]);
  precision = conf[1:, 1:].sum() / (conf[1:, :].sum() + eps);
  recall = conf[1:, 1:].sum() / (conf[:, 1:].sum() + eps), eps = float32 machine epsilon.
  Where the API would divide 0 by 0 (completion IoU with nothing but empty voxels) we return 0.

One deviation, forced: the API also maps the *prediction* through the scoring map, so a
predicted raw 1/52/99 becomes 255 and crashes its 20 x 20 matrix; here a predicted 255 counts as
empty (0).

Functions return fractions in [0, 1]; `diffssc evaluate` reports percentages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io.classes import CLASS_NAMES, NUM_CLASSES, SSC_IGNORE, UNLABELED, learning_map
from ..sparse.neighbours import NearestIndex

_EPS = float(np.finfo(np.float32).eps)


def eval_mask(target: np.ndarray, invalid: np.ndarray | None = None) -> np.ndarray:
    """Scored voxels (semantic-kitti-api ``get_eval_mask``): target not 255 and not invalid."""
    mask = np.asarray(target) != SSC_IGNORE
    if invalid is not None:
        mask &= ~np.asarray(invalid, dtype=bool).reshape(mask.shape)
    return mask


def confusion_matrix(pred: np.ndarray, target: np.ndarray, invalid: np.ndarray | None = None,
                     num_classes: int = NUM_CLASSES) -> np.ndarray:
    """Confusion matrix conf[pred, target] over scored voxels.

    Args:
        pred: [...] SSC classes (0..C-1; 255 counts as 0).
        target: [...] SSC classes (0..C-1, 255 = ignore).
        invalid: [...] bool/0-1, True = not scored (optional).
    Returns:
        [C, C] int64.
    """
    pred = np.asarray(pred).reshape(-1).astype(np.int64)  # [V]
    target = np.asarray(target).reshape(-1).astype(np.int64)  # [V]
    if pred.shape != target.shape:
        raise InputError(f"prediction has {pred.size} voxels, ground truth {target.size}")
    mask = eval_mask(target, invalid).reshape(-1)
    pred = np.where(pred == SSC_IGNORE, 0, pred)[mask]
    target = target[mask]
    if pred.size and (pred.max() >= num_classes or pred.min() < 0):
        raise InputError(f"predicted classes must be in [0, {num_classes - 1}]")
    if target.size and (target.max() >= num_classes or target.min() < 0):
        raise InputError(f"target classes must be in [0, {num_classes - 1}] or 255")
    return np.bincount(pred * num_classes + target, minlength=num_classes ** 2).reshape(
        num_classes, num_classes).astype(np.int64)


@dataclass(frozen=True)
class SSCScores:
    """Scores from a confusion matrix (fractions in [0, 1]).

    Attributes:
        iou: completion IoU (occupied vs empty).  precision, recall: of occupancy.
        miou: mean IoU over classes 1..C-1.  per_class_iou: [C] (index 0 = empty).
    """

    iou: float
    precision: float
    recall: float
    miou: float
    per_class_iou: np.ndarray

    def per_class(self, names: tuple[str, ...] = CLASS_NAMES) -> dict[str, float]:
        """{class name: IoU} for classes 1..C-1."""
        return {names[c]: float(self.per_class_iou[c]) for c in range(1, len(self.per_class_iou))}

    def percent(self) -> dict[str, object]:
        """The JSON-ready scores in percent: iou, miou, precision, recall, per_class."""
        return {"iou": 100.0 * self.iou, "miou": 100.0 * self.miou, "precision": 100.0 * self.precision,
                "recall": 100.0 * self.recall, "per_class": {k: 100.0 * v for k, v in self.per_class().items()}}


def class_iou(conf: np.ndarray) -> np.ndarray:
    """Per-class IoU ``tp / (tp + fp + fn + 1e-15)`` ``[C]`` of ``conf[pred, target]`` (np_ioueval.getIoU)."""
    conf = np.asarray(conf, dtype=np.float64)  # [C, C] rows pred, cols target
    tp = np.diag(conf)
    return tp / (conf.sum(axis=1) + conf.sum(axis=0) - tp + 1e-15)  # [C]


def point_confusion(pred: np.ndarray, target: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """``[C, C]`` confusion ``conf[pred, target]`` of per-point classes over the labelled points
    (target != 0)."""
    target = np.asarray(target).reshape(-1).astype(np.int64)  # [N]
    mask = target != UNLABELED
    pred = np.asarray(pred).reshape(-1).astype(np.int64)[mask]
    return np.bincount(pred * num_classes + target[mask], minlength=num_classes**2).reshape(num_classes, num_classes)


def point_scores(conf: np.ndarray) -> tuple[float, float, dict[int, float]]:
    """``(accuracy, miou, {class: IoU})`` of a point confusion (fractions): the mIoU and the
    per-class IoU over the classes 1..C-1 present in the target."""
    present = np.flatnonzero(conf.sum(axis=0)[1:] > 0) + 1  # classes in the target
    iou = class_iou(conf)  # [C]
    miou = float(iou[present].mean()) if present.size else 0.0
    return float(np.trace(conf) / max(int(conf.sum()), 1)), miou, {int(c): float(iou[c]) for c in present}


def segmentation_scores(pred: np.ndarray, target: np.ndarray, num_classes: int = NUM_CLASSES) -> dict[str, float]:
    """Point segmentation scores over labelled points (target != 0), for training validation:
    ``accuracy`` and ``miou``, the mean IoU of classes 1..C-1 present in the target (a validation
    batch holds few classes; absent ones would only add zeros)."""
    accuracy, miou, _ = point_scores(point_confusion(pred, target, num_classes))
    return {"miou": miou, "accuracy": accuracy}


def ssc_scores(conf: np.ndarray) -> SSCScores:
    """Completion IoU, precision, recall, per-class IoU and mIoU (evaluate_completion.py)."""
    conf = np.asarray(conf, dtype=np.float64)  # [C, C] rows pred, cols target
    per_class = class_iou(conf)  # [C]
    occ_tp = conf[1:, 1:].sum()
    denom = conf.sum() - conf[0, 0]
    return SSCScores(
        iou=float(occ_tp / denom) if denom > 0 else 0.0,
        precision=float(occ_tp / (conf[1:, :].sum() + _EPS)),
        recall=float(occ_tp / (conf[:, 1:].sum() + _EPS)),
        miou=float(per_class[1:].mean()),
        per_class_iou=per_class,
    )


def raw_to_ssc_prediction(raw: np.ndarray) -> np.ndarray:
    """Raw ids of a submission `.label` -> SSC classes, ignore classes counted as empty."""
    return learning_map(raw)


def nearest_distances(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Exact distance from each query point ``[Q, 3]`` to its nearest point in ``ref`` ``[R, 3]``
    (``geometry.NearestIndex``, the one nearest-neighbour implementation of the runtime)."""
    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if len(query) == 0:
        return np.zeros(0)
    if len(ref) == 0:
        return np.full(len(query), np.inf)
    return NearestIndex(ref).query(query)[1]


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance in metres (LiDiff convention):
    0.5 * (mean_a min_b |a - b| + mean_b min_a |b - a|), exact nearest neighbours."""
    if len(a) == 0 or len(b) == 0:
        raise InputError("Chamfer distance needs two non-empty point clouds")
    return 0.5 * (float(nearest_distances(a, b).mean()) + float(nearest_distances(b, a).mean()))
