"""Visibility carving: drop generated points that lie in space the scan itself saw as free.

A LiDAR return at range ``r`` along a ray proves the ray was empty from the sensor up to ``r``.
A completion point in front of that return (closer to the sensor along the same ray) therefore
contradicts the observation and is removed. Occluded space (behind a return) and directions
without any return (sky, dropouts on dark or specular surfaces) are never carved, so the filter
only removes points that are certainly wrong at scan time. This is the free-space evidence that
voxel SSC methods feed their nets (SSCNet's TSDF, LMSCNet's occupancy); DiffSSC's local
diffusion spreads the upsampled scan about 1 m in every direction, and the part of that spread
that lands in front of the observed surfaces is exactly what this removes.

Range image (spherical, sensor at the origin of the LiDAR frame): azimuth bins of
``azimuth_res_deg`` (wrapping at +-180 deg) times elevation bins of ``elevation_res_deg``
spanning the scan's elevations. Each pixel stores the smallest observed range; the free range
of a pixel is the minimum over its 3 x 3 neighbourhood (conservative at depth edges) and exists
only where the pixel itself holds a return. A query point is free space when its range is less
than that free range minus ``margin`` metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config_base import ConfigSection
from .errors import InputError

__all__ = ["VisibilityConfig", "RangeImage", "free_space_mask"]


@dataclass(frozen=True)
class VisibilityConfig(ConfigSection):
    """Range-image resolution and safety margin of visibility carving.

    Args:
        azimuth_res_deg: azimuth bin width (0.35; about 2x an HDL-64E's 0.17 deg).
        elevation_res_deg: elevation bin width (0.5; about an HDL-64E's beam spacing).
        margin: metres a point must lie in front of the observed surface to be carved (0.1).
    """

    azimuth_res_deg: float = 0.35
    elevation_res_deg: float = 0.5
    margin: float = 0.1

    def __post_init__(self) -> None:
        for key in ("azimuth_res_deg", "elevation_res_deg"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not 0.0 < float(v) <= 10.0:
                raise InputError(f"VisibilityConfig.{key} must be in (0, 10] degrees, got {v!r}")
        if not isinstance(self.margin, (int, float)) or float(self.margin) < 0.0:
            raise InputError(f"VisibilityConfig.margin must be >= 0 metres, got {self.margin!r}")


def _spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, azimuth, elevation) of ``points [N, 3]`` in float64, radians."""
    p = np.asarray(points, np.float64)[:, :3]  # [N, 3]
    r = np.linalg.norm(p, axis=1)  # [N]
    az = np.arctan2(p[:, 1], p[:, 0])  # [N] in [-pi, pi]
    el = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))  # [N]
    return r, az, el


class RangeImage:
    """Per-pixel free range of one scan (see the module docstring)."""

    def __init__(self, scan: np.ndarray, config: VisibilityConfig | None = None) -> None:
        cfg = config if config is not None else VisibilityConfig()
        scan = np.asarray(scan)
        if scan.ndim != 2 or scan.shape[1] < 3 or scan.shape[0] == 0:
            raise InputError(f"visibility carving needs a non-empty scan [N, >=3], got shape {scan.shape}")
        self.config = cfg
        r, az, el = _spherical(scan)
        self.width = int(np.ceil(360.0 / cfg.azimuth_res_deg))
        self.el_step = np.radians(cfg.elevation_res_deg)
        self.el0 = float(el.min())
        self.height = int((el.max() - self.el0) // self.el_step) + 1
        rows, cols = self._pixels(az, el)
        img = np.full((self.height, self.width), np.inf)  # [H, W] nearest return per pixel
        np.minimum.at(img, (rows, cols), r)
        pad = np.pad(img, ((1, 1), (0, 0)), constant_values=np.inf)  # [H + 2, W]
        pad = np.concatenate([pad[:, -1:], pad, pad[:, :1]], axis=1)  # [H + 2, W + 2] azimuth wraps
        nb = np.min(np.stack([pad[dy:dy + self.height, dx:dx + self.width] for dy in range(3) for dx in range(3)]), axis=0)
        self.free_range = np.where(np.isfinite(img), nb, -np.inf)  # [H, W]; -inf: never carve

    def _pixels(self, az: np.ndarray, el: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cols = np.floor((az + np.pi) / (2.0 * np.pi) * self.width).astype(np.int64) % self.width
        rows = np.floor((el - self.el0) / self.el_step).astype(np.int64)
        return rows, cols

    def free_space(self, points: np.ndarray) -> np.ndarray:
        """``[M]`` bool: True where a point of ``points [M, >=3]`` lies in observed free space."""
        points = np.asarray(points)
        out = np.zeros(points.shape[0], bool)
        if points.shape[0] == 0:
            return out
        r, az, el = _spherical(points)
        rows, cols = self._pixels(az, el)
        inside = (rows >= 0) & (rows < self.height)
        out[inside] = r[inside] < self.free_range[rows[inside], cols[inside]] - float(self.config.margin)
        return out


def free_space_mask(scan: np.ndarray, points: np.ndarray, config: VisibilityConfig | None = None) -> np.ndarray:
    """``[M]`` bool: which ``points`` (LiDAR frame) the ``scan`` (same frame) saw as empty."""
    return RangeImage(scan, config).free_space(points)
