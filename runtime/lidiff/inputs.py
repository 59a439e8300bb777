"""Graph inputs of the LiDiff-family nets in numpy: rounded voxel coordinates, the five-level
pyramid, and the partial-encoder voxel nearest to every voxel.

LiDiff ("Scaling Diffusion Models to Real-World 3D LiDAR Scene Completion", Nunes et al., CVPR
2024; docs/lidiff.md) runs MinkowskiEngine nets over points quantized as ``round(p / r)``
(r = ``data.resolution``, 0.05 m), in float32 as torch rounds (half to even). Its denoiser
``MinkUNetDiff`` modulates the features before each of its eight stages with those of the
partial-scan encoder's stride-16 voxel nearest to each voxel (``match_part_to_full``: a KeOps
argKmin over MinkowskiEngine coordinates, which are the voxel's corner in base-voxel units,
``c_s * s`` at stride ``s``). Here the search is exact (``NearestIndex``) and ties, frequent on
the integer lattice, are broken by the fixed offset ``TIE_BREAK`` of the queries, so the row
is unique and independent of voxel order; KeOps leaves a tie to its reduction order.

Classifier-free guidance evaluates the denoiser with two conditions, the partial scan and an
all-zero cloud (one voxel at the origin). One graph call takes both: the noisy cloud's pyramid
is tiled twice and the match rows of copy ``c`` point into the concatenated encoder outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..sparse.denoiser_inputs import TIE_BREAK
from ..sparse.keys import MAX_ABS_COORD
from ..sparse.neighbours import NearestIndex
from ..sparse.pyramid import Levels, Pyramid, coord_levels, level_strides, pyramid_plans

#: Pyramid depth of every LiDiff net (strides 1, 2, 4, 8, 16).
LEVELS = 5
STRIDES = tuple(level_strides(LEVELS))
#: Stride of the partial encoder's output voxels (``MinkGlobalEnc`` ends at stage 4).
ENCODER_STRIDE = STRIDES[-1]

__all__ = ["LEVELS", "STRIDES", "EncoderIndex", "denoiser_inputs", "encoder_inputs", "lidiff_coords",
           "lidiff_levels", "match_names", "match_rows"]


def lidiff_coords(points: np.ndarray, resolution: float) -> np.ndarray:
    """``round(p / r)`` of the xyz of ``points`` ``[N, >=3]`` as int64 ``[N, 3]``, computed in
    float32 and rounded half to even, as LiDiff's ``torch.round(points / r)``."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or points.shape[0] == 0:
        raise InputError(f"points must have shape [N >= 1, >=3], got {points.shape}")
    if not resolution > 0:
        raise InputError(f"resolution must be > 0, got {resolution}")
    xyz = points[:, :3].astype(np.float32)  # [N, 3]
    if not np.isfinite(xyz).all():
        raise InputError("points have NaN/Inf coordinates; drop them before completion")
    coords = np.rint(xyz / np.float32(resolution))  # [N, 3] float32, half to even
    if np.abs(coords).max() > MAX_ABS_COORD:
        raise InputError(f"points up to {float(np.abs(xyz).max()):.3g} m exceed the voxel grid at {resolution} m")
    return coords.astype(np.int64)


def lidiff_levels(points: np.ndarray, resolution: float) -> Levels:
    """The voxel sets of the five levels over ``points`` (``lidiff_coords``)."""
    return coord_levels(lidiff_coords(points, resolution), resolution, LEVELS)


def match_names() -> list[str]:
    """Names of the match-row inputs of the denoiser graph, one per stride."""
    return [f"match_s{s}" for s in STRIDES]


@dataclass(frozen=True)
class EncoderIndex:
    """One condition of the denoiser: the encoder pyramid of a partial cloud and the nearest
    index over its output (stride-16) voxels.

    Attributes:
        pyramid: the encoder graph's index inputs (output row ``i`` = voxel ``i`` of
            ``pyramid.coords[-1]``).
        index: exact nearest-neighbour index over those voxels' corners in base-voxel units.
        num_rows: the encoder's output rows.
    """

    pyramid: Pyramid
    index: NearestIndex
    num_rows: int


def encoder_inputs(points: np.ndarray, resolution: float, parts: int = 1, workers: int = 1) -> EncoderIndex:
    """The partial encoder's inputs over the condition cloud ``points`` ``[N_c, >=3]``."""
    pyr = pyramid_plans(lidiff_levels(points, resolution), 1, parts)
    corners = pyr.coords[-1].astype(np.float64) * ENCODER_STRIDE  # [M_16, 3] base-voxel units
    return EncoderIndex(pyr, NearestIndex(corners, workers), int(corners.shape[0]))


def match_rows(levels: Levels, encoder: EncoderIndex, first_row: int = 0) -> dict[str, np.ndarray]:
    """``match_s{s}`` ``[M_s]`` int64: the encoder row (plus ``first_row``) nearest to each voxel
    of ``levels`` at every stride, by MinkowskiEngine coordinates (``c_s * s``)."""
    out = {}
    for coords, s, name in zip(levels.coords, STRIDES, match_names()):
        rows, _ = encoder.index.query(coords.astype(np.float64) * s + TIE_BREAK)  # [M_s]
        out[name] = rows + first_row
    return out


def denoiser_inputs(points: np.ndarray, encoders: list[EncoderIndex], resolution: float,
                    parts: int = 1) -> dict[str, np.ndarray]:
    """Every index input of one denoiser call over the noisy cloud ``points`` ``[N, >=3]``,
    tiled for one copy per condition in ``encoders`` (the encoder outputs are concatenated in
    that order): the pyramid tensors and ``match_s{s}``."""
    if not encoders:
        raise InputError("the denoiser needs at least one condition")
    lv = lidiff_levels(points, resolution)
    pyr = pyramid_plans(lv, len(encoders), parts)
    per_copy, first = [], 0
    for enc in encoders:
        per_copy.append(match_rows(lv, enc, first))
        first += enc.num_rows
    matches = {name: np.concatenate([m[name] for m in per_copy]) for name in match_names()}
    return {**pyr.tensors, **matches}
