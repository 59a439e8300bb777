"""``diffssc ros2 --model M [--input-topic /points] [--output-topic /points_completed]``: a ROS 2 node.

Subscribes to ``sensor_msgs/PointCloud2`` on ``--input-topic`` with the sensor-data QoS at depth
1 (best effort, keep last 1, volatile) and publishes each completion on ``--output-topic``
(reliable, keep last 1: RViz and reliable subscribers both match it) with the input message's
header, so stamp and frame id are the scan's. The fields are those of
:mod:`diffssc_runtime.io.completion_cloud` (x, y, z, label, rgb, prob, generated). The
completion runs on a worker thread (:class:`diffssc_runtime.ros2_node.LatestOnlyWorker`): the
subscription callback never waits for it, only the latest message waits, and the messages that
arrive during a completion are dropped and their count logged. Ctrl-C (or a ROS shutdown) stops
the worker, waits for a completion in progress, then destroys the node.

rclpy and the message packages come with a ROS 2 install (``source
/opt/ros/<distro>/setup.bash``), not from PyPI; they are imported here only, and their absence
is refused with that line. Every flag is checked and the model loaded before ``rclpy.init``.
"""

from __future__ import annotations

import argparse
import array
import re
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from diffssc_runtime.errors import InputError
from diffssc_runtime.io.optional import require
from diffssc_runtime.io.pointcloud2 import PointCloud2
from diffssc_runtime.model.sessions import SessionOptions
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.ros2_node import CompletedMessage, FrameHooks, LatestOnlyWorker, MessageCompleter
from diffssc_runtime.runs.dataset import open_model

from .complete import completion_options, sensor_settings

WHERE = "diffssc ros2"
#: A ROS 2 topic name without substitutions: tokens of letters, digits and underscores, not
#: starting with a digit, separated by single slashes; absolute (``/``), private (``~/``) or relative.
_TOPIC = re.compile(r"(~/|/)?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*", re.ASCII)
_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*", re.ASCII)
#: Seconds Ctrl-C waits for a completion in progress before the node is destroyed.
STOP_TIMEOUT_S = 30.0


def check_topic(name: str, flag: str) -> str:
    """``name`` if it is a valid ROS 2 topic name; ``InputError`` naming ``flag`` otherwise."""
    if not _TOPIC.fullmatch(name):
        raise InputError(f"{flag} {name!r} is not a ROS 2 topic name: tokens of letters, digits and underscores (not "
                         "starting with a digit) separated by single '/', e.g. /points or /os_cloud_node/points")
    return name


def check_topics(input_topic: str, output_topic: str) -> tuple[str, str]:
    """Both topic flags checked, and refused when they name the same topic (the node would
    complete its own output)."""
    inp, out = check_topic(input_topic, "--input-topic"), check_topic(output_topic, "--output-topic")
    if inp.lstrip("/") == out.lstrip("/"):
        raise InputError(f"--input-topic and --output-topic are both {inp!r}: the node would complete its own output "
                         "again and again; publish to another topic, e.g. --output-topic /points_completed")
    return inp, out


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS 2 node name; ``InputError`` naming ``--node-name`` otherwise."""
    if not _NODE_NAME.fullmatch(name):
        raise InputError(f"--node-name {name!r} is not a ROS 2 node name: letters, digits and underscores, not starting "
                         "with a digit (e.g. diffssc_completion)")
    return name


@dataclass(frozen=True)
class Ros:
    """The parts of rclpy and sensor_msgs the node uses."""

    rclpy: ModuleType
    node_class: type
    qos: ModuleType
    point_cloud2: type
    point_field: type
    shutdown_error: type[BaseException]


def import_ros() -> Ros:
    """rclpy, its QoS and executors modules and the PointCloud2 message types, or an
    ``InputError`` saying to source a ROS 2 install."""
    what = "ROS 2 nodes"
    rclpy = require("rclpy", what, WHERE)
    node = require("rclpy.node", what, WHERE)
    qos = require("rclpy.qos", what, WHERE)
    executors = require("rclpy.executors", what, WHERE)
    msgs = require("sensor_msgs.msg", what, WHERE)
    return Ros(rclpy, node.Node, qos, msgs.PointCloud2, msgs.PointField, executors.ExternalShutdownException)


def sensor_qos(ros: Ros) -> Any:
    """The subscription's QoS: the sensor-data profile (best effort, volatile) at depth 1."""
    q = ros.qos
    return q.QoSProfile(history=q.HistoryPolicy.KEEP_LAST, depth=1, reliability=q.ReliabilityPolicy.BEST_EFFORT,
                        durability=q.DurabilityPolicy.VOLATILE)


def output_qos(ros: Ros) -> Any:
    """The publisher's QoS: reliable, keep last 1, volatile (matches reliable and best-effort subscribers)."""
    q = ros.qos
    return q.QoSProfile(history=q.HistoryPolicy.KEEP_LAST, depth=1, reliability=q.ReliabilityPolicy.RELIABLE,
                        durability=q.DurabilityPolicy.VOLATILE)


def to_ros_message(cloud: PointCloud2, header: Any, ros: Ros) -> Any:
    """Our :class:`~diffssc_runtime.io.pointcloud2.PointCloud2` as a ``sensor_msgs.msg.PointCloud2``
    carrying ``header`` (the input message's: its stamp and frame id)."""
    data = array.array("B")
    data.frombytes(cloud.data)  # rclpy's fast path for uint8[] (a bytes object is checked value by value)
    msg = ros.point_cloud2()
    msg.header = header
    msg.height, msg.width = cloud.height, cloud.width
    msg.fields = [ros.point_field(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in cloud.fields]
    msg.is_bigendian, msg.is_dense = cloud.is_bigendian, cloud.is_dense
    msg.point_step, msg.row_step = cloud.point_step, cloud.row_step
    msg.data = data
    return msg


class CompletionNode:
    """The rclpy node: a PointCloud2 subscription feeding a :class:`LatestOnlyWorker`, whose
    completions go out on the publisher with the input's header."""

    def __init__(self, ros: Ros, name: str, input_topic: str, output_topic: str, completer: MessageCompleter) -> None:
        self.ros = ros
        self.node = ros.node_class(name)
        self.log = self.node.get_logger()
        self.publisher = self.node.create_publisher(ros.point_cloud2, output_topic, output_qos(ros))
        self.worker = LatestOnlyWorker(completer, self._publish, self.log, completer.name)
        self.subscription = self.node.create_subscription(ros.point_cloud2, input_topic, self.worker.submit,
                                                          sensor_qos(ros))

    def _publish(self, done: CompletedMessage, msg: Any) -> None:
        self.publisher.publish(to_ros_message(done.cloud, msg.header, self.ros))

    def close(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """Stop the worker (waiting up to ``timeout`` s for a completion in progress), then destroy the node."""
        self.worker.stop(timeout)
        self.node.destroy_node()


def _describe(args: argparse.Namespace, options: CompletionOptions, inp: str, out: str) -> str:
    settings = ", ".join(f"{k} {v}" for k, v in (("sampler", options.sampler), ("steps", options.steps)) if v is not None)
    return (f"completing {inp} -> {out} with {args.model} ({settings or 'the manifest settings'}; provider "
            f"{args.provider}); only the latest message is completed, the ones arriving meanwhile are dropped")


def ros2_main(args: argparse.Namespace) -> int:
    inp, out = check_topics(args.input_topic, args.output_topic)
    name = check_node_name(args.node_name)
    options = completion_options(args)
    frame, intensity_scale = sensor_settings(args)
    if frame.output == "model" and not frame.is_identity:
        raise InputError("--output-frame model: the node republishes each completion with its input's header, whose "
                         "frame id names the sensor's frame; drop --output-frame (the points go back to that frame)")
    SessionOptions(args.threads, args.provider)  # refuse bad --threads / --provider before any work
    ros = import_ros()
    pipe = open_model(args.model, args.threads, args.provider, load_gate=not args.no_gate, precision=args.precision,
                      cpu_arena=args.cpu_arena)
    pipe.check_options(options)
    completer = MessageCompleter(pipe, options, inp, FrameHooks(frame.to_model, frame.to_output), intensity_scale)
    ros.rclpy.init()
    node = None
    try:
        node = CompletionNode(ros, name, inp, out, completer)
        node.worker.start()
        node.log.info(_describe(args, options, inp, out))
        ros.rclpy.spin(node.node)
    except (KeyboardInterrupt, ros.shutdown_error):
        pass  # Ctrl-C or a ROS shutdown: stop below
    finally:
        if node is not None:
            node.close()
        ros.rclpy.try_shutdown()
    return 0
