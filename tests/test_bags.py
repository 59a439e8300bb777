"""Bags in and out (``io.bags``, ``io.bag_writer``, ``runs.bag_output``): ROS 1 bags, ROS 2 bags
(sqlite3 and mcap storage) and lone MCAP / db3 files written by rosbags (the independent writer)
read back bit-exact, one scan per PointCloud2 message with topic + stamp as its name; the topic
choice and the damaged bags refused by name and cause; the journal's identity of a message; the
PCD output kind; and ``diffssc complete BAG --out-bag OUT`` end to end with a stand-in pipeline
(no model: fast), a corrupt message recorded while the others complete, the output bag read back
with rosbags. The 20-scan Ouster-like bag through the real model and the kill -9 loop are in
``test_bags_slow.py``."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import refused
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from diffssc.cli import main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import bags, completion_cloud, pcd, pointcloud2
from diffssc_runtime.io.bag_writer import OutMessage, write_bag
from diffssc_runtime.io.files import temporary_path
from diffssc_runtime.outputs import OUTPUTS, output_kinds, output_paths, write_outputs
from diffssc_runtime.pipeline import Completion
from diffssc_runtime.runs import dataset
from diffssc_runtime.runs.journal import Journal, message_identity, valid_done
from diffssc_runtime.runs.scans import Shard, find_scans, read_item

TOPIC = "/os_cloud_node/points"
PC2 = "sensor_msgs/msg/PointCloud2"
#: An Ouster OS driver's point: x, y, z, intensity float32, t uint32, reflectivity, ring and ambient
#: uint16, range uint32, padded to point_step 48 (bytes 12-16 and 36-48 are padding).
OUSTER = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                   "formats": ["<f4"] * 4 + ["<u4", "<u2", "<u2", "<u2", "<u4"],
                   "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


def same_columns(arr: np.ndarray, cols: dict[str, np.ndarray]) -> bool:
    """Whether the records ``arr`` hold exactly ``cols``: the same names, in order, types and bits."""
    return arr.dtype.names == tuple(cols) and all(
        arr[k].dtype.newbyteorder("=") == cols[k].dtype
        and np.ascontiguousarray(arr[k]).tobytes() == np.ascontiguousarray(cols[k]).tobytes() for k in cols)


def ouster_points(scan: np.ndarray, height: int) -> np.ndarray:
    """``scan [N, 4]`` as an organised Ouster cloud ``[height, width]`` of ``OUSTER`` records, the
    cells past the last point NaN (missing returns)."""
    width = -(-scan.shape[0] // height)
    arr = np.zeros(height * width, OUSTER)
    for c in ("x", "y", "z"):
        arr[c] = np.nan
    for i, c in enumerate("xyz"):
        arr[c][: scan.shape[0]] = scan[:, i]
    arr["intensity"][: scan.shape[0]] = scan[:, 3] * 255.0
    arr["t"] = np.arange(arr.shape[0]) * 100
    arr["reflectivity"] = np.arange(arr.shape[0]) % 65535
    arr["ring"] = np.repeat(np.arange(height), width)
    arr["ambient"], arr["range"] = 7, 12345
    return arr.reshape(height, width)


def cloud_message(store, arr: np.ndarray, stamp_ns: int, frame_id: str = "os_sensor", ros1: bool = False,
                  point_step: int | None = None):
    """A ``sensor_msgs/msg/PointCloud2`` of ``store`` holding the records ``arr [H, W]``."""
    t = store.types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id) if ros1
              else t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id))
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=arr.dtype.fields[n][1],
                                              datatype=pointcloud2.DATATYPE_OF[arr.dtype.fields[n][0].name], count=1)
              for n in arr.dtype.names]
    step = point_step or arr.dtype.itemsize
    return t[PC2](header=header, height=arr.shape[0], width=arr.shape[1], fields=fields, is_bigendian=False,
                  point_step=step, row_step=step * arr.shape[1],
                  data=np.frombuffer(arr.tobytes(), np.uint8)[: step * arr.size].copy(), is_dense=False)


#: How the tests' independent writer (rosbags) lays a bag out: (ROS 1?, storage, a lone file?).
LAYOUTS = {"ros2-sqlite3-folder": (False, "sqlite3", False), "ros2-mcap-folder": (False, "mcap", False),
           "mcap-file": (False, "mcap", True), "db3-file": (False, "sqlite3", True), "ros1-bag": (True, None, True)}


def write_input_bag(path: Path, layout: str, messages: list[tuple[str, int, object]],
                    others: tuple[str, ...] = ("/imu/status",)) -> Path:
    """Write ``messages`` (topic, record time, message of the layout's type store) and one
    ``std_msgs/String`` on each of ``others`` with rosbags; returns the bag's path to read."""
    ros1, storage, lone = LAYOUTS[layout]
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    writer = (Writer1(path.with_suffix(".bag")) if ros1
              else Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()]))
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    with writer:
        conns = {t: writer.add_connection(t, PC2, typestore=store) for t in dict.fromkeys(t for t, _, _ in messages)}
        text = {t: writer.add_connection(t, "std_msgs/msg/String", typestore=store) for t in others}
        for t in others:
            writer.write(text[t], 1, serialize(store.types["std_msgs/msg/String"](data="ok"), "std_msgs/msg/String"))
        for topic, log_ns, msg in messages:
            writer.write(conns[topic], log_ns, serialize(msg, PC2))
    if ros1:
        return path.with_suffix(".bag")
    return path / f"{path.name}.{'mcap' if storage == 'mcap' else 'db3'}" if lone else path


def store_of(layout: str):
    return get_typestore(Stores.ROS1_NOETIC if LAYOUTS[layout][0] else Stores.ROS2_HUMBLE)


def scans(n: int, points: int = 400, seed: int = 0) -> list[np.ndarray]:
    """``n`` random scans ``[points, 4]`` (x, y, z in a 40 m box, remission in [0, 1])."""
    rng = np.random.default_rng(seed)
    return [np.concatenate([rng.uniform(-20, 20, (points, 3)), rng.uniform(0, 1, (points, 1))], axis=1)
            .astype(np.float32) for _ in range(n)]


STAMP0 = 1_700_000_000_000_000_000


def simple_bag(tmp_path: Path, layout: str = "mcap-file", n: int = 3, topics: tuple[str, ...] = (TOPIC,),
               others: tuple[str, ...] = ("/imu/status",)) -> tuple[Path, list[np.ndarray]]:
    store, data = store_of(layout), scans(n)
    msgs = [(t, 5_000 + i, cloud_message(store, ouster_points(s, 4), STAMP0 + i * 100_000_000, ros1=LAYOUTS[layout][0]))
            for t in topics for i, s in enumerate(data)]
    return write_input_bag(tmp_path / "in", layout, msgs, others), data


# -- reading: every layout from rosbags, bit-exact ----------------------------------------------


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_every_bag_layout_reads_back_bit_exact_one_scan_per_message(tmp_path, layout):
    bag, data = simple_bag(tmp_path, layout)
    items = find_scans(bag)
    assert [it.key for it in items] == [f"os_cloud_node_points/1700000000.{i * 100_000_000:09d}" for i in range(3)]
    for it, scan in zip(items, data):
        got = read_item(it)  # the NaN cells of the organised cloud are dropped
        assert np.array_equal(_bits(got.points), _bits(scan[:, :3]))
        assert np.array_equal(_bits(got.intensity), _bits(scan[:, 3] * np.float32(255.0)))
        assert (got.frame_id, got.intensity_type) == ("os_sensor", "float32")
        assert got.stamp_ns == it.message.stamp_ns
    assert items[1].name == f"{bag.name} {TOPIC} @ 1700000000.100000000"


def test_messages_of_one_stamp_get_their_own_names_and_shards_split_them_like_files(tmp_path):
    store, data = store_of("mcap-file"), scans(5)
    msgs = [(TOPIC, 100 + i // 2, cloud_message(store, ouster_points(s, 2), STAMP0 + (i // 2)))
            for i, s in enumerate(data)]
    items = find_scans(write_input_bag(tmp_path / "in", "mcap-file", msgs))
    assert [it.frame for it in items] == ["1700000000.000000000", "1700000000.000000000-1", "1700000000.000000001",
                                          "1700000000.000000001-1", "1700000000.000000002"]
    assert [np.array_equal(read_item(it).points, d[:, :3]) for it, d in zip(items, data)] == [True] * 5
    assert [it.frame[-2:] for it in Shard(1, 2).select(items)] == ["-1", "-1"]


def test_a_bag_changed_after_its_listing_is_refused_naming_the_message(tmp_path):
    bag, _ = simple_bag(tmp_path)
    item = find_scans(bag)[1]
    stale = bags.BagMessage(**{**vars(item.message), "sha256": "0" * 64})  # listed, then the bag was rewritten
    with pytest.raises(InputError, match=r"@ 1700000000.100000000: the bag changed since its messages were listed"):
        bags.read_message(bag, stale)


# -- the topic, and bags refused by name and cause ----------------------------------------------


def _complete(src: Path, out: Path, *extra: str, model: str = "no-model") -> list[str]:
    return ["complete", str(src), "--model", model, "--out", str(out), "--no-png", *extra]


def test_the_only_pointcloud2_topic_is_taken_and_several_are_listed(tmp_path, capsys):
    bag, _ = simple_bag(tmp_path, topics=(TOPIC, "/velodyne_points"))
    err = refused(_complete(bag, tmp_path / "out"), capsys, str(bag), "2 PointCloud2 topics",
                  f"{TOPIC} (3 messages)", "/velodyne_points (3 messages)", "choose one with --topic")
    assert "/imu/status" not in err
    assert {it.message.topic for it in find_scans(bag, topic="/velodyne_points")} == {"/velodyne_points"}


def test_a_bag_without_a_pointcloud2_topic_is_refused_listing_its_topics(tmp_path, capsys):
    bag = write_input_bag(tmp_path / "in", "mcap-file", [], others=("/imu/status", "/tf_names"))
    refused(_complete(bag, tmp_path / "out"), capsys, str(bag), "no sensor_msgs/msg/PointCloud2 topic",
            "/imu/status (std_msgs/msg/String)")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("topic, needles", [
    ("/points", ("--topic /points: is not in {bag}", f"pass one of its PointCloud2 topics: {TOPIC} (3 messages)")),
    ("/imu/status", ("--topic /imu/status: is a std_msgs/msg/String topic of {bag}, not sensor_msgs/msg/PointCloud2",)),
])
def test_an_unknown_or_wrong_topic_is_refused_with_the_choices(tmp_path, capsys, topic, needles):
    bag, _ = simple_bag(tmp_path)
    refused(_complete(bag, tmp_path / "out", "--topic", topic), capsys, *(n.format(bag=bag) for n in needles))
    assert not (tmp_path / "out").exists()


def _truncated_mcap(tmp_path: Path) -> Path:
    bag, _ = simple_bag(tmp_path)
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a recorder killed mid-recording: no summary, no end magic
    return cut


def _damaged(tmp_path: Path, kind: str) -> Path:
    if kind == "truncated mcap":
        return _truncated_mcap(tmp_path)
    if kind == "empty ros1 bag":
        (tmp_path / "e.bag").write_bytes(b"")
        return tmp_path / "e.bag"
    if kind == "unindexed ros1 bag":
        bag, _ = simple_bag(tmp_path, "ros1-bag")
        data = bag.read_bytes()
        (tmp_path / "u.bag").write_bytes(data[: len(data) - 200])
        return tmp_path / "u.bag"
    if kind == "db3 that is not sqlite":
        (tmp_path / "x.db3").write_bytes(b"not a database" * 100)
        return tmp_path / "x.db3"
    if kind == "pcd named mcap":
        (tmp_path / "scan.mcap").write_bytes(b"# .PCD v0.7\nVERSION 0.7\n")
        return tmp_path / "scan.mcap"
    folder = tmp_path / "ros2bag"  # a ROS 2 bag folder whose metadata.yaml is not one
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: [not, a, mapping\n")
    return folder


@pytest.mark.parametrize("kind", ["truncated mcap", "empty ros1 bag", "unindexed ros1 bag", "db3 that is not sqlite",
                                  "pcd named mcap", "ros2 folder with a broken metadata.yaml"])
def test_damaged_bags_are_refused_naming_the_bag_and_the_fix(tmp_path, capsys, kind):
    bag = _damaged(tmp_path, kind)
    err = refused(_complete(bag, tmp_path / "out"), capsys, f"{bag}: not a readable bag", "damaged or truncated")
    assert "mcap recover" in err and "rosbag reindex" in err
    assert not (tmp_path / "out").exists()


def test_the_base_install_refuses_a_bag_with_the_pip_hint(tmp_path, capsys, monkeypatch):
    bag, _ = simple_bag(tmp_path)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # the base install: no rosbags
    refused(_complete(bag, tmp_path / "out"), capsys, str(bag), "rosbags is not installed",
            "pip install 'diffssc[formats]'")


def test_bag_flags_are_refused_where_they_do_not_apply(tmp_path, capsys):
    bag, data = simple_bag(tmp_path)
    scan = tmp_path / "scan.npy"
    np.save(scan, data[0])
    out = tmp_path / "out"
    refused(_complete(scan, out, "--topic", TOPIC), capsys, f"--topic {TOPIC}: {scan} is not a bag")
    refused(_complete(scan, out, "--out-bag", str(tmp_path / "o.mcap")), capsys, f"the input {scan} is not a bag",
            "--format pcd")
    refused(_complete(bag, out, "--labels", str(scan)), capsys, "--labels works with a single scan file")
    refused(_complete(bag, out, "--out-bag", str(tmp_path / "o.bagz")), capsys, "unknown bag suffix '.bagz'", ".mcap")
    refused(_complete(bag, out, "--out-bag", str(bag)), capsys, f"--out-bag {bag}: that is the input bag")
    refused(_complete(bag, out, "--out-bag", str(tmp_path / "o.mcap"), "--shard", "0/2"), capsys,
            "--out-bag with --shard", "rerun once without --shard")
    from diffssc_commands.complete import _out_bag  # --output-frame model: the completions would lie about their frame

    with pytest.raises(InputError, match="--out-bag with --output-frame model: .* the input messages' frame id"):
        _out_bag(SimpleNamespace(out_bag=str(tmp_path / "o.mcap"), output_frame="model"), bag, Shard())
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "notes.txt").write_text("mine")
    refused(_complete(bag, out, "--out-bag", str(tmp_path / "keep")), capsys, "a folder that is not a ROS 2 bag")
    refused(_complete(bag, out, "--out-bag", str(tmp_path / "keep" / "notes.txt" / "o.mcap")), capsys,
            "is not writable")
    assert (tmp_path / "keep" / "notes.txt").read_text() == "mine" and not out.exists()


def test_a_folder_of_bags_is_refused_saying_to_complete_one_bag_at_a_time(tmp_path, capsys):
    simple_bag(tmp_path)
    folder = tmp_path / "in"  # a ROS 2 folder written as mcap-file: its .mcap inside, no scans
    (folder / "metadata.yaml").unlink()
    refused(_complete(folder, tmp_path / "out"), capsys, "it holds bags (in.mcap)", "one bag at a time")


# -- the journal's identity of a message ---------------------------------------------------------


def test_a_message_is_identified_by_topic_stamp_and_its_own_bytes_not_the_bag(tmp_path):
    bag, _ = simple_bag(tmp_path)
    item = find_scans(bag)[0]
    m = item.message
    ident = message_identity(bag, m.topic, m.stamp_ns, m.size, m.sha256)
    assert ident["sha256"] != hashlib.sha256(bag.read_bytes()).hexdigest()
    out = tmp_path / "out"
    outputs = {"npz": out / "a.npz"}
    out.mkdir()
    outputs["npz"].write_bytes(b"x" * 10)
    journal = Journal.open(out, {"model": {}, "settings": {}})
    try:
        journal.record_done(item.key, ident, outputs, 1.0)
        assert valid_done(journal.done[item.key])
        os.utime(bag, ns=(1, 1))  # the bag touched: its messages are the same
        moved = message_identity(tmp_path / "moved.mcap", m.topic, m.stamp_ns, m.size, m.sha256)
        assert journal.is_done(item.key, moved, outputs)
        assert not journal.is_done(item.key, {**moved, "sha256": "1" * 64}, outputs)  # other bytes: redone
        assert not journal.is_done(item.key, moved, outputs, required=("npz", "pcd"))  # a kind added: redone
    finally:
        journal.close()
    assert not valid_done({"kind": "done", "scan": "a/b", "outputs": {}, "input": {**ident, "stamp_ns": "7"}})


# -- the PCD output kind ---------------------------------------------------------------------


def _completion(n: int = 60, observed: int = 40) -> Completion:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    labels = rng.integers(0, 20, n)
    probs = rng.dirichlet(np.ones(20), n).astype(np.float32)
    return Completion(pts, labels, probs, pts[:observed], labels[:observed], None, observed=observed)


def test_the_pcd_output_holds_the_robot_fields_and_is_written_when_asked(tmp_path):
    assert "pcd" not in output_kinds() and output_kinds(png=False, formats=("pcd",)) == ("npz", "ply", "pcd", "kitti",
                                                                                         "pano")
    result = _completion()
    paths = output_paths(tmp_path, "00", "000001", ("pcd",))
    assert write_outputs(result, paths) == ["pcd"] and paths["pcd"] == tmp_path / "sequences/00/predictions/000001.pcd"
    arr = pcd.read_pcd_array(paths["pcd"])
    want = completion_cloud.completion_columns(result.points, result.labels, result.probs, result.generated())
    assert arr.dtype.names == completion_cloud.COLUMNS and same_columns(arr, want)
    assert arr["generated"].tolist() == [0] * 40 + [1] * 20
    assert OUTPUTS["pcd"].default is False


# -- bags out ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["o.mcap", "o.db3", "o.bag", "o_folder"])
def test_every_output_layout_reads_back_with_rosbags_and_a_rewrite_replaces_it_whole(tmp_path, name):
    path = tmp_path / name
    c = _completion()
    cols = completion_cloud.completion_columns(c.points, c.labels, c.probs, c.generated())
    cloud = pointcloud2.encode(cols, 0, "")
    msgs = [OutMessage("/a/completed", 10 + i, cloud, STAMP0 + i, "os_sensor") for i in range(3)]
    stale = temporary_path(path).with_name(temporary_path(path).name.replace(f".{os.getpid()}-", ".999999999-"))
    stale.mkdir()  # a writer killed mid-write (no such pid): its temporary folder is removed
    assert write_bag(path, ["/a/completed"], msgs[:2]) == 2
    assert write_bag(path, ["/a/completed"], msgs) == 3
    assert not stale.exists() and sorted(p.name for p in tmp_path.iterdir()) == [name]
    with AnyReader([path]) as reader:
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert [(topic, t) for topic, t, _ in got] == [("/a/completed", 10), ("/a/completed", 11), ("/a/completed", 12)]
    for i, (_, _, msg) in enumerate(got):
        assert pointcloud2._stamp_ns(msg) == STAMP0 + i and msg.header.frame_id == "os_sensor"
        arr = pointcloud2.decode_array(msg)
        assert [f.name for f in msg.fields] == list(completion_cloud.COLUMNS) and same_columns(arr, cols)


class StandInPipeline:
    """A pipeline stand-in: a completion that is a fixed function of the input (the observed
    points, then a quarter of them moved out by 10 %), so the test knows every output bit."""

    def __init__(self) -> None:
        self.manifest = {"weights_sha256": "stand-in"}
        self.support_gate = None
        self.precision = "fp32"

    def check_options(self, options):
        return SimpleNamespace(output_bytes=1)

    def complete(self, points, options, labels=None, progress=None):
        return stand_in_completion(points)


def stand_in_completion(points: np.ndarray) -> Completion:
    xyz = np.ascontiguousarray(points[:, :3])  # [N, 3]
    new = xyz[::4] * np.float32(1.1)
    pts = np.concatenate([xyz, new]).astype(np.float32)  # [M, 3]
    labels = (np.abs(pts[:, 0]).astype(np.int64) % 19) + 1
    probs = np.full((pts.shape[0], 20), 0.01, np.float32)
    probs[np.arange(pts.shape[0]), labels] = 0.81
    return Completion(pts, labels, probs, xyz, labels[: xyz.shape[0]], None, timings={"total_s": 0.0},
                      settings={"sampler": "stand-in", "steps": 0}, observed=xyz.shape[0])


def read_bag(path: Path) -> list[tuple[str, int, object, bytes]]:
    """Every message of ``path``: (topic, record time, deserialized message, serialized bytes)."""
    with AnyReader([path]) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype), bytes(raw)) for c, t, raw in reader.messages()]


def test_complete_a_bag_with_a_corrupt_message_into_an_out_bag_and_rerun(tmp_path, capsys, monkeypatch):
    """Four messages, the third with a point_step shorter than its fields: three complete, the
    third is recorded failed naming bag, topic and stamp; the output bag holds the four inputs as
    recorded and three completions with their header; a rerun skips the three and rewrites the
    same bag, byte for byte."""
    monkeypatch.setattr(dataset, "load_pipeline", lambda spec: StandInPipeline())
    store, data = store_of("ros2-sqlite3-folder"), scans(4)
    inputs = [cloud_message(store, ouster_points(s, 4), STAMP0 + i * 100_000_000, point_step=20 if i == 2 else None)
              for i, s in enumerate(data)]
    bag = write_input_bag(tmp_path / "drive", "ros2-sqlite3-folder",
                          [(TOPIC, 9_000 + i, m) for i, m in enumerate(inputs)])
    out, out_bag = tmp_path / "out", tmp_path / "completed.mcap"
    argv = _complete(bag, out, "--topic", TOPIC, "--out-bag", str(out_bag))
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert f"{bag} {TOPIC} @ 1700000000.200000000: field 't' ends at byte 24 (offset 20 + 4) but point_step is 20" in \
        captured.err
    assert "completed 3 scan(s), skipped 0 (done before), failed 1" in captured.err
    assert f"--out-bag {out_bag}: 3 completed PointCloud2 on {TOPIC}/completed, 4 input clouds" in captured.out
    got = read_bag(out_bag)
    assert [(t, log) for t, log, _, _ in got] == [(TOPIC, 9000), (f"{TOPIC}/completed", 9000), (TOPIC, 9001),
                                                  (f"{TOPIC}/completed", 9001), (TOPIC, 9002), (TOPIC, 9003),
                                                  (f"{TOPIC}/completed", 9003)]
    recorded = [m for t, _, m, _ in got if t == TOPIC]
    assert [bytes(m.data) == bytes(i.data) and m.point_step == i.point_step
            for m, i in zip(recorded, inputs)] == [True] * 4
    completed = [m for t, _, m, _ in got if t != TOPIC]
    for msg, i in zip(completed, (0, 1, 3)):
        assert pointcloud2._stamp_ns(msg) == STAMP0 + i * 100_000_000 and msg.header.frame_id == "os_sensor"
        want = stand_in_completion(data[i])
        cols = completion_cloud.completion_columns(want.points, want.labels, want.probs, want.generated())
        assert same_columns(pointcloud2.decode_array(msg), cols)
    first = out_bag.read_bytes()
    assert main(argv) == 1
    assert "completed 0 scan(s), skipped 3 (done before), failed 1" in capsys.readouterr().err
    assert out_bag.read_bytes() == first


# -- the bench figure's machinery ------------------------------------------------------------


def test_bench_bag_measures_listing_reading_and_the_completion_per_message(tmp_path):
    from diffssc_commands.bench_bag import measure_bag, synthetic_bags

    found = synthetic_bags(tmp_path, scans(1, points=5000)[0], 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ouster.mcap", "ouster_sqlite3"]
    for path in found.values():
        r = measure_bag(path, None, StandInPipeline(), repeats=2)
        assert (r["messages"], r["points"]) == (3, 5000)
        assert r["message_mb"] == round(64 * 79 * 48 / 2**20, 2)  # 64 rows of 79 points, 48 bytes each
        assert 0 < r["list_ms"] and 0 < r["read_ms"] and 0 < r["complete_ms"] and r["share"] > 0


def test_bench_bag_refuses_a_path_that_is_not_a_bag_before_loading_a_model(tmp_path, capsys):
    refused(["bench", "bag", "--bag", str(tmp_path / "scan.pcd"), "--model", str(tmp_path / "none")], capsys,
            f"--bag {tmp_path / 'scan.pcd'}: not a bag")


def test_the_base_install_refuses_an_out_bag_with_the_pip_hint_before_any_work(tmp_path, capsys, monkeypatch):
    from diffssc_runtime.io.bag_writer import check_out_bag

    bag, _ = simple_bag(tmp_path)
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(InputError, match=r"o.mcap: bag writers \(--out-bag\) need the 'formats' extra \(rosbags is not "
                                         r"installed\): pip install 'diffssc\[formats\]'"):
        check_out_bag(tmp_path / "o.mcap", bag)


def test_format_pcd_writes_the_pcd_of_a_scan_file_and_a_rerun_that_asks_for_it_redoes_the_scans_without_it(
        tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(dataset, "load_pipeline", lambda spec: StandInPipeline())
    folder = tmp_path / "scans"
    folder.mkdir()
    for i, s in enumerate(scans(2)):
        np.save(folder / f"{i:06d}.npy", s)
    out = tmp_path / "out"
    pcds = [out / "sequences" / "00" / "predictions" / f"{i:06d}.pcd" for i in range(2)]
    assert main(_complete(folder, out)) == 0 and not any(p.exists() for p in pcds)
    assert main(_complete(folder, out, "--format", "pcd")) == 0
    assert "completed 2 scan(s), skipped 0" in capsys.readouterr().out  # done before, but without the PCD
    want = stand_in_completion(scans(2)[1])
    cols = completion_cloud.completion_columns(want.points, want.labels, want.probs, want.generated())
    assert same_columns(pcd.read_pcd_array(pcds[1]), cols)
    assert main(_complete(folder, out, "--format", "pcd")) == 0
    assert "completed 0 scan(s), skipped 2" in capsys.readouterr().out
