"""What every benchmark shares: the scan it measures on, the thread count, the timers.

``diffssc bench`` (sparse, step, pipeline, batch, train) and ``diffssc verify`` measure on one
scan: the real SemanticKITTI sample scan 00/000000 when it is there (``$DIFFSSC_SHARED_DATA``, or
the ``shared/data`` folder beside the checkout), else a synthetic HDL-64E scan (seed 0, frame 0),
so a number always says which one it was measured on (``source``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["BENCH_THREADS", "median_ms", "paired_ratio", "reference_scan", "round_robin_ms"]

#: Threads of every side of a benchmark (the project's target: a 2-core machine).
BENCH_THREADS = 2
_SAMPLE = Path("semantickitti-full-sample/sequences/00/velodyne/000000.bin")
_BESIDE_CHECKOUT = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def round_robin_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 2) -> dict[str, np.ndarray]:
    """Wall times ``[repeats]`` in milliseconds of each of ``fns``, measured in rounds that call
    every function once, in order (after ``warmup`` rounds). Ratios taken round by round
    (``paired_ratio``) compare calls made seconds apart, so the slow drifts of a shared machine
    cancel out of them."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {name: np.array(t) for name, t in times.items()}


def paired_ratio(num: np.ndarray, den: np.ndarray) -> float:
    """Median over the rounds of ``round_robin_ms`` of ``num / den``."""
    return float(np.median(np.asarray(num) / np.asarray(den)))


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median wall time of ``fn`` in milliseconds over ``repeats`` calls after ``warmup`` calls."""
    return float(np.median(round_robin_ms({"fn": fn}, repeats, warmup)["fn"]))


def reference_scan() -> tuple[np.ndarray, str]:
    """The benchmark scan ``[N, 4]`` float32 and where it came from (see the module docstring)."""
    root = os.environ.get("DIFFSSC_SHARED_DATA")
    path = (Path(root) if root else _BESIDE_CHECKOUT) / _SAMPLE
    if path.is_file():
        from .io.kitti import read_scan

        return read_scan(path), str(path)
    from .synth.sequence import synthetic_scan

    return synthetic_scan(seed=0)[0], "synthetic (seed 0, frame 0)"
