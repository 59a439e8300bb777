"""Conv plans: one sparse conv as gather -> GEMM -> gather-reduce index tensors (no scatter).

The graphs only Gather, MatMul, ReduceSum, Concat and CumSum over these tensors (docs/design.md,
"The export-friendly sparse core"); training evaluates the same plan's segment sum with one
``index_add_`` (``slot_rows``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..errors import InputError
from .kernel_map import KernelMap
from .keys import CENTER_3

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

    #: The part names of the fields, in order; the graph inputs are ``input_name(conv, part)``.
    PARTS = ("gather", "chunks", "pairs", "blocks", "spans", "unperm")

    #: Which axes of each part vary with the cloud, as the exported graphs name them (``{p}``: the
    #: conv's prefix); ``None`` is a static axis (``blocks`` ``[B, K + 1]``, ``spans`` ``[B + 1]``:
    #: the part count is fixed at export).
    AXES = {
        "gather": ("{p}_chunks", "{p}_chunk"),
        "chunks": ("{p}_chunks",),
        "pairs": ("{p}_pairs",),
        "blocks": (None, None),
        "spans": (None,),
        "unperm": ("{p}_rows",),
    }

    @classmethod
    def input_name(cls, conv: str, part: str) -> str:
        """The graph input (and pyramid key) that holds ``part`` of conv ``conv``'s plan."""
        return f"{conv}_{part}"

    @classmethod
    def conv_of(cls, name: str, part: str) -> str | None:
        """The conv whose ``part`` the graph input ``name`` is, else None (``input_name`` inverted)."""
        suffix = cls.input_name("", part)
        return name[: -len(suffix)] if name.endswith(suffix) and len(name) > len(suffix) else None

    def as_arrays(self) -> dict[str, np.ndarray]:
        return dict(zip(self.PARTS, (getattr(self, f.name) for f in fields(self))))

    def as_inputs(self, conv: str) -> dict[str, np.ndarray]:
        """The plan as graph inputs of conv ``conv`` (``input_name`` -> tensor)."""
        return {self.input_name(conv, part): arr for part, arr in self.as_arrays().items()}

    @classmethod
    def from_inputs(cls, inputs: dict[str, np.ndarray], conv: str) -> "ConvPlan":
        """Conv ``conv``'s plan out of a dict of graph inputs (``as_inputs`` inverted)."""
        return cls(*(np.asarray(inputs[cls.input_name(conv, part)]) for part in cls.PARTS))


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
