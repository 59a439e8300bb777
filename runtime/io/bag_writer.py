"""Writing PointCloud2 messages as a bag a robot stack reads, through rosbags (the ``formats``
extra): the layout is chosen by the path (``BAG_LAYOUTS``).

* ``OUT.mcap``: one ROS 2 MCAP file (``ros2 bag play OUT.mcap``, Foxglove);
* ``OUT.db3``: one ROS 2 sqlite3 file;
* ``OUT.bag``: a ROS 1 bag;
* ``OUT`` (no suffix): a ROS 2 bag folder, sqlite3 storage and ``metadata.yaml``.

Each message is given as a PointCloud2 (this package's :class:`~.pointcloud2.PointCloud2` or a
message object with the same fields) with its topic, record time, header stamp and frame id; it
is serialized with rosbags' type store (ROS 2 Humble's CDR, ROS 1 Noetic's). The bag is written
in a temporary beside ``OUT`` and renamed into place, so a killed writer leaves no partial bag
(its temporary is removed by the next write) and a rewrite replaces the old bag whole.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .bags import POINTCLOUD2
from .files import check_writable_dir, remove_stale_temporaries, temporary_path
from .optional import require


@dataclass(frozen=True)
class BagLayout:
    """One writable layout: its name, the suffix that picks it (``""``: a folder), ROS 1 or 2,
    and the ROS 2 storage plugin."""

    name: str
    suffix: str
    ros1: bool = False
    storage: str = "sqlite3"

    @property
    def folder(self) -> bool:
        return self.suffix == ""


BAG_LAYOUTS = (
    BagLayout("ROS 2 MCAP file", ".mcap", storage="mcap"),
    BagLayout("ROS 2 sqlite3 file", ".db3"),
    BagLayout("ROS 1 bag", ".bag", ros1=True),
    BagLayout("ROS 2 bag folder (sqlite3 + metadata.yaml)", ""),
)


def bag_layout(path: Path, flag: str = "--out-bag") -> BagLayout:
    """The layout ``path``'s suffix names; ``InputError`` listing the layouts otherwise."""
    suffix = Path(path).suffix.lower()
    for layout in BAG_LAYOUTS:
        if layout.suffix == suffix:
            return layout
    raise InputError(f"{flag} {path}: unknown bag suffix {suffix!r}; write "
                     + ", ".join(f"{b.suffix or 'a name without suffix'} ({b.name})" for b in BAG_LAYOUTS))


def check_out_bag(path: Path, inputs: Path, flag: str = "--out-bag") -> BagLayout:
    """``path`` as an output bag, refused before any work: a known layout, rosbags installed,
    not the input bag nor inside it, its folder writable (made if needed), an existing folder
    only when it is a ROS 2 bag (it is replaced whole)."""
    layout = bag_layout(path, flag)
    require("rosbags", f"bag writers ({flag})", path)
    target, src = Path(path).resolve(), Path(inputs).resolve()
    if target == src or src in target.parents:
        raise InputError(f"{flag} {path}: that is the input bag {inputs} (or inside it); name a new file or folder")
    check_writable_dir(target.parent, flag)  # made if needed, as --out is
    if target.is_dir() and not (layout.folder and (target / "metadata.yaml").is_file()):
        raise InputError(f"{flag} {path}: a folder that is not a ROS 2 bag is there; name another path (a bag folder "
                         "written before is replaced, nothing else)")
    if target.exists() and not target.is_dir() and layout.folder:
        raise InputError(f"{flag} {path}: a file is there; a ROS 2 bag folder needs a new name (or add a suffix: "
                         ".mcap, .db3, .bag)")
    return layout


@dataclass(frozen=True)
class OutMessage:
    """One message to write: a PointCloud2 ``cloud`` (fields ``height``, ``width``, ``fields``,
    ``is_bigendian``, ``point_step``, ``row_step``, ``data``, ``is_dense``) on ``topic`` at record
    time ``log_ns`` with the header ``stamp_ns`` and ``frame_id``."""

    topic: str
    log_ns: int
    cloud: Any
    stamp_ns: int
    frame_id: str


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def to_ros(store: Any, msg: OutMessage, ros1: bool) -> Any:
    """``msg`` as a ``sensor_msgs/msg/PointCloud2`` object of the type store ``store``."""
    t = store.types
    sec, nsec = divmod(int(msg.stamp_ns), 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=msg.frame_id) if ros1
              else t["std_msgs/msg/Header"](stamp=stamp, frame_id=msg.frame_id))
    field = t["sensor_msgs/msg/PointField"]
    c = msg.cloud
    fields = [field(name=str(f.name), offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
              for f in c.fields]
    data = np.frombuffer(memoryview(c.data).cast("B"), np.uint8) if not isinstance(c.data, np.ndarray) else c.data
    return t[POINTCLOUD2](header=header, height=int(c.height), width=int(c.width), fields=fields,
                          is_bigendian=bool(c.is_bigendian), point_step=int(c.point_step), row_step=int(c.row_step),
                          data=np.ascontiguousarray(data, np.uint8).reshape(-1), is_dense=bool(c.is_dense))


def _write(layout: BagLayout, path: Path, topics: Sequence[str], messages: Iterable[OutMessage]) -> int:
    """Write ``messages`` as a new bag at ``path`` (for ROS 2, a bag folder); their count."""
    store = _typestore(layout.ros1)
    if layout.ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
        serialize = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin[layout.storage.upper()])
        serialize = store.serialize_cdr
    count = 0
    with writer:
        conns = {t: writer.add_connection(t, POINTCLOUD2, typestore=store) for t in topics}
        for m in messages:
            writer.write(conns[m.topic], int(m.log_ns), serialize(to_ros(store, m, layout.ros1), POINTCLOUD2))
            count += 1
    return count


def _publish(made: Path, path: Path, scratch: Path) -> None:
    """Move ``made`` to ``path``: a file by one rename; a folder after moving the old one (a bag
    written before) into ``scratch``."""
    if made.is_dir() and path.is_dir():
        os.replace(path, scratch / "replaced")
    os.replace(made, path)


def write_bag(path: Path, topics: Sequence[str], messages: Iterable[OutMessage]) -> int:
    """Write ``messages`` (on ``topics``, in order) as the bag ``path`` in the layout of its
    suffix, atomically; returns the count written."""
    path = Path(path)
    layout = bag_layout(path)
    require("rosbags", "bag writers", path)
    remove_stale_temporaries([path])
    scratch = temporary_path(path)
    scratch.mkdir()
    try:
        whole = layout.ros1 or layout.folder  # else rosbags writes a folder NAME/ holding NAME.mcap (.db3)
        target = scratch / (path.name if whole else path.stem)
        made = target if whole else target / f"{path.stem}{layout.suffix}"
        count = _write(layout, target, topics, messages)
        _publish(made, path, scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return count


__all__ = ["BAG_LAYOUTS", "BagLayout", "OutMessage", "bag_layout", "check_out_bag", "to_ros", "write_bag"]
