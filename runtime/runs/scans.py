"""Finding and reading the scans of a completion run: one file, a folder, or a dataset root.

A run's unit is a :class:`ScanItem`: the input file and the ``(sequence, frame)`` its outputs are
named by (``OUT/sequences/SS/predictions/FFFFFF.*``). Two inputs that would write the same outputs
(``x.npz`` beside ``x.ply``, or the same frame found twice) are refused before any work, and a
dataset is split into shards deterministically (``--shard I/N``). A bag (``io.bags``) is a list of
items too, one per PointCloud2 message of its topic: sequence = the topic, frame = the header
stamp, so its messages are journaled, skipped on resume and sharded like files.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import bags, readers
from ..io.bags import BagMessage
from ..io.cloud import Scan
from ..io.readers import SCAN_SUFFIXES, scan_suffix


def _read_file(path: Path) -> Scan:
    if path.is_symlink() and not path.exists():
        raise InputError(f"{path}: a symbolic link that does not resolve (-> {os.readlink(path)}: missing, "
                         "or a loop of links); point it at the scan or remove it")
    return readers.read_scan(path)


def read_points(path: Path, scale: float | None = None) -> np.ndarray:
    """A scan ``[N, 4]`` (x, y, z, remission; ``[N, 3]`` when the file has no intensity) float32
    from any format of the reader registry (``io.readers``), the intensity scaled to KITTI's
    remission in [0, 1]: by ``scale`` (``--intensity-scale F``), or (None, auto) by its stored
    type (``io.cloud.remission_scale``)."""
    return _read_file(path).as_array(scale)


@dataclass(frozen=True)
class ScanItem:
    """One scan of a run: its input file and the sequence / frame its outputs are named by; for
    a message of a bag, ``path`` is the bag and ``message`` says which message."""

    path: Path
    sequence: str
    frame: str
    message: BagMessage | None = None

    @property
    def key(self) -> str:
        """``SS/FFFFFF``: the scan's name in the journal and in messages."""
        return f"{self.sequence}/{self.frame}"

    @property
    def name(self) -> str:
        """What progress lines call it: the file's name, or ``BAG TOPIC @ STAMP``."""
        return self.path.name if self.message is None else self.message.where(Path(self.path.name))

    @property
    def where(self) -> str:
        """What error messages call it: the file's path, or ``BAG TOPIC @ STAMP``."""
        return str(self.path) if self.message is None else self.message.where(self.path)


def read_item(item: ScanItem) -> Scan:
    """The :class:`Scan` of ``item``: its file through the reader registry, or its message of
    the bag (``io.bags.read_message``)."""
    return _read_file(item.path) if item.message is None else bags.read_message(item.path, item.message)


def topic_folder(topic: str) -> str:
    """The sequence folder of a topic's outputs: ``/os_cloud_node/points`` -> ``os_cloud_node_points``."""
    return topic.strip("/").replace("/", "_") or "topic"


def bag_items(bag: Path, topic: str | None = None) -> list[ScanItem]:
    """One item per PointCloud2 message of ``bag`` (its ``topic``, or its only one), in bag
    order; frame = the header stamp ``SEC.NANOSEC`` (``-K`` added to the K-th repeat of a stamp)."""
    chosen, messages = bags.list_messages(bag, topic)
    seen: dict[str, int] = {}
    items = []
    for m in messages:
        repeat = seen[m.stamp] = seen.get(m.stamp, -1) + 1
        items.append(ScanItem(bag, topic_folder(chosen), m.stamp + (f"-{repeat}" if repeat else ""), m))
    return items


def scan_item(path: Path) -> ScanItem:
    """``.../sequences/08/velodyne/000123.bin`` -> (08, 000123); the sequence is ``00`` when
    the path holds no ``sequences/SS/`` folder."""
    parts = (*path.parent.resolve().parts, path.name)  # the link's own place, even when it does not resolve
    seq = "00"
    if "sequences" in parts:
        i = len(parts) - 1 - parts[::-1].index("sequences")
        if i + 1 < len(parts) - 1:
            seq = parts[i + 1]
    suffix = scan_suffix(path)
    return ScanItem(path, seq, path.name[: -len(suffix)] if suffix else path.stem)


def scan_folder(folder: Path) -> Path:
    """The folder the scans of ``folder`` are read from: its ``velodyne/`` when it has one."""
    return folder / "velodyne" if (folder / "velodyne").is_dir() else folder


def _folder_scans(folder: Path) -> list[Path]:
    """The scan files of a folder; a link that does not resolve is listed too (the run records it
    as a failed scan, naming it, instead of skipping it silently)."""
    return sorted(p for p in scan_folder(folder).iterdir()
                  if scan_suffix(p) is not None and (p.is_file() or (p.is_symlink() and not p.exists())))


def check_out_not_input(src: Path, out: Path) -> None:
    """Refuse an output root that is the input folder (or the folder its scans are in): the
    outputs' ``sequences/`` would make it look like a dataset root, so a rerun (the resume of a
    killed run) would find no scans."""
    if not src.is_dir():
        return
    inputs = {src.resolve(), scan_folder(src).resolve()}
    if out.resolve() in inputs:
        raise InputError(f"--out {out} is the input folder {src}: its outputs (OUT/sequences/...) would mix with "
                         "the scans and a rerun could not find them; choose another --out (e.g. a sibling folder)")


def find_scans(src: Path, sequences: tuple[str, ...] = (), topic: str | None = None) -> list[ScanItem]:
    """The scans of a file, a folder (its ``velodyne/`` if present) or a dataset root
    (``sequences/SS/velodyne/``, restricted to ``sequences`` when given), sorted by
    (sequence, frame); or the messages of a bag's PointCloud2 ``topic`` (:func:`bag_items`).
    Raises ``InputError`` when none is found or two map to one output."""
    if bags.is_bag(src):
        if sequences:
            raise InputError(f"--sequences selects the sequences of a dataset root; {src} is a bag (choose its topic "
                             "with --topic)")
        return bag_items(src, topic)
    if topic is not None:
        raise InputError(f"--topic {topic}: {src} is not a bag (.bag, .mcap, .db3 or a ROS 2 bag folder); leave "
                         "--topic out")
    if src.is_file():
        return [scan_item(src)]
    if not src.is_dir():
        raise InputError(f"{src}: no such scan file or folder")
    if (src / "sequences").is_dir():
        seq_dirs = sorted(d for d in (src / "sequences").iterdir() if d.is_dir())
        if sequences:
            missing = sorted(set(sequences) - {d.name for d in seq_dirs})
            if missing:
                raise InputError(f"--sequences {' '.join(missing)}: not found under {src / 'sequences'}")
            seq_dirs = [d for d in seq_dirs if d.name in sequences]
        paths = [p for d in seq_dirs for p in _folder_scans(d)]
    elif sequences:
        raise InputError(f"--sequences needs a dataset root holding sequences/SS/; {src} has no sequences/ folder")
    else:
        paths = _folder_scans(src)
    if not paths:
        held = sorted(p.name for p in src.iterdir() if bags.is_bag(p))[:3] if src.is_dir() else []
        raise InputError(f"{src}: no scans ({', '.join(SCAN_SUFFIXES)}) found"
                         + (f"; it holds bags ({', '.join(held)}): complete one bag at a time (diffssc complete BAG)"
                            if held else ""))
    items = sorted((scan_item(p) for p in paths), key=lambda it: (it.sequence, it.frame, it.path.suffix))
    _refuse_shared_outputs(items)
    return items


def _refuse_shared_outputs(items: list[ScanItem]) -> None:
    by_key: dict[str, list[Path]] = {}
    for it in items:
        by_key.setdefault(it.key, []).append(it.path)
    clashes = {k: v for k, v in by_key.items() if len(v) > 1}
    if clashes:
        k, paths = next(iter(clashes.items()))
        raise InputError(
            f"{len(clashes)} scan name(s) appear more than once, so their outputs would overwrite each "
            f"other: {k} <- {', '.join(str(p) for p in paths)}; keep one file per frame (rename or move the others)"
        )


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count`` (``--shard I/N``, 0 <= I < N): every N-th scan from the I-th."""

    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, text: str) -> "Shard":
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if not m or int(m.group(2)) < 1 or int(m.group(1)) >= int(m.group(2)):
            raise InputError(f"--shard must be I/N with 0 <= I < N (e.g. 0/4 ... 3/4), got {text!r}")
        return cls(int(m.group(1)), int(m.group(2)))

    @property
    def name(self) -> str:
        return "" if self.count == 1 else f"shard-{self.index}-of-{self.count}"

    def select(self, items: list[ScanItem]) -> list[ScanItem]:
        """This shard's scans: a fixed round-robin over the sorted list (balanced sequences)."""
        return items[self.index::self.count]
