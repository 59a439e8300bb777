"""`diffssc evaluate --pred DIR --gt DIR [--volume pano|kitti] [--json]`.

Ground truth (`--gt`): a dataset root whose `sequences/SS/voxels/` (V_kitti) or
`sequences/SS/voxels_pano/` (V_pano) hold `FFFFFF.label` (uint16 raw ids) + `FFFFFF.invalid`.

Predictions (`--pred`), looked up per ground-truth frame SS/FFFFFF in this order:
  1. point predictions `PRED/sequences/SS/predictions/FFFFFF.{npz,ply}`,
     `PRED/sequences/SS/FFFFFF.{npz,ply}`, or flat `PRED/FFFFFF.{npz,ply}` (flat files only when
     the ground truth has a single sequence): points [N, 3] float32 in the scan's LiDAR frame and
     labels [N] learning classes 0..19 (NPZ keys `points`, `labels`; PLY vertex x, y, z, label),
     voxelized into the volume (majority class per voxel); they also give the Chamfer distance;
  2. `PRED/sequences/SS/predictions/FFFFFF.label` (`predictions_pano/` for --volume pano):
     the semantic-kitti-api submission layout, uint16 raw ids on the volume's grid.
Frames without a prediction are skipped (listed on stderr); no match at all is an error.

Scores: semantic-kitti-api evaluate_completion.py (see metrics.py), accumulated over all frames in
one confusion matrix. IoU, precision, recall, mIoU and per-class IoU are PERCENTAGES (0-100) in
both the table and the JSON. Chamfer distance (metres, mean over frames) compares point
predictions with `GT/sequences/SS/gt_points/FFFFFF.npz`, both cropped to the volume; it is null
when predictions are voxels or no gt_points exist.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import classes, files, npz, ply, ssc
from ..io.classes import NUM_CLASSES
from ..io.ssc import Volume
from ..outputs import OUTPUTS, POINT_KINDS, output_paths
from . import metrics


@dataclass(frozen=True)
class GTFrame:
    """One ground-truth frame: sequence id, frame id, label file path."""

    sequence: str
    frame: str
    label_path: Path


def find_gt_frames(gt_root: Path, volume: Volume, flag: str = "--gt") -> list[GTFrame]:
    """All `sequences/SS/<voxel dir>/FFFFFF.label` under the dataset root, sorted (``flag``:
    the option that named the root, for the error message)."""
    seq_root = gt_root / "sequences"
    if not seq_root.is_dir():
        raise InputError(f"{flag} {gt_root}: no sequences/ folder (expected a dataset root with "
                         f"sequences/SS/{ssc.VOXEL_DIRS[volume.name]}/FFFFFF.label)")
    vdir = ssc.VOXEL_DIRS[volume.name]
    frames = [GTFrame(p.parent.parent.name, p.stem, p)
              for p in sorted(seq_root.glob(f"*/{vdir}/*.label"))]
    if not frames:
        raise InputError(f"{flag} {gt_root}: no sequences/SS/{vdir}/*.label files (run "
                         f"`diffssc data gt --root {gt_root} --sequence SS --volume {volume.name}`)")
    return frames


def load_gt(f: GTFrame, volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """(SSC target ``[X, Y, Z]`` 0 empty / 1..19 / 255 ignore, invalid mask ``[X, Y, Z]``) of a frame."""
    target = classes.ssc_map(ssc.read_voxel_label(f.label_path, volume))
    return target, ssc.read_voxel_bits(f.label_path.with_suffix(".invalid"), volume)


def find_prediction(pred_root: Path, f: GTFrame, volume: Volume, flat_ok: bool) -> Path | None:
    """The prediction file of a GT frame (see module doc for the search order), or None."""
    ours = output_paths(pred_root, f.sequence, f.frame, (*POINT_KINDS, volume.name))  # what `complete` writes
    pdir = ours[volume.name].parent  # predictions/ or predictions_pano/
    seq = pred_root / "sequences" / f.sequence
    # point clouds first (they also give the Chamfer distance), then voxel predictions
    candidates = []
    for kind in POINT_KINDS:
        name = f"{f.frame}{OUTPUTS[kind].suffix}"
        candidates += [ours[kind], pdir / name, seq / name]
    candidates.append(ours[volume.name])
    if flat_ok:
        candidates += [pred_root / f"{f.frame}{OUTPUTS[kind].suffix}" for kind in POINT_KINDS]
    return next((c for c in candidates if c.is_file()), None)


def load_point_prediction(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] float32, labels [N] int64 learning classes) from `.npz` or `.ply`."""
    if path.suffix == ".npz":
        d = npz.read_npz(path, required=("points", "labels"))
        pts, lab = np.asarray(d["points"], np.float32), np.asarray(d["labels"]).reshape(-1)
    else:
        d = ply.read_ply(path)
        if "label" not in d:
            raise InputError(f"{path}: PLY prediction needs a per-vertex 'label' property")
        pts, lab = d["points"], d["label"]
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) != len(lab):
        raise InputError(f"{path}: need points [N, 3] and labels [N], got {pts.shape} / {lab.shape}")
    files.check_finite(pts, path)
    lab = lab.astype(np.int64)
    bad = (lab < 0) | (lab >= NUM_CLASSES)  # [N]
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} labels outside the learning classes 0..{NUM_CLASSES - 1} "
                         f"(e.g. {int(lab[bad][0])}); predictions carry learning classes - map raw SemanticKITTI ids "
                         "with learning_map (diffssc_runtime.io.classes.learning_map) first")
    return pts, lab


def _crop(points: np.ndarray, volume: Volume) -> np.ndarray:
    _, inside = volume.voxel_indices(points)
    return points[inside]


def evaluate(pred_root: str | Path, gt_root: str | Path, volume_name: str = "kitti"
             ) -> dict[str, object]:
    """Score predictions against ground truth; returns the JSON-ready result dict."""
    volume = ssc.get_volume(volume_name)
    pred_root, gt_root = Path(pred_root), Path(gt_root)
    if not pred_root.is_dir():
        raise InputError(f"--pred {pred_root}: not a folder")
    gt_frames = find_gt_frames(gt_root, volume)
    flat_ok = len({f.sequence for f in gt_frames}) == 1
    conf = np.zeros((classes.NUM_CLASSES, classes.NUM_CLASSES), np.int64)
    chamfers: list[float] = []
    missing: list[str] = []
    n = 0
    for f in gt_frames:
        ppath = find_prediction(pred_root, f, volume, flat_ok)
        if ppath is None:
            missing.append(f"{f.sequence}/{f.frame}")
            continue
        target, invalid = load_gt(f, volume)
        if ppath.suffix == ".label":
            pred = metrics.raw_to_ssc_prediction(ssc.read_voxel_label(ppath, volume))
        else:
            pts, lab = load_point_prediction(ppath)
            pred = ssc.voxelize_prediction(pts, lab, volume)
            gt_pts_path = gt_root / "sequences" / f.sequence / "gt_points" / f"{f.frame}.npz"
            if gt_pts_path.is_file():
                gt_pts = _crop(npz.read_npz(gt_pts_path, ("points",))["points"], volume)
                p_pts = _crop(pts, volume)
                if len(gt_pts) and len(p_pts):
                    chamfers.append(metrics.chamfer_distance(p_pts, gt_pts))
        conf += metrics.confusion_matrix(pred, target, invalid)
        n += 1
    if n == 0:
        raise InputError(f"--pred {pred_root}: no prediction matches any of the {len(gt_frames)} "
                         f"ground-truth frames (expected e.g. {pred_root}/sequences/"
                         f"{gt_frames[0].sequence}/predictions/{gt_frames[0].frame}.label or "
                         f".npz; see docs/data.md)")
    if missing:
        print(f"diffssc evaluate: {len(missing)} ground-truth frames have no prediction and were "
              f"skipped: {', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}",
              file=sys.stderr)
    s = metrics.ssc_scores(conf)
    return {
        **s.percent(),
        "chamfer": float(np.mean(chamfers)) if chamfers else None,
        "frames": n, "volume": volume.name,
    }
