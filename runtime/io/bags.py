"""ROS bags and MCAP files of ``sensor_msgs/PointCloud2``, read through rosbags (the ``formats``
extra) with no ROS install.

A bag is a ROS 1 ``.bag``, a ROS 2 bag folder (``metadata.yaml`` beside sqlite3 ``.db3`` or
``.mcap`` storage) or a lone ``.mcap`` / ``.db3`` file. :func:`list_messages` picks the
PointCloud2 topic (``--topic``; the only one when the bag has one, else the choices are listed)
and lists its messages in bag order, each a :class:`BagMessage`: where it is (log time and rank)
and what identifies it (topic, header stamp, the sha256 of its serialized bytes), so a run never
hashes the whole bag per message. :func:`read_message` reads one back, checks it is the message
listed and decodes it (:func:`.pointcloud2.decode`). What rosbags raises about a damaged bag is
refused as an ``InputError`` naming the bag and the fix; what is wrong with one message names
the message (bag, topic and stamp), so the run records it and goes on.
"""

from __future__ import annotations

import atexit
import hashlib
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError
from .cloud import Scan
from .optional import require
from .pointcloud2 import decode

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: Suffixes of the bag files (a ROS 2 bag folder is known by its ``metadata.yaml``).
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
_DAMAGED = ("the bag is damaged or truncated (a recording cut short); an MCAP is mended with `mcap recover BAG -o "
            "FIXED.mcap`, a ROS 1 bag with `rosbag reindex BAG`, a ROS 2 bag folder with `ros2 bag reindex BAG`")


def is_bag(path: Path) -> bool:
    """Whether ``path`` names a bag: a ``.bag`` / ``.mcap`` / ``.db3`` file or a folder with a
    ``metadata.yaml`` (a ROS 2 bag)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


@dataclass(frozen=True)
class BagMessage:
    """One PointCloud2 message of a bag.

    Attributes:
        topic: its topic.  log_ns: the bag's record time of it (nanoseconds), where it is read from.
        rank: its place among the topic's messages of the same ``log_ns`` (0 unless two share it).
        stamp_ns: its header stamp (the record time when the header cannot be read).
        frame_id: its header frame id.  size: its serialized length in bytes.
        sha256: the sha256 of its serialized bytes.
    """

    topic: str
    log_ns: int
    rank: int
    stamp_ns: int
    frame_id: str
    size: int
    sha256: str

    @property
    def stamp(self) -> str:
        """The header stamp as ``SEC.NANOSEC``."""
        sec, nsec = divmod(self.stamp_ns, 1_000_000_000)
        return f"{sec}.{nsec:09d}"

    def where(self, bag: Path) -> str:
        """How messages name it: ``BAG TOPIC @ SEC.NANOSEC``."""
        return f"{bag} {self.topic} @ {self.stamp}"


@contextmanager
def open_bag(path: Path) -> Iterator[Any]:
    """An open rosbags ``AnyReader`` of ``path``; the import and every error of opening it are
    refused naming the bag."""
    require("rosbags", "ROS bags and MCAP files", path)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not Path(path).exists():
        raise InputError(f"{path}: no such bag file or folder")
    # bags written without message definitions (ROS 2 Foxy, Galactic) are read with the standard types
    reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.LATEST))
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - any error of the library on a damaged bag is a refusal naming it
        raise InputError(f"{path}: not a readable bag ({type(exc).__name__}: {exc}); {_DAMAGED}") from None
    try:
        yield reader
    finally:
        reader.close()


def cloud_topics(reader: Any) -> dict[str, int]:
    """``{topic: message count}`` of the PointCloud2 topics of an open reader."""
    return {name: info.msgcount for name, info in sorted(reader.topics.items()) if info.msgtype == POINTCLOUD2}


def choose_topic(path: Path, reader: Any, topic: str | None) -> str:
    """``topic`` checked against the bag's PointCloud2 topics, or the only one when it is None;
    ``InputError`` listing the choices otherwise."""
    clouds = cloud_topics(reader)
    listed = ", ".join(f"{t} ({n} messages)" for t, n in clouds.items())
    if topic is not None:
        if topic in clouds:
            return topic
        other = reader.topics.get(topic)
        what = f"is a {other.msgtype} topic of {path}, not {POINTCLOUD2}" if other is not None else f"is not in {path}"
        fix = f"pass one of its PointCloud2 topics: {listed}" if clouds else "the bag has no PointCloud2 topic"
        raise InputError(f"--topic {topic}: {what}; {fix}")
    if not clouds:
        others = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(reader.topics.items())) or "none"
        raise InputError(f"{path}: the bag has no {POINTCLOUD2} topic (topics: {others}); record the LiDAR's "
                         "PointCloud2 topic, or convert the scans to a scan format (README 'Scan formats')")
    if len(clouds) > 1:
        raise InputError(f"{path}: the bag has {len(clouds)} PointCloud2 topics: {listed}; choose one with --topic")
    return next(iter(clouds))


def _header(raw: bytes, ros1: bool) -> tuple[int, str] | None:
    """The header stamp (ns) and frame id at the start of a serialized PointCloud2, or None when
    the bytes are too short to hold them (the message is then refused when it is read).

    ROS 1: ``uint32 seq, uint32 sec, uint32 nsec, uint32 len, frame_id``; ROS 2 (CDR): a 4-byte
    encapsulation header (its second byte 1: little-endian), ``int32 sec, uint32 nanosec,
    uint32 len, frame_id`` (NUL-terminated)."""
    try:
        if ros1:
            _, sec, nsec, n = struct.unpack_from("<IIII", raw, 0)
            return sec * 1_000_000_000 + nsec, bytes(raw[16:16 + n]).decode("utf-8", "replace")
        order = "<" if raw[1] == 1 else ">"
        sec, nsec, n = struct.unpack_from(order + "iII", raw, 4)
        return sec * 1_000_000_000 + nsec, bytes(raw[16:16 + n]).rstrip(b"\0").decode("utf-8", "replace")
    except (struct.error, IndexError):
        return None


def list_messages(path: Path, topic: str | None = None) -> tuple[str, list[BagMessage]]:
    """The PointCloud2 topic (:func:`choose_topic`) and its messages in bag order."""
    with open_bag(path) as reader:
        chosen = choose_topic(path, reader, topic)
        conns = [c for c in reader.connections if c.topic == chosen]
        found: list[BagMessage] = []
        ranks: dict[int, int] = {}
        try:
            for _, log_ns, raw in reader.messages(connections=conns):
                header = _header(raw, not reader.is2) or (log_ns, "")
                rank = ranks[log_ns] = ranks.get(log_ns, -1) + 1
                found.append(BagMessage(chosen, log_ns, rank, header[0], header[1], len(raw),
                                        hashlib.sha256(raw).hexdigest()))
        except Exception as exc:  # noqa: BLE001 - a chunk or record the library cannot read
            raise InputError(f"{path}: reading the messages of {chosen} failed after {len(found)} "
                             f"({type(exc).__name__}: {exc}); {_DAMAGED}") from None
    if not found:
        raise InputError(f"{path}: the topic {chosen} holds no message; nothing to complete")
    return chosen, found


def fetch(reader: Any, path: Path, msg: BagMessage) -> Any:
    """The deserialized message ``msg`` of the open reader of the bag ``path``, checked to be the
    one listed (its sha256)."""
    where = msg.where(path)
    conns = [c for c in reader.connections if c.topic == msg.topic]
    try:
        same_time = [(c, raw) for c, _, raw in reader.messages(connections=conns, start=msg.log_ns,
                                                                stop=msg.log_ns + 1)]
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{where}: the message cannot be read ({type(exc).__name__}: {exc}); {_DAMAGED}") from None
    if len(same_time) <= msg.rank or hashlib.sha256(same_time[msg.rank][1]).hexdigest() != msg.sha256:
        raise InputError(f"{where}: the bag changed since its messages were listed (this message is gone or holds "
                         "other bytes); rerun the command to list them again")
    conn, raw = same_time[msg.rank]
    try:
        return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:  # noqa: BLE001 - a message the type system cannot parse
        raise InputError(f"{where}: the message does not deserialize as {conn.msgtype} ({type(exc).__name__}: "
                         f"{exc}); it is corrupt") from None


#: The bag a worker reads messages from, kept open between its messages: ``(identity, reader,
#: its context)``. Opening a bag and compiling rosbags' deserializer for its type store cost more
#: than reading and decoding the message itself (about 13 and 15 of 40 ms a message, profiled on
#: an MCAP of Ouster-layout scans), so they are done once per bag, not per message.
_OPEN: list[tuple[tuple, Any, Any]] = []


def _identity(path: Path) -> tuple:
    """What a changed bag changes: the path, and the size and mtime of each of its files."""
    files = sorted(p for p in Path(path).rglob("*") if p.is_file()) if Path(path).is_dir() else [Path(path)]
    return (str(Path(path).resolve()), *((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files))


def close_kept() -> None:
    """Close the bag kept open by :func:`read_cloud` (also run at exit, before the interpreter
    tears down the modules rosbags' close needs)."""
    while _OPEN:
        _OPEN.pop()[2].__exit__(None, None, None)


atexit.register(close_kept)


def _reader(path: Path) -> Any:
    """The open reader of ``path`` (the one kept open when the bag is unchanged; else the kept
    one is closed and ``path`` opened)."""
    key = _identity(path)
    if _OPEN and _OPEN[0][0] == key:
        return _OPEN[0][1]
    close_kept()
    ctx = open_bag(path)
    reader = ctx.__enter__()
    _OPEN.append((key, reader, ctx))
    return reader


def read_cloud(path: Path, msg: BagMessage) -> Any:
    """The PointCloud2 message ``msg`` of the bag ``path``, deserialized (rosbags' object); the
    bag stays open for the next message read from it."""
    return fetch(_reader(path), path, msg)


def read_message(path: Path, msg: BagMessage) -> Scan:
    """The :class:`Scan` of the message ``msg`` of the bag ``path`` (its stamp and frame id
    kept); ``InputError`` naming the message when it cannot be read or its layout lies."""
    return decode(read_cloud(path, msg), msg.where(path))


__all__ = ["BAG_SUFFIXES", "POINTCLOUD2", "BagMessage", "choose_topic", "cloud_topics", "fetch", "is_bag",
           "close_kept", "list_messages", "open_bag", "read_cloud", "read_message"]
