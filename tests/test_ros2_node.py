"""``diffssc ros2``: the node's logic (``diffssc_runtime.ros2_node``: latest message only, drops
counted and logged, bad messages skipped by name, a clean stop) and its rclpy binding
(``diffssc_commands.ros2``: QoS, the worker thread, the input header on the output, Ctrl-C),
against the fake rclpy of ``tests/fake_ros2`` (rclpy comes with a ROS 2 install and cannot be
installed here; the live node has not been run)."""

from __future__ import annotations

import array
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import refused, small_scan

from diffssc.cli import main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import classes, pointcloud2
from diffssc_runtime.io.completion_cloud import COLUMNS, completion_columns, unpack_rgb
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.pipeline import Completion
from diffssc_runtime.ros2_node import CompletedMessage, FrameHooks, LatestOnlyWorker, MessageCompleter
from diffssc_runtime.runs.dataset import open_model

REPO = Path(__file__).resolve().parents[1]
STUDENT = REPO / "models" / "diffssc-synth-cpu" / "students" / "s2"
FAKE_ROS = Path(__file__).resolve().parent / "fake_ros2"
FAKE_PACKAGES = ("rclpy", "sensor_msgs", "std_msgs", "builtin_interfaces")
TOPIC = "/os_cloud_node/points"


# -- helpers ---------------------------------------------------------------------------------


class Log:
    """A node logger that records (level, message)."""

    def __init__(self) -> None:
        self.records: list[tuple[str, str]] = []

    def info(self, message: str) -> None:
        self.records.append(("info", message))

    def warning(self, message: str) -> None:
        self.records.append(("warning", message))

    def error(self, message: str) -> None:
        self.records.append(("error", message))

    def lines(self, level: str) -> list[str]:
        return [m for lv, m in self.records if lv == level]


class StubPipe:
    """A pipeline stand-in: ``complete`` returns the scan, then each point 1 m higher as a
    generated one (class 9, road); it waits on ``gate`` when one is set; ``fail`` raises."""

    def __init__(self, gate: threading.Event | None = None, fail: BaseException | None = None) -> None:
        self.gate, self.fail = gate, fail
        self.calls: list[np.ndarray] = []
        self.started = threading.Event()

    def check_options(self, options: CompletionOptions) -> None:
        """Like ``Pipeline.check_options``: nothing to refuse."""

    def complete(self, points: np.ndarray, options: CompletionOptions | None = None) -> Completion:
        self.calls.append(points.copy())
        self.started.set()
        if self.gate is not None:
            assert self.gate.wait(10), "the test never opened the gate"
        if self.fail is not None:
            raise self.fail
        xyz = points[:, :3].astype(np.float32)  # [N, 3]
        pts = np.concatenate([xyz, xyz + np.float32([0, 0, 1])])  # [2N, 3]
        labels = np.full(pts.shape[0], 9, np.int64)
        probs = np.full((pts.shape[0], classes.NUM_CLASSES), 0.01, np.float32)
        probs[:, 9] = 0.81
        return Completion(pts, labels, probs, xyz, labels[: len(xyz)], None, observed=len(xyz))


def ouster_cloud(seed: int = 0, stamp_ns: int = 12_000_000_005, n: int = 400) -> pointcloud2.PointCloud2:
    """An Ouster-like PointCloud2 (x, y, z, intensity float32, t uint32, reflectivity, ring,
    ambient uint16, range uint32, padded to 48 bytes), every 10th point a NaN (no return)."""
    scan = small_scan(seed)[:n]  # [n, 4]
    xyz = scan[:, :3].copy()
    xyz[::10] = np.nan
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": scan[:, 3] * np.float32(255),
            "t": np.arange(n, dtype=np.uint32), "reflectivity": np.arange(n, dtype=np.uint16),
            "ring": (np.arange(n) % 16).astype(np.uint16), "ambient": np.zeros(n, np.uint16),
            "range": np.zeros(n, np.uint32)}
    return pointcloud2.encode(cols, stamp_ns, "os_sensor", point_step=48)


def wait_until(condition: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def worker_of(process: Any) -> tuple[LatestOnlyWorker, list, Log]:
    published: list = []
    log = Log()
    worker = LatestOnlyWorker(process, lambda done, msg: published.append(msg), log, getattr(process, "name", str))
    worker.start()
    return worker, published, log


# -- the worker: latest message only ----------------------------------------------------------


def test_messages_arriving_during_a_completion_are_dropped_for_the_latest_and_counted_once():
    gate, started = threading.Event(), threading.Event()

    def process(msg: str) -> CompletedMessage:
        started.set()
        if msg == "a":
            assert gate.wait(10)
        return CompletedMessage(pointcloud2.encode({"x": np.zeros(1, np.float32)}), 1, 1, 0.5)

    worker, published, log = worker_of(process)
    worker.submit("a")
    assert started.wait(10)
    t0 = time.perf_counter()
    for msg in "bcd":  # while "a" is being completed
        worker.submit(msg)
    assert time.perf_counter() - t0 < 1.0  # the callback never waits for the completion (blocked for 10 s)
    assert (worker.counts.received, worker.counts.dropped) == (4, 2)  # b and c replaced, d waits
    gate.set()
    wait_until(lambda: len(published) == 2)
    assert published == ["a", "d"]
    warnings = log.lines("warning")
    assert len(warnings) == 1 and "dropped 2 message(s) that arrived during the last completion" in warnings[0]
    assert "(a completion takes 0.50 s); 2 dropped in all" in warnings[0]
    assert worker.stop(5)
    assert not worker.running
    assert "stopped: 4 received, 2 completed, 2 dropped (arrived during a completion), 0 failed" in log.lines("info")[-1]


def test_stop_waits_for_the_completion_in_progress_publishes_nothing_more_and_ends_the_thread():
    gate = threading.Event()
    pipe = StubPipe(gate)
    worker, published, log = worker_of(MessageCompleter(pipe, CompletionOptions(), TOPIC))
    worker.submit(ouster_cloud(0))
    assert pipe.started.wait(10)
    worker.submit(ouster_cloud(1))  # waiting: dropped by the stop
    threading.Timer(0.2, gate.set).start()
    t0 = time.perf_counter()
    assert worker.stop(5)  # Ctrl-C while a completion runs: it ends, unpublished
    assert time.perf_counter() - t0 >= 0.15
    assert not worker.running and published == [] and len(pipe.calls) == 1
    worker.submit(ouster_cloud(2))  # a late callback after the stop is ignored
    assert (worker.counts.received, worker.counts.dropped, worker.counts.completed) == (2, 1, 0)


def test_a_stop_that_times_out_says_so_and_leaves_the_completion_unpublished():
    gate = threading.Event()
    pipe = StubPipe(gate)
    worker, published, log = worker_of(MessageCompleter(pipe, CompletionOptions(), TOPIC))
    worker.submit(ouster_cloud(0))
    assert pipe.started.wait(10)
    assert not worker.stop(0.05)
    assert "the completion in progress did not end within 0.05 s; leaving it unpublished" in log.lines("warning")
    gate.set()
    wait_until(lambda: not worker.running)
    assert published == []


def test_a_message_that_cannot_be_completed_is_logged_by_topic_and_stamp_and_the_next_one_completes():
    pipe = StubPipe()
    worker, published, log = worker_of(MessageCompleter(pipe, CompletionOptions(), TOPIC))
    no_xyz = pointcloud2.encode({"intensity": np.ones(5, np.float32)}, 7_000_000_042, "os_sensor")
    worker.submit(no_xyz)
    wait_until(lambda: worker.counts.failed == 1)
    worker.submit(ouster_cloud(0))
    wait_until(lambda: len(published) == 1)
    pipe.fail = RuntimeError("onnxruntime ran out of memory")
    worker.submit(ouster_cloud(1, stamp_ns=8_000_000_000))
    wait_until(lambda: worker.counts.failed == 2)
    worker.stop(5)
    errors = log.lines("error")
    assert errors[0].startswith(f"{TOPIC} message at stamp 7.000000042: the PointCloud2 has no field x, y, z")
    assert errors[0].endswith("; message skipped") and "Traceback" not in errors[0]
    assert errors[1].startswith(f"{TOPIC} message at stamp 8.000000000: RuntimeError: onnxruntime ran out of memory")
    assert "Traceback" in errors[1]  # an unexpected error keeps its traceback for the bug report
    assert published == [published[0]] and worker.counts.completed == 1


# -- one message -> its completion ------------------------------------------------------------


def test_the_completion_message_has_the_input_stamp_frame_id_and_the_completion_fields():
    pipe = StubPipe()
    shift = np.float32([0, 0, 1.73])
    frame = FrameHooks(to_model=lambda p: p + np.concatenate([shift, [0]]).astype(np.float32)[: p.shape[1]],
                       to_input=lambda p: p - shift)
    msg = ouster_cloud(0, stamp_ns=1_700_000_000_123_456_789)
    done = MessageCompleter(pipe, CompletionOptions(), TOPIC, frame)(msg)
    scan = pointcloud2.decode(msg)  # the NaN rows dropped, intensity float up to 255 -> / 255
    fed = pipe.calls[0]
    assert np.array_equal(fed[:, :3], scan.points + shift) and np.allclose(fed[:, 3], scan.intensity / 255)
    out = done.cloud
    assert (out.stamp_ns, out.frame_id) == (1_700_000_000_123_456_789, "os_sensor")
    assert tuple(f.name for f in out.fields) == COLUMNS
    arr = pointcloud2.decode_array(out)
    n = scan.points.shape[0]
    back = np.stack([arr["x"], arr["y"], arr["z"]], 1)[:n]  # [n, 3] back in the input frame (+ 1.73 - 1.73)
    assert np.allclose(back, scan.points, rtol=0, atol=1e-6) and not np.allclose(back, scan.points + shift)
    assert np.array_equal(arr["generated"], np.repeat(np.uint8([0, 1]), n))
    assert set(arr["label"].tolist()) == {int(classes.to_raw(np.array([9]))[0])}
    assert np.allclose(arr["prob"], 0.81)
    assert np.array_equal(unpack_rgb(arr["rgb"])[0], classes.colors_rgb(np.array([9]))[0])
    assert (done.points_in, done.points_out) == (n, 2 * n)


@pytest.fixture(scope="module")
def student():
    """The shipped student, loaded once (about 1 s)."""
    return open_model(STUDENT)


def test_a_message_completes_to_the_bytes_of_its_scan_completed_directly(student):
    scan = small_scan(3)[::4]  # [N, 4] remission in [0, 1]
    cols = {"x": scan[:, 0], "y": scan[:, 1], "z": scan[:, 2], "intensity": scan[:, 3]}
    msg = pointcloud2.encode(cols, 5, "velodyne", point_step=32)
    options = CompletionOptions(seed=3, num_points=2000)
    done = MessageCompleter(student, options, TOPIC)(msg)
    direct = student.complete(scan, options)
    expected = pointcloud2.encode(completion_columns(direct.points, direct.labels, direct.probs, direct.generated()))
    assert done.cloud.data == expected.data and done.cloud.fields == expected.fields


# -- the command, against the fake rclpy ------------------------------------------------------


@pytest.fixture
def ros(monkeypatch):
    """The fake rclpy and message packages first on sys.path (removed from sys.modules after)."""
    monkeypatch.syspath_prepend(str(FAKE_ROS))
    yield _fresh_rclpy()
    _forget_fake_modules()


def _forget_fake_modules() -> None:
    for name in [m for m in sys.modules if m.split(".")[0] in FAKE_PACKAGES]:
        del sys.modules[name]


def _fresh_rclpy() -> Any:
    _forget_fake_modules()
    import rclpy

    return rclpy


def ros_message(cloud: pointcloud2.PointCloud2) -> Any:
    """``cloud`` as the fake ``sensor_msgs.msg.PointCloud2`` a driver would publish."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    from diffssc_commands.ros2 import import_ros, to_ros_message

    sec, nsec = divmod(cloud.stamp_ns, 1_000_000_000)
    return to_ros_message(cloud, Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=cloud.frame_id), import_ros())


def _node_args(*extra: str) -> list[str]:
    return ["ros2", "--model", str(STUDENT), "--input-topic", TOPIC, "--points", "2000", *extra]


def test_without_rclpy_the_node_is_refused_with_the_ros_install_to_source(monkeypatch, capsys):
    for name in FAKE_PACKAGES:
        monkeypatch.setitem(sys.modules, name, None)  # `import rclpy` raises ImportError
    err = refused(["ros2", "--model", "no/such/model"], capsys, "diffssc ros2: ROS 2 nodes need rclpy",
                  "which comes with a ROS 2 install, not PyPI: source /opt/ros/<distro>/setup.bash")
    assert "no/such/model" not in err  # refused before the model is looked at


@pytest.mark.parametrize("flags, needles", [
    (["--input-topic", "points with space"], ["--input-topic 'points with space' is not a ROS 2 topic name"]),
    (["--output-topic", "/points/"], ["--output-topic '/points/' is not a ROS 2 topic name"]),
    (["--input-topic", "/1points"], ["--input-topic '/1points' is not a ROS 2 topic name"]),
    (["--input-topic", "/points", "--output-topic", "points"], ["--input-topic and --output-topic are both",
                                                               "the node would complete its own output"]),
    (["--node-name", "my-node"], ["--node-name 'my-node' is not a ROS 2 node name"]),
    (["--steps", "0"], ["--steps"]),
    (["--threads", "999"], ["--threads must be an integer between 1 and"]),
    (["--sensor-height", "-3"], ["--sensor-height"]),
    (["--extrinsics", "1,2,3"], ["--extrinsics"]),
    (["--intensity-scale", "0"], ["--intensity-scale"]),
    (["--sensor-height", "1.0", "--output-frame", "model"], ["--output-frame model: the node republishes"]),
])
def test_bad_flags_are_refused_before_ros_starts(ros, capsys, flags, needles):
    refused(["ros2", "--model", str(STUDENT), *flags], capsys, *needles)
    assert ros.CALLS == []  # rclpy.init never ran


def test_a_model_that_cannot_run_the_settings_is_refused_before_ros_starts(ros, capsys):
    refused(_node_args("--steps", "100000"), capsys, "--steps")
    assert ros.CALLS == []


def _spin_sending(ros: Any, messages: list[Any], after_each: Any) -> list[float]:
    """Make the fake spin deliver ``messages`` to the node's subscription, calling
    ``after_each(node, i)`` after each, then Ctrl-C; returns each callback's duration."""
    took: list[float] = []

    def spin(node: Any) -> None:
        (sub,) = node.subscriptions
        for i, msg in enumerate(messages):
            t0 = time.perf_counter()
            sub.callback(msg)
            took.append(time.perf_counter() - t0)
            after_each(node, i)
        raise KeyboardInterrupt

    ros.SPIN = spin
    return took


def test_the_node_completes_each_message_on_its_worker_thread_and_republishes_it_with_the_input_header(
        ros, student, monkeypatch, capsys):
    monkeypatch.setattr("diffssc_commands.ros2.open_model", lambda *a, **k: student)  # loaded once per module
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    messages = [ros_message(ouster_cloud(i, stamp_ns=(i + 1) * 1_000_000_000 + i)) for i in range(2)]
    took = _spin_sending(ros, messages, lambda node, i: node.publishers[0].wait_for(i + 1))
    assert main(_node_args("--output-topic", "/points_completed", "--node-name", "completion")) == 0
    (node,) = ros.NODES
    (sub,), (pub,) = node.subscriptions, node.publishers
    assert (node.name, sub.topic, sub.msg_type, pub.topic, pub.msg_type) == (
        "completion", TOPIC, PointCloud2, "/points_completed", PointCloud2)
    q = sub.qos_profile
    assert (q.history, q.depth, q.reliability, q.durability) == (
        HistoryPolicy.KEEP_LAST, 1, ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)
    assert (pub.qos_profile.depth, pub.qos_profile.reliability) == (1, ReliabilityPolicy.RELIABLE)
    assert len(pub.published) == 2 and pub.threads == ["diffssc-completion"] * 2
    for msg, out in zip(messages, pub.published):
        assert out.header is msg.header  # stamp and frame id are the scan's
        assert isinstance(out.data, array.array) and out.data.typecode == "B"  # rclpy's fast path
        assert [f.name for f in out.fields] == list(COLUMNS)
        assert pointcloud2.decode(out).points.shape[0] == out.width > pointcloud2.decode(msg).points.shape[0]
    assert max(took) < 0.2  # the callback hands the message over and returns (a completion takes 0.3 s or more)
    assert node.destroyed and ros.CALLS == ["init", "spin", "shutdown"]
    assert not [t for t in threading.enumerate() if t.name == "diffssc-completion"]
    info = [m for lv, m in node.logger.records if lv == "info"]
    assert info[0].startswith(f"completing {TOPIC} -> /points_completed with {STUDENT}")
    assert f"{TOPIC} message at stamp 1.000000000: 360 points in ->" in info[1]
    assert info[-1] == "stopped: 2 received, 2 completed, 0 dropped (arrived during a completion), 0 failed"


def test_a_burst_during_a_completion_is_dropped_to_the_latest_and_the_count_logged(ros, monkeypatch):
    gate = threading.Event()
    pipe = StubPipe(gate)
    monkeypatch.setattr("diffssc_commands.ros2.open_model", lambda *a, **k: pipe)
    messages = [ros_message(ouster_cloud(0, stamp_ns=i + 1)) for i in range(5)]

    def after_each(node: Any, i: int) -> None:
        if i == 0:
            assert pipe.started.wait(10)  # the first is being completed; 2-5 arrive meanwhile
        if i == 4:
            gate.set()
            assert node.publishers[0].wait_for(2)

    _spin_sending(ros, messages, after_each)
    assert main(_node_args()) == 0
    (node,) = ros.NODES
    assert [m.header for m in node.publishers[0].published] == [messages[0].header, messages[4].header]
    warnings = [m for lv, m in node.logger.records if lv == "warning"]
    assert len(warnings) == 1 and warnings[0].startswith("dropped 3 message(s) that arrived during the last completion")


@pytest.mark.parametrize("how", ["ctrl-c", "ros shutdown"])
def test_a_stop_during_a_completion_waits_for_it_publishes_nothing_and_shuts_down(ros, monkeypatch, how):
    from rclpy.executors import ExternalShutdownException

    gate = threading.Event()
    pipe = StubPipe(gate)
    monkeypatch.setattr("diffssc_commands.ros2.open_model", lambda *a, **k: pipe)

    def spin(node: Any) -> None:
        node.subscriptions[0].callback(ros_message(ouster_cloud(0)))
        assert pipe.started.wait(10)
        threading.Timer(0.2, gate.set).start()  # the completion ends after the stop began
        raise KeyboardInterrupt if how == "ctrl-c" else ExternalShutdownException()

    ros.SPIN = spin
    assert main(_node_args()) == 0
    (node,) = ros.NODES
    assert node.publishers[0].published == [] and len(pipe.calls) == 1
    assert not [m for lv, m in node.logger.records if lv == "error"]  # nothing published to a destroyed node
    assert node.destroyed and ros.CALLS[-1] == "shutdown"
    assert not [t for t in threading.enumerate() if t.name == "diffssc-completion"]


def test_the_message_conversion_round_trips_every_field_through_the_codec(ros):
    cloud = ouster_cloud(2, stamp_ns=3_000_000_007)
    msg = ros_message(cloud)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (3, 7, "os_sensor")
    assert bytes(msg.data) == cloud.data and msg.point_step == 48
    back = pointcloud2.decode_array(msg)
    ref = pointcloud2.decode_array(cloud)
    assert back.tobytes() == ref.tobytes() and back.dtype == ref.dtype


def test_a_truncated_rclpy_message_is_refused_by_the_codec(ros):
    msg = ros_message(ouster_cloud(0))
    msg.data.pop()  # rclpy's uint8[] is an array.array: its length is checked like bytes
    with pytest.raises(InputError, match="m: the data holds 19199 bytes, but row_step x height"):
        pointcloud2.decode(msg, "m")


def test_the_sensor_flags_reach_the_nodes_completer(ros, student, monkeypatch):
    monkeypatch.setattr("diffssc_commands.ros2.open_model", lambda *a, **k: student)
    import diffssc_commands.ros2 as command

    made = []
    real = command.MessageCompleter
    monkeypatch.setattr(command, "MessageCompleter", lambda *a, **k: made.append((a, k)) or real(*a, **k))
    _spin_sending(ros, [], lambda node, i: None)
    assert main(_node_args("--sensor-height", "1.0", "--intensity-scale", "0.5")) == 0
    (args, _), = made
    frame, scale = args[3], args[4]
    road = np.array([[5.0, 0.0, -1.0, 0.2]], np.float32)  # the road under a sensor mounted 1 m high
    assert np.allclose(frame.to_model(road)[0, :3], [5.0, 0.0, -1.73], atol=1e-6) and scale == 0.5
    assert np.allclose(frame.to_input(frame.to_model(road)[:, :3]), road[:, :3], atol=1e-6)
