"""`diffssc complete SCAN_OR_DIR --model MODEL_DIR --out DIR`: scan completion outputs.

For every scan (a velodyne ``.bin``, a ``.ply`` or an ``.npz`` with ``points``) it writes, under
``OUT/sequences/SS/`` (``SS`` read off a ``sequences/SS/velodyne/`` input path, else ``00``):

* ``predictions/FFFFFF.npz`` - ``points`` [M, 3] float32 (by default the completed scene: the
  observed scan, then the generated points that survive visibility carving and the model's
  per-class support gate; ``--generated-only``, ``--no-carve`` and ``--no-gate`` change that), ``labels`` [M] learning classes,
  ``probs`` [M, C] float16, ``input_points``, ``input_labels``, and the run settings;
* ``predictions/FFFFFF.ply`` - binary PLY, RGB by class, label;
* ``predictions/FFFFFF.label`` and ``predictions_pano/FFFFFF.label`` - the completion voxelized
  into V_kitti (256x256x32) and V_pano (512x256x32), uint16 RAW SemanticKITTI ids
  (``learning_map_inv``), ready for semantic-kitti-api's ``evaluate_completion.py``;
* ``predictions/FFFFFF.png`` - bird's-eye and side views, input beside completion, with a legend
  (needs matplotlib: the ``viz`` extra; skipped with a warning otherwise).

Every file is written atomically. A folder input processes every scan and resumes: scans whose
outputs all exist are skipped. The same seed gives the same bytes.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from . import classes, formats
from .errors import DiffsscError, InputError
from .metrics import voxelize_prediction
from .io_utils import check_writable_dir
from .pipeline import Completion, Pipeline
from .support_gate import read_gate

SCAN_SUFFIXES = (".bin", ".ply", ".npz")


def read_points(path: Path) -> np.ndarray:
    """A scan ``[N, 4]`` (or ``[N, 3]``) from ``.bin``, ``.ply`` or ``.npz`` (key ``points``)."""
    if path.suffix == ".bin":
        return formats.read_scan(path)
    if path.suffix == ".ply":
        ply = formats.read_ply(path)
        pts = ply["points"]
    elif path.suffix == ".npz":
        pts = np.asarray(formats.read_npz(path, required=("points",))["points"], np.float32)
    else:
        raise InputError(f"{path}: unsupported scan format (use .bin, .ply or .npz)")
    formats.check_finite(pts, path)
    return pts


def scan_id(path: Path) -> tuple[str, str]:
    """(sequence, frame) of a scan path: ``.../sequences/08/velodyne/000123.bin`` -> (08, 000123)."""
    parts = path.resolve().parts
    seq = "00"
    if "sequences" in parts:
        i = len(parts) - 1 - parts[::-1].index("sequences")
        if i + 1 < len(parts) - 1:
            seq = parts[i + 1]
    return seq, path.stem


def output_paths(out: Path, seq: str, frame: str) -> dict[str, Path]:
    base = out / "sequences" / seq
    return {
        "npz": base / "predictions" / f"{frame}.npz",
        "ply": base / "predictions" / f"{frame}.ply",
        "kitti": base / "predictions" / f"{frame}.label",
        "pano": base / "predictions_pano" / f"{frame}.label",
        "png": base / "predictions" / f"{frame}.png",
    }


def write_outputs(result: Completion, paths: dict[str, Path], png: bool = True) -> None:
    """Write one completion's NPZ, PLY, SSC voxel files and PNG (each atomically)."""
    formats.write_npz(
        paths["npz"], points=result.points, labels=result.labels, probs=result.probs.astype(np.float16),
        input_points=result.input_points.astype(np.float32), input_labels=result.input_labels,
        settings=np.array(json.dumps(result.settings, sort_keys=True)),
    )
    formats.write_ply(paths["ply"], result.points, classes.colors_rgb(result.labels), result.labels)
    for vol in ("kitti", "pano"):
        grid = voxelize_prediction(result.points, result.labels, formats.get_volume(vol))  # [X, Y, Z]
        formats.write_voxel_label(paths[vol], classes.to_raw(grid))
    if png:
        from .render import render_completion

        try:
            render_completion(paths["png"], result.input_points, result.input_labels, result.points, result.labels,
                              title=f"{paths['png'].stem}: {result.settings.get('sampler', 'no diffusion')} "
                                    f"S={result.settings.get('steps', 0)}")
        except DiffsscError as exc:  # matplotlib missing: the other outputs are still useful
            warnings.warn(str(exc), stacklevel=2)


def list_scans(src: Path) -> list[Path]:
    """The scans of a file or folder argument (sorted; a folder's ``velodyne/`` if present)."""
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise InputError(f"{src}: no such scan file or folder")
    folder = src / "velodyne" if (src / "velodyne").is_dir() else src
    scans = sorted(p for p in folder.iterdir() if p.suffix in SCAN_SUFFIXES and p.is_file())
    if not scans:
        raise InputError(f"{src}: no scans (.bin, .ply, .npz) found")
    return scans


def _progress(name: str):  # noqa: ANN202
    def show(i: int, total: int) -> None:
        bar = "#" * int(30 * i / total)
        sys.stderr.write(f"\r{name} [{bar:<30}] {i}/{total} denoiser steps")
        if i == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def complete_main(args: argparse.Namespace) -> int:
    src, out = Path(args.scan), Path(args.out)
    every = int(getattr(args, "every", 1) or 1)
    if every < 1:
        raise InputError(f"--every must be >= 1, got {every}")
    scans = list_scans(src)[::every]
    check_writable_dir(out, "--out")
    own_gate = getattr(args, "support_gate", None)
    no_gate = bool(getattr(args, "no_gate", False))
    pipe = Pipeline.from_dir(args.model, threads=args.threads, load_gate=not (no_gate or own_gate))
    if own_gate and not no_gate:
        pipe.support_gate = read_gate(own_gate, str(pipe.manifest.get("weights_sha256", "")))
    external = None
    if args.labels is not None:
        if len(scans) != 1:
            raise InputError("--labels works with a single scan file")
        external = np.load(args.labels) if args.labels.endswith(".npy") else formats.read_label(args.labels)[0]
    done = 0
    for path in scans:
        seq, frame = scan_id(path)
        paths = output_paths(out, seq, frame)
        needed = [p for k, p in paths.items() if k != "png"]
        if all(p.is_file() for p in needed):
            print(f"{path.name}: outputs exist, skipped")
            continue
        points = read_points(path)
        stages = getattr(args, "stages", "full")
        result = pipe.complete(points, steps=args.steps, sampler=args.sampler, guidance=args.guidance, seed=args.seed,
                               labels=external, progress=_progress(path.name), stages=stages,
                               num_points=getattr(args, "points", None), repeats=getattr(args, "repeats", None),
                               merge_input=not getattr(args, "generated_only", False),
                               carve=not getattr(args, "no_carve", False),
                               semantics=getattr(args, "semantics", "diffusion"),
                               gate=not no_gate)
        write_outputs(result, paths)
        done += 1
        t = result.timings
        print(f"{path.name}: {result.input_points.shape[0]} points in -> {result.points.shape[0]} out "
              f"in {t['total_s']:.2f} s -> {paths['npz'].parent}")
    print(f"completed {done} scan(s), skipped {len(scans) - done}")
    return 0
