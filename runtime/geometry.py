"""Voxel geometry and kernel maps in numpy: the data-dependent half of the sparse core.

Everything data-dependent (hashing, neighbour search, voxelization) happens here and enters
the ONNX graphs as integer index tensors (docs/design.md, "The export-friendly sparse core"). The
graphs then only Gather, MatMul, ReduceSum, Concat and CumSum (a ``ConvPlan``; no scatter).
Training evaluates the same plan's segment sum with one ``index_add_`` (``slot_rows``).

Conventions
-----------
* Voxel coordinates are int64 ``[M, 3]`` (x, y, z), ``floor(p / voxel_size)``; negative
  coordinates are fine.
* A voxel set is always stored in ascending *key* order (``encode_keys``), so every
  voxelization is deterministic and independent of the input point order.
* Kernel maps are **output-centric pair lists grouped by kernel offset**: for offset ``k``
  the slice ``splits[k]:splits[k+1]`` of ``in_idx`` / ``out_idx`` lists the (input row,
  output row) pairs. Within one offset every output row appears at most once.
* "No neighbour" is expressed by absence from the pair list; dense views (``dense_neighbors``)
  use the sentinel ``num_in`` (one past the last row), which graphs map to a zero row.
* Submanifold maps leave out the centre offset: it is the identity and the conv applies its
  centre weight to all rows directly (``has_identity``).

Offsets of a 3x3x3 kernel are ordered as ``itertools.product((-1, 0, 1), repeat=3)``
(index ``k = 9 (dx+1) + 3 (dy+1) + (dz+1)``, centre ``k = 13``); those of a 2x2x2 stride-2
kernel as ``itertools.product((0, 1), repeat=3)`` (``k = 4 ox + 2 oy + oz``), matching the
weight layout ``[K, C_in, C_out]`` of the torch modules.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass

import numpy as np

from .errors import InputError

KEY_BITS = 21
_KEY_OFFSET = 1 << (KEY_BITS - 1)  # coordinates are stored offset-binary per axis
#: Largest |coordinate| accepted; leaves a margin so neighbour keys never overflow an axis.
MAX_ABS_COORD = _KEY_OFFSET - 4

OFFSETS_3 = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)  # [27, 3]
OFFSETS_2 = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.int64)  # [8, 3]
CENTER_3 = 13


def _check_coords(coords: np.ndarray, what: str = "coordinates") -> np.ndarray:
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
    c = _check_coords(coords) + _KEY_OFFSET  # [M, 3], all >= 0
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


@dataclass(frozen=True)
class KernelMap:
    """Output-centric (input row, output row) pairs grouped by kernel offset.

    Attributes:
        in_idx: ``[P]`` int64 input rows.
        out_idx: ``[P]`` int64 output rows; unique within each offset group.
        splits: ``[K + 1]`` int64 group boundaries (offset ``k`` = ``splits[k]:splits[k+1]``).
        num_in: rows of the input feature matrix.
        num_out: rows of the output feature matrix.
        has_identity: submanifold maps omit the centre offset; the conv applies it to all rows.
    """

    in_idx: np.ndarray
    out_idx: np.ndarray
    splits: np.ndarray
    num_in: int
    num_out: int
    has_identity: bool = False

    @property
    def num_offsets(self) -> int:
        return int(self.splits.shape[0] - 1)

    def transposed(self) -> "KernelMap":
        """The same pairs with input and output swapped (transposed conv reuses encoder maps)."""
        return KernelMap(self.out_idx, self.in_idx, self.splits, self.num_out, self.num_in, self.has_identity)

    def tiled(self, times: int) -> "KernelMap":
        """The map of ``times`` stacked copies of the same voxel set (copy ``b`` of a tensor of
        ``R`` rows occupies rows ``b R .. (b + 1) R - 1``); offset groups stay contiguous."""
        if times == 1:
            return self
        ins, outs = [], []
        for k in range(self.num_offsets):
            a, b = self.splits[k], self.splits[k + 1]
            ins.append(np.concatenate([self.in_idx[a:b] + c * self.num_in for c in range(times)]))
            outs.append(np.concatenate([self.out_idx[a:b] + c * self.num_out for c in range(times)]))
        return _from_groups(ins, outs, times * self.num_in, times * self.num_out, self.has_identity)

    def dense_neighbors(self) -> np.ndarray:
        """``[num_out, K]`` input row per (output, offset), sentinel ``num_in`` where absent."""
        nbr = np.full((self.num_out, self.num_offsets), self.num_in, dtype=np.int64)
        for k in range(self.num_offsets):
            a, b = self.splits[k], self.splits[k + 1]
            nbr[self.out_idx[a:b], k] = self.in_idx[a:b]
        return nbr

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The three index tensors a graph takes."""
        return {"in": self.in_idx, "out": self.out_idx, "splits": self.splits}


def _from_groups(ins: list[np.ndarray], outs: list[np.ndarray], num_in: int, num_out: int, identity: bool) -> KernelMap:
    sizes = np.array([len(g) for g in ins], dtype=np.int64)
    splits = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    cat = lambda gs: np.concatenate(gs).astype(np.int64, copy=False) if gs else np.zeros(0, np.int64)  # noqa: E731
    return KernelMap(cat(ins), cat(outs), splits, num_in, num_out, identity)


def submanifold_map(keys: np.ndarray) -> KernelMap:
    """3x3x3 submanifold kernel map of a sorted voxel set (its ``keys``; centre omitted).

    For output voxel ``o`` and offset ``d`` the input is the voxel at ``o + d`` if active.
    Cost: one ``searchsorted`` per (dx, dy) column for the half-space of offsets with
    ``(dx, dy) > (0, 0)``; z-neighbours are found among the next sorted positions (keys of one
    column are contiguous in z), and the opposite offsets are the same pairs swapped. Pairs of
    one offset are in ascending output row.
    """
    keys = np.asarray(keys, dtype=np.int64)
    m = keys.shape[0]
    if m == 0:
        raise InputError("kernel map of an empty voxel set")
    ins: list[np.ndarray | None] = [None] * 27
    outs: list[np.ndarray | None] = [None] * 27
    padded = np.append(keys, np.full(3, np.iinfo(np.int64).max))  # [M + 3], guards for the +j probes
    for dx, dy in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        if dx == 0 and dy == 0:
            # Same column: o + (0,0,1) is the next key if active.
            below = np.flatnonzero(padded[1 : m + 1] == keys + 1)
            pairs = {1: (below + 1, below)}
        else:
            base = keys + (key_delta(np.array([dx, dy, 0])) - 1)  # [M] key of o + (dx, dy, -1)
            pos = np.searchsorted(keys, base)  # [M] first candidate row
            # keys are unique and ascending, so the candidates pos + j (j = 0, 1, 2) lie at
            # increasing key distances d_j >= j from base: z-offset dz = v - 1 hits at most one j <= v
            dist = [padded[pos + j] - base for j in range(3)]  # 3 x [M]
            pairs = {}
            for v in range(3):
                hit = np.full(m, -1, dtype=np.int64)
                for j in range(v, -1, -1):
                    hit[dist[j] == v] = j
                rows = np.flatnonzero(hit >= 0)
                pairs[v - 1] = (pos[rows] + hit[rows], rows)
        for dz, (inp, out) in pairs.items():
            k = 9 * (dx + 1) + 3 * (dy + 1) + (dz + 1)
            ins[k], outs[k] = inp, out
            kn = 26 - k  # the opposite offset: same pairs, roles swapped
            ins[kn], outs[kn] = out, inp
    order = [k for k in range(27) if k != CENTER_3]
    return _from_groups([ins[k] for k in order], [outs[k] for k in order], m, m, True)  # type: ignore[misc]


@dataclass(frozen=True)
class Downsample:
    """A stride-2 level: the coarse voxel set and the 2x2x2 stride-2 conv map fine -> coarse.

    Attributes:
        coords: ``[M_c, 3]`` coarse coordinates (``fine >> 1``), key-sorted.
        keys: ``[M_c]`` their keys.
        parent: ``[M_f]`` coarse row of each fine voxel.
        kmap: ``KernelMap`` with 8 offsets (``OFFSETS_2``), in = fine rows, out = coarse rows.
            ``kmap.transposed()`` is the transposed-conv (upsampling) map coarse -> fine.
    """

    coords: np.ndarray
    keys: np.ndarray
    parent: np.ndarray
    kmap: KernelMap


def downsample(coords: np.ndarray) -> Downsample:
    """Stride-2 downsampling of a key-sorted voxel set ``[M_f, 3]`` (kernel 2, stride 2)."""
    coords = _check_coords(coords, "fine voxel coordinates")
    m_f = coords.shape[0]
    coarse = voxelize_coords(coords >> 1)  # arithmetic shift = floor division by 2
    child = coords & 1  # [M_f, 3] offset inside the parent
    k_of = child[:, 0] * 4 + child[:, 1] * 2 + child[:, 2]  # [M_f]
    fine_rows = np.arange(m_f, dtype=np.int64)
    order = np.argsort(k_of.astype(np.uint8), kind="stable")  # offsets 0..7: radix sort
    counts = np.bincount(k_of, minlength=8)
    splits = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    kmap = KernelMap(fine_rows[order], coarse.point_to_voxel[order], splits, m_f, coarse.num_voxels, False)
    return Downsample(coarse.coords, coarse.keys, coarse.point_to_voxel, kmap)


#: Largest / smallest rows per GEMM chunk in a ``ConvPlan`` (a chunk uses one kernel offset).
CHUNK = 1024
MIN_CHUNK = 16


#: Pairs per part of a ``ConvPlan`` (``conv_plan(parts=...)``): a graph holds one part's gathered
#: rows and products at a time, about ``PART_PAIRS x (C_in + 2 C_out)`` floats per conv.
PART_PAIRS = 1 << 17
MAX_PARTS = 64


@dataclass(frozen=True)
class ConvPlan:
    """How a graph evaluates one sparse conv with no scatter: gather -> GEMM -> gather-reduce.

    Output rows are ordered by their number of pairs ``c`` and cut into ``B`` parts, contiguous
    in that order and about equal in pairs (parts past the cloud's need are empty). Part ``b``
    runs steps 1-3 on its own slots, so a graph holds one part's intermediate buffers at a time:
    1. ``X = x[gather[spans[b]:spans[b+1]]]`` ``[num_chunks_b, chunk, C_in]``: the input rows of
       the part's (input, output) pairs, grouped by kernel offset and padded per offset to whole
       chunks; within an offset, the pairs of block ``c = 1, 2, ...`` follow each other, so the
       gather of step 3 reads each block's slots as dense ranges. The chunk size is the second
       axis of ``gather`` (a power of two in ``[MIN_CHUNK, CHUNK]`` sized to the cloud), so
       small clouds do not pay for large chunks.
    2. ``Y = X @ W[chunk_offset[...]]`` (one batched MatMul) -> ``[num_chunks_b * chunk, C_out]``:
       one contribution per pair.
    3. Block ``c`` of the part gathers its pairs' contributions
       ``Y[pairs[blocks[b, c-1]:blocks[b, c]]]`` as ``[n_bc, c, C_out]`` and sums over the
       middle axis (ReduceSum).
    4. The concatenated blocks of all parts are put back into row order by ``unperm``.

    Attributes (all int64):
        gather: ``[num_chunks, chunk]`` input row of each padded pair slot, part after part.
        chunk_offset: ``[num_chunks]`` kernel offset of each chunk.
        pairs: ``[P]`` slot of each real pair, counted from its part's first slot, grouped by
            output row in block order.
        blocks: ``[B, K + 1]`` boundaries in ``pairs`` of the blocks ``c = 1..K`` of each part.
        spans: ``[B + 1]`` boundaries of the parts in ``gather``'s chunks.
        unperm: ``[num_out]`` position of each output row in the concatenated blocks.
    """

    gather: np.ndarray
    chunk_offset: np.ndarray
    pairs: np.ndarray
    blocks: np.ndarray
    spans: np.ndarray
    unperm: np.ndarray

    PARTS = ("gather", "chunks", "pairs", "blocks", "spans", "unperm")

    def as_arrays(self) -> dict[str, np.ndarray]:
        return dict(zip(self.PARTS, (self.gather, self.chunk_offset, self.pairs, self.blocks, self.spans, self.unperm)))

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str = "") -> "ConvPlan":
        """The plan of ``as_arrays`` (keys ``{prefix}{part}``)."""
        return cls(*(np.asarray(arrays[f"{prefix}{part}"]) for part in cls.PARTS))


def slot_rows(plan: ConvPlan) -> np.ndarray:
    """Output row of every padded pair slot of ``plan`` (``num_out`` = padding).

    The plan's step 3 (gather per pair-count block, ReduceSum, ``unperm``) is the segment sum
    ``out[slot_rows[s]] += Y[s]`` over the slots of all parts; training evaluates it that way
    with one ``index_add_`` (``diffssc.sparse.sparse_conv_train``), inference keeps the
    scatter-free plan.

    Returns:
        ``[gather.size]`` int64.
    """
    m = int(plan.unperm.shape[0])
    blocks, num_k = plan.blocks, plan.blocks.shape[1] - 1
    per_block = np.diff(blocks, axis=1) // np.arange(1, num_k + 1, dtype=np.int64)  # [B, K] rows with c pairs
    count = np.repeat(np.tile(np.arange(1, num_k + 1, dtype=np.int64), blocks.shape[0]), per_block.ravel())  # [M]
    rowperm = np.empty(m, dtype=np.int64)
    rowperm[plan.unperm] = np.arange(m, dtype=np.int64)  # block position -> output row
    part = np.repeat(np.arange(blocks.shape[0], dtype=np.int64), blocks[:, -1] - blocks[:, 0])  # [P]
    out = np.full(plan.gather.size, m, dtype=np.int64)
    out[plan.pairs + plan.spans[part] * plan.gather.shape[1]] = np.repeat(rowperm, count)  # rows in block order
    return out


def chunk_size(num_pairs: int, num_groups: int) -> int:
    """Power-of-two chunk size for ``num_pairs`` pairs in ``num_groups`` offset groups."""
    mean = max(1, num_pairs // max(1, num_groups))
    return int(min(CHUNK, max(MIN_CHUNK, 1 << int(np.ceil(np.log2(mean))))))


def conv_plan(kmap: KernelMap, offsets: list[int], chunk: int | None = None, parts: int = 1) -> ConvPlan:
    """Plan of ``kmap`` for a conv whose weight has ``max(offsets) + 1`` kernel offsets.

    Args:
        kmap: the pairs; group ``g`` uses kernel offset ``offsets[g]``. A submanifold map's
            implicit identity is added as the centre offset (``CENTER_3``).
        offsets: kernel offset of each group of ``kmap``.
        chunk: rows per GEMM chunk (default: ``chunk_size`` of a part).
        parts: ``B``, the parts of the plan (the graph's, fixed at export); the pairs fill
            ``ceil(P / PART_PAIRS)`` of them, at most ``B``, and the rest stay empty.
    """
    if not 1 <= parts <= MAX_PARTS:
        raise InputError(f"conv plan: parts must be in [1, {MAX_PARTS}], got {parts}")
    splits = [int(v) for v in kmap.splits]
    groups = [(k, kmap.in_idx[a:b], kmap.out_idx[a:b]) for k, a, b in zip(offsets, splits[:-1], splits[1:])]
    m = kmap.num_out
    if kmap.has_identity:
        ident = np.arange(m, dtype=np.int64)
        groups.append((CENTER_3, ident, ident))
    num_k = max((k for k, _, _ in groups), default=0) + 1
    count = np.bincount(kmap.out_idx, minlength=m) + int(kmap.has_identity)  # [M] pairs per row (unique within a group)
    if m and count.min() == 0:
        raise InputError("conv plan: an output row has no input pair (every active site needs one)")
    rowperm = np.argsort(count.astype(np.uint8), kind="stable")  # rows by pair count (<= 27): radix sort
    unperm = np.empty(m, dtype=np.int64)
    unperm[rowperm] = np.arange(m, dtype=np.int64)
    sorted_count = count[rowperm]
    total = int(sorted_count.sum())
    before = np.cumsum(sorted_count) - sorted_count  # [M] pairs of the rows before, in block order
    part_of, used = _row_parts(before, rowperm, total, parts)
    if chunk is None:
        chunk = chunk_size(total // used, len(groups))
    fill = np.empty(m, dtype=np.int64)  # next free position of each row in ``pairs``
    fill[rowperm] = before
    in_part, nch = _chunk_counts(groups, part_of, parts, used, chunk)
    first = (np.cumsum(nch.ravel()) - nch.ravel()).reshape(nch.shape)  # [B, G] first chunk
    spans = np.concatenate([[0], np.cumsum(nch.sum(axis=1))]).astype(np.int64)  # [B + 1]
    gather = np.zeros(int(spans[-1]) * chunk, dtype=np.int64)  # padding slots read row 0 and are never read back
    pairs = np.empty(total, dtype=np.int64)
    klass = (part_of * (num_k + 1) + count).astype(np.uint16)  # [M] (part, pair count): a row's block
    for g, (_, gin, gout) in enumerate(groups):
        # The group's pairs block after block (stable, so in group order within a block): step
        # 3's gather of a block then reads a dense range of each offset's slots.
        order = np.argsort(klass[gout], kind="stable")  # 16-bit keys: radix sort
        gin, gout = gin[order], gout[order]
        if used == 1:  # one part: the group's slots are one range
            s0 = int(first[0, g]) * chunk
            gather[s0 : s0 + gin.shape[0]] = gin
            local = np.arange(s0, s0 + gin.shape[0], dtype=np.int64)  # [n_g]
        else:  # the parts are the outer key of the order: a part's pairs are one range
            part = part_of[gout]
            rank = np.arange(gin.shape[0], dtype=np.int64) - (np.cumsum(in_part[:, g]) - in_part[:, g])[part]
            slot = first[part, g] * chunk + rank  # [n_g] global slot of each pair
            local = slot - spans[part] * chunk
            gather[slot] = gin
        pairs[fill[gout]] = local  # a row's pairs in group order, slots counted from its part's first
        fill[gout] += 1
    chunk_offset = np.repeat(np.tile(np.array([k for k, _, _ in groups], dtype=np.int64), parts), nch.ravel())
    blocks = _block_bounds(count, part_of, parts, num_k)
    return ConvPlan(gather.reshape(-1, chunk), chunk_offset, pairs, blocks, spans, unperm)


def _chunk_counts(groups: list, part_of: np.ndarray, parts: int, used: int,
                  chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs and chunks of every (part, offset group), ``[B, G]`` each (slots are laid out part
    after part, offset group after offset group, each padded to whole chunks)."""
    in_part = np.zeros((parts, len(groups)), dtype=np.int64)
    if used == 1:
        in_part[0] = [gin.shape[0] for _, gin, _ in groups]
    else:
        in_part[:] = np.stack([np.bincount(part_of[gout], minlength=parts) for _, _, gout in groups], axis=1)
    return in_part, -(-in_part // chunk)


def _row_parts(before: np.ndarray, rowperm: np.ndarray, total: int, parts: int) -> tuple[np.ndarray, int]:
    """The part of every output row ``[M]`` (contiguous ranges of the block order, about
    ``total / used`` pairs each) and ``used``, the parts filled: ``ceil(total / PART_PAIRS)``,
    between 1 and ``parts``. ``before``: pairs of the rows before each, in block order."""
    used = max(1, min(parts, -(-total // PART_PAIRS)))
    part_of = np.zeros(rowperm.shape[0], dtype=np.int64)
    if used > 1:
        part_of[rowperm] = before * used // total
    return part_of, used


def _block_bounds(count: np.ndarray, part_of: np.ndarray, parts: int, num_k: int) -> np.ndarray:
    """``blocks`` ``[B, K + 1]``: the boundaries in ``pairs`` of each part's blocks ``c = 1..K``
    (rows with ``c`` pairs), part after part. ``count``, ``part_of``: pairs and part per row."""
    rows = np.bincount(part_of * (num_k + 1) + count, minlength=parts * (num_k + 1)).reshape(parts, -1)[:, 1:]  # [B, K]
    flat = np.concatenate([[0], np.cumsum((rows * np.arange(1, num_k + 1)).ravel())]).astype(np.int64)  # [B K + 1]
    return flat[np.arange(parts)[:, None] * num_k + np.arange(num_k + 1)]


#: Points per leaf of ``NearestIndex``'s KD-tree.
TREE_LEAF = 32


class NearestIndex:
    """Exact nearest-neighbour queries against a fixed point set (e.g. the condition voxels).

    Built once per scan, queried every sampler step (points move, the condition does not).
    Uses ``scipy.spatial.cKDTree`` (exact, compiled); ties are resolved by the tree. ``workers``
    threads split the queries (each query is answered alone, so any count gives the same rows).
    The tree is balanced, with shrunk node boxes and 32 points per leaf: it is built once and
    queried at every step, and the first-step query of the shipped model's 48k points takes
    38 ms of CPU time against 49 ms for the quicker-to-build unbalanced tree with 16 per leaf
    (``TREE_LEAF``; 20 runs each, interleaved).
    """

    def __init__(self, targets: np.ndarray, workers: int = 1) -> None:
        from scipy.spatial import cKDTree

        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[0] == 0:
            raise InputError(f"nearest-neighbour targets must be a non-empty [M, D] array, got {targets.shape}")
        if not np.isfinite(targets).all():
            raise InputError("nearest-neighbour targets contain NaN/Inf")
        self.num_targets = targets.shape[0]
        self.workers = int(workers)
        self._tree = cKDTree(targets, leafsize=TREE_LEAF)

    def query(self, queries: np.ndarray, workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target row ``[Q]`` int64 and distance ``[Q]`` float64 for each query, on
        ``workers`` threads (default the index's)."""
        queries = np.asarray(queries, dtype=np.float64)
        if queries.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        dist, idx = self._tree.query(queries, k=1, workers=self.workers if workers is None else workers)
        return idx.astype(np.int64, copy=False), dist


#: Queries per chunk of a ``QueryQueue`` (the unit a free thread takes).
QUERY_CHUNK = 8192


class QueryQueue:
    """Nearest-neighbour queries of one ``NearestIndex``, answered in chunks by whichever thread
    is free.

    ``add`` enqueues queries and returns the row array ``[Q]`` that ``drain`` fills. Helper
    threads call ``drain`` first and take chunks as they come; the thread that adds them calls
    ``close`` when it has added all, then ``drain`` to join in, then waits for the helpers. Each
    query is answered alone, so the rows are those of one ``NearestIndex.query`` call whatever
    the threads or chunks.
    """

    def __init__(self, index: NearestIndex, chunk: int | None = None) -> None:
        self.index = index
        self.chunk = int(QUERY_CHUNK if chunk is None else chunk)
        self._chunks: list[tuple[np.ndarray, np.ndarray]] = []  # (queries [q, D], their rows [q]) views
        self._next = 0
        self._closed = False
        self._cv = threading.Condition()

    def add(self, queries: np.ndarray) -> np.ndarray:
        """Enqueue ``queries`` ``[Q, D]``; returns their rows ``[Q]`` int64, filled once every
        ``drain`` has returned."""
        queries = np.asarray(queries, dtype=np.float64)
        rows = np.empty(queries.shape[0], dtype=np.int64)
        with self._cv:
            self._chunks += [(queries[a:a + self.chunk], rows[a:a + self.chunk])
                             for a in range(0, queries.shape[0], self.chunk)]
            self._cv.notify_all()
        return rows

    def close(self) -> None:
        """No more queries: ``drain`` returns once the queue is empty."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def drain(self) -> None:
        """Answer chunks until the queue is closed and empty (on one thread of the index)."""
        while True:
            with self._cv:
                while self._next == len(self._chunks) and not self._closed:
                    self._cv.wait()
                if self._next == len(self._chunks):
                    return
                queries, rows = self._chunks[self._next]
                self._next += 1
            rows[...] = self.index.query(queries, 1)[0]
