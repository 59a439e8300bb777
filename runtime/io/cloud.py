"""One LiDAR scan as every reader returns it, and the intensity scale the model expects.

:class:`Scan` is the common result of ``io.readers.read_scan``: points ``[N, 3]`` float32 in the
file's own frame, an intensity ``[N]`` (or none) with the type it was stored as, a stamp and a
frame id when the format has them. The model reads KITTI remission in [0, 1]; sensors store
intensity as uint8 (Velodyne, 0-255), uint16 (Ouster reflectivity) or float (0-1 or 0-255).
:func:`remission_scale` picks the factor from the stored type and range.
"""

from __future__ import annotations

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
    """The factor that maps a stored intensity to KITTI's remission in [0, 1].

    KITTI ``.bin`` remission (``REMISSION``) is kept. Integer types are divided by their full scale (uint8: 255, Velodyne; uint16: 65535, Ouster
    reflectivity). Floats already in [0, 1] (KITTI, most drivers' normalised output) are kept;
    floats up to 255 (Velodyne drivers that publish 0-255 as float32, nuScenes) are divided by
    255; larger floats by their maximum.
    """
    if stored_type == REMISSION:
        return 1.0
    if stored_type in INTEGER_FULL_SCALE:
        return 1.0 / INTEGER_FULL_SCALE[stored_type]
    finite = intensity[np.isfinite(intensity)]
    top = float(finite.max()) if finite.size else 0.0
    if top <= 1.0:
        return 1.0
    return 1.0 / 255.0 if top <= 255.0 else 1.0 / top


__all__ = ["INTEGER_FULL_SCALE", "INTENSITY_FIELDS", "REMISSION", "Scan", "remission_scale", "scan_from_records"]
