"""What a completion records as it runs: its settings and the seconds of each stage."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any, Iterator

__all__ = ["StageTrace", "timed"]


@dataclass
class StageTrace:
    """What a completion records as it goes: its settings (saved in the NPZ) and stage timings."""

    settings: dict[str, Any]
    timings: dict[str, float]


@contextlib.contextmanager
def timed(timings: dict[str, float], key: str) -> Iterator[None]:
    """Add the seconds spent in the block to ``timings[key]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
