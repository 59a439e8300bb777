"""The ROS 2 node's logic without ROS: one PointCloud2 in, its completion out, latest message only.

``diffssc ros2`` (``diffssc_commands.ros2``) binds this to rclpy; everything here is plain
Python + numpy, so it is tested without a ROS install.

* :class:`MessageCompleter` turns one ``sensor_msgs/PointCloud2`` (rclpy's, rosbags' or
  :class:`~diffssc_runtime.io.pointcloud2.PointCloud2`) into the completion's PointCloud2
  (:mod:`~diffssc_runtime.io.completion_cloud` fields: x, y, z, label, rgb, prob, generated)
  with the input's stamp and frame id. :class:`FrameHooks` is where a sensor-to-model frame
  transform plugs in (identity by default).
* :class:`LatestOnlyWorker` runs those completions one at a time on its own thread. The
  subscription callback only hands a message over (:meth:`LatestOnlyWorker.submit`, never
  blocking); at most one message waits (depth 1), so a message that arrives while a completion
  runs replaces the waiting one, which is dropped and counted. After each completion that had
  drops, one warning gives their count (so the log grows by at most one line per completion,
  however fast the sensor is). A message that cannot be completed is logged by its topic and
  stamp and skipped; the next one is completed as usual.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from .errors import DiffsscError
from .io import pointcloud2
from .io.completion_cloud import completion_columns
from .options import CompletionOptions

if TYPE_CHECKING:
    from .pipeline import Completion


class NodeLog(Protocol):
    """What the worker logs through (rclpy's ``node.get_logger()`` has these methods)."""

    def info(self, message: str) -> Any: ...

    def warning(self, message: str) -> Any: ...

    def error(self, message: str) -> Any: ...


class Completer(Protocol):
    """What completes a scan: a loaded ``Pipeline`` (``runs.dataset.open_model``)."""

    def complete(self, points: np.ndarray, options: CompletionOptions | None = None) -> Completion: ...


def _identity(points: np.ndarray) -> np.ndarray:
    return points


@dataclass(frozen=True)
class FrameHooks:
    """The sensor frame around a completion (the place ``--extrinsics`` / ``--sensor-height``
    plug in; identity by default).

    Attributes:
        to_model: the decoded scan ``[N, 4]`` (or ``[N, 3]`` without intensity) in the sensor's
            frame -> the model's frame (KITTI velodyne: x forward, z up, 1.73 m above the road).
        to_input: the completed points ``[M, 3]`` in the model's frame -> the frame the output is
            published in (the input's, whose frame id the output header carries).
    """

    to_model: Callable[[np.ndarray], np.ndarray] = _identity
    to_input: Callable[[np.ndarray], np.ndarray] = _identity


@dataclass(frozen=True)
class CompletedMessage:
    """One message's completion: the ``cloud`` to publish, and what the log line reports."""

    cloud: pointcloud2.PointCloud2
    points_in: int
    points_out: int
    seconds: float


def message_name(topic: str, msg: Any) -> str:
    """``TOPIC message at stamp SEC.NANOSEC``: how the log names one message."""
    stamp = pointcloud2._stamp_ns(msg)  # noqa: SLF001 - the codec's one reading of a header stamp
    if stamp is None:
        return f"{topic} message (no stamp)"
    sec, nsec = divmod(int(stamp), 1_000_000_000)
    return f"{topic} message at stamp {sec}.{nsec:09d}"


class MessageCompleter:
    """Completes PointCloud2 messages of one topic with a loaded pipeline.

    Args:
        pipe: the loaded model (``Pipeline`` or ``LidiffPipeline``).
        options: the completion settings (validated; checked against the model by the caller).
        topic: the input topic (it names messages in the log).
        frame: the sensor-frame hooks (identity: the input is taken to be in KITTI's frame).
        intensity_scale: the factor from the stored intensity to remission; None reads it from the
            field's type and range (``io.cloud.remission_scale``).
    """

    def __init__(self, pipe: Completer, options: CompletionOptions, topic: str, frame: FrameHooks = FrameHooks(),
                 intensity_scale: float | None = None) -> None:
        self.pipe, self.options, self.topic = pipe, options, topic
        self.frame, self.intensity_scale = frame, intensity_scale

    def name(self, msg: Any) -> str:
        """How the log names ``msg``."""
        return message_name(self.topic, msg)

    def __call__(self, msg: Any) -> CompletedMessage:
        """Decode ``msg``, complete it and encode the completion with the input's stamp and frame id."""
        t0 = time.perf_counter()
        scan = pointcloud2.decode(msg, self.name(msg))
        points = self.frame.to_model(scan.as_array(self.intensity_scale))  # [N, 4] model frame
        result = self.pipe.complete(points, self.options)
        xyz = self.frame.to_input(result.points)  # [M, 3] output frame
        columns = completion_columns(xyz, result.labels, result.probs, result.generated())
        cloud = pointcloud2.encode(columns, scan.stamp_ns or 0, scan.frame_id or "")
        return CompletedMessage(cloud, int(scan.points.shape[0]), int(result.points.shape[0]),
                                time.perf_counter() - t0)


@dataclass
class WorkerCounts:
    """Messages so far: ``received`` by the callback, ``completed`` and published, ``dropped``
    (replaced while waiting, or waiting at shutdown), ``failed`` (could not be completed)."""

    received: int = 0
    completed: int = 0
    dropped: int = 0
    failed: int = 0

    def report(self) -> str:
        return (f"{self.received} received, {self.completed} completed, {self.dropped} dropped "
                f"(arrived during a completion), {self.failed} failed")


@dataclass(eq=False)
class LatestOnlyWorker:
    """A completion thread fed with the latest message only (depth 1).

    Args:
        process: ``process(msg) -> CompletedMessage`` (a :class:`MessageCompleter`).
        publish: ``publish(completed, msg)``: sends the completion, with ``msg``'s header.
        log: where messages go (rclpy's node logger).
        name: ``name(msg) -> str``, how a message is named in the log.
    """

    process: Callable[[Any], CompletedMessage]
    publish: Callable[[CompletedMessage, Any], None]
    log: NodeLog
    name: Callable[[Any], str] = lambda msg: "message"
    counts: WorkerCounts = field(default_factory=WorkerCounts)

    def __post_init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: Any = None
        self._stopping = False
        self._unreported = 0  # drops since the last warning
        self._thread = threading.Thread(target=self._run, name="diffssc-completion", daemon=True)

    # -- the subscription side ------------------------------------------------------------

    def start(self) -> None:
        """Start the completion thread."""
        self._thread.start()

    def submit(self, msg: Any) -> None:
        """Hand ``msg`` over (the subscription callback; returns at once). A message still
        waiting is dropped for it."""
        with self._cond:
            if self._stopping:
                return
            self.counts.received += 1
            if self._pending is not None:
                self._drop()
            self._pending = msg
            self._cond.notify()

    def stop(self, timeout: float = 30.0) -> bool:
        """Stop taking messages, drop the waiting one and wait up to ``timeout`` s for a completion
        in progress to end (it is not published). Returns whether the thread has ended."""
        with self._cond:
            self._stopping = True
            if self._pending is not None:
                self._drop()
                self._pending = None
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        ended = not self._thread.is_alive()
        if not ended:
            self.log.warning(f"the completion in progress did not end within {timeout:g} s; leaving it unpublished")
        self.log.info(f"stopped: {self.counts.report()}")
        return ended

    @property
    def running(self) -> bool:
        """Whether the completion thread is alive."""
        return self._thread.is_alive()

    # -- the completion thread ------------------------------------------------------------

    def _drop(self) -> None:
        self.counts.dropped += 1
        self._unreported += 1

    def _take(self) -> Any:
        """The next message, or None once stopping."""
        with self._cond:
            while self._pending is None and not self._stopping:
                self._cond.wait()
            if self._stopping:
                return None
            msg, self._pending = self._pending, None
            return msg

    def _run(self) -> None:
        while (msg := self._take()) is not None:
            done = self._complete(msg)
            with self._cond:
                if self._stopping:
                    return  # shutting down: the completion is not published
            if done is not None:
                self._publish(done, msg)
            self._report_drops(done)

    def _publish(self, done: CompletedMessage, msg: Any) -> None:
        try:
            self.publish(done, msg)
        except Exception as exc:  # noqa: BLE001 - a failed publish is logged; the node goes on
            self.log.error(f"{self.name(msg)}: publishing the completion failed: {type(exc).__name__}: {exc}\n"
                           f"{traceback.format_exc()}")
            return
        self.counts.completed += 1
        self.log.info(f"{self.name(msg)}: {done.points_in} points in -> {done.points_out} out in {done.seconds:.2f} s")

    def _complete(self, msg: Any) -> CompletedMessage | None:
        """``process(msg)``, or None (logged, counted) when the message cannot be completed."""
        try:
            return self.process(msg)
        except Exception as exc:  # noqa: BLE001 - one bad message never stops the node
            self.counts.failed += 1
            name = self.name(msg)
            if isinstance(exc, DiffsscError):
                text = str(exc)
                self.log.error(f"{text if name in text else f'{name}: {text}'}; message skipped")
            else:
                self.log.error(f"{name}: {type(exc).__name__}: {exc}; message skipped\n{traceback.format_exc()}")
            return None

    def _report_drops(self, done: CompletedMessage | None) -> None:
        with self._cond:
            count, self._unreported = self._unreported, 0
            total = self.counts.dropped
        if count:
            took = f" (a completion takes {done.seconds:.2f} s)" if done is not None else ""
            self.log.warning(f"dropped {count} message(s) that arrived during the last completion{took}; "
                             f"{total} dropped in all. Only the latest message is completed (depth 1)")


__all__ = ["CompletedMessage", "FrameHooks", "LatestOnlyWorker", "MessageCompleter", "NodeLog", "WorkerCounts",
           "message_name"]
