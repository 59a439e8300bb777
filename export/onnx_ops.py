"""ONNX translations of the opaque torch ops of ``diffssc.sparse`` (standard ONNX ops only).

``diffssc::sparse_conv`` -> per part ``b`` of the plan: Slice of the part's chunks (bounds read
from the ``spans`` tensor), Gather, Reshape, MatMul (batched, one chunk per kernel offset), then
per pair-count block ``c``: Slice of the pair list with bounds read from the ``blocks`` tensor
(native data-dependent Slice), Gather, and for ``c > 1`` Reshape ``[n_bc, c, C_out]`` and
ReduceSum; Concat and a final Gather restoring row order. The parts are chained only through
that Concat, so onnxruntime (which orders the nodes depth-first from the outputs) runs one part
after the other and frees its products before the next part's. Mirrors
``diffssc.sparse.sparse_conv_eager`` step by step; the parity tests hold the two equal.
"""

from __future__ import annotations

import torch
from onnxscript import opset18 as op


def _at(flat, i: int):  # noqa: ANN001, ANN202
    """Element ``i`` of a 1-D int64 tensor as a 1-element tensor (a Slice bound)."""
    return op.Slice(flat, op.Constant(value_ints=[i]), op.Constant(value_ints=[i + 1]))


def sparse_conv_onnx(x, weight, plan):  # noqa: ANN001, ANN201
    """Translation of ``diffssc::sparse_conv`` (onnxscript traced function); ``plan``: the conv's
    plan inputs in ``ConvPlan.PARTS`` order. The part count ``B`` is the static first axis of
    ``blocks`` (one part: the slices of ``gather`` are left out)."""
    gather, chunks, pairs, blocks, spans, unperm = plan
    num_k, cin, cout = (int(d) for d in weight.shape)
    num_parts = int(blocks.shape[0])
    flat_blocks = op.Reshape(blocks, op.Constant(value_ints=[-1]))  # [B (K + 1)]
    rows_shape = op.Constant(value_ints=[-1, cout])
    parts = []
    for b in range(num_parts):
        g, ch = gather, chunks
        if num_parts > 1:
            g = op.Slice(gather, _at(spans, b), _at(spans, b + 1))  # [S_b / chunk, chunk]
            ch = op.Slice(chunks, _at(spans, b), _at(spans, b + 1))
        xg = op.Gather(x, g, axis=0)  # [S_b / chunk, chunk, C_in] (gather is 2-D)
        contrib = op.Reshape(op.MatMul(xg, op.Gather(weight, ch, axis=0)), rows_shape)  # [S_b, C_out]
        base = b * (num_k + 1)
        for c in range(1, num_k + 1):
            idx = op.Slice(pairs, _at(flat_blocks, base + c - 1), _at(flat_blocks, base + c))
            rows = op.Gather(contrib, idx, axis=0)  # [n_bc * c, C_out]
            if c > 1:  # a one-pair row's sum is its product
                rows = op.Reshape(rows, op.Constant(value_ints=[-1, c, cout]))  # [n_bc, c, C_out]
                rows = op.ReduceSum(rows, op.Constant(value_ints=[1]), keepdims=0)  # [n_bc, C_out]
            parts.append(rows)
    return op.Gather(op.Concat(*parts, axis=0), unperm, axis=0)  # [N_out, C_out]


def translation_table() -> dict:
    """``custom_translation_table`` for ``torch.onnx.export``."""
    import diffssc.sparse  # noqa: F401  (registers the custom op)

    return {torch.ops.diffssc.sparse_conv.default: sparse_conv_onnx}
