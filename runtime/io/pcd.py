"""PCL's ``.pcd`` point clouds (format 0.7): ``ascii``, ``binary`` and ``binary_compressed``.

Header lines ``VERSION``, ``FIELDS``, ``SIZE``, ``TYPE`` (I, U, F), ``COUNT``, ``WIDTH``,
``HEIGHT``, ``VIEWPOINT``, ``POINTS``, then ``DATA``. ``binary`` data is the points one after
another (little-endian, packed); ``binary_compressed`` is two uint32 (compressed and raw sizes)
and LZF data of the fields one after another (all x, then all y, ...). Every header value is
checked against the others and against the data before a point is read: a header that lies
(``POINTS`` against ``WIDTH x HEIGHT``, a ``SIZE`` its ``TYPE`` cannot have, a short file) is
refused naming the file and the line. The parser is our own: it needs no extra package (the C LZF
decoder of ``python-lzf`` is used when installed) and it checks more than PCL does.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import lzf
from .cloud import Scan, scan_from_records
from .files import PathLike, atomic_write_bytes, read_bytes

#: (TYPE, SIZE) -> numpy type name
_TYPES = {("I", 1): "int8", ("I", 2): "int16", ("I", 4): "int32", ("I", 8): "int64",
          ("U", 1): "uint8", ("U", 2): "uint16", ("U", 4): "uint32", ("U", 8): "uint64",
          ("F", 4): "float32", ("F", 8): "float64"}
_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_MAX_HEADER = 64 * 1024


def _header(data: bytes, path: PathLike) -> tuple[dict[str, list[str]], int]:
    """The header's ``KEY -> values`` and the byte offset of the data."""
    head: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in head:
        end = data.find(b"\n", pos)
        if end < 0 or end > _MAX_HEADER:
            raise InputError(f"{path}: no DATA line in the first {_MAX_HEADER // 1024} KiB; not a PCD file, or its "
                             "header is cut")
        line = data[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _KEYS:
            raise InputError(f"{path}: unknown PCD header line {line[:60]!r} (keys: {', '.join(_KEYS)})")
        if key in head:
            raise InputError(f"{path}: the PCD header has two {key} lines")
        head[key] = values
    return head, pos


def _ints(head: dict[str, list[str]], key: str, path: PathLike, n: int | None = None) -> list[int]:
    values = head.get(key)
    if values is None:
        raise InputError(f"{path}: the PCD header has no {key} line")
    try:
        out = [int(v) for v in values]
    except ValueError:
        raise InputError(f"{path}: PCD {key} {' '.join(values)!r} is not a list of integers") from None
    if any(v < 0 for v in out) or (n is not None and len(out) != n):
        raise InputError(f"{path}: PCD {key} {' '.join(values)} must be {n or 'some'} non-negative integer(s)")
    return out


def _layout(head: dict[str, list[str]], path: PathLike) -> tuple[np.dtype, int]:
    """The packed dtype of one point and the point count, every header value checked."""
    fields = head.get("FIELDS")
    if not fields:
        raise InputError(f"{path}: the PCD header has no FIELDS")
    k = len(fields)
    sizes = _ints(head, "SIZE", path)
    types = head.get("TYPE") or []
    counts = _ints(head, "COUNT", path) if "COUNT" in head else [1] * k
    for key, values in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(values) != k:
            raise InputError(f"{path}: PCD {key} has {len(values)} entries for {k} FIELDS ({' '.join(fields)})")
    if len(set(fields)) != k:
        raise InputError(f"{path}: PCD FIELDS {' '.join(fields)} names a field twice")
    formats = []
    for name, size, typ, count in zip(fields, sizes, types, counts):
        if (typ, size) not in _TYPES:
            raise InputError(f"{path}: PCD field {name!r} has TYPE {typ} with SIZE {size}; valid: I/U with 1, 2, 4, 8 "
                             "and F with 4 or 8")
        if count < 1:
            raise InputError(f"{path}: PCD field {name!r} has COUNT {count}; counts are >= 1")
        base = np.dtype(_TYPES[(typ, size)]).newbyteorder("<")
        formats.append(base if count == 1 else np.dtype((base, (count,))))
    width, = _ints(head, "WIDTH", path, 1)
    height, = _ints(head, "HEIGHT", path, 1) if "HEIGHT" in head else (1,)
    points, = _ints(head, "POINTS", path, 1) if "POINTS" in head else (width * height,)
    if points != width * height:
        raise InputError(f"{path}: PCD POINTS {points} is not WIDTH x HEIGHT = {width} x {height} = {width * height}; "
                         "the header is wrong")
    return np.dtype({"names": fields, "formats": formats}), points


def _ascii(body: bytes, dtype: np.dtype, points: int, path: PathLike) -> np.ndarray:
    width = sum(int(np.prod(dtype.fields[n][0].shape or (1,))) for n in dtype.names)
    text = body.decode("ascii", "replace")
    try:
        values = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2) if text.strip() else np.zeros((0, width))
    except ValueError as exc:
        raise InputError(f"{path}: the ascii data is not {width} numbers per line (FIELDS x COUNT): {exc}") from None
    if values.shape[0] != points:
        raise InputError(f"{path}: {values.shape[0]} data lines, the header says POINTS {points}")
    if values.shape[1] != width:
        raise InputError(f"{path}: the data lines hold {values.shape[1]} numbers each, FIELDS x COUNT = {width}")
    arr, col = np.zeros(points, dtype), 0
    for name in dtype.names:
        c = int(np.prod(dtype.fields[name][0].shape or (1,)))
        arr[name] = values[:, col] if c == 1 else values[:, col:col + c]
        col += c
    return arr


def _compressed(body: bytes, dtype: np.dtype, points: int, path: PathLike) -> np.ndarray:
    if len(body) < 8:
        raise InputError(f"{path}: binary_compressed data is cut before its two size words")
    packed, raw = struct.unpack("<II", body[:8])
    if raw != points * dtype.itemsize:
        raise InputError(f"{path}: binary_compressed raw size {raw} is not POINTS x point size = {points} x "
                         f"{dtype.itemsize}; the header or the data is wrong")
    if packed > len(body) - 8:
        raise InputError(f"{path}: binary_compressed says {packed} compressed bytes, the file holds {len(body) - 8}: "
                         "it is truncated")
    flat = lzf.decompress(body[8:8 + packed], raw, str(path))
    arr, pos = np.zeros(points, dtype), 0
    for name in dtype.names:  # field-major: all of one field, then the next
        sub = dtype.fields[name][0]
        n = points * sub.itemsize
        arr[name] = np.frombuffer(flat, sub.base, count=points * int(np.prod(sub.shape or (1,))),
                                  offset=pos).reshape((points, *sub.shape))
        pos += n
    return arr


def read_pcd_array(path: PathLike) -> np.ndarray:
    """Every field of a ``.pcd`` file as a structured array ``[POINTS]``."""
    data = read_bytes(path, "PCD")
    head, start = _header(data, path)
    dtype, points = _layout(head, path)
    mode = (head["DATA"] or [""])[0].lower()
    body = data[start:]
    if mode == "ascii":
        return _ascii(body, dtype, points, path)
    if mode == "binary":
        need = points * dtype.itemsize
        if len(body) < need:
            raise InputError(f"{path}: binary data holds {len(body)} bytes, POINTS x point size = {points} x "
                             f"{dtype.itemsize} = {need}: the file is truncated")
        return np.frombuffer(body, dtype, count=points).copy()
    if mode == "binary_compressed":
        return _compressed(body, dtype, points, path)
    raise InputError(f"{path}: PCD DATA {mode!r}; this reader knows ascii, binary and binary_compressed")


def read_pcd(path: PathLike) -> Scan:
    """A ``.pcd`` scan (``cloud.scan_from_records``: x, y, z as float32, points with a NaN
    coordinate dropped, as PCL marks missing returns of organised clouds, the first intensity
    field present)."""
    return scan_from_records(read_pcd_array(path), str(path), "PCD")


def write_pcd(path: PathLike, columns: dict[str, np.ndarray], binary: bool = True) -> None:
    """Write ``columns`` (name -> ``[N]``, in order) as an unorganised PCD (atomic)."""
    n = {int(np.shape(v)[0]) for v in columns.values()}
    if len(n) != 1:
        raise InputError(f"{path}: PCD columns must have one length, got {sorted(n)}")
    points = n.pop()
    spec = {v: k for k, v in _TYPES.items()}
    types = [spec.get(np.asarray(v).dtype.name) for v in columns.values()]
    if None in types:
        raise InputError(f"{path}: PCD fields must be (u)int8-64 or float32/64")
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", f"FIELDS {' '.join(columns)}",
        f"SIZE {' '.join(str(t[1]) for t in types)}", f"TYPE {' '.join(t[0] for t in types)}",
        f"COUNT {' '.join('1' for _ in types)}", f"WIDTH {points}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {points}", f"DATA {'binary' if binary else 'ascii'}"]) + "\n"
    dtype = np.dtype([(k, np.asarray(v).dtype.newbyteorder("<")) for k, v in columns.items()])
    arr = np.zeros(points, dtype)
    for k, v in columns.items():
        arr[k] = v
    if binary:
        body = arr.tobytes()
    else:
        body = "".join(" ".join(repr(x.item()) if isinstance(x, np.floating) else str(x) for x in row) + "\n"
                       for row in arr).encode()
    atomic_write_bytes(Path(path), header.encode() + body)


__all__ = ["read_pcd", "read_pcd_array", "write_pcd"]
