"""Fake ``rclpy.qos``: ``QoSProfile`` and the policies the node sets."""

from __future__ import annotations

from enum import IntEnum


class HistoryPolicy(IntEnum):
    SYSTEM_DEFAULT, KEEP_LAST, KEEP_ALL = 0, 1, 2


class ReliabilityPolicy(IntEnum):
    SYSTEM_DEFAULT, RELIABLE, BEST_EFFORT = 0, 1, 2


class DurabilityPolicy(IntEnum):
    SYSTEM_DEFAULT, TRANSIENT_LOCAL, VOLATILE = 0, 1, 2


class QoSProfile:
    __slots__ = ("history", "depth", "reliability", "durability")

    def __init__(self, history: HistoryPolicy | None = None, depth: int | None = None,
                 reliability: ReliabilityPolicy | None = None, durability: DurabilityPolicy | None = None) -> None:
        if history is None and depth is None:
            raise ValueError("History and/or depth settings are required.")
        self.history = HistoryPolicy.KEEP_LAST if history is None else history
        self.depth = 10 if depth is None else depth
        self.reliability = ReliabilityPolicy.RELIABLE if reliability is None else reliability
        self.durability = DurabilityPolicy.VOLATILE if durability is None else durability


qos_profile_sensor_data = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                                     reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
