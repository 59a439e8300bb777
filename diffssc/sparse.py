"""Sparse convolution in plain PyTorch over precomputed index tensors (export-friendly).

The index tensors come from ``diffssc_runtime.sparse.pyramid.build_pyramid`` (numpy); these modules
only gather, multiply, reduce and take prefix sums, so the exported ONNX graph is made of
Gather / MatMul / ReduceSum / CumSum / Concat and runs in onnxruntime without custom ops and
without any scatter. ``index_add`` / ``index_put(accumulate=True)`` are never used: they export
to ScatterND(add), which onnxruntime sums wrongly with repeated indices on 2+ threads
(docs/design.md, the measured pitfall).

Functional code first (docs/design.md, habit 4), thin modules after. Weights are stored as
``[K, C_in, C_out]`` with offsets ordered as in ``diffssc_runtime.sparse``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from diffssc_runtime.sparse.plan import ConvPlan

Maps = dict[str, Tensor]

#: The training index's part (``ConvPlan.input_name(conv, SLOTS)``), which only training maps carry.
SLOTS = "slots"


def _bounds(blocks: Tensor) -> list[int]:
    """Block boundaries as Python ints (data-dependent sizes under torch.export)."""
    values = blocks.tolist()
    for v in values:
        torch._check(v >= 0)
    return values


def sparse_conv_eager(
    x: Tensor,  # [N_in, C_in]
    weight: Tensor,  # [K, C_in, C_out]
    plan: Sequence[Tensor],  # the conv's ConvPlan tensors, in ConvPlan.PARTS order
) -> Tensor:
    """Sparse convolution ``out[o] = sum_(i, k) W_k x[i]`` over the pairs of a ``ConvPlan``.

    ``plan`` holds, in ``ConvPlan.PARTS`` order: ``gather`` [S / chunk, chunk] (padded pair slots
    -> input row, part after part), ``chunks`` [S / chunk] (kernel offset per chunk), ``pairs``
    [P] (pair slots from the part's first, grouped by output row, in block order), ``blocks``
    [B, K + 1] (block boundaries in ``pairs`` of each part), ``spans`` [B + 1] (part boundaries
    in the chunks), ``unperm`` [N_out] (block position of each output row).

    Part by part: gather -> one batched GEMM (a chunk of pairs per kernel offset) -> per
    pair-count block, gather the contributions and ReduceSum; then restore row order. No
    scatter at all, so the result is deterministic on any thread count; one part's products
    are alive at a time (``diffssc_runtime.sparse.plan.ConvPlan``).
    """
    gather, chunks, pairs, blocks, spans, unperm = plan
    cin, cout = weight.shape[1], weight.shape[2]
    spans_at = _bounds(spans)
    parts = []
    for b in range(blocks.shape[0]):
        s0, s1 = spans_at[b], spans_at[b + 1]
        torch._check(s1 >= s0)
        torch._check(s1 <= gather.shape[0])
        g = gather[s0:s1]  # [S_b / chunk, chunk]
        xg = x.index_select(0, g.reshape(-1)).reshape(g.shape[0], g.shape[1], cin)  # [S_b/ch, ch, C_in]
        contrib = torch.bmm(xg, weight.index_select(0, chunks[s0:s1])).reshape(-1, cout)  # [S_b, C_out]
        bounds = _bounds(blocks[b])
        for c in range(1, len(bounds)):
            lo, hi = bounds[c - 1], bounds[c]
            torch._check(hi >= lo)
            torch._check(hi <= pairs.shape[0])
            torch._check((hi - lo) % c == 0)
            rows = contrib.index_select(0, pairs[lo:hi])  # [n_bc * c, C_out]
            parts.append(rows.reshape(-1, c, cout).sum(dim=1) if c > 1 else rows)  # [n_bc, C_out]
    return torch.cat(parts, dim=0).index_select(0, unperm)  # [N_out, C_out]


@torch.library.custom_op("diffssc::sparse_conv", mutates_args=())
def _sparse_conv_op(x: Tensor, weight: Tensor, plan: list[Tensor]) -> Tensor:
    """One opaque node per conv for ``torch.export``; ``diffssc_export.onnx_ops`` translates it
    into standard ONNX ops (Gather, MatMul, Slice, ReduceSum, Concat)."""
    return sparse_conv_eager(x, weight, plan)


@_sparse_conv_op.register_fake
def _sparse_conv_fake(x, weight, plan):  # noqa: ANN001, ANN202
    unperm = plan[ConvPlan.PARTS.index("unperm")]  # [N_out]
    return x.new_empty((unperm.shape[0], weight.shape[2]))


def sparse_conv(x: Tensor, weight: Tensor, plan: Sequence[Tensor]) -> Tensor:
    """``sparse_conv_eager`` (differentiable) in eager mode; under ``torch.export`` the opaque op
    ``diffssc::sparse_conv``, which keeps the data-dependent block slicing out of the tracer and
    exports in seconds instead of minutes."""
    if torch.compiler.is_exporting():
        return _sparse_conv_op(x, weight, list(plan))
    return sparse_conv_eager(x, weight, plan)


def sparse_conv_train(
    x: Tensor,  # [N_in, C_in]
    weight: Tensor,  # [K, C_in, C_out]
    gather: Tensor,  # [S / chunk, chunk]
    chunks: Tensor,  # [S / chunk]
    slots: Tensor,  # [S] output row of each pair slot (N_out = padding), geometry.slot_rows
    num_out: int,
) -> Tensor:
    """The training path of the same conv: gather -> batched GEMM -> ONE ``index_add_`` of the
    pair contributions into their output rows.

    Equal to :func:`sparse_conv_eager` up to the float summation order (a test holds them
    equal, values and gradients). Why it exists (torch.profiler, cpu config, batch 2): the
    plan's per-block gathers have one backward each that zero-fills and accumulates the whole
    ``[S, C_out]`` contribution gradient, 73 % of a training step; here the backward is one
    gather. ``index_add_`` exports to ScatterND(add), which onnxruntime sums wrongly on 2+
    threads, so export and inference never take this path (their maps carry no ``*_slots``).
    Deterministic on CPU; on CUDA ``index_add_`` accumulates with atomics (run-to-run float
    differences).
    """
    cin, cout = weight.shape[1], weight.shape[2]
    xg = x.index_select(0, gather.reshape(-1)).reshape(gather.shape[0], gather.shape[1], cin)  # [S/ch, ch, C_in]
    contrib = torch.bmm(xg, weight.index_select(0, chunks)).reshape(-1, cout)  # [S, C_out]
    out = contrib.new_zeros((num_out + 1, cout)).index_add_(0, slots, contrib)  # [N_out + 1, C_out]
    return out[:num_out]


def conv_with_plan(x: Tensor, weight: Tensor, maps: Maps, prefix: str) -> Tensor:
    """The conv ``prefix`` over ``maps``: :func:`sparse_conv_train` when the maps carry the
    training index ``{prefix}_slots`` (``diffssc.data`` adds it), else :func:`sparse_conv` with
    the plan tensors ``ConvPlan.input_name(prefix, part)`` (export, inference,
    reference sampler)."""
    slots = maps.get(ConvPlan.input_name(prefix, SLOTS))
    if slots is not None and not torch.compiler.is_exporting():
        gather, chunks, unperm = (maps[ConvPlan.input_name(prefix, part)] for part in ("gather", "chunks", "unperm"))
        return sparse_conv_train(x, weight, gather, chunks, slots, unperm.shape[0])
    return sparse_conv(x, weight, [maps[ConvPlan.input_name(prefix, part)] for part in ConvPlan.PARTS])


def training_maps(maps: dict, levels: int) -> dict:
    """``maps`` (numpy plan tensors of a ``levels``-level pyramid) plus ``{conv}_slots`` for every
    conv, which switches :func:`conv_with_plan` to the training path."""
    from diffssc_runtime.sparse.plan import slot_rows
    from diffssc_runtime.sparse.pyramid import conv_names

    out = dict(maps)
    for prefix in conv_names(levels):
        out[ConvPlan.input_name(prefix, SLOTS)] = slot_rows(ConvPlan.from_inputs(maps, prefix))
    return out


def voxel_mean(
    feats: Tensor,  # [N, C]
    order: Tensor,  # [N] points sorted by voxel
    offsets: Tensor,  # [M + 1] CSR boundaries
) -> Tensor:
    """Point -> voxel mean pooling as a segment sum: CumSum over voxel-sorted points, then
    differences at the CSR boundaries. The prefix sum runs in float64 so the differences keep
    float32 precision even over 10^5 points; no scatter is involved."""
    sorted_feats = feats.index_select(0, order).to(torch.float64)  # [N, C]
    csum = torch.cumsum(sorted_feats, dim=0)  # [N, C]
    csum = torch.cat([csum.new_zeros((1, csum.shape[1])), csum], dim=0)  # [N + 1, C]
    sums = csum.index_select(0, offsets[1:]) - csum.index_select(0, offsets[:-1])  # [M, C]
    counts = (offsets[1:] - offsets[:-1]).to(torch.float64).clamp(min=1.0)  # [M]
    return (sums / counts.unsqueeze(1)).to(feats.dtype)  # [M, C]


def voxel_to_points(voxel_feats: Tensor, point_to_voxel: Tensor) -> Tensor:
    """Voxel -> point slicing: ``[M, C]`` -> ``[N, C]``."""
    return voxel_feats.index_select(0, point_to_voxel)


def _init_weight(k: int, cin: int, cout: int) -> nn.Parameter:
    w = torch.empty(k, cin, cout)
    bound = 1.0 / math.sqrt(k * cin)
    nn.init.uniform_(w, -bound, bound)
    return nn.Parameter(w)


class SparseConv3d(nn.Module):
    """A sparse conv with weight ``[K, C_in, C_out]`` evaluated over the plan ``key`` of the maps.

    The key says which conv it is (``diffssc_runtime.sparse.pyramid.conv_names``): ``subm_sS`` the
    3x3x3 submanifold conv at stride S (K = 27), ``down_sFsC`` the 2x2x2 stride-2 encoder conv
    (K = 8), ``up_sCsF`` the decoder's transposed conv (K = 8, planned from the transpose of the
    encoder's down map).
    """

    def __init__(self, cin: int, cout: int, key: str) -> None:
        super().__init__()
        self.cin, self.cout, self.key = cin, cout, key
        self.weight = _init_weight(27 if key.startswith("subm_") else 8, cin, cout)  # [K, C_in, C_out]

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        return conv_with_plan(x, self.weight, maps, self.key)


class NormAct(nn.Module):
    """Per-voxel LayerNorm over channels + SiLU. Row-local (no batch statistics), so results do
    not depend on the batch composition: DDP shards and single-process batches agree."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(c)
        self.act = nn.SiLU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(x))


class ResBlock(nn.Module):
    """conv-norm-act-conv-norm + skip (linear when widths differ), then activation."""

    def __init__(self, cin: int, cout: int, stride_name: str) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(cin, cout, f"subm_{stride_name}")
        self.na1 = NormAct(cout)
        self.conv2 = SparseConv3d(cout, cout, f"subm_{stride_name}")
        self.norm2 = nn.LayerNorm(cout)
        self.skip = nn.Identity() if cin == cout else nn.Linear(cin, cout, bias=False)
        self.act = nn.SiLU()

    def forward(self, x: Tensor, maps: Maps) -> Tensor:
        h = self.na1(self.conv1(x, maps))  # [M, C_out]
        h = self.norm2(self.conv2(h, maps))  # [M, C_out]
        return self.act(h + self.skip(x))


class SparseUNet(nn.Module):
    """A MinkUNet-shaped sparse UNet over a pyramid of ``len(widths_enc)`` levels.

    stem (ResBlock at s1) -> per level: stride-2 conv + ResBlock -> per level back up:
    transposed conv, concatenate the skip, ResBlock. ``widths`` = encoder widths from s1 down
    (e.g. [32, 32, 64, 128, 256]) and decoder widths back up (e.g. [256, 128, 96, 96]), as in
    LiDiff's MinkUNet. An optional ``modulate(stage_index, feats)`` hook lets a
    caller (the denoiser's fusion layers) transform the features before each stage after the stem
    (``stage_inputs`` lists them).
    """

    def __init__(self, cin: int, enc: list[int], dec: list[int]) -> None:
        super().__init__()
        if len(dec) != len(enc) - 1:
            raise ValueError(f"need len(dec) == len(enc) - 1, got enc={enc} dec={dec}")
        self.enc_widths, self.dec_widths = list(enc), list(dec)
        self.levels = len(enc)
        strides = [1 << i for i in range(self.levels)]
        self.strides = strides
        self.stem = ResBlock(cin, enc[0], "s1")
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        for i in range(1, self.levels):
            self.down.append(SparseConv3d(enc[i - 1], enc[i], f"down_s{strides[i - 1]}s{strides[i]}"))
            self.enc.append(ResBlock(enc[i], enc[i], f"s{strides[i]}"))
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        prev = enc[-1]
        for j, width in enumerate(dec):
            lvl = self.levels - 2 - j  # target level index
            self.up.append(SparseConv3d(prev, width, f"up_s{strides[lvl + 1]}s{strides[lvl]}"))
            self.dec.append(ResBlock(width + enc[lvl], width, f"s{strides[lvl]}"))
            prev = width
        self.out_channels = prev

    def stage_inputs(self) -> list[tuple[str, int, int]]:
        """(stage name, level stride, input width) of each stage, in execution order."""
        names = []
        for i in range(1, self.levels):
            names.append((f"enc_s{self.strides[i]}", self.strides[i], self.enc_widths[i - 1]))
        prev = self.enc_widths[-1]
        for j, width in enumerate(self.dec_widths):
            lvl = self.levels - 2 - j
            names.append((f"dec_s{self.strides[lvl + 1]}s{self.strides[lvl]}", self.strides[lvl + 1], prev))
            prev = width
        return names

    def forward(self, x: Tensor, maps: Maps, modulate=None) -> Tensor:  # noqa: ANN001
        """``x``: ``[M_s1, C_in]`` voxel features at stride 1 -> ``[M_s1, C_out]``."""
        mod = modulate or (lambda i, f: f)
        h = self.stem(x, maps)  # [M_s1, enc0]
        skips = [h]
        stage = -1
        for i in range(1, self.levels):
            stage += 1
            h = mod(stage, h)
            h = self.enc[i - 1](self.down[i - 1](h, maps), maps)  # [M_si, enc_i]
            skips.append(h)
        for j in range(len(self.dec_widths)):
            stage += 1
            lvl = self.levels - 2 - j
            h = mod(stage, h)
            h = self.up[j](h, maps)  # [M_lvl, dec_j]
            h = self.dec[j](torch.cat([h, skips[lvl]], dim=1), maps)  # [M_lvl, dec_j]
        return h
