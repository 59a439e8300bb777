"""Voxelization: points grouped into voxels in key order, and dense grid cells."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .keys import MAX_ABS_COORD, decode_keys, encode_keys


@dataclass(frozen=True)
class Voxelization:
    """Points grouped into voxels, voxels in ascending key order.

    Attributes:
        coords: ``[M, 3]`` int64 voxel coordinates.
        keys: ``[M]`` int64 sorted keys of ``coords``.
        point_to_voxel: ``[N]`` int64 voxel row of every point (the voxel->point slicing map).
        order: ``[N]`` int64 point indices sorted by voxel (stable: ties keep input order).
        offsets: ``[M + 1]`` int64 CSR boundaries: points of voxel ``v`` are
            ``order[offsets[v]:offsets[v + 1]]``.
    """

    coords: np.ndarray
    keys: np.ndarray
    point_to_voxel: np.ndarray
    order: np.ndarray
    offsets: np.ndarray

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def counts(self) -> np.ndarray:
        """``[M]`` int64 points per voxel."""
        return np.diff(self.offsets)


def quantize(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """``floor(points / voxel_size)`` as int64 ``[N, 3]``; rejects empty or non-finite input."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"points must have shape [N, >=3], got {points.shape}")
    if points.shape[0] == 0:
        raise InputError("empty point cloud (0 points): nothing to voxelize")
    if voxel_size <= 0:
        raise InputError(f"voxel_size must be > 0, got {voxel_size}")
    xyz = points[:, :3].astype(np.float64)  # [N, 3]
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} points have NaN/Inf coordinates; drop them before voxelizing")
    scaled = np.floor(xyz / voxel_size)  # [N, 3]; grid_cells with the origin at 0
    if np.abs(scaled).max() > MAX_ABS_COORD:
        raise InputError(
            f"points up to {float(np.abs(xyz).max()):.3g} m exceed the voxel grid range "
            f"(+-{MAX_ABS_COORD} voxels of {voxel_size} m); crop the scan first"
        )
    return scaled.astype(np.int64)


def grid_cells(points: np.ndarray, origin: np.ndarray, cell: float, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Cells of a bounded regular grid: ``ijk = floor((p - origin) / cell)`` ``[N, 3]`` int64 and
    ``inside`` ``[N]`` bool (``0 <= ijk < shape`` on every axis). The one grid-indexing rule of
    the SSC volumes (``formats.Volume``) and the free-space grid of the ground truth."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]  # [N, 3]
    ijk = np.floor((pts - np.asarray(origin, dtype=np.float64)) / cell).astype(np.int64)  # [N, 3]
    inside = np.all((ijk >= 0) & (ijk < np.asarray(shape[:3])), axis=1)  # [N]
    return ijk, inside


def voxelize_coords(coords: np.ndarray) -> Voxelization:
    """Group integer coordinates ``[N, 3]`` (duplicates allowed) into unique sorted voxels."""
    keys = encode_keys(coords)  # [N]
    order = np.argsort(keys, kind="stable")  # [N]
    sorted_keys = keys[order]
    is_new = np.empty(sorted_keys.shape[0], dtype=bool)
    is_new[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=is_new[1:])
    starts = np.flatnonzero(is_new)  # [M]
    uniq = sorted_keys[starts]  # [M]
    voxel_of_sorted = np.cumsum(is_new) - 1  # [N]
    point_to_voxel = np.empty_like(voxel_of_sorted)
    point_to_voxel[order] = voxel_of_sorted
    offsets = np.append(starts, sorted_keys.shape[0]).astype(np.int64)  # [M + 1]
    return Voxelization(decode_keys(uniq), uniq, point_to_voxel, order.astype(np.int64, copy=False), offsets)


def voxelize(points: np.ndarray, voxel_size: float) -> Voxelization:
    """Voxelize points ``[N, >=3]`` at ``voxel_size`` metres (deterministic, key-sorted)."""
    return voxelize_coords(quantize(points, voxel_size))
