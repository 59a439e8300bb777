"""Fake ``builtin_interfaces.msg``: ``Time``."""


class Time:
    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int = 0, nanosec: int = 0) -> None:
        self.sec, self.nanosec = sec, nanosec
