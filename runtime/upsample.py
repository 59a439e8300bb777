"""Semantic-scan preparation shared by training and the runtime (numpy only).

- :func:`subsample`: deterministic (seeded) subsample / duplicate to an exact count.
- :func:`upsample_scan`: paper Fig. 2 "upsampling": the semantic scan is brought to
  ``num_points`` points and tiled ``repeats`` times (LiDiff: 18k x 10 = 180k). The result is the
  sampler's anchor ``a`` ``[num_points * repeats, 3 + C]`` (docs/sampler_derivation.md).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["subsample_indices", "subsample", "upsample_scan"]


def subsample_indices(n: int, count: int, seed: int | np.random.Generator) -> np.ndarray:
    """``count`` row indices into ``n`` rows: a random subset without replacement when
    ``n >= count``, else every row once plus ``count - n`` rows drawn with replacement.
    Deterministic given ``seed``; returned sorted within each part (stable point order)."""
    if n < 1:
        raise InputError("cannot subsample an empty point cloud")
    if count < 1:
        raise InputError(f"count must be >= 1, got {count}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if n >= count:
        return np.sort(rng.choice(n, size=count, replace=False)).astype(np.int64)
    extra = np.sort(rng.integers(0, n, size=count - n))
    return np.concatenate([np.arange(n), extra]).astype(np.int64)


def subsample(points: np.ndarray, count: int, seed: int | np.random.Generator) -> np.ndarray:
    """Rows of ``points`` picked by :func:`subsample_indices`."""
    points = np.asarray(points)
    return points[subsample_indices(points.shape[0], count, seed)]


def upsample_scan(points: np.ndarray, num_points: int, repeats: int, seed: int | np.random.Generator = 0) -> np.ndarray:
    """The anchor of the reverse process: ``[num_points * repeats, 3 + C]``.

    Args:
        points: semantic scan ``[N, 3 + C]`` (xyz metres + logits or probabilities).
        num_points: points kept (LiDiff 18k); fewer points are duplicated.
        repeats: tiling factor (LiDiff 10); copy ``r`` occupies rows ``r num_points ..``.
        seed: subsampling seed (deterministic).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"semantic scan must have shape [N, 3 + C], got {points.shape}")
    if repeats < 1:
        raise InputError(f"repeats must be >= 1, got {repeats}")
    base = subsample(points, num_points, seed)  # [num_points, 3 + C]
    return np.tile(base, (repeats, 1))  # [num_points * repeats, 3 + C]
