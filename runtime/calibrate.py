"""`diffssc calibrate MODEL --data ROOT --sequences 00 01`: fit the per-class support gate.

Runs the pipeline (visibility carving on, no gate) on every ground-truth frame of the given
sequences - training sequences, never the one that is scored - and picks for each class ``c``
the support radius ``r_c`` (:mod:`.support_gate`) from a fixed grid that maximises class
``c``'s SSC IoU over all those frames, voxelized and scored exactly as ``diffssc evaluate``
does (majority vote per voxel, semantic-kitti-api confusion matrix). Classes are fitted one
after the other (coordinate ascent, one pass in class order); ties go to the smaller radius, so
a class the calibration frames cannot judge (absent there) is not added. The result is written
to ``MODEL/support_gate.json`` (or ``--out``), with the frames used and the scores with and
without the gate.

Scoring is sparse: only voxels holding a point are looked at; the empty-prediction row of the
confusion matrix follows from the per-class counts of scored target voxels.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import kitti, ssc
from .io.classes import NUM_CLASSES
from .io.ssc import Volume
from .options import CompletionOptions
from .pipeline import Pipeline
from .scoring import metrics
from .scoring.evaluate import find_gt_frames, load_gt
from .support_gate import SupportGateConfig

#: Candidate support radii (metres); ``inf`` = unlimited.
RADIUS_GRID = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, float("inf"))


@dataclass
class GateFrame:
    """One calibration frame, reduced to what scoring a gate needs.

    Attributes:
        obs_flat / obs_labels: flat voxel index ``[N]`` and class of the observed points inside
            the volume.  gen_flat / gen_labels / gen_dist: the same for the generated points,
            plus their distance to the nearest observed point ``[M]``.
        touched: sorted flat indices ``[U]`` of every voxel holding a point; touched_target
            ``[U]`` their SSC class, ``-1`` where not scored (ignore / invalid).
        target_counts: ``[C]`` scored target voxels per class over the whole volume.
    """

    obs_flat: np.ndarray
    obs_labels: np.ndarray
    gen_flat: np.ndarray
    gen_labels: np.ndarray
    gen_dist: np.ndarray
    touched: np.ndarray
    touched_target: np.ndarray
    target_counts: np.ndarray


def gate_frame(observed: np.ndarray, observed_labels: np.ndarray, generated: np.ndarray,
               generated_labels: np.ndarray, target: np.ndarray, invalid: np.ndarray, volume: Volume) -> GateFrame:
    """A :class:`GateFrame` from points ``[N, 3]`` / ``[M, 3]`` with classes and the frame's
    SSC target grid ``[X, Y, Z]`` (0 empty, 1..19, 255 ignore) and invalid mask."""
    dist = metrics.nearest_distances(generated, observed)  # [M]; inf when nothing was observed
    obs_flat, obs_in = ssc.volume_flat_indices(observed, volume)
    gen_flat, gen_in = ssc.volume_flat_indices(generated, volume)
    scored = metrics.eval_mask(target, invalid)  # [X, Y, Z]
    tflat = np.where(scored, np.asarray(target, np.int64), -1).reshape(-1)  # [V]
    touched = np.unique(np.concatenate([obs_flat, gen_flat]))  # [U]
    counts = np.bincount(tflat[tflat >= 0], minlength=NUM_CLASSES)
    return GateFrame(obs_flat, np.asarray(observed_labels, np.int64)[obs_in], gen_flat,
                     np.asarray(generated_labels, np.int64)[gen_in], dist[gen_in], touched,
                     tflat[touched], counts)


def frame_confusion(f: GateFrame, radius: np.ndarray) -> np.ndarray:
    """``[C, C]`` confusion matrix (``conf[pred, target]``) of one frame with the generated
    points gated by ``radius [C]``; equals ``metrics.confusion_matrix`` of the voxelized scene."""
    keep = f.gen_dist <= radius[f.gen_labels]  # [M]
    flat = np.concatenate([f.obs_flat, f.gen_flat[keep]])
    labels = np.concatenate([f.obs_labels, f.gen_labels[keep]])
    vox, winner = ssc.majority_vote(flat, labels, unlabeled=0)  # [U'], [U']
    target = f.touched_target[np.searchsorted(f.touched, vox)]  # [U']
    sel = (target >= 0) & (winner > 0)
    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    conf[1:] = np.bincount(winner[sel] * NUM_CLASSES + target[sel], minlength=NUM_CLASSES ** 2
                           ).reshape(NUM_CLASSES, NUM_CLASSES)[1:]
    conf[0] = f.target_counts - conf[1:].sum(axis=0)  # every other scored voxel is predicted empty
    return conf


def gated_scores(frames: list[GateFrame], radius: np.ndarray) -> metrics.SSCScores:
    """SSC scores over ``frames`` (one confusion matrix) with the gate ``radius [C]``."""
    return metrics.ssc_scores(sum(frame_confusion(f, radius) for f in frames))


def fit_radii(frames: list[GateFrame], grid: tuple[float, ...] = RADIUS_GRID) -> np.ndarray:
    """Per-class radii ``[C]`` maximising each class's IoU (coordinate ascent, see module doc)."""
    if not frames:
        raise InputError("support gate calibration needs at least one ground-truth frame")
    radius = np.full(NUM_CLASSES, np.inf)
    for c in range(1, NUM_CLASSES):
        best_r, best_iou = None, -1.0
        for r in sorted(grid):
            trial = radius.copy()
            trial[c] = r
            iou = float(gated_scores(frames, trial).per_class_iou[c])
            if iou > best_iou + 1e-12:
                best_r, best_iou = r, iou
        radius[c] = best_r
    return radius


def calibrate(pipe: Pipeline, data_root: str | Path, sequences: list[str], volume_name: str = "pano",
              options: CompletionOptions | None = None, log=print) -> SupportGateConfig:  # noqa: ANN001
    """Complete the GT frames of ``sequences`` under ``data_root`` with ``options`` (stages,
    sampler, steps, seed; the gate always off: it is what is fitted) and fit the gate."""
    opts = replace(options or CompletionOptions(), gate=False)
    volume = ssc.get_volume(volume_name)
    root = Path(data_root)
    wanted = set(sequences)
    gt = [f for f in find_gt_frames(root, volume, "--data") if f.sequence in wanted]
    missing = sorted(wanted - {f.sequence for f in gt})
    if missing:
        raise InputError(f"--data {root}: sequences {missing} have no {ssc.VOXEL_DIRS[volume.name]}/ ground "
                         f"truth (run `diffssc data gt --root {root} --sequence SS`)")
    t0 = time.perf_counter()
    frames: list[GateFrame] = []
    digest = hashlib.sha256()  # identifies the data (scans + ground truth), not where it lay
    for f in gt:
        scan_path = root / "sequences" / f.sequence / "velodyne" / f"{f.frame}.bin"
        if not scan_path.is_file():
            raise InputError(f"{scan_path}: scan of ground-truth frame {f.sequence}/{f.frame} missing")
        scan = kitti.read_scan(scan_path)
        res = pipe.complete(scan, opts)
        n = len(res.input_points)  # the completed scene: observed points first, labelled as evaluate reads them
        target, invalid = load_gt(f, volume)
        for part in (f"{f.sequence}/{f.frame}".encode(), scan.tobytes(), target.tobytes(), invalid.tobytes()):
            digest.update(part)
        frames.append(gate_frame(res.points[:n], res.labels[:n], res.points[n:], res.labels[n:], target, invalid, volume))
        log(f"calibrate: {f.sequence}/{f.frame}: {len(res.points) - n} generated points")
    t1 = time.perf_counter()
    radius = fit_radii(frames)
    before, after = gated_scores(frames, np.full(NUM_CLASSES, np.inf)), gated_scores(frames, radius)
    settings = res.settings
    provenance = {
        "sequences": sorted(wanted), "frames": len(frames), "frame_list": [f"{f.sequence}/{f.frame}" for f in gt],
        "data_sha256": digest.hexdigest(),
        "volume": volume.name, "stages": opts.stages, "sampler": settings.get("sampler"), "steps": settings.get("steps"),
        "seed": opts.seed, "radius_grid": [None if not np.isfinite(r) else r for r in RADIUS_GRID],
        "objective": "per-class SSC IoU, coordinate ascent in class order, ties -> smaller radius",
        "ungated": before.percent(), "gated": after.percent(),
        "completion_s": round(t1 - t0, 1), "fit_s": round(time.perf_counter() - t1, 1),
    }
    return SupportGateConfig.from_table(radius, str(pipe.manifest.get("weights_sha256", "")), provenance)


__all__ = ["RADIUS_GRID", "GateFrame", "gate_frame", "frame_confusion", "gated_scores", "fit_radii", "calibrate"]
