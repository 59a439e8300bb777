"""Fake ``rclpy`` (tests only): ``init``, ``ok``, ``spin``, ``shutdown``, ``try_shutdown``.

``spin(node)`` calls ``SPIN(node)`` on the calling thread, as the single-threaded executor runs
callbacks; a test sets ``SPIN`` to deliver messages, and ends it by raising KeyboardInterrupt
(Ctrl-C). ``NODES`` and ``CALLS`` record what the code under test did."""

from __future__ import annotations

from typing import Any, Callable

NODES: list[Any] = []
CALLS: list[str] = []
_state = {"ok": False}


def _ctrl_c(node: Any) -> None:
    raise KeyboardInterrupt


SPIN: Callable[[Any], None] = _ctrl_c


def init(args: Any = None, **kwargs: Any) -> None:
    if _state["ok"]:
        raise RuntimeError("rclpy.init() called twice")
    _state["ok"] = True
    CALLS.append("init")


def ok(**kwargs: Any) -> bool:
    return _state["ok"]


def spin(node: Any, executor: Any = None) -> None:
    if not _state["ok"]:
        raise RuntimeError("spin() before rclpy.init()")
    CALLS.append("spin")
    SPIN(node)


def shutdown(**kwargs: Any) -> None:
    if not _state["ok"]:
        raise RuntimeError("rclpy.shutdown() already called")
    _state["ok"] = False
    CALLS.append("shutdown")


def try_shutdown(**kwargs: Any) -> None:
    if _state["ok"]:
        shutdown()
