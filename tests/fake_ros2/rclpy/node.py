"""Fake ``rclpy.node``: ``Node`` with subscriptions, publishers (recording what they publish) and a logger."""

from __future__ import annotations

import threading
from typing import Any, Callable

import rclpy
from rclpy.qos import QoSProfile


class Logger:
    """Records ``(level, message)``; thread-safe like rcutils' logger."""

    def __init__(self) -> None:
        self.records: list[tuple[str, str]] = []
        self._lock = threading.Lock()

    def _log(self, level: str, message: str) -> bool:
        with self._lock:
            self.records.append((level, str(message)))
        return True

    def debug(self, message: str) -> bool:
        return self._log("debug", message)

    def info(self, message: str) -> bool:
        return self._log("info", message)

    def warning(self, message: str) -> bool:
        return self._log("warning", message)

    def error(self, message: str) -> bool:
        return self._log("error", message)


class Subscription:
    def __init__(self, msg_type: type, topic: str, callback: Callable[[Any], None], qos_profile: QoSProfile) -> None:
        self.msg_type, self.topic, self.callback, self.qos_profile = msg_type, topic, callback, qos_profile


class Publisher:
    def __init__(self, node: Node, msg_type: type, topic: str, qos_profile: QoSProfile) -> None:
        self.node, self.msg_type, self.topic, self.qos_profile = node, msg_type, topic, qos_profile
        self.published: list[Any] = []
        self.threads: list[str] = []
        self.sent = threading.Condition()

    def publish(self, msg: Any) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"Expected {self.msg_type}, got {type(msg)}")
        if self.node.destroyed:
            raise RuntimeError("publisher's context is invalid (the node was destroyed)")
        with self.sent:
            self.published.append(msg)
            self.threads.append(threading.current_thread().name)
            self.sent.notify_all()

    def wait_for(self, count: int, timeout: float = 10.0) -> bool:
        """Test helper: wait until ``count`` messages were published."""
        with self.sent:
            return self.sent.wait_for(lambda: len(self.published) >= count, timeout)


class Node:
    def __init__(self, node_name: str, **kwargs: Any) -> None:
        if not rclpy.ok():
            raise RuntimeError("rclpy.init() has not been called")
        self.name = node_name
        self.subscriptions: list[Subscription] = []
        self.publishers: list[Publisher] = []
        self.logger = Logger()
        self.destroyed = False
        rclpy.NODES.append(self)

    def _check_qos(self, qos_profile: Any) -> None:
        if not isinstance(qos_profile, (QoSProfile, int)):
            raise TypeError(f"qos_profile must be a QoSProfile or a depth, got {type(qos_profile)}")

    def create_subscription(self, msg_type: type, topic: str, callback: Callable[[Any], None], qos_profile: Any,
                            **kwargs: Any) -> Subscription:
        self._check_qos(qos_profile)
        sub = Subscription(msg_type, topic, callback, qos_profile)
        self.subscriptions.append(sub)
        return sub

    def create_publisher(self, msg_type: type, topic: str, qos_profile: Any, **kwargs: Any) -> Publisher:
        self._check_qos(qos_profile)
        pub = Publisher(self, msg_type, topic, qos_profile)
        self.publishers.append(pub)
        return pub

    def get_logger(self) -> Logger:
        return self.logger

    def destroy_node(self) -> None:
        self.destroyed = True
