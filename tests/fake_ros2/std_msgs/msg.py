"""Fake ``std_msgs.msg``: ``Header``."""

from builtin_interfaces.msg import Time


class Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self, stamp: Time | None = None, frame_id: str = "") -> None:
        self.stamp = Time() if stamp is None else stamp
        self.frame_id = frame_id
