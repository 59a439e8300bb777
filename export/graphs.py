"""The graph registry: every exported graph once, with the trained net it is cut from, the torch
module it runs, its export spec (``specs.py``) and its output width. Export, the manifest,
``diffssc verify`` and the benchmarks iterate over ``GRAPH_DEFS``; a graph's pyramid layout (voxel
size, levels, conv plan parts) comes from its config sections (``diffssc.config.GRAPH_SECTIONS``,
``Config.layout``), and the runtime opens the graphs its manifest schema names
(``diffssc_runtime.model.manifest.GRAPHS``; a test holds the three lists equal).

Adding a graph: one ``GraphDef`` here, its spec builder in ``specs.py``, its sections in
``GRAPH_SECTIONS``, its name in the runtime's ``GRAPHS`` and the stage of the pipeline that runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from torch import nn

from .specs import GraphSpec, condition_spec, denoiser_spec, refiner_spec, segmenter_spec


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
