"""One export spec per graph (docs/design.md, habit 6): input/output names, symbolic axes, opset,
tolerance and a dummy-input builder."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from diffssc_runtime.sparse.plan import ConvPlan
from diffssc_runtime.logits import softmax
from diffssc_runtime.sparse.pyramid import conv_names

OPSET = 20

# Symbolic axis of each ConvPlan part; `{p}` is the conv prefix.
_PLAN_AXES = {
    "gather": "{p}_chunks",
    "chunks": "{p}_chunks",
    "pairs": "{p}_pairs",
    "blocks": None,  # static [B, K + 1]
    "spans": None,  # static length B + 1
    "unperm": "{p}_rows",
}


def pyramid_axes(levels: int, points_axis: str = "num_points") -> dict[str, dict[int, str]]:
    """Symbolic axes of every pyramid tensor: ``{name: {axis: symbol}}``."""
    axes: dict[str, dict[int, str]] = {
        "p2v_order": {0: points_axis},
        "p2v_offsets": {0: "num_voxels_s1_plus_1"},
        "p2v_index": {0: points_axis},
    }
    for prefix in conv_names(levels):
        for part in ConvPlan.PARTS:
            sym = _PLAN_AXES[part]
            axes[f"{prefix}_{part}"] = {0: sym.format(p=prefix)} if sym else {}
        axes[f"{prefix}_gather"][1] = f"{prefix}_chunk"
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

def _cloud_with_semantics(seed: int, n: int, num_classes: int, extent: float = 8.0) -> np.ndarray:
    """``[n, 3 + C]`` float32: clustered xyz + random logits."""
    rng = np.random.default_rng(seed + 7)
    xyz = random_cloud(seed, n, extent)
    return np.concatenate([xyz, rng.normal(size=(n, num_classes))], axis=1).astype(np.float32)


def _fusion_axes(levels: int) -> dict[str, dict[int, str]]:
    from diffssc_runtime.sparse.denoiser_inputs import fusion_strides

    axes: dict[str, dict[int, str]] = {}
    for s in fusion_strides(levels):
        axes[f"cond_idx_s{s}"] = {0: f"num_voxels_s{s}"}
        axes[f"batch_s{s}"] = {0: f"num_voxels_s{s}"}
    return axes


def segmenter_spec(config) -> GraphSpec:  # noqa: ANN001 - diffssc.config.Config
    """``scan [N, 4]`` + pyramid -> ``logits [N, C]``."""
    layout = config.layout("segmenter")
    axes = {"scan": {0: "num_points"}, **pyramid_axes(layout.levels)}

    def dummy(seed: int, n: int = 4000) -> dict[str, np.ndarray]:
        pts = random_cloud(seed, n)
        rem = np.random.default_rng(seed).uniform(0, 1, size=(n, 1))
        scan = np.concatenate([pts, rem], axis=1).astype(np.float32)
        return {"scan": scan, **layout.build(scan).tensors}

    return GraphSpec("segmenter", list(axes), ["logits"], axes, dummy=dummy)


def condition_spec(config) -> GraphSpec:  # noqa: ANN001
    """``cond_x [N_c, 3 + C]`` + condition pyramid -> ``cond_rows [S, M_c + 1, H]`` (every fusion
    stage's condition MLP over the encoder's rows and the NULL row: ``DiffusionModel.encode``)."""
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs

    layout = config.layout("condition")
    axes = {"cond_x": {0: "num_cond_points"}, **pyramid_axes(layout.levels, "num_cond_points")}

    def dummy(seed: int, n: int = 4000) -> dict[str, np.ndarray]:
        x = _cloud_with_semantics(seed, n, config.num_classes)
        cond = condition_inputs(x, layout)
        return {"cond_x": x, **cond.pyramid.tensors}

    return GraphSpec("condition", list(axes), ["cond_rows"], axes, dummy=dummy)


def denoiser_spec(config) -> GraphSpec:  # noqa: ANN001
    """``y_t [N, 3 + C]``, ``t [B]``, ``cond_rows [S, M_c + 1, H]`` + denoiser inputs -> ``eps``."""
    from diffssc.models.denoiser import stage_fusion_strides
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs

    den, layout = config.denoiser, config.layout("denoiser")
    levels = layout.levels
    axes = {
        "y_t": {0: "num_points"}, "t": {0: "num_scans"}, "cond_rows": {1: "num_cond_rows"},
        **pyramid_axes(levels), **_fusion_axes(levels), "cond_offset": {0: "num_points"},
    }

    def dummy(seed: int, n: int = 4000) -> dict[str, np.ndarray]:
        # two scans in one batch, so the per-scan timestep axis is dynamic too
        y = _cloud_with_semantics(seed, n, config.num_classes)
        batch = (np.arange(n) >= n // 2).astype(np.int64)
        cond = condition_inputs(y, config.layout("condition", parts=1), batch=batch)
        rng = np.random.default_rng(seed)
        stages = len(stage_fusion_strides(levels))
        rows = rng.normal(size=(stages, cond.num_rows + 1, den.fusion_hidden)).astype(np.float32)
        t = rng.integers(0, config.diffusion.schedule.num_timesteps, size=2).astype(np.int64)
        return {"y_t": y, "t": t, "cond_rows": rows, **denoiser_inputs(y, cond, layout, batch=batch)}

    return GraphSpec("denoiser", list(axes), ["eps"], axes, dummy=dummy)


def refiner_spec(config) -> GraphSpec:  # noqa: ANN001
    """``x [N, 3 + C]`` (xyz, class probabilities) + pyramid -> ``offsets [N, k, 3]``."""
    layout = config.layout("refiner")
    axes = {"x": {0: "num_points"}, **pyramid_axes(layout.levels)}

    def dummy(seed: int, n: int = 4000) -> dict[str, np.ndarray]:
        x = _cloud_with_semantics(seed, n, config.num_classes)
        x[:, 3:] = softmax(x[:, 3:])  # [N, C]
        return {"x": x, **layout.build(x).tensors}

    return GraphSpec("refiner", list(axes), ["offsets"], axes, dummy=dummy)
