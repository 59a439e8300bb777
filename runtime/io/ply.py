"""PLY point clouds: written binary little-endian (``x y z`` float, optional ``red green blue`` uchar
and a ``label``); read binary little- or big-endian or ascii, any vertex property order and type."""

from __future__ import annotations

import io

import numpy as np

from ..errors import InputError
from .files import PathLike, atomic_write_bytes, check_finite, read_bytes

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
    "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8",
}


def write_ply(path: PathLike, points: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None, label_type: str = "ushort") -> None:
    """Write a binary little-endian PLY (atomic).

    Args:
        points: [N, 3] -> x, y, z float.
        colors: [N, 3] uint8 -> red, green, blue uchar (optional).
        labels: [N] -> label `label_type` ("ushort" or "uint") (optional).
    """
    pts = np.asarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{path}: PLY points must be [N, 3], got {pts.shape}")
    check_finite(pts, path)
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labels is not None:
        if label_type not in ("ushort", "uint"):
            raise InputError(f"PLY label_type must be 'ushort' or 'uint', got {label_type!r}")
        fields.append(("label", _PLY_TYPES[label_type]))
    rec = np.zeros(len(pts), dtype=fields)  # [N] structured
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8)  # [N, 3]
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if labels is not None:
        rec["label"] = np.asarray(labels)
    names = {"<f4": "float", "u1": "uchar", "<u2": "ushort", "<u4": "uint"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}"]
    header += [f"property {names[t]} {n}" for n, t in fields]
    header.append("end_header")
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode() + rec.tobytes())


def _vertex_layout(path: PathLike, header: list[str]) -> tuple[int, list[tuple[str, str]], bool]:
    """The vertex element of a PLY header: its count, its ``(name, dtype)`` properties and
    whether other elements follow it (their data lies after the vertices). Strict: the vertex
    element comes first, once, with a non-negative integer count."""
    elements: list[str] = []
    n_vertex, fields = 0, []
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            if len(parts) != 3 or not parts[2].isdigit() or not parts[2].isascii():
                raise InputError(f"{path}: PLY header line {line!r}: an element needs a name and a count, a "
                                 "non-negative integer (e.g. 'element vertex 1200'); write the header with the "
                                 "number of points")
            first = not elements
            if (parts[1] == "vertex") != first:
                raise InputError(f"{path}: PLY header line {line!r}: the vertex element must come first, once; "
                                 "write the points as the file's first element")
            elements.append(parts[1])
            if parts[1] == "vertex":
                n_vertex = int(parts[2])
        elif parts[:1] == ["property"] and elements == ["vertex"]:
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise InputError(f"{path}: unsupported vertex property {line!r}; expected 'property TYPE NAME' "
                                 "with a scalar TYPE (float, double, uchar, ushort, int, ...)")
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    if not elements:
        raise InputError(f"{path}: PLY header has no 'element vertex N' line; write the points as a vertex element")
    return n_vertex, fields, len(elements) > 1


#: The PLY formats: name -> numpy byte order (None: ascii).
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": None}


def _format(path: PathLike, header: list[str]) -> str:
    lines = [ln.split() for ln in header if ln.startswith("format")]
    if len(lines) != 1 or len(lines[0]) != 3 or lines[0][1] not in _FORMATS:
        raise InputError(f"{path}: PLY needs one 'format F 1.0' line with F one of {', '.join(_FORMATS)}; got "
                         f"{[' '.join(ln) for ln in lines]}")
    return lines[0][1]


def _ascii_vertices(path: PathLike, body: bytes, n_vertex: int, dtype: np.dtype, more: bool) -> np.ndarray:
    lines = body.decode("ascii", errors="replace").splitlines()
    rows = [ln for ln in lines if ln.strip()]
    if len(rows) < n_vertex or (len(rows) > n_vertex and not more):
        raise InputError(f"{path}: {len(rows)} data lines for the {n_vertex} vertices the header declares; write the "
                         "header with the number of points")
    rec = np.zeros(n_vertex, dtype)
    if n_vertex == 0:
        return rec
    try:
        values = np.loadtxt(io.StringIO("\n".join(rows[:n_vertex])), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: the ascii vertices are not {len(dtype.names)} numbers per line: {exc}") from None
    if values.shape[1] != len(dtype.names):
        raise InputError(f"{path}: the ascii vertices hold {values.shape[1]} numbers per line, the header declares "
                         f"{len(dtype.names)} properties")
    for i, name in enumerate(dtype.names):
        rec[name] = values[:, i]
    return rec


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """Read a PLY's vertex element (binary little- or big-endian, or ascii; any property order
    and scalar type) -> {property name: [N] array}.

    Also adds "points" [N, 3] float32 (and "colors" [N, 3] uint8 when red/green/blue exist).
    The header is read strictly (:func:`_vertex_layout`) and the data must match its count: no
    fewer bytes, and no more unless other elements follow the vertices.
    """
    data = read_bytes(path, "PLY")
    end = data.find(b"end_header")
    stop = data.find(b"\n", end) if end >= 0 else -1
    if not data.startswith(b"ply") or end < 0 or stop < 0:
        raise InputError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body = data[stop + 1:]
    order = _FORMATS[_format(path, header)]
    n_vertex, fields, more = _vertex_layout(path, header)
    if not {"x", "y", "z"} <= {name for name, _ in fields}:
        raise InputError(f"{path}: PLY vertices need x, y, z properties")
    try:
        dtype = np.dtype([(n, np.dtype(t).newbyteorder(order or "<")) for n, t in fields])
    except (TypeError, ValueError) as exc:  # a property name given twice
        raise InputError(f"{path}: PLY vertex properties {[n for n, _ in fields]} are not distinct ({exc})") from None
    if order is None:
        rec = _ascii_vertices(path, body, n_vertex, dtype, more)
    else:
        need = n_vertex * dtype.itemsize
        if len(body) < need:
            raise InputError(f"{path}: truncated: {n_vertex} vertices need {need} bytes, found {len(body)}")
        if len(body) > need and not more:
            raise InputError(f"{path}: {len(body) - need} bytes after the {n_vertex} vertices the header declares "
                             f"({need} bytes): the 'element vertex' count is wrong or the file holds data the header "
                             "does not describe; write the header with the number of points")
        rec = np.frombuffer(body, dtype=dtype, count=n_vertex)
    out = {name: rec[name].copy() for name, _ in fields}
    out["points"] = np.stack([out["x"], out["y"], out["z"]], axis=1).astype(np.float32)  # [N, 3]
    if {"red", "green", "blue"} <= out.keys():
        out["colors"] = np.stack([out["red"], out["green"], out["blue"]], axis=1).astype(np.uint8)
    return out
