"""Every index input of one condition-encoder call and one denoiser call (numpy only).

Training (``diffssc.train``), the torch reference sampler (``diffssc.models.denoiser.
DenoiserAdapter``) and the onnxruntime pipeline all build their graph inputs with these two
functions, so they cannot disagree.

Condition alignment (paper Sec. Denoiser Architecture: "a closest point algorithm is employed to
align the conditional input with the features"): for the voxels of every pyramid level the
denoiser fuses at, ``cond_idx_s{s}[v]`` is the row of the condition voxel (stride 1 of the
condition pyramid, at the denoiser's base voxel size) whose centre is closest to the centre of
voxel ``v``. The value ``num_cond_rows`` selects the learned NULL row (classifier-free guidance).
``batch_s{s}[v]`` is the scan of voxel ``v`` (an index into the per-scan timesteps ``t [B]``),
read off the voxel coordinates, which carry the ``BATCH_STRIDE`` shift of ``build_pyramid``.

Exact, batch-invariant ties: voxel centres lie on a lattice, so a coarse voxel's centre is
often equidistant to several condition voxels (e.g. the 8 fine centres around a stride-2 centre)
and a KD-tree would break the tie by its build order, which changes with the batch. So the
search runs in doubled base-voxel units, where every centre is an exact integer
(``2 c + 1`` at stride 1, ``(2 c_s + 1) s`` at stride ``s``), and the queries are moved by the
fixed tiny offset ``TIE_BREAK`` (incommensurate components, far below the smallest gap between
distinct lattice distances): the nearest voxel is unique and the same whatever else is in the
batch or in which order.

Batched clouds: both pyramids are built with the same ``batch`` ids, so the shifted centres of
different scans are ``BATCH_STRIDE`` voxels apart and a nearest-neighbour query never crosses
scans (as long as each scan has condition points).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .neighbours import NearestIndex, QueryQueue
from .pyramid import BATCH_STRIDE, Levels, Pyramid, PyramidLayout, level_strides, pyramid_levels, pyramid_plans

#: Offset of the queries (doubled base-voxel units) that makes lattice ties unique.
TIE_BREAK = np.array([1.0, 2.0**0.5, 3.0**0.5]) * 1e-6

__all__ = ["ConditionIndex", "condition_inputs", "denoiser_inputs", "fusion_strides", "voxel_batch_ids"]


def fusion_strides(levels: int) -> list[int]:
    """Strides whose voxels get a fusion layer: the encoder stages act on s1 .. s(2^(L-2)) before
    their stride-2 conv, the decoder stages on s(2^(L-1)) .. s2 before their transposed conv;
    together every level. (``SparseUNet.stage_inputs`` labels encoder stages by their OUTPUT
    stride; the features fused are at the input stride listed here.)"""
    return level_strides(levels) if levels > 1 else []


def voxel_batch_ids(coords: np.ndarray, stride: int) -> np.ndarray:
    """Scan index ``[M]`` of voxels at ``stride`` from their (batch-shifted) coordinates."""
    x = np.asarray(coords, dtype=np.int64)[:, 0] * stride  # base-voxel x, shifted by b * BATCH_STRIDE
    return np.floor_divide(x + BATCH_STRIDE // 2, BATCH_STRIDE).astype(np.int64, copy=False)


def _check_extent(points: np.ndarray, voxel_size: float) -> None:
    lim = (BATCH_STRIDE // 2 - 2) * voxel_size
    if points.shape[0] and np.abs(points[:, 0]).max() >= lim:
        raise InputError(
            f"points reach |x| = {np.abs(points[:, 0]).max():.1f} m; batching at voxel {voxel_size} m "
            f"needs |x| < {lim:.1f} m: crop the scan to V_sphere first"
        )


@dataclass(eq=False)
class ConditionIndex:
    """The condition encoder's pyramid and the nearest-voxel index over its output rows
    (mutable: each :func:`denoiser_inputs` call updates its ``memo``; compared by identity).

    Attributes:
        pyramid: index tensors of the condition encoder (row ``i`` of its output = voxel ``i``
            of ``pyramid.coords[0]``).
        index: nearest-neighbour index over the (batch-shifted) stride-1 voxel centres, in
            doubled base-voxel units (``2 c + 1``).
        num_rows: M_c, the number of condition rows; ``num_rows`` itself means NULL.
        memo: per fused stride, the voxel keys of the previous :func:`denoiser_inputs` call and
            their nearest condition rows (sorted keys ``[M]``, rows ``[M]``). A voxel centre is
            the same query whenever its voxel is active again, so a sampler step asks the
            KD-tree only about the voxels that were not active at the step before (69-100 %
            stay active from one DDIM step to the next, more at coarser strides): the same
            rows, fewer queries.
    """

    pyramid: Pyramid
    index: NearestIndex
    num_rows: int
    memo: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    def voxel_rows(self, stride: int, keys: np.ndarray) -> np.ndarray:
        """The memo's answers ``[M]`` int64 (-1 where not known) for the voxels of ascending
        ``keys`` ``[M]`` (``Pyramid.keys``) at ``stride``."""
        rows = np.full(keys.shape[0], -1, dtype=np.int64)
        if stride in self.memo:
            old_keys, old_rows = self.memo[stride]
            pos = np.minimum(np.searchsorted(old_keys, keys), old_keys.shape[0] - 1)  # [M]; a level is never empty
            hit = old_keys[pos] == keys
            rows[hit] = old_rows[pos[hit]]
        return rows

    def remember(self, stride: int, keys: np.ndarray, rows: np.ndarray) -> None:
        """Keep this call's answers at ``stride`` for the next call (replacing the older ones)."""
        self.memo[stride] = (keys, rows)


def _point_grid(points: np.ndarray, voxel_size: float, batch: np.ndarray | None) -> np.ndarray:
    """``[N, 3]`` float64 point positions in (batch-shifted) base-voxel units."""
    grid = np.asarray(points, dtype=np.float64)[:, :3] / voxel_size  # [N, 3]
    if batch is not None:
        grid[:, 0] += np.asarray(batch, dtype=np.int64) * BATCH_STRIDE
    return grid


def _point_offsets(grid: np.ndarray, idx: np.ndarray, cond: ConditionIndex, voxel_size: float,
                   batch: np.ndarray | None, null_copies: tuple[bool, ...], drop: np.ndarray | None) -> np.ndarray:
    """``[copies N, 3]`` float32 offsets of the points (``grid``) to their closest condition voxel
    centre (rows ``idx``)."""
    centres = (cond.pyramid.coords[0][idx] + 0.5).astype(np.float64)  # [N, 3] voxel units
    off = ((grid - centres) * voxel_size).astype(np.float32)  # [N, 3] metres
    if drop is not None:
        scan = np.zeros(len(off), np.int64) if batch is None else np.asarray(batch, dtype=np.int64)
        off[np.asarray(drop, dtype=bool)[scan]] = 0.0
    zeros = np.zeros_like(off)
    return np.concatenate([zeros if n else off for n in null_copies])


def _voxel_queries(lv: Levels, fused: list[int], levels: list[int], cond: ConditionIndex, queue: QueryQueue
                   ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Enqueue the closest-condition queries of the voxels at the ``fused`` strides (pyramid
    ``levels``): the centre ``(2 c + 1) s`` in doubled base-voxel units, moved by ``TIE_BREAK``.
    Voxels the memo knows are not asked again. Returns per stride the rows ``[M_s]`` (-1 where
    asked), the voxels asked ``[n_s]`` and their answers ``[n_s]`` (filled once the queue is
    drained)."""
    coords, keys = lv.coords, lv.keys
    known = [cond.voxel_rows(s, keys[i]) for s, i in zip(fused, levels)]  # [M_s] rows or -1
    todo = [np.flatnonzero(rows < 0) for rows in known]  # [n_s] voxels to ask
    found = [queue.add(((2 * coords[i][t] + 1) * s).astype(np.float64) + TIE_BREAK)  # [n_s]
             for s, i, t in zip(fused, levels, todo)]
    return known, todo, found


def _pyramid_and_nearest(points: np.ndarray, grid: np.ndarray, cond: ConditionIndex, layout: PyramidLayout,
                         batch: np.ndarray | None, copies: int) -> tuple[Pyramid, np.ndarray, list[np.ndarray]]:
    """The pyramid and the closest condition row of every point ``[N]`` and of every voxel
    ``[M_s]`` of the fused strides. The queries are shared out in chunks (``QueryQueue``):
    helper threads (the index's threads but one) start on the points while this thread builds
    the voxel sets, enqueues their queries and builds the conv plans, then joins in. A first
    step (nothing memoised) of the shipped model takes 0.88x the time of the previous order, in
    which this thread queried the voxels only after the plans (docs/benchmarks.md)."""
    queue = QueryQueue(cond.index)
    point_rows = queue.add(2.0 * grid + TIE_BREAK)  # [N] doubled units
    fused = fusion_strides(layout.levels)
    fused_levels = [level_strides(layout.levels).index(s) for s in fused]  # pyramid level of each stride
    threads = max(1, cond.index.workers - 1)
    with ThreadPoolExecutor(threads) as pool:
        helpers = [pool.submit(queue.drain) for _ in range(threads)]
        try:
            lv = pyramid_levels(points, layout.voxel_size, layout.levels, batch)
            known, todo, found = _voxel_queries(lv, fused, fused_levels, cond, queue)
        finally:
            queue.close()
        pyr = pyramid_plans(lv, copies, layout.parts)
        queue.drain()
        for helper in helpers:
            helper.result()
    for s, i, rows, t, f in zip(fused, fused_levels, known, todo, found):
        rows[t] = f
        cond.remember(s, pyr.keys[i], rows)
    return pyr, point_rows, known


def condition_inputs(cond_points: np.ndarray, layout: PyramidLayout, batch: np.ndarray | None = None,
                     workers: int = 1) -> ConditionIndex:
    """Index inputs of the condition encoder over the partial semantic scan ``[N_c, >=3]``.

    Built once per scan (per batch in training); ``.pyramid.tensors`` are the encoder's graph
    inputs and ``.index`` is passed to :func:`denoiser_inputs` at every sampler step (its
    queries run on ``workers`` threads).
    """
    cond_points = np.asarray(cond_points)
    _check_extent(cond_points, layout.voxel_size)
    pyr = layout.build(cond_points, batch=batch)
    centres = (2 * pyr.coords[0] + 1).astype(np.float64)  # [M_c, 3] doubled units, exact integers
    return ConditionIndex(pyr, NearestIndex(centres, workers), int(pyr.coords[0].shape[0]))


def denoiser_inputs(
    points: np.ndarray,
    cond: ConditionIndex,
    layout: PyramidLayout,
    batch: np.ndarray | None = None,
    copies: int = 1,
    null_copies: tuple[bool, ...] | None = None,
    drop: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """All index inputs of one denoiser call over the current points ``[N, >=3]``.

    Args:
        points: current samples (only xyz is used), one row per point of every scan.
        cond: from :func:`condition_inputs` (same base voxel and ``batch`` convention).
        layout: the denoiser's base voxel, pyramid depth and conv plan parts.
        batch: ``[N]`` scan index (0..B-1) or None for one scan.
        copies: stacked identical copies (classifier-free guidance: 2, cond + uncond in one
            batch sharing one kernel-map build).
        null_copies: per copy, True = every voxel of that copy uses the NULL condition row;
            default: no copy for ``copies == 1``, the second for ``copies == 2``.
        drop: ``[B]`` bool, scans whose condition is dropped (CFG training).

    Returns:
        ``pyramid_names(levels)`` tensors plus ``cond_idx_s{s}`` and ``batch_s{s}`` ``[M_s]``
        int64 for every ``s`` in :func:`fusion_strides` (rows of copy ``c`` follow copy
        ``c - 1``, as in the tiled pyramid), and ``cond_offset`` ``[copies N, 3]`` float32: each
        point's position relative to the centre of its closest condition voxel, in metres
        (zeros where the condition is NULL / dropped). The closest-voxel alignment of the fusion
        layers is per voxel; this per-point offset tells the denoiser on which side of the
        observed surface a point lies, which the unit noise of the xyz channels depends on.
    """
    points = np.asarray(points)
    voxel_size, levels = layout.voxel_size, layout.levels
    _check_extent(points, voxel_size)
    if null_copies is None:
        null_copies = tuple(c == 1 for c in range(copies)) if copies == 2 else (False,) * copies
    if len(null_copies) != copies:
        raise InputError(f"null_copies needs {copies} entries, got {len(null_copies)}")
    grid = _point_grid(points, voxel_size, batch)  # [N, 3]
    pyr, point_idx, level_idx = _pyramid_and_nearest(points, grid, cond, layout, batch, copies)
    strides = level_strides(levels)
    fused = [(s, pyr.coords[strides.index(s)]) for s in fusion_strides(levels)]  # [M_s, 3] voxels (one copy)
    out = dict(pyr.tensors)
    out["cond_offset"] = _point_offsets(grid, point_idx, cond, voxel_size, batch, null_copies, drop)
    for (s, coords), idx in zip(fused, level_idx):
        bid = voxel_batch_ids(coords, s)  # [M_s]
        if drop is not None:
            drop = np.asarray(drop, dtype=bool)
            if bid.size and bid.max() >= drop.shape[0]:
                raise InputError(f"drop has {drop.shape[0]} entries but the batch has scan id {bid.max()}")
            idx = np.where(drop[bid], cond.num_rows, idx)
        null = np.full_like(idx, cond.num_rows)
        out[f"cond_idx_s{s}"] = np.concatenate([null if n else idx for n in null_copies]).astype(np.int64, copy=False)
        out[f"batch_s{s}"] = np.tile(bid, copies).astype(np.int64, copy=False)
    return out
