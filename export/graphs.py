"""The graph registry: every exported graph once, with the trained net it is cut from, the torch
module it runs, its export spec (built here on the helpers of ``specs.py``) and its output width.
Export, the manifest, ``diffssc verify`` and the benchmarks iterate over ``GRAPH_DEFS``. The
runtime's manifest schema names the graphs and the config sections of each one's pyramid layout
(``diffssc_runtime.model.manifest.GRAPH_SECTIONS``, read by ``diffssc.config.Config.layout``);
a test holds the two lists equal.

Adding a graph: its ``GraphDef`` and spec builder here, its entry in ``GRAPH_SECTIONS``, and the
stage of the pipeline that runs it (docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from torch import nn

from diffssc_runtime.logits import softmax

from .specs import GraphSpec, cloud_with_semantics, pyramid_axes, random_cloud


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
        x = cloud_with_semantics(seed, n, config.num_classes)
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
        y = cloud_with_semantics(seed, n, config.num_classes)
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
        x = cloud_with_semantics(seed, n, config.num_classes)
        x[:, 3:] = softmax(x[:, 3:])  # [N, C]
        return {"x": x, **layout.build(x).tensors}

    return GraphSpec("refiner", list(axes), ["offsets"], axes, dummy=dummy)


def _condition_graph(diffusion: nn.Module) -> nn.Module:
    from diffssc.models.denoiser import ConditionGraph

    return ConditionGraph(diffusion)


@dataclass(frozen=True)
class GraphDef:
    """One exported graph.

    Attributes:
        name: graph name (file ``{name}.onnx``, manifest ``graphs.{name}``).
        net: the trained net (``diffssc.config.NETS``) whose checkpoint holds its weights.
        leading: positional inputs of the module before the pyramid tensors (a dict argument).
        module: the torch module of the graph, from the trained net.
        spec: the export spec from the net's config.
        output_channels: the width of its output from the net's config.
    """

    name: str
    net: str
    leading: int
    module: Callable[[nn.Module], nn.Module]
    spec: Callable[[Any], GraphSpec]
    output_channels: Callable[[Any], int]


GRAPH_DEFS: tuple[GraphDef, ...] = (
    GraphDef("segmenter", "segmenter", 1, lambda net: net, segmenter_spec, lambda cfg: cfg.num_classes),
    GraphDef("condition", "diffusion", 1, _condition_graph, condition_spec, lambda cfg: cfg.denoiser.fusion_hidden),
    GraphDef("denoiser", "diffusion", 3, lambda net: net.denoiser, denoiser_spec, lambda cfg: 3 + cfg.num_classes),
    GraphDef("refiner", "refiner", 1, lambda net: net, refiner_spec, lambda cfg: 3),
)


@dataclass(frozen=True)
class BuiltGraph:
    """A registry entry applied to trained nets: what export and verify run."""

    definition: GraphDef
    module: nn.Module
    config: Any  # diffssc.config.Config of its net
    spec: GraphSpec

    @property
    def leading(self) -> int:
        return self.definition.leading


def build_graphs(trained: dict[str, tuple[nn.Module, Any]]) -> dict[str, BuiltGraph]:
    """``{graph: BuiltGraph}`` of every registry entry, from ``{net: (module in eval mode, config)}``."""
    out = {}
    for d in GRAPH_DEFS:
        net, config = trained[d.net]
        out[d.name] = BuiltGraph(d, d.module(net), config, d.spec(config))
    return out


def manifest_graph(graph: BuiltGraph, num_classes: int) -> dict[str, Any]:
    """The manifest record ``graphs.{name}`` of one graph (``diffssc_runtime.model.manifest``)."""
    spec = graph.spec
    return {
        "file": f"{spec.name}.onnx", "inputs": spec.inputs, "outputs": spec.outputs,
        **graph.config.layout(spec.name).manifest_entry(),
        "num_classes": num_classes, "output_channels": graph.definition.output_channels(graph.config),
        "atol": spec.atol, "opset": spec.opset,
    }
