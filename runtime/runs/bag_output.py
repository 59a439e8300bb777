"""The output bag of a run over a bag (``--out-bag``): one completed PointCloud2 per input message.

The bag is assembled at the end of the run (and of every rerun) from what the run left in
``--out``: for each message of the run, in bag order, the input cloud as recorded on its topic,
then - when the message is complete (its PCD output is there: a failed scan keeps none) - the
completion (``io.completion_cloud`` fields, read back from that PCD) on ``TOPIC/completed``; both
at the input's record time with its header stamp and frame id. The per-scan outputs are what
the journal makes resumable (bit for bit after a kill), the assembly reads only them and the
input bag, and the bag is written to a temporary and renamed (``io.bag_writer``), so a rerun
after a kill at any moment writes the same messages.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from ..errors import InputError
from ..io.bag_writer import OutMessage, write_bag
from ..io.bags import fetch, open_bag
from ..io.completion_cloud import COLUMNS
from ..io.pcd import read_pcd_array
from ..io.pointcloud2 import encode
from ..outputs import OUTPUTS
from .scans import ScanItem

#: The completion's topic is the input's with this suffix.
COMPLETED_SUFFIX = "/completed"


def completed_topic(topic: str) -> str:
    """The topic of the completions of ``topic``'s messages: ``/points`` -> ``/points/completed``."""
    return topic.rstrip("/") + COMPLETED_SUFFIX


def completion_path(out: Path, item: ScanItem) -> Path:
    """The PCD output of ``item`` in the output root ``out``, which the bag is assembled from."""
    return OUTPUTS["pcd"].path(out, item.sequence, item.frame)


def _messages(items: list[ScanItem], out: Path, reader: object, counts: dict[str, int]) -> Iterator[OutMessage]:
    for it in items:
        m = it.message
        assert m is not None
        yield OutMessage(m.topic, m.log_ns, fetch(reader, it.path, m), m.stamp_ns, m.frame_id)
        pcd = completion_path(out, it)
        if pcd.is_file():
            arr = read_pcd_array(pcd)
            cloud = encode({name: arr[name] for name in COLUMNS}, m.stamp_ns, m.frame_id)
            counts["completed"] += 1
            yield OutMessage(completed_topic(m.topic), m.log_ns, cloud, m.stamp_ns, m.frame_id)


def write_run_bag(out_bag: Path, items: list[ScanItem], out: Path) -> dict[str, int]:
    """Write the output bag of a run's ``items`` (messages of one bag and topic) from their
    outputs in ``out``; returns the counts of input and completed messages written."""
    if not items:
        return {"inputs": 0, "completed": 0}
    bags = {(it.path, it.message.topic if it.message else None) for it in items}
    if len(bags) != 1 or None in {t for _, t in bags}:
        raise InputError(f"--out-bag {out_bag}: the run's scans are not the messages of one bag topic; --out-bag "
                         "needs a bag as input")
    (bag, topic), = bags
    counts = {"inputs": len(items), "completed": 0}
    with open_bag(bag) as reader:
        write_bag(out_bag, (topic, completed_topic(topic)), _messages(items, out, reader, counts))
    return counts


__all__ = ["COMPLETED_SUFFIX", "completed_topic", "completion_path", "write_run_bag"]
