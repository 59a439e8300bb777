"""ONNX translations of the opaque torch ops of ``diffssc.sparse`` (standard ONNX ops only).

``diffssc::sparse_conv`` -> Gather, Reshape, MatMul (batched, one chunk per kernel offset),
then per pair-count block ``c``: Slice of the pair list with bounds read from the ``blocks``
tensor (native data-dependent Slice), Gather, Reshape ``[n_c, c, C_out]``, ReduceSum; Concat and
a final Gather restoring row order. Mirrors ``diffssc.sparse.sparse_conv_eager`` step by step;
the parity tests hold the two equal.
"""

from __future__ import annotations

import torch
from onnxscript import opset18 as op


def sparse_conv_onnx(x, weight, gather, chunks, pairs, blocks, unperm):  # noqa: ANN001, ANN201
    """Translation of ``diffssc::sparse_conv`` (onnxscript traced function)."""
    num_k, cin, cout = (int(d) for d in weight.shape)
    xg = op.Gather(x, gather, axis=0)  # [S / chunk, chunk, C_in] (gather is 2-D)
    contrib = op.MatMul(xg, op.Gather(weight, chunks, axis=0))  # [S / chunk, chunk, C_out]
    contrib = op.Reshape(contrib, op.Constant(value_ints=[-1, cout]))  # [S, C_out]
    parts = []
    for c in range(1, num_k + 1):
        start = op.Slice(blocks, op.Constant(value_ints=[c - 1]), op.Constant(value_ints=[c]))
        end = op.Slice(blocks, op.Constant(value_ints=[c]), op.Constant(value_ints=[c + 1]))
        rows = op.Gather(contrib, op.Slice(pairs, start, end), axis=0)  # [n_c * c, C_out]
        rows = op.Reshape(rows, op.Constant(value_ints=[-1, c, cout]))  # [n_c, c, C_out]
        parts.append(op.ReduceSum(rows, op.Constant(value_ints=[1]), keepdims=0))  # [n_c, C_out]
    return op.Gather(op.Concat(*parts, axis=0), unperm, axis=0)  # [N_out, C_out]


def translation_table() -> dict:
    """``custom_translation_table`` for ``torch.onnx.export``."""
    import diffssc.sparse  # noqa: F401  (registers the custom op)

    return {torch.ops.diffssc.sparse_conv.default: sparse_conv_onnx}
