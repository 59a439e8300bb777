"""``diffssc bench bag``: what reading a bag costs a completion run, per message, against a student
completion of that message (torch-free; rosbags, the ``formats`` extra).

Per message of a bag (``--bag BAG [--topic T]``; default: ``--messages`` copies of the benchmark
scan in an Ouster driver's layout, 48-byte points, organised 64 rows with NaN cells, written by
rosbags as an MCAP file and as a ROS 2 sqlite3 folder), in rounds that alternate the two
(``benchmarks.round_robin_ms``):

* ``list_ms``: the run's listing of the bag (``io.bags.list_messages``: every message's header and
  sha256), divided by the messages;
* ``read_ms``: what ``ScanWorker.complete`` does before the model: open the bag, read the message,
  check its sha256, deserialize and decode it (``runs.scans.read_item``) into ``[N, 4]``;
* ``complete_ms``: the student's completion of those points (the shipped ``students/s2`` unless
  ``--model``, its default sampler and steps, ``BENCH_THREADS`` threads).

``share`` = (list + read) / complete, the median of the rounds' ratios; the acceptance bound is
0.02. Assembling the output bag (``runs.bag_output.write_run_bag``, once per run: each input
message fetched again, each completion read back from its PCD, both written to an MCAP) is timed
apart: ``out_bag_ms`` per message.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from diffssc_runtime.benchmarks import BENCH_THREADS, paired_ratio, reference_scan, round_robin_ms
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import bags
from diffssc_runtime.io.bag_writer import OutMessage, write_bag
from diffssc_runtime.io.completion_cloud import completion_columns
from diffssc_runtime.io.optional import require
from diffssc_runtime.io.pcd import write_pcd
from diffssc_runtime.io.pointcloud2 import DATATYPE_OF, PointCloud2, PointField
from diffssc_runtime.model.shipped import shipped_model
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.runs.bag_output import completion_path, write_run_bag
from diffssc_runtime.runs.scans import bag_items, read_item

#: An Ouster OS driver's point (x, y, z, intensity float32, t uint32, reflectivity, ring, ambient
#: uint16, range uint32) padded to 48 bytes.
OUSTER = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                   "formats": ["<f4"] * 4 + ["<u4", "<u2", "<u2", "<u2", "<u4"],
                   "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
ROWS = 64


def ouster_cloud(scan: np.ndarray, stamp_ns: int) -> PointCloud2:
    """``scan [N, 4]`` as an organised Ouster PointCloud2 of ``ROWS`` rows, NaN past the last point."""
    width = -(-scan.shape[0] // ROWS)
    arr = np.zeros(ROWS * width, OUSTER)
    for i, c in enumerate("xyz"):
        arr[c] = np.nan
        arr[c][: scan.shape[0]] = scan[:, i]
    arr["intensity"][: scan.shape[0]] = scan[:, 3] * 255.0
    arr["ring"] = np.repeat(np.arange(ROWS), width)
    fields = tuple(PointField(n, OUSTER.fields[n][1], DATATYPE_OF[OUSTER.fields[n][0].name])
                   for n in OUSTER.names)
    return PointCloud2(ROWS, width, fields, False, OUSTER.itemsize, OUSTER.itemsize * width, arr.tobytes(),
                       stamp_ns=stamp_ns, frame_id="os_sensor")


def synthetic_bags(folder: Path, scan: np.ndarray, messages: int) -> dict[str, Path]:
    """``messages`` copies of ``scan`` on ``/os_cloud_node/points`` at 10 Hz, as an MCAP file and
    a ROS 2 sqlite3 folder."""
    stamps = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(messages)]
    clouds = [OutMessage("/os_cloud_node/points", s, ouster_cloud(scan, s), s, "os_sensor") for s in stamps]
    found = {"mcap": folder / "ouster.mcap", "sqlite3": folder / "ouster_sqlite3"}
    for path in found.values():
        write_bag(path, ["/os_cloud_node/points"], clouds)
    return found


def _student(model: str | None) -> Path:
    from diffssc_commands.bench_pipeline import bench_model_dir

    return bench_model_dir(model or str(shipped_model() / "students" / "s2"))


def measure_bag(bag: Path, topic: str | None, pipe: Any, repeats: int) -> dict[str, Any]:
    """The per-message costs of ``bag`` (the module docstring) with the loaded ``pipe``."""
    t0 = time.perf_counter()
    items = bag_items(bag, topic)
    list_ms = (time.perf_counter() - t0) * 1e3 / len(items)
    cursor = iter(range(10**9))
    options = CompletionOptions(seed=0)
    points = read_item(items[0]).as_array()
    result = pipe.complete(points, options)

    def read() -> None:
        read_item(items[next(cursor) % len(items)]).as_array()

    times = round_robin_ms({"read": read, "complete": lambda: pipe.complete(points, options)}, repeats, warmup=1)
    cols = completion_columns(result.points, result.labels, result.probs, result.generated())
    with tempfile.TemporaryDirectory() as tmp:
        for it in items:  # what a run leaves: each message's PCD output
            write_pcd(completion_path(Path(tmp), it), cols)
        t0 = time.perf_counter()
        write_run_bag(Path(tmp) / "completed.mcap", items, Path(tmp))
        out_bag_ms = (time.perf_counter() - t0) * 1e3 / len(items)
    read_ms, complete_ms = times["read"], times["complete"]
    return {"bag": str(bag), "messages": len(items), "points": int(points.shape[0]),
            "message_mb": round(items[0].message.size / 2**20, 2), "list_ms": round(list_ms, 2),
            "read_ms": round(float(np.median(read_ms)), 2), "complete_ms": round(float(np.median(complete_ms)), 1),
            "share": round(paired_ratio(read_ms + list_ms, complete_ms), 4), "out_bag_ms": round(out_bag_ms, 2)}


def bench_bag(bag: str | None, topic: str | None, model: str | None, messages: int = 10,
              repeats: int = 3) -> dict[str, Any]:
    """:func:`measure_bag` of ``bag`` (default: the synthetic Ouster bags, both storages)."""
    require("rosbags", "ROS bags (bench bag)", bag or "bench bag")
    from diffssc_runtime.runs.dataset import open_model

    if bag is not None and not (bags.is_bag(Path(bag)) and Path(bag).exists()):
        raise InputError(f"--bag {bag}: not a bag (a .bag, .mcap or .db3 file, or a ROS 2 bag folder); leave --bag out "
                         "for the synthetic Ouster bag")
    folder = _student(model)
    pipe = open_model(folder, BENCH_THREADS)
    scan, source = reference_scan()
    with tempfile.TemporaryDirectory() as tmp:
        found = {"given": Path(bag)} if bag else synthetic_bags(Path(tmp), scan, messages)
        runs = {name: measure_bag(path, topic, pipe, repeats) for name, path in found.items()}
    peak = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)  # the process: model, bags, completions
    return {"model": str(folder), "threads": BENCH_THREADS, "source": "the bag" if bag else source, "bags": runs,
            "peak_rss_mb": peak}


def bench_bag_main(args: argparse.Namespace) -> int:
    """``diffssc bench bag [--bag BAG [--topic T]] [--model M] [--messages N] [--repeats R] [--json]``."""
    result = bench_bag(args.bag, args.topic, args.model, args.messages, args.repeats or 3)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"model {result['model']} ({result['threads']} threads), scan: {result['source']}; peak RSS "
          f"{result['peak_rss_mb']} MB")
    for name, r in result["bags"].items():
        print(f"  {name}: {r['messages']} messages of {r['points']} points ({r['message_mb']} MB): list "
              f"{r['list_ms']} ms + read {r['read_ms']} ms per message against a completion of {r['complete_ms']} ms "
              f"= {100 * r['share']:.2f} % (bound 2 %); the output bag: {r['out_bag_ms']} ms per message")
    return 0
