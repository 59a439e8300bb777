"""The files of one completed scan: one registry entry per output kind, each written atomically.

Under ``OUT/sequences/SS/`` for frame ``FFFFFF`` (``OUTPUTS``, in the order they are written):

* ``npz``: ``predictions/FFFFFF.npz`` - ``points`` [M, 3] float32, ``labels`` [M] learning
  classes, ``probs`` [M, C] float16, ``input_points``, ``input_labels``, ``generated`` [M] bool
  (False for the observed points merged in), and the run ``settings``;
* ``ply``: ``predictions/FFFFFF.ply`` - binary PLY, RGB by class, label;
* ``pcd``: ``predictions/FFFFFF.pcd`` - binary PCD with the fields of a robot stack
  (``io.completion_cloud``: x, y, z float32, SemanticKITTI ``label`` uint16, ``rgb`` packed as PCL
  does, ``prob`` float32, ``generated`` uint8); written when asked (``--format pcd``, and for
  ``--out-bag``, which is assembled from them);
* ``kitti`` and ``pano``: ``predictions/FFFFFF.label`` and ``predictions_pano/FFFFFF.label`` -
  the completion voxelized into V_kitti (256x256x32) and V_pano (512x256x32), uint16 RAW
  SemanticKITTI ids (``learning_map_inv``), ready for semantic-kitti-api's
  ``evaluate_completion.py``;
* ``png``: ``predictions/FFFFFF.png`` - bird's-eye and side views, input beside completion, with
  a legend (optional: it needs matplotlib, the ``viz`` extra, and is skipped with a warning
  otherwise; ``--no-png`` leaves it out).

Writing, the journal, ``diffssc evaluate``, the demo and the training data reader all take the
paths from here, so a new format is one entry of ``OUTPUTS``.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from .errors import DiffsscError
from .io import classes, npz, pcd, ply, ssc
from .io.completion_cloud import completion_columns

if TYPE_CHECKING:
    from .pipeline import Completion


def _write_npz(path: Path, result: Completion) -> None:
    npz.write_npz(
        path, points=result.points, labels=result.labels, probs=result.probs.astype(np.float16),
        input_points=result.input_points.astype(np.float32), input_labels=result.input_labels,
        generated=result.generated(), settings=np.array(json.dumps(result.settings, sort_keys=True)),
    )


def _write_ply(path: Path, result: Completion) -> None:
    ply.write_ply(path, result.points, classes.colors_rgb(result.labels), result.labels)


def _write_pcd(path: Path, result: Completion) -> None:
    pcd.write_pcd(path, completion_columns(result.points, result.labels, result.probs, result.generated()))


def _voxel_writer(volume: str) -> Callable[[Path, Completion], None]:
    def write(path: Path, result: Completion) -> None:
        grid = ssc.voxelize_prediction(result.points, result.labels, ssc.get_volume(volume))  # [X, Y, Z]
        ssc.write_voxel_label(path, classes.to_raw(grid))

    return write


def _write_png(path: Path, result: Completion) -> None:
    from .render import RenderOptions, render_completion

    title = f"{path.stem}: {result.settings.get('sampler', 'no diffusion')} S={result.settings.get('steps', 0)}"
    render_completion(path, result.input_points, result.input_labels, result.points, result.labels,
                      RenderOptions(title=title))


@dataclass(frozen=True)
class OutputKind:
    """One file of a completed scan: ``OUT/sequences/SS/{folder}/FFFFFF{suffix}``, its writer
    ``write(path, completion)``, whether it is optional (a ``DiffsscError`` of its writer, a
    missing extra, is a warning and the other outputs stand) and whether a run writes it unless
    told otherwise (``default``; the others are asked for by name, ``--format``)."""

    folder: str
    suffix: str
    write: Callable[[Path, Completion], None]
    optional: bool = False
    default: bool = True
    #: made from the model-frame completion whatever ``--output-frame`` says (the SSC volumes:
    #: grids of KITTI's frame, ahead of its sensor; ``sensor_frame``)
    model_frame: bool = False

    def path(self, out: Path, seq: str, frame: str) -> Path:
        return Path(out) / "sequences" / seq / self.folder / f"{frame}{self.suffix}"


#: Output kinds in the order they are written (the PNG last: it is the slowest and optional).
OUTPUTS: dict[str, OutputKind] = {
    "npz": OutputKind("predictions", ".npz", _write_npz),
    "ply": OutputKind("predictions", ".ply", _write_ply),
    "pcd": OutputKind("predictions", ".pcd", _write_pcd, default=False),
    "kitti": OutputKind("predictions", ".label", _voxel_writer("kitti"), model_frame=True),
    "pano": OutputKind("predictions_pano", ".label", _voxel_writer("pano"), model_frame=True),
    "png": OutputKind("predictions", ".png", _write_png, optional=True),
}
KINDS = tuple(OUTPUTS)
#: The kinds that hold the completion's points (``diffssc evaluate`` reads them back).
POINT_KINDS = ("npz", "ply")


#: The kinds written only when asked for (``--format``).
ON_REQUEST = tuple(k for k in KINDS if not OUTPUTS[k].default)


def output_kinds(png: bool = True, formats: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The kinds a run writes, in registry order: the default ones (all but the PNG with
    ``png`` False, ``--no-png``) and those of ``formats`` (``--format pcd``)."""
    return tuple(k for k in KINDS if (OUTPUTS[k].default and (png or k != "png")) or k in formats)


def output_paths(out: Path, seq: str, frame: str, kinds: tuple[str, ...] = KINDS) -> dict[str, Path]:
    """``{kind: path}`` of one scan's outputs under the output root ``out``."""
    return {k: OUTPUTS[k].path(out, seq, frame) for k in kinds}


def write_outputs(result: Completion, paths: dict[str, Path], model_result: Completion | None = None) -> list[str]:
    """Write one completion's outputs ``{kind: path}`` (each atomically, in registry order);
    returns the kinds written (an optional one whose writer failed is left out, with a warning).
    ``result`` is in the output frame; ``model_result``, the same completion in the model's frame
    (default ``result``), feeds the ``model_frame`` kinds."""
    written = []
    for kind, path in paths.items():
        source = model_result if model_result is not None and OUTPUTS[kind].model_frame else result
        try:
            OUTPUTS[kind].write(path, source)
        except DiffsscError as exc:
            if not OUTPUTS[kind].optional:
                raise
            warnings.warn(str(exc), stacklevel=2)  # matplotlib missing: the other outputs are still useful
            continue
        written.append(kind)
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
