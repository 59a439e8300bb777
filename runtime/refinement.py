"""The refiner's output rule, shared by training (torch) and the runtime (numpy).

The refiner predicts ``k`` offsets ``b_k`` per point (paper Sec. Refinement, Eq. (refinement)):
each point ``x_i`` becomes ``k`` points ``x_i + b_{i,j}`` that inherit its class probabilities.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["propagate"]


def propagate(xyz: Any, probs: Any, offsets: Any) -> tuple[Any, Any]:
    """New points ``[N k, 3]`` = ``xyz [N, 3] + offsets [N, k, 3]`` and their probabilities
    ``[N k, C]`` (row ``i k + j`` is offset ``j`` of point ``i`` and carries ``probs[i]``).

    Array-agnostic: numpy arrays or torch tensors (gradients flow through both outputs).
    """
    n, k, _ = offsets.shape
    pts = (xyz[:, None, :] + offsets).reshape(n * k, 3)  # [N k, 3]
    rows = np.repeat(np.arange(n), k)  # [N k] source point of each new point
    return pts, probs[rows]  # [N k, 3], [N k, C]
