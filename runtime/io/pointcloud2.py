"""``sensor_msgs/PointCloud2`` in numpy: decode any layout, encode the completion's fields.

A PointCloud2 is a byte buffer of ``height`` rows of ``row_step`` bytes, each row ``width``
points of ``point_step`` bytes; every field sits at its ``offset`` in a point with a ROS
datatype (``INT8`` ... ``FLOAT64``) and a ``count``, all big- or little-endian. Drivers order
fields freely, pad points (Ouster: 48 bytes for 36 of fields) and rows, and mark missing returns
as NaN in organised clouds. :func:`decode` reads every such layout through one numpy structured
dtype (no copy per field) and drops the NaN points; it refuses a layout that lies (a field beyond
``point_step``, fields overlapping, a buffer not ``row_step x height``) naming the message and
the field. The message may be a :class:`PointCloud2` of this module or any object with the same
attributes (rosbags' and rclpy's messages).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from .cloud import Scan, scan_from_records

#: ROS ``sensor_msgs/PointField`` datatypes -> numpy type names.
DATATYPES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32", 7: "float32", 8: "float64"}
DATATYPE_OF = {v: k for k, v in DATATYPES.items()}


@dataclass(frozen=True)
class PointField:
    """One field of a point: ``name`` at byte ``offset``, ``datatype`` (``DATATYPES``), ``count`` values."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True)
class PointCloud2:
    """The fields of a ``sensor_msgs/PointCloud2`` message (header as stamp + frame id)."""

    height: int
    width: int
    fields: tuple[PointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool = False
    stamp_ns: int = 0
    frame_id: str = ""


def _stamp_ns(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    if header is None:
        return getattr(msg, "stamp_ns", None)
    stamp = header.stamp
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsec", 0))
    return int(stamp.sec) * 1_000_000_000 + int(nsec)


def _frame_id(msg: Any) -> str | None:
    header = getattr(msg, "header", None)
    return getattr(header, "frame_id", None) if header is not None else getattr(msg, "frame_id", None)


def _int(msg: Any, name: str, where: str) -> int:
    value = getattr(msg, name, None)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InputError(f"{where}: PointCloud2 {name} must be a non-negative integer, got {value!r}")
    return int(value)


def point_dtype(fields: Sequence[Any], point_step: int, bigendian: bool, where: str) -> np.dtype:
    """The numpy structured dtype of one point (itemsize ``point_step``); refuses unknown
    datatypes, zero counts, duplicate names, fields beyond ``point_step`` and overlapping fields."""
    order = ">" if bigendian else "<"
    names, formats, offsets, spans = [], [], [], []
    for f in fields:
        name, offset, dtype_id, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        if dtype_id not in DATATYPES:
            raise InputError(f"{where}: field {name!r} has datatype {dtype_id}, not a PointField type (1-8: "
                             f"{', '.join(f'{k} {v}' for k, v in DATATYPES.items())}); the message is corrupt")
        if count < 1 or offset < 0:
            raise InputError(f"{where}: field {name!r} has offset {offset} and count {count}; offsets are >= 0 and "
                             "counts >= 1")
        if name in names:
            raise InputError(f"{where}: field {name!r} appears twice; each field name must be unique")
        size = np.dtype(DATATYPES[dtype_id]).itemsize * count
        if offset + size > point_step:
            raise InputError(f"{where}: field {name!r} ends at byte {offset + size} (offset {offset} + {size}) but "
                             f"point_step is {point_step}: point_step must cover every field")
        base = np.dtype(DATATYPES[dtype_id]).newbyteorder(order)
        names.append(name)
        formats.append(base if count == 1 else np.dtype((base, (count,))))
        offsets.append(offset)
        spans.append((offset, offset + size, name))
    spans.sort()
    for (a0, a1, an), (b0, _, bn) in zip(spans, spans[1:]):
        if b0 < a1:
            raise InputError(f"{where}: fields {an!r} (bytes {a0}-{a1}) and {bn!r} (from byte {b0}) overlap; the "
                             "layout is corrupt")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def decode_array(msg: Any, where: str = "PointCloud2") -> np.ndarray:
    """The message's points as a structured array ``[height * width]`` (every field; NaN kept)."""
    height, width = _int(msg, "height", where), _int(msg, "width", where)
    point_step, row_step = _int(msg, "point_step", where), _int(msg, "row_step", where)
    fields = list(getattr(msg, "fields", None) or ())
    if not fields:
        raise InputError(f"{where}: the PointCloud2 has no fields; it needs at least x, y, z")
    dtype = point_dtype(fields, point_step, bool(msg.is_bigendian), where)
    data = memoryview(bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray, memoryview, np.ndarray))
                      else msg.data).cast("B")
    if row_step < width * point_step:
        raise InputError(f"{where}: row_step {row_step} is less than width x point_step = {width} x {point_step}")
    if len(data) != row_step * height:
        raise InputError(f"{where}: the data holds {len(data)} bytes, but row_step x height = {row_step} x {height} "
                         f"= {row_step * height}; the message is truncated or its header is wrong")
    if height * width == 0:
        return np.zeros(0, dtype)
    rows = np.frombuffer(data, np.uint8).reshape(height, row_step)[:, : width * point_step]  # [H, W * step]
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)  # [H * W]


def decode(msg: Any, where: str = "PointCloud2") -> Scan:
    """The :class:`~diffssc_runtime.io.cloud.Scan` of a PointCloud2 message
    (``cloud.scan_from_records``: NaN points dropped, the first intensity field present) with the
    header's stamp and frame id."""
    return scan_from_records(decode_array(msg, where), where, "PointCloud2", _stamp_ns(msg), _frame_id(msg))


def encode(columns: dict[str, np.ndarray], stamp_ns: int = 0, frame_id: str = "", bigendian: bool = False,
           point_step: int | None = None) -> PointCloud2:
    """An unorganised PointCloud2 (height 1) of ``columns`` (name -> ``[N]`` array, in order,
    packed; ``point_step`` larger than the packed size pads each point)."""
    order = ">" if bigendian else "<"
    n = {int(np.shape(v)[0]) for v in columns.values()}
    if len(n) != 1:
        raise InputError(f"PointCloud2 columns must have one length, got {sorted(n)}")
    fields, offset = [], 0
    for name, values in columns.items():
        dt = np.asarray(values).dtype
        if dt.name not in DATATYPE_OF:
            raise InputError(f"PointCloud2 field {name!r}: {dt} is not a PointField type")
        fields.append(PointField(name, offset, DATATYPE_OF[dt.name]))
        offset += dt.itemsize
    step = offset if point_step is None else point_step
    dtype = point_dtype(fields, step, bigendian, "PointCloud2")
    arr = np.zeros(n.pop(), dtype)
    for name, values in columns.items():
        arr[name] = np.asarray(values).astype(np.dtype(values.dtype.name).newbyteorder(order))
    return PointCloud2(1, arr.shape[0], tuple(fields), bigendian, step, step * arr.shape[0], arr.tobytes(),
                       is_dense=True, stamp_ns=stamp_ns, frame_id=frame_id)


__all__ = ["DATATYPES", "PointCloud2", "PointField", "decode", "decode_array", "encode",
           "point_dtype"]
