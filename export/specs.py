"""What an export spec is (docs/design.md, habit 6): input/output names, symbolic axes, opset,
tolerance and a dummy-input builder, with the symbolic axes of the pyramid tensors and the random
clouds the dummy inputs are made of. Each graph's own spec is built in ``graphs.py``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from diffssc_runtime.sparse.plan import ConvPlan
from diffssc_runtime.sparse.pyramid import conv_names

OPSET = 20


def pyramid_axes(levels: int, points_axis: str = "num_points") -> dict[str, dict[int, str]]:
    """Symbolic axes of every pyramid tensor: ``{name: {axis: symbol}}``."""
    axes: dict[str, dict[int, str]] = {
        "p2v_order": {0: points_axis},
        "p2v_offsets": {0: "num_voxels_s1_plus_1"},
        "p2v_index": {0: points_axis},
    }
    for prefix in conv_names(levels):
        for part in ConvPlan.PARTS:
            named = enumerate(ConvPlan.AXES[part])
            axes[ConvPlan.input_name(prefix, part)] = {i: sym.format(p=prefix) for i, sym in named if sym}
    return axes


@dataclass(frozen=True)
class GraphSpec:
    """How one graph is exported and checked.

    Attributes:
        name: graph name (file ``{name}.onnx``).
        inputs: input names in positional order.
        outputs: output names.
        axes: symbolic axes per input ``{name: {axis: symbol}}``.
        atol: max abs difference allowed between torch and onnxruntime per output.
        dummy: builds example inputs ``{name: np.ndarray}`` from a seed.
    """

    name: str
    inputs: list[str]
    outputs: list[str]
    axes: dict[str, dict[int, str]]
    atol: float = 1e-4
    opset: int = OPSET
    dummy: Callable[[int], dict[str, np.ndarray]] | None = field(default=None, compare=False)


def random_cloud(seed: int, n: int, extent: float = 6.0) -> np.ndarray:
    """A clustered random cloud ``[n, 3]`` (surfaces-like: points near a few planes)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-extent, extent, size=(n, 3))
    plane = rng.integers(0, 3, size=n)
    pts[np.arange(n), plane] = rng.normal(0, 0.05, size=n) + rng.choice([-2.0, 0.0, 2.0], size=n)
    return pts


# --- the four DiffSSC graphs ---------------------------------------------------------------

def cloud_with_semantics(seed: int, n: int, num_classes: int, extent: float = 8.0) -> np.ndarray:
    """``[n, 3 + C]`` float32: clustered xyz + random logits."""
    rng = np.random.default_rng(seed + 7)
    xyz = random_cloud(seed, n, extent)
    return np.concatenate([xyz, rng.normal(size=(n, num_classes))], axis=1).astype(np.float32)
