"""torch -> ONNX export of one graph per ``GraphSpec``: a single self-contained file
(external_data=False), dynamic axes, ``onnx.checker`` full check."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffssc_runtime.io_utils import atomic_path

from .onnx_ops import translation_table
from .specs import GraphSpec


class FlatInputs(nn.Module):
    """Adapter: positional tensors named by ``spec.inputs`` -> ``module(first, {rest})``.

    Graph modules take ``(features, maps)``; ONNX wants a flat, named signature.
    """

    def __init__(self, module: nn.Module, names: list[str]) -> None:
        super().__init__()
        self.module, self.names = module, list(names)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        first, rest = tensors[0], dict(zip(self.names[1:], tensors[1:]))
        return self.module(first, rest)


def export_onnx(
    module: nn.Module, spec: GraphSpec, example: dict[str, np.ndarray], path: str | Path,
    metadata: dict[str, str] | None = None, flat: bool = True,
) -> Path:
    """Export ``module`` to ``path`` (atomically) and run ``onnx.checker`` (full check).

    Args:
        module: torch module; with ``flat`` it is called as ``module(x, {name: tensor})``,
            otherwise with the inputs positionally in ``spec.inputs`` order.
        spec: names, symbolic axes and opset.
        example: example inputs by name (numpy).
        path: target ``.onnx`` file.
        metadata: string key/values stored in the model's ``metadata_props``.
    """
    import onnx

    path = Path(path)
    module = module.eval()
    wrapped = FlatInputs(module, spec.inputs) if flat else module
    args = tuple(torch.from_numpy(np.ascontiguousarray(example[n])) for n in spec.inputs)
    dynamic = tuple({ax: torch.export.Dim.AUTO for ax in spec.axes.get(n, {})} or None for n in spec.inputs)
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger("torch").setLevel(logging.ERROR)
        program = torch.onnx.export(
            wrapped, args, dynamo=True, external_data=False, opset_version=spec.opset,
            input_names=spec.inputs, output_names=spec.outputs, dynamic_shapes=(dynamic,) if flat else dynamic,
            optimize=False, verbose=False, custom_translation_table=translation_table(),
        )
    model = program.model_proto
    for i, name in enumerate(spec.inputs):  # readable symbolic axis names
        dims = model.graph.input[i].type.tensor_type.shape.dim
        for ax, sym in spec.axes.get(name, {}).items():
            if dims[ax].HasField("dim_param") or not dims[ax].HasField("dim_value"):
                dims[ax].dim_param = sym
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    with atomic_path(path) as tmp:
        onnx.save_model(model, str(tmp), save_as_external_data=False)
        onnx.checker.check_model(str(tmp), full_check=True)
    return path
