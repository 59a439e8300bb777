"""The files of one completed scan, each written atomically.

Under ``OUT/sequences/SS/`` for frame ``FFFFFF``:

* ``predictions/FFFFFF.npz`` - ``points`` [M, 3] float32, ``labels`` [M] learning classes,
  ``probs`` [M, C] float16, ``input_points``, ``input_labels``, and the run ``settings``;
* ``predictions/FFFFFF.ply`` - binary PLY, RGB by class, label;
* ``predictions/FFFFFF.label`` and ``predictions_pano/FFFFFF.label`` - the completion voxelized
  into V_kitti (256x256x32) and V_pano (512x256x32), uint16 RAW SemanticKITTI ids
  (``learning_map_inv``), ready for semantic-kitti-api's ``evaluate_completion.py``;
* ``predictions/FFFFFF.png`` - bird's-eye and side views, input beside completion, with a legend
  (needs matplotlib: the ``viz`` extra; skipped with a warning otherwise).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from .io import classes, npz, ply, ssc
from .errors import DiffsscError
from .metrics import voxelize_prediction
from .pipeline import Completion

#: Output kinds in the order they are written (the PNG last: it is the slowest and optional).
KINDS = ("npz", "ply", "kitti", "pano", "png")


def output_paths(out: Path, seq: str, frame: str) -> dict[str, Path]:
    """``{kind: path}`` of one scan's outputs under the output root ``out``."""
    base = out / "sequences" / seq
    return {
        "npz": base / "predictions" / f"{frame}.npz",
        "ply": base / "predictions" / f"{frame}.ply",
        "kitti": base / "predictions" / f"{frame}.label",
        "pano": base / "predictions_pano" / f"{frame}.label",
        "png": base / "predictions" / f"{frame}.png",
    }


def write_outputs(result: Completion, paths: dict[str, Path], png: bool = True) -> list[str]:
    """Write one completion's NPZ, PLY, SSC voxel files and PNG (each atomically); returns the
    kinds written (the PNG is left out when matplotlib is missing)."""
    npz.write_npz(
        paths["npz"], points=result.points, labels=result.labels, probs=result.probs.astype(np.float16),
        input_points=result.input_points.astype(np.float32), input_labels=result.input_labels,
        settings=np.array(json.dumps(result.settings, sort_keys=True)),
    )
    ply.write_ply(paths["ply"], result.points, classes.colors_rgb(result.labels), result.labels)
    for vol in ("kitti", "pano"):
        grid = voxelize_prediction(result.points, result.labels, ssc.get_volume(vol))  # [X, Y, Z]
        ssc.write_voxel_label(paths[vol], classes.to_raw(grid))
    written = ["npz", "ply", "kitti", "pano"]
    if png:
        from .render import RenderOptions, render_completion

        title = f"{paths['png'].stem}: {result.settings.get('sampler', 'no diffusion')} S={result.settings.get('steps', 0)}"
        try:
            render_completion(paths["png"], result.input_points, result.input_labels, result.points, result.labels,
                              RenderOptions(title=title))
            written.append("png")
        except DiffsscError as exc:  # matplotlib missing: the other outputs are still useful
            warnings.warn(str(exc), stacklevel=2)
    return written


def remove_outputs(paths: dict[str, Path]) -> list[str]:
    """Delete every output file of one scan that exists (a failed scan keeps none of an older
    run's: ``diffssc evaluate`` would score them); returns the kinds removed."""
    removed = []
    for kind, p in paths.items():
        if p.is_file():
            p.unlink()
            removed.append(kind)
    return removed
