"""A Rerun recording (``.rrd``) of completed scans: ``diffssc view OUT`` and ``complete --rrd FILE``.

One recording holds, for every completed scan (its NPZ, :mod:`.outputs`), one entry of the
``scan`` timeline (0, 1, ... in the order given) with three point clouds coloured by class:

* ``world/input``: the input scan, with the segmenter's classes (``input_points``, ``input_labels``);
* ``world/completion/observed``: the observed points merged into the completion;
* ``world/completion/generated``: the points the diffusion generated (``generated`` mask);

so ``world/completion`` is the whole completed scene, and a ``scans`` text log names each entry
(``SS/FFFFFF`` and its point counts). A static annotation context at the root gives every class
id SemanticKITTI's name and colour (:mod:`.io.classes`), and ``world`` is KITTI's velodyne frame
(x forward, y left, z up). Every entity is logged at every entry (empty when a scan has no such
points), so scrubbing the timeline never shows the previous scan's points.

It is written headless, to a temporary beside the target that is renamed once the recording is
complete and read back with Rerun's own reader; the viewer (``rerun FILE``) opens it anywhere.
rerun-sdk is the ``viewer`` extra, imported only here and only when a recording is written.
"""

from __future__ import annotations

import os
import re
import sys
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from .errors import InputError
from .io import classes, npz
from .io.files import atomic_path, check_writable_dir
from .io.optional import require
from .outputs import OUTPUTS

APPLICATION_ID = "diffssc"
TIMELINE = "scan"
SUFFIX = ".rrd"
#: The point-cloud entities of one scan, by the NPZ part they show (the completion's two together).
INPUT, COMPLETION = "world/input", "world/completion"
OBSERVED, GENERATED = f"{COMPLETION}/observed", f"{COMPLETION}/generated"
SCAN_LOG = "scans"
#: The NPZ arrays a recording reads (``outputs._write_npz`` writes them).
NPZ_ARRAYS = ("points", "labels", "input_points", "input_labels", "generated")


@dataclass(frozen=True)
class RecordedScan:
    """One completed scan of a recording: its name ``SS/FFFFFF`` and its NPZ."""

    key: str
    npz: Path

    @classmethod
    def of(cls, out: Path, sequence: str, frame: str) -> RecordedScan:
        """The scan ``sequence/frame`` of the output folder ``out``."""
        return cls(f"{sequence}/{frame}", OUTPUTS["npz"].path(out, sequence, frame))


@dataclass(frozen=True)
class ScanClouds:
    """The clouds of one completed scan, checked: float32 points ``[*, 3]``, learning classes."""

    input_points: np.ndarray  # [N, 3]
    input_labels: np.ndarray  # [N]
    points: np.ndarray  # [M, 3]
    labels: np.ndarray  # [M]
    generated: np.ndarray  # [M] bool

    def summary(self, key: str) -> str:
        """The scan's line of the ``scans`` log."""
        gen = int(self.generated.sum())
        return (f"{key}: {len(self.input_points)} input points -> {len(self.points)} completed "
                f"({len(self.points) - gen} observed, {gen} generated)")


def _scan_order(npz_path: Path) -> tuple[str, list[int | str]]:
    """Sequence, then frame with its digit runs as numbers: a bag's stamps ``SEC.NANOSEC`` in time
    order (``999.5`` before ``1000.0``), KITTI's ``FFFFFF`` as they sort anyway."""
    return npz_path.parents[1].name, [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", npz_path.stem)]


def completed_scans(out: str | os.PathLike) -> list[RecordedScan]:
    """The completed scans of an output folder ``out``: every ``sequences/SS/predictions/FFFFFF.npz``,
    sorted; ``InputError`` naming the folder when there is none."""
    out = Path(out)
    if not out.is_dir():
        raise InputError(f"{out}: not a folder; name the --out folder of a `diffssc complete` run")
    kind = OUTPUTS["npz"]
    found = sorted(out.glob(f"sequences/*/{kind.folder}/*{kind.suffix}"), key=_scan_order)
    if not found:
        raise InputError(f"{out}: no completed scans (no sequences/SS/{kind.folder}/FFFFFF{kind.suffix}); complete "
                         f"scans into it first: diffssc complete SCAN --model MODEL --out {out}")
    return [RecordedScan(f"{p.parents[1].name}/{p.stem}", p) for p in found]


def _labelled_cloud(points: np.ndarray, labels: np.ndarray, what: str) -> str | None:
    """What is wrong with ``points [K, 3]`` (finite floats) and their ``labels [K]`` (learning
    classes) of the NPZ part ``what``, or None."""
    if points.ndim != 2 or points.shape[1] != 3 or labels.shape != (points.shape[0],):
        return f"'{what}' need points [K, 3] and labels [K], got {points.shape} and {labels.shape}"
    if points.dtype.kind != "f" or labels.dtype.kind not in "ui":
        return f"'{what}' need float points and integer labels, got {points.dtype} and {labels.dtype}"
    nonfinite = int((~np.isfinite(points)).any(axis=1).sum())
    if nonfinite:
        return f"{nonfinite} of {len(points)} '{what}' have NaN/Inf coordinates"
    bad = (labels < 0) | (labels >= classes.NUM_CLASSES)  # [K]
    if bad.any():
        return (f"{int(bad.sum())} '{what}' labels outside the learning classes 0..{classes.NUM_CLASSES - 1} "
                f"(e.g. {int(labels[bad][0])})")
    return None


def _mask_defect(generated: np.ndarray, count: int) -> str | None:
    if generated.dtype != np.bool_ or generated.shape != (count,):
        return f"'generated' must be a bool mask [{count}] like 'labels', got {generated.dtype} {generated.shape}"
    return None


def read_clouds(path: Path) -> ScanClouds:
    """The clouds of one completion NPZ, each array checked; ``InputError`` naming the file, the
    defect and the fix (remove it and complete again: the journal then redoes that scan)."""
    fix = (f"remove {path} and run the same `diffssc complete` again to redo that scan (it is damaged, or not "
           "a completion NPZ of this version)")
    arrays = npz.read_npz(path, NPZ_ARRAYS, fix)
    labels = arrays["labels"]
    defect = (_labelled_cloud(arrays["input_points"], arrays["input_labels"], "input_points")
              or _labelled_cloud(arrays["points"], labels, "points") or _mask_defect(arrays["generated"], len(labels)))
    if defect:
        raise InputError(f"{path}: {defect}; {fix}")
    return ScanClouds(arrays["input_points"].astype(np.float32), arrays["input_labels"].astype(np.uint16),
                      arrays["points"].astype(np.float32), labels.astype(np.uint16), arrays["generated"])


def _rerun(path: Path) -> ModuleType:
    return require("rerun", "Rerun recordings", path)


def check_recording_path(path: str | os.PathLike, flag: str) -> Path:
    """``path`` as the recording to write, refused before any work: an ``.rrd`` name, not a
    folder, in a writable folder, with rerun-sdk installed (the ``pip install`` hint)."""
    path = Path(path)
    if path.suffix != SUFFIX:
        raise InputError(f"{flag} {path}: a Rerun recording is an {SUFFIX} file; name it e.g. "
                         f"{path.with_suffix(SUFFIX).name}")
    if path.is_dir():
        raise InputError(f"{flag} {path}: is a folder; name the {SUFFIX} file to write")
    check_writable_dir(path.parent, flag)
    _rerun(path)
    return path


def _annotation_context(rr: ModuleType) -> object:
    """SemanticKITTI's learning classes: id, name and RGB colour."""
    return rr.AnnotationContext([rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in classes.COLORS_RGB[i]))
                                 for i, name in enumerate(classes.CLASS_NAMES)])


def _blueprint(rrb: ModuleType) -> object:
    """The default layout: the input scan beside the completion (both seen from behind and above the
    sensor, x forward), the ``scans`` log below; the timeline panel open to step through the scans."""
    eye = {"position": (-22.0, 0.0, 14.0), "look_target": (12.0, 0.0, 0.0), "eye_up": (0.0, 0.0, 1.0)}
    views = rrb.Horizontal(
        rrb.Spatial3DView(name="input scan", origin="/world", contents=[f"/{INPUT}"], eye_controls=rrb.EyeControls3D(**eye)),
        rrb.Spatial3DView(name="completion", origin="/world", contents=[f"/{COMPLETION}/**"],
                          eye_controls=rrb.EyeControls3D(**eye)),
    )
    return rrb.Blueprint(rrb.Vertical(views, rrb.TextLogView(name="scans", origin=f"/{SCAN_LOG}"), row_shares=[4, 1]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def _log_scan(rec: object, rr: ModuleType, index: int, key: str, clouds: ScanClouds) -> None:
    gen = clouds.generated  # [M]
    rec.set_time(TIMELINE, sequence=index)
    rec.log(INPUT, rr.Points3D(clouds.input_points, class_ids=clouds.input_labels))
    rec.log(OBSERVED, rr.Points3D(clouds.points[~gen], class_ids=clouds.labels[~gen]))
    rec.log(GENERATED, rr.Points3D(clouds.points[gen], class_ids=clouds.labels[gen]))
    rec.log(SCAN_LOG, rr.TextLog(clouds.summary(key)))


def _check_readable(path: Path, target: Path) -> None:
    """Rerun's reader opens the written file whole (its footer, i.e. the writer closed it)."""
    from rerun.chunk import RrdReader

    try:
        RrdReader(path).store()
    except Exception as exc:  # noqa: BLE001 - rerun raises its own types (ValueError, OSError, bindings errors)
        raise InputError(f"{target}: the recording could not be written whole ({type(exc).__name__}: {exc}); "
                         "check the disk and the folder, then run again") from None


def write_recording(path: str | os.PathLike, scans: Sequence[RecordedScan]) -> int:
    """Write the recording of ``scans`` (one ``scan`` timeline entry each, in order) to ``path``
    atomically; returns how many scans it holds. A scan whose NPZ is damaged is refused
    (``InputError`` naming it) and nothing is written."""
    path = Path(path)
    rr = _rerun(path)
    if not scans:
        raise InputError(f"{path}: no completed scan to record")
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        try:
            rec.save(tmp, default_blueprint=_blueprint(rr.blueprint))
            rec.log("/", _annotation_context(rr), static=True)
            rec.log("world", rr.ViewCoordinates.FLU, static=True)  # KITTI's velodyne: x forward, y left, z up
            for index, scan in enumerate(scans):
                _log_scan(rec, rr, index, scan.key, read_clouds(scan.npz))
        finally:
            rec.disconnect()  # flushes and closes the file (its footer), also when a scan was refused
        _check_readable(tmp, path)
    return len(scans)


def has_display() -> bool:
    """Whether a native viewer window can open here (macOS and Windows always; Linux with X or Wayland)."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_command(path: Path, web_port: int | None = None) -> list[str]:
    """The Rerun viewer's command line on the recording ``path``: the native viewer, or (``web_port``)
    the web viewer served over HTTP on that port."""
    cmd = [sys.executable, "-m", "rerun_cli"]
    if web_port is not None:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    return [*cmd, str(path)]


__all__ = ["GENERATED", "INPUT", "OBSERVED", "SCAN_LOG", "TIMELINE", "RecordedScan", "ScanClouds", "check_recording_path",
           "completed_scans", "has_display", "read_clouds", "viewer_command", "write_recording"]
