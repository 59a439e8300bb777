"""Voxel keys: integer coordinates packed into sortable int64 keys, and the kernel offsets.

Voxel coordinates are int64 ``[M, 3]`` (x, y, z), ``floor(p / voxel_size)``; negative
coordinates are fine. A voxel set is always stored in ascending *key* order (``encode_keys``),
so every voxelization is deterministic and independent of the input point order.

Offsets of a 3x3x3 kernel are ordered as ``itertools.product((-1, 0, 1), repeat=3)``
(index ``k = 9 (dx+1) + 3 (dy+1) + (dz+1)``, centre ``k = 13``); those of a 2x2x2 stride-2
kernel as ``itertools.product((0, 1), repeat=3)`` (``k = 4 ox + 2 oy + oz``), matching the
weight layout ``[K, C_in, C_out]`` of the torch modules.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..errors import InputError

KEY_BITS = 21

_KEY_OFFSET = 1 << (KEY_BITS - 1)  # coordinates are stored offset-binary per axis

#: Largest |coordinate| accepted; leaves a margin so neighbour keys never overflow an axis.
MAX_ABS_COORD = _KEY_OFFSET - 4

OFFSETS_3 = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)  # [27, 3]

OFFSETS_2 = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.int64)  # [8, 3]

CENTER_3 = 13


def check_coords(coords: np.ndarray, what: str = "coordinates") -> np.ndarray:
    coords = np.asarray(coords)
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise InputError(f"{what} must have shape [M, 3], got {coords.shape}")
    if coords.shape[0] == 0:
        raise InputError(f"{what}: empty input (0 points); a scan needs at least one point")
    if not np.issubdtype(coords.dtype, np.integer):
        raise InputError(f"{what} must be integer voxel coordinates, got {coords.dtype}")
    coords = coords.astype(np.int64, copy=False)
    if np.abs(coords).max() > MAX_ABS_COORD:
        raise InputError(
            f"{what}: voxel coordinate {int(np.abs(coords).max())} exceeds the supported range "
            f"+-{MAX_ABS_COORD}; points are too far away for this voxel size "
            "(crop the scan or use a larger voxel size)"
        )
    return coords


def encode_keys(coords: np.ndarray) -> np.ndarray:
    """Pack integer voxel coordinates ``[M, 3]`` into sortable int64 keys ``[M]``.

    The packing is linear per axis (``key(c + d) = key(c) + key_delta(d)`` while each axis
    stays in range), which the neighbour search relies on.
    """
    c = check_coords(coords) + _KEY_OFFSET  # [M, 3], all >= 0
    return (c[:, 0] << (2 * KEY_BITS)) | (c[:, 1] << KEY_BITS) | c[:, 2]  # [M]


def decode_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of ``encode_keys``: int64 keys ``[M]`` -> coordinates ``[M, 3]``."""
    keys = np.asarray(keys, dtype=np.int64)
    mask = (1 << KEY_BITS) - 1
    out = np.stack([(keys >> (2 * KEY_BITS)) & mask, (keys >> KEY_BITS) & mask, keys & mask], axis=1)
    return out - _KEY_OFFSET  # [M, 3]


def key_delta(offset: np.ndarray) -> int:
    """Key difference of a coordinate offset ``(dx, dy, dz)``."""
    dx, dy, dz = (int(v) for v in offset)
    return (dx << (2 * KEY_BITS)) + (dy << KEY_BITS) + dz
