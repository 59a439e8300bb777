"""One LiDAR scan as every reader returns it, and the intensity scale the model expects.

:class:`Scan` is the common result of ``io.readers.read_scan``: points ``[N, 3]`` float32 in the
file's own frame, an intensity ``[N]`` (or none) with the type it was stored as, a stamp and a
frame id when the format has them. The model reads KITTI remission in [0, 1]; sensors store
intensity as uint8 (Velodyne, 0-255), uint16 (Ouster reflectivity) or float (0-1 or 0-255).
:func:`remission_scale` picks the factor from the stored type and range (``--intensity-scale
auto``); :func:`intensity_choice` says which rule it took, or applies a fixed factor (``F``), and a
scan without intensity is warned about with what it costs (:data:`NO_INTENSITY_COST`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Scan:
    """A decoded scan.

    Attributes:
        points: ``[N, 3]`` float32 x, y, z (finite).
        intensity: ``[N]`` float32 as stored (not yet scaled), or None when the file has none.
        intensity_type: the stored type of the intensity (``uint8``, ``uint16``, ``float32``...), or None.
        stamp_ns: acquisition time in nanoseconds when the format records one.
        frame_id: the sensor frame when the format records one.
    """

    points: np.ndarray
    intensity: np.ndarray | None = None
    intensity_type: str | None = None
    stamp_ns: int | None = None
    frame_id: str | None = None

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.points.dtype != np.float32:
            raise InputError(f"a Scan's points must be [N, 3] float32, got {self.points.dtype} {self.points.shape}")
        if self.intensity is not None and self.intensity.shape != (self.points.shape[0],):
            raise InputError(f"a Scan's intensity must be [N] = [{self.points.shape[0]}], got {self.intensity.shape}")

    def as_array(self, scale: float | None = None) -> np.ndarray:
        """``[N, 4]`` float32 (x, y, z, remission = intensity x ``scale``; ``scale`` None: the
        :func:`remission_scale` of the stored type), or ``[N, 3]`` without intensity."""
        if self.intensity is None:
            return self.points
        factor = remission_scale(self.intensity, self.intensity_type) if scale is None else scale
        remission = self.intensity if factor == 1.0 else (self.intensity * np.float32(factor)).astype(np.float32)
        return np.concatenate([self.points, remission[:, None]], axis=1)  # [N, 4]


#: Intensity fields of point records (PCD, PointCloud2, PLY), the first present wins: PCL and most
#: drivers, KITTI tools, Ouster, CloudCompare, short forms.
INTENSITY_FIELDS = ("intensity", "remission", "reflectivity", "scalar_Intensity", "i")


def scan_from_records(arr: np.ndarray, where: str, what: str, stamp_ns: int | None = None,
                      frame_id: str | None = None) -> Scan:
    """The :class:`Scan` of point records (a structured array ``[N]`` of a PCD or a PointCloud2):
    scalar x, y, z as float32, points with a non-finite coordinate dropped (organised clouds mark
    missing returns so), the first of ``INTENSITY_FIELDS`` present as intensity; ``InputError``
    naming ``where`` (the file or message) and ``what`` (the format) otherwise."""
    names = arr.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(f"{where}: the {what} has no field {', '.join(missing)} (fields: {', '.join(names)}); a scan "
                         "needs x, y and z")
    if arr.shape[0] == 0:
        raise InputError(f"{where}: the {what} holds 0 points; nothing to complete")
    for c in "xyz":
        if arr.dtype.fields[c][0].shape:
            raise InputError(f"{where}: field {c!r} has count {arr.dtype.fields[c][0].shape[0]}; x, y, z must be scalars")
    xyz = np.stack([arr[c].astype(np.float32) for c in "xyz"], axis=1)  # [N, 3]
    keep = np.isfinite(xyz).all(axis=1)
    if not keep.any():
        raise InputError(f"{where}: all {arr.shape[0]} points have NaN/Inf coordinates (no return); nothing to complete")
    name = next((n for n in INTENSITY_FIELDS if n in names and not arr.dtype.fields[n][0].shape), None)
    intensity = arr[name][keep].astype(np.float32) if name else None
    stored = arr.dtype.fields[name][0].name if name else None
    return Scan(np.ascontiguousarray(xyz[keep]), intensity, stored, stamp_ns, frame_id)


#: The stored type of formats whose fourth value is KITTI remission by definition (a velodyne
#: ``.bin``): kept as it is.
REMISSION = "remission"

#: The full scale of integer intensity types: the stored value / full scale is the remission.
INTEGER_FULL_SCALE = {"uint8": 255.0, "int8": 127.0, "uint16": 65535.0, "int16": 32767.0,
                      "uint32": 4294967295.0, "int32": 2147483647.0}


def remission_scale(intensity: np.ndarray, stored_type: str | None) -> float:
    """The factor that maps a stored intensity to KITTI's remission in [0, 1] (``--intensity-scale
    auto``; :func:`intensity_choice` says why).

    KITTI ``.bin`` remission (``REMISSION``) is kept. Integer types are divided by their full
    scale (uint8: 255, Velodyne; uint16: 65535, Ouster reflectivity). Floats already in [0, 1] (KITTI, most drivers' normalised output) are kept;
    floats up to 255 (Velodyne drivers that publish 0-255 as float32, nuScenes) are divided by
    255; larger floats by their maximum.
    """
    return _auto_choice(intensity, stored_type).factor  # type: ignore[return-value]


@dataclass(frozen=True)
class IntensityChoice:
    """How a scan's stored intensity became the model's remission (:func:`intensity_choice`).

    Attributes:
        factor: remission = intensity x ``factor``; None when the scan has no intensity (the
            pipeline then gives every point remission 0).
        rule: the rule, the same for every scan it fits (``"uint16 / 65535"``): a run says it once.
        why: what the rule was chosen from (``"Ouster reflectivity: the type's full scale"``).
        detail: this scan's range where the rule read it (``"max 254"``), else ``""``.
    """

    factor: float | None
    rule: str
    why: str
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.rule}, {self.detail}" if self.detail else self.rule


_TYPE_NAMES = {"uint8": "Velodyne 0-255", "uint16": "Ouster reflectivity"}


def _auto_choice(intensity: np.ndarray, stored_type: str | None) -> IntensityChoice:
    """``--intensity-scale auto``: the factor from the stored type and, for floats, the range."""
    if stored_type == REMISSION:
        return IntensityChoice(1.0, "remission as stored", "the format holds KITTI remission")
    kind = stored_type or "float32"
    if stored_type in INTEGER_FULL_SCALE:
        full = INTEGER_FULL_SCALE[stored_type]
        why = f"{_TYPE_NAMES[stored_type]}: " if stored_type in _TYPE_NAMES else ""
        return IntensityChoice(1.0 / full, f"{kind} / {full:g}", f"{why}the type's full scale")
    finite = intensity[np.isfinite(intensity)]
    top = float(finite.max()) if finite.size else 0.0
    detail = f"max {top:g}"
    if top <= 1.0:
        return IntensityChoice(1.0, f"{kind} x 1", "a float already in [0, 1]", detail)
    if top <= 255.0:
        return IntensityChoice(1.0 / 255.0, f"{kind} / 255", "a float in 0-255, as Velodyne drivers publish", detail)
    return IntensityChoice(1.0 / top, f"{kind} / its maximum", "a float above 255 of no known scale: the scan's "
                           "maximum becomes remission 1; set --intensity-scale F if your sensor's scale is known",
                           detail)


def intensity_choice(scan: Scan, scale: float | None) -> IntensityChoice:
    """How ``scan``'s intensity is scaled: by ``scale`` (``--intensity-scale F``), or (None,
    auto) by :func:`remission_scale`'s rule; ``factor`` None when the scan has no intensity."""
    if scan.intensity is None:
        return IntensityChoice(None, "no intensity", "remission 0 for every point")
    if scale is not None:
        return IntensityChoice(scale, f"{scan.intensity_type or 'float32'} x {scale:g}", "the --intensity-scale factor")
    return _auto_choice(scan.intensity, scan.intensity_type)


def parse_intensity_scale(text: str | float | None, flag: str = "--intensity-scale") -> float | None:
    """``--intensity-scale``: ``auto`` (or None) -> None; a finite factor > 0 -> that factor;
    anything else is refused naming the flag."""
    if text is None or (isinstance(text, str) and text.strip().lower() == "auto"):
        return None
    try:
        factor = float(text)
    except (TypeError, ValueError):
        factor = math.nan
    if not math.isfinite(factor) or factor <= 0.0:
        raise InputError(f"{flag} must be auto (the factor read from the field's type and range) or a finite "
                         f"factor > 0 (remission = intensity x F, e.g. 0.00392156862745098 for 0-255), got {text!r}")
    return factor


#: What a scan without intensity costs, measured on synthetic val 08 with the shipped student s2
#: (README "The sensor's frame and intensity"; docs/data.md): the same 12 frames with their
#: remission and as ``[N, 3]`` scans.
NO_INTENSITY_COST = ("on synthetic val 08 the shipped student's mIoU falls from 29.8 to 8.6 (V_pano; V_kitti 27.6 -> "
                     "7.4) while the geometry holds (IoU 32.9 -> 33.1): the segmenter reads the class from the "
                     "remission")


def no_intensity_warning(where: str) -> str:
    """The warning for a scan without an intensity field, naming it and the cost."""
    return (f"{where}: no intensity field: the model gets remission 0 for every point, and {NO_INTENSITY_COST}; "
            "give scans with their intensity (--intensity-scale auto scales any stored type)")


#: A scan with fewer distinct point positions than this is refused: it is not a LiDAR sweep (all
#: points at the sensor origin, or one return repeated), and the reverse process would invent a
#: full scene around nothing.
MIN_DISTINCT_POINTS = 100


def check_scan_array(scan: np.ndarray) -> np.ndarray:
    """``scan`` as float32 ``[N, >=3]`` with finite values; ``InputError`` naming the defect."""
    scan = np.asarray(scan, dtype=np.float32)
    if scan.ndim != 2 or scan.shape[1] < 3:
        raise InputError(f"scan must have shape [N, 3] or [N, 4], got {scan.shape}")
    if scan.shape[0] == 0:
        raise InputError("empty scan (0 points): nothing to complete")
    for cols, what in ((slice(0, 3), "x, y, z coordinates"), (slice(3, 4), "remission (4th column)")):
        bad = int((~np.isfinite(scan[:, cols])).any(axis=1).sum())
        if bad:
            raise InputError(f"{bad} of {scan.shape[0]} points have NaN/Inf {what}; drop or fix them first")
    return scan


def check_distinct(xyz: np.ndarray) -> None:
    """Refuse points ``[N, 3]`` with fewer than ``MIN_DISTINCT_POINTS`` distinct positions (1 cm)."""
    def distinct(rows: np.ndarray) -> int:
        q = np.clip(np.round(rows.astype(np.float64) * 100.0) + 2**20, 0, 2**21 - 1).astype(np.int64)  # [n, 3]
        return int(np.unique((q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]).size)

    xyz = np.asarray(xyz)
    if distinct(xyz[: 8 * MIN_DISTINCT_POINTS]) >= MIN_DISTINCT_POINTS:
        return  # a real sweep passes on its first rows
    count = distinct(xyz)
    if count < MIN_DISTINCT_POINTS:
        raise InputError(
            f"the scan has {xyz.shape[0]} points in range but only {count} distinct positions (1 cm "
            f"cells; at least {MIN_DISTINCT_POINTS} needed): it is not a LiDAR sweep (points at the sensor "
            "origin, or one return repeated); check how the file was written"
        )


__all__ = ["INTEGER_FULL_SCALE", "INTENSITY_FIELDS", "MIN_DISTINCT_POINTS", "NO_INTENSITY_COST", "REMISSION",
           "IntensityChoice", "Scan", "check_distinct", "check_scan_array", "intensity_choice", "no_intensity_warning",
           "parse_intensity_scale", "remission_scale", "scan_from_records"]
