"""Reduced-precision variants of an exported model: ``diffssc export --precision int8 fp16``.

The variants are rewritten from the fp32 ONNX files and written beside them
(``denoiser.int8.onnx``, ...); ``manifest.json`` lists them under ``variants`` with their
sha256 in ``files``, and each variant embeds the same manifest as the fp32 graph it came from.

* **int8** (dynamic quantization of the sparse convs): weights in 7 bits (``WEIGHT_QMAX``),
  symmetric, one scale per output channel shared by the kernel offsets; activations quantized
  per call and per row (``activation``),
  so nothing is calibrated and the noise level of a sampler step cannot fall outside a
  calibrated range. onnxruntime's ``quantize_dynamic`` only reaches a MatMul whose weight is an
  initializer, and its activations get one scale per tensor; a sparse conv's batched MatMul takes
  its weights through ``Gather(weight, chunks)`` (one offset per chunk), so the rewrite is done here:
  ``MatMul(Gather(x, gather), Gather(W, chunks))`` ->
  ``MatMulInteger(Gather(q(x), gather), Gather(W_int8, chunks), 128)`` x ``Gather(row_scale(x), gather)``
  x ``Gather(W_scale, chunks)`` (the activation is quantized once, before its rows are gathered:
  the gather then moves bytes, not floats).
  Linear layers stay float32 (``LOWERED_LINEARS``), as do the gathers, LayerNorm, reductions
  and prefix sums.
* **fp16** (mixed precision, as autocast does it): the same products, conv and linear, run in
  float16 with float16 weights (``Cast`` of the activation once, before the gather; the product
  cast back to float32); LayerNorm, reductions, the float64 prefix sums of the voxel means and
  the sampler's arithmetic stay in float32. (``onnxconverter_common.float16`` was tried first:
  its whole-graph conversion leaves mixed float16/float32 inputs on LayerNorm, Gemm and
  ConstantOfShape nodes of these torch.export graphs, which onnxruntime refuses to load.)
  onnxruntime's CPU provider runs float16 MatMuls slower than float32 (docs/benchmarks.md): the
  variant is for GPU providers.

Tolerances against torch per precision are in ``diffssc_export.verify`` (``VARIANT_BARS``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from diffssc_runtime.errors import InputError, ModelError
from diffssc_runtime.io.files import atomic_write_bytes
from diffssc_runtime.model.manifest import (
    GRAPHS,
    VARIANT_PRECISIONS,
    check_recorded_sha256,
    file_sha256,
    read_manifest,
    variant_file,
)
from diffssc_runtime.sparse.plan import ConvPlan

from .model_folder import ModelFolderWriter

#: precisions whose variant also lowers the Linear layers (Gemm). int8 keeps them in float32:
#: quantized alone, the denoiser's input-to-output skip changed its output by 4.4 % RMS and the
#: head by 1.9 % (shipped model, real scan), the convs all together by 0.14 %; Gemm is 8 % of a
#: paper-scale step (docs/benchmarks.md), the convs most of the rest.
LOWERED_LINEARS = ("fp16",)


def _initializers(graph: onnx.GraphProto) -> dict[str, onnx.TensorProto]:
    return {t.name: t for t in graph.initializer}


#: Largest |int8 weight|: 7 bits. onnxruntime's uint8 x int8 kernel on x86 CPUs without VNNI
#: (AVX2, e.g. AMD Zen 2/3) adds two uint8 x int8 products in int16 with saturation
#: (``vpmaddubsw``); with the activation's zero point 128 the uint8 values reach 255, so full
#: int8 weights (+-127) overflowed it: the segmenter's int8 graph was off by 18 % RMS on such a
#: CPU, against 0.7-1 % with 7-bit weights (2 x 255 x 63 = 32130 fits int16). onnxruntime's own
#: quantizer calls this ``reduce_range``.
WEIGHT_QMAX = 63


def _int8_weight(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric 7-bit conv weights ``[K, C_in, C_out]`` as int8 and one float32 scale per output
    channel ``[C_out]`` (max |w| / ``WEIGHT_QMAX`` over offsets and inputs). One scale for all
    offsets lets it leave the pair sum: it multiplies the ``[N_out, C_out]`` conv output, not
    every pair."""
    scale = np.abs(w).max(axis=(0, 1)).astype(np.float32) / np.float32(WEIGHT_QMAX)  # [C_out]
    scale = np.where(scale > 0, scale, np.float32(1.0)).astype(np.float32)
    return np.clip(np.rint(w / scale), -WEIGHT_QMAX, WEIGHT_QMAX).astype(np.int8), scale


class _Rewriter:
    """Builds the reduced-precision nodes of one graph (``nodes`` replaces ``graph.node``)."""

    def __init__(self, graph: onnx.GraphProto, precision: str) -> None:
        self.precision = precision
        self.inits = _initializers(graph)
        self.producer = {o: n for n in graph.node for o in n.output}
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for n in graph.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.new_inits: dict[str, onnx.TensorProto] = {}
        self.lowered: dict[str, tuple[str, ...]] = {}  # activation -> its int8 (q, row scale) or fp16 name
        #: int8: output of a conv's last Gather -> the channel scales that multiply it
        self.rescale: dict[str, str] = {}

    def constant(self, name: str, value: np.ndarray) -> str:
        if name not in self.new_inits:
            self.new_inits[name] = numpy_helper.from_array(np.asarray(value), name)
        return name

    def activation(self, x: str, out: list[onnx.NodeProto]) -> tuple[str, ...]:
        """``x`` in the variant's type, converted once however many products read it: fp16
        ``(x16,)``; int8 ``(q, row_scale)``, ``q = round(x / row_scale) + 128`` as uint8 with
        ``row_scale = max |x_row| / 127`` ``[N]`` (symmetric, one scale per row: one scale per
        tensor lost 4-8 % of these nets' outputs; zero point 128 keeps onnxruntime's fast
        uint8 x int8 kernel, int8 x int8 ran 13x slower)."""
        if x in self.lowered:
            return self.lowered[x]
        if self.precision == "fp16":
            names: tuple[str, ...] = (f"{x}__fp16",)
            out.append(helper.make_node("Cast", [x], list(names), to=TensorProto.FLOAT16))
        else:
            names = (f"{x}__q", f"{x}__rscale")
            c = self.constant
            out += [helper.make_node("Abs", [x], [f"{x}__abs"]),
                    helper.make_node("ReduceMax", [f"{x}__abs", c("__last_axis", np.array([-1], np.int64))],
                                     [f"{x}__amax"], keepdims=1),  # [N, 1]
                    helper.make_node("Mul", [f"{x}__amax", c("__inv127", np.float32(1.0 / 127.0))], [f"{x}__rs0"]),
                    helper.make_node("Max", [f"{x}__rs0", c("__tiny", np.float32(1e-30))], [f"{x}__rs"]),
                    helper.make_node("Div", [x, f"{x}__rs"], [f"{x}__unit"]),
                    helper.make_node("QuantizeLinear", [f"{x}__unit", c("__one", np.float32(1.0)),
                                                        c("__zero128", np.uint8(128))], [names[0]]),  # round, saturate
                    helper.make_node("Reshape", [f"{x}__rs", c("__flat", np.array([-1], np.int64))], [names[1]])]
        self.lowered[x] = names
        return names

    def _output_gather(self, mm: onnx.NodeProto, plan: str) -> onnx.NodeProto:
        """The conv's last node, ``Gather(blocks, unperm)`` with its plan's ``unperm`` input, found
        downstream of its MatMul."""
        unperm = ConvPlan.input_name(plan, "unperm")
        todo, seen = list(mm.output), set(mm.output)
        while todo:
            for n in self.consumers.get(todo.pop(), []):
                if n.op_type == "Gather" and n.input[1] == unperm:
                    return n
                todo += [o for o in n.output if o not in seen]
                seen.update(n.output)
        raise ModelError(f"int8 variant: no Gather({unperm}) after {mm.name}; was the graph exported by diffssc?")

    def _plan_conv(self, name: str) -> str | None:
        """The conv whose plan input ``gather`` ``name`` is (one part) or slices (a part of a
        plan in parts), else None."""
        node = self.producer.get(name)
        if node is not None and node.op_type == "Slice":
            name = node.input[0]
        return ConvPlan.conv_of(name, "gather")

    def conv(self, mm: onnx.NodeProto, out: list[onnx.NodeProto]) -> bool:
        """Rewrite a sparse conv's ``MatMul(Gather(x, gather), Gather(W, chunks))`` (per part of
        its plan); the activation is converted before its rows are gathered (the gather then
        moves int8 / fp16 rows)."""
        a, b = self.producer.get(mm.input[0]), self.producer.get(mm.input[1])
        if a is None or b is None or a.op_type != "Gather" or b.op_type != "Gather" or b.input[0] not in self.inits:
            return False
        w = numpy_helper.to_array(self.inits[b.input[0]])  # [K, C_in, C_out]
        conv = self._plan_conv(a.input[1])
        if w.ndim != 3 or conv is None:
            return False
        x, p, gather, chunks = self.activation(a.input[0], out), mm.name or mm.output[0], a.input[1], b.input[1]
        out.append(helper.make_node("Gather", [x[0], gather], [f"{p}__x"], axis=0))  # [S/ch, ch, C_in]
        if self.precision == "fp16":
            wh = self.constant(f"{b.input[0]}__fp16", w.astype(np.float16))
            out += [helper.make_node("Gather", [wh, chunks], [f"{p}__w"], axis=0),  # [S/ch, C_in, C_out]
                    helper.make_node("MatMul", [f"{p}__x", f"{p}__w"], [f"{p}__y"]),
                    helper.make_node("Cast", [f"{p}__y"], [mm.output[0]], to=TensorProto.FLOAT)]
            return True
        wq, scale = _int8_weight(w)
        flat = self.constant("__flat", np.array([-1], np.int64))
        out += [helper.make_node("Gather", [self.constant(f"{b.input[0]}__int8", wq), chunks], [f"{p}__w"], axis=0),
                helper.make_node("MatMulInteger", [f"{p}__x", f"{p}__w", "__zero128"], [f"{p}__acc"]),  # int32
                helper.make_node("Reshape", [f"{p}__acc", self.constant(f"__rows_{w.shape[2]}",
                                                                        np.array([-1, w.shape[2]], np.int64))],
                                 [f"{p}__acc2"]),  # [S, C_out]
                helper.make_node("Reshape", [gather, flat], [f"{p}__slots"]),
                helper.make_node("Gather", [x[1], f"{p}__slots"], [f"{p}__xs"], axis=0),  # [S] row scale per pair
                helper.make_node("DequantizeLinear", [f"{p}__acc2", f"{p}__xs"], [mm.output[0]], axis=0)]
        last = self._output_gather(mm, conv)
        self.rescale[last.output[0]] = self.constant(f"{b.input[0]}__scale", scale)
        return True

    def rescaled(self, node: onnx.NodeProto, out: list[onnx.NodeProto]) -> bool:
        """int8: a conv's output Gather, followed by the multiply with its weights' channel scales."""
        scale = self.rescale.get(node.output[0]) if node.output else None
        if scale is None:
            return False
        y = node.output[0]
        renamed = onnx.NodeProto()
        renamed.CopyFrom(node)
        renamed.output[0] = f"{y}__unscaled"
        out += [renamed, helper.make_node("Mul", [f"{y}__unscaled", scale], [y])]  # [N_out, C_out]
        return True

    def linear(self, gemm: onnx.NodeProto, out: list[onnx.NodeProto]) -> bool:
        """fp16: ``Gemm(A, W, b)`` with ``transB=1`` (torch's Linear) and initializer weights."""
        attrs = {a.name: helper.get_attribute_value(a) for a in gemm.attribute}
        if attrs.get("transA", 0) or not attrs.get("transB", 0) or attrs.get("alpha", 1.0) != 1.0 \
                or attrs.get("beta", 1.0) != 1.0 or gemm.input[1] not in self.inits:
            return False
        w = numpy_helper.to_array(self.inits[gemm.input[1]]).T  # [C_in, C_out]
        bias = gemm.input[2] if len(gemm.input) > 2 and gemm.input[2] else None
        x, p = self.activation(gemm.input[0], out), gemm.name or gemm.output[0]
        y = f"{p}__y" if bias else gemm.output[0]
        wh = self.constant(f"{gemm.input[1]}__fp16", np.ascontiguousarray(w).astype(np.float16))
        out += [helper.make_node("MatMul", [x[0], wh], [f"{p}__yh"]),
                helper.make_node("Cast", [f"{p}__yh"], [y], to=TensorProto.FLOAT)]
        if bias:
            out.append(helper.make_node("Add", [y, bias], [gemm.output[0]]))  # the bias stays float32
        return True


def _prune(graph: onnx.GraphProto) -> None:
    """Drop nodes whose outputs nothing reads and initializers no node reads (in place)."""
    needed = {o.name for o in graph.output}
    kept = []
    for node in reversed(list(graph.node)):
        if any(o in needed for o in node.output):
            kept.append(node)
            needed.update(i for i in node.input if i)  # (the exported graphs have no subgraphs)
    del graph.node[:]
    graph.node.extend(reversed(kept))
    inits = [t for t in graph.initializer if t.name in needed]
    del graph.initializer[:]
    graph.initializer.extend(inits)


def variant_model(model: onnx.ModelProto, precision: str) -> tuple[onnx.ModelProto, dict[str, int]]:
    """The ``precision`` variant of a graph (module docstring) and how many convs / linears it rewrote."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    rw = _Rewriter(model.graph, precision)
    nodes: list[onnx.NodeProto] = []
    counts = {"convs": 0, "linears": 0}
    for node in model.graph.node:
        if node.op_type == "MatMul" and rw.conv(node, nodes):
            counts["convs"] += 1
        elif node.op_type == "Gemm" and precision in LOWERED_LINEARS and rw.linear(node, nodes):
            counts["linears"] += 1
        elif rw.rescaled(node, nodes):
            pass
        else:
            nodes.append(node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    model.graph.initializer.extend(rw.new_inits.values())
    _prune(model.graph)
    onnx.checker.check_model(model)
    return model, counts


def write_variants(model_dir: str | Path, precisions: list[str], flag: str = "--model") -> dict:
    """Write the ``precisions`` variants of every graph of ``model_dir`` beside its fp32 files and
    record them in ``manifest.json`` (each file via a temporary file and a rename, the manifest
    last), holding the folder's lock (``model_folder.ModelFolderWriter.existing``: one writer at
    a time; ``flag`` names the folder in refusals). Returns the new manifest."""
    model_dir = Path(model_dir)
    unknown = [p for p in precisions if p not in VARIANT_PRECISIONS]
    if unknown:
        raise ModelError(f"--precision {unknown}: variants are {', '.join(VARIANT_PRECISIONS)} (fp32 is the export itself)")
    with ModelFolderWriter.existing(model_dir, flag):
        return _write_variants(model_dir, precisions, flag)


def _student_refusal(model_dir: Path, manifest: dict, precisions: list[str], flag: str) -> InputError:
    base = os.path.normpath(model_dir / str(manifest["base"]))
    return InputError(f"{flag} {model_dir}: a distilled student takes no precision variants (it runs its teacher's "
                      f"segmenter and refiner from {base}); export the variants of the base model instead: "
                      f"diffssc export --model {base} --precision {' '.join(precisions)}")


def _write_variants(model_dir: Path, precisions: list[str], flag: str) -> dict:
    """``write_variants`` in the folder it holds."""
    from diffssc_runtime.lidiff.manifest import is_lidiff_model, read_lidiff_manifest

    lidiff = is_lidiff_model(model_dir)  # an imported LiDiff-family folder: its own graph list
    manifest = read_lidiff_manifest(model_dir) if lidiff else read_manifest(model_dir)
    if manifest.get("base") is not None:
        raise _student_refusal(model_dir, manifest, precisions, flag)
    graphs = tuple(manifest["graphs"]) if lidiff else GRAPHS
    variants = dict(manifest.get("variants", {}))
    files = dict(manifest["files"])
    for precision in precisions:
        entry = {}
        for g in graphs:
            src = model_dir / manifest["graphs"][g]["file"]
            check_recorded_sha256(src, manifest)
            name = variant_file(src.name, precision)
            converted, _ = variant_model(onnx.load(str(src)), precision)
            atomic_write_bytes(model_dir / name, converted.SerializeToString())
            files[name] = file_sha256(model_dir / name)
            entry[g] = name
        variants[precision] = entry
    manifest = {**manifest, "variants": variants, "files": files}
    atomic_write_bytes(model_dir / "manifest.json", (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return manifest
