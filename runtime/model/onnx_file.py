"""What an ONNX file's weights are, read from its bytes (the runtime does not import ``onnx``).

An ONNX file is a protobuf ``ModelProto``; its ``graph`` (field 7) lists the initializers (field
5), each a ``TensorProto`` whose ``data_type`` (field 2) is an ``onnx.TensorProto.DataType``. The
variants ``diffssc export --precision`` writes (``diffssc_export.precision``) are told apart by
their weights: the int8 variant holds int8 conv weights, the fp16 variant float16 ones, an fp32
export neither. Walking the wire format for those fields only takes about 2 ms per graph.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

#: ``TensorProto.DataType`` values of the reduced-precision weights
INT8, FLOAT16 = 3, 10
#: ``--precision`` names by the weight type that marks them, the first one found wins
PRECISION_OF_TYPE = {INT8: "int8", FLOAT16: "fp16"}

_MODEL_GRAPH, _GRAPH_INITIALIZER, _TENSOR_DATA_TYPE = 7, 5, 2


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    """The varint at ``buf[i]`` and the offset after it."""
    value = shift = 0
    while True:
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i
        shift += 7


def _fields(buf: memoryview, start: int, stop: int) -> Iterator[tuple[int, int | tuple[int, int]]]:
    """``(field number, value)`` of the protobuf message in ``buf[start:stop]``: a varint's value, a
    length-delimited field's ``(start, stop)``; fixed-width fields are skipped."""
    i = start
    while i < stop:
        key, i = _varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
            yield field, value
        elif wire == 2:
            size, i = _varint(buf, i)
            if i + size > stop:
                raise ValueError("a field runs past its message")
            yield field, (i, i + size)
            i += size
        elif wire in (1, 5):
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"wire type {wire}")
    if i != stop:
        raise ValueError("truncated message")


def _sub(value: int | tuple[int, int]) -> tuple[int, int]:
    if not isinstance(value, tuple):
        raise ValueError("a message field holds a number")
    return value


def initializer_types(data: bytes) -> set[int]:
    """The ``data_type`` of every initializer of the ONNX model ``data``; ``ValueError`` (or
    ``IndexError``) when the bytes are no protobuf message."""
    buf = memoryview(data)
    types: set[int] = set()
    for field, graph in _fields(buf, 0, len(buf)):
        if field != _MODEL_GRAPH:
            continue
        for gfield, tensor in _fields(buf, *_sub(graph)):
            if gfield == _GRAPH_INITIALIZER:
                types.update(v for f, v in _fields(buf, *_sub(tensor)) if f == _TENSOR_DATA_TYPE and isinstance(v, int))
    return types


def graph_precision(path: str | Path) -> str:
    """The ``--precision`` of an exported graph file by its weights: ``int8`` (int8 initializers),
    ``fp16`` (float16 initializers) or ``fp32`` (neither)."""
    types = initializer_types(Path(path).read_bytes())
    return next((p for t, p in PRECISION_OF_TYPE.items() if t in types), "fp32")
