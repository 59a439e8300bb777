"""``diffssc bench batch``: scans per minute of a dataset run, in one process and on Ray.

Synthesizes ``--scans`` HDL-64E scans (the validation seed), then completes them three times
into fresh output folders, side by side in one run: the plain folder run (one process,
``threads`` = all CPUs), Ray with one actor (the same threads: the difference is Ray's overhead)
and Ray with two actors (half the threads each). Reports scans per minute, seconds per scan, the
Ray start-up and the overhead of Ray per scan, and checks that the three runs wrote the same bytes.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import tempfile
import time
from pathlib import Path

from diffssc_runtime.io.kitti import write_scan
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.runs.dataset import RunSpec, run_scans
from diffssc_runtime.runs.scans import find_scans

from .bench_pipeline import bench_model_dir


def _make_scans(root: Path, n: int) -> Path:
    from diffssc_runtime.synth import SPLIT_SEEDS
    from diffssc_runtime.synth.sequence import SynthConfig, synthetic_scan

    seq, seed = next(iter(SPLIT_SEEDS["val"].items()))
    folder = root / "sequences" / seq / "velodyne"
    cfg = SynthConfig(seed=seed, frames=n)
    for i in range(n):
        write_scan(folder / f"{i:06d}.bin", synthetic_scan(frame=i, cfg=cfg)[0])
    return folder.parent


def _bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "sequences").rglob("*")) if p.is_file()}


def _timed_run(items, spec: RunSpec, outcomes=None) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # the per-scan lines; the JSON is the output
        summary = run_scans(items, spec, outcomes=outcomes)
    if summary.failed or summary.completed != len(items):
        raise RuntimeError(f"bench run failed: {summary.report()}")
    return time.perf_counter() - t0


def bench_batch(model: Path, scans: int, steps: int | None) -> dict:
    """Side-by-side timings of the three runs (see the module docstring)."""
    import ray

    from diffssc_runtime.runs.ray_cluster import RayOptions, ray_outcomes

    cpus = len(os.sched_getaffinity(0))
    options = CompletionOptions(steps=steps)
    with tempfile.TemporaryDirectory(prefix="diffssc-bench-batch-") as tmp:
        items = find_scans(_make_scans(Path(tmp) / "data", scans))
        spec = lambda name, threads: RunSpec(model, Path(tmp) / name, options, threads=threads)  # noqa: E731
        local_s = _timed_run(items, spec("local", cpus))
        t0 = time.perf_counter()
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        ray_init_s = time.perf_counter() - t0
        try:
            runs = {}
            for actors in (1, 2):
                s = spec(f"ray{actors}", max(1, cpus // actors))
                runs[actors] = _timed_run(items, s, ray_outcomes(s, RayOptions(actors=actors)))
        finally:
            ray.shutdown()
        same = _bytes(Path(tmp) / "local") == _bytes(Path(tmp) / "ray1") == _bytes(Path(tmp) / "ray2")
    per_min = lambda s: round(60.0 * scans / s, 2)  # noqa: E731
    return {
        "scans": scans, "cpus": cpus, "model": model.name, "steps": steps,
        "local_s": round(local_s, 2), "ray_1_actor_s": round(runs[1], 2), "ray_2_actors_s": round(runs[2], 2),
        "local_scans_per_min": per_min(local_s), "ray_1_actor_scans_per_min": per_min(runs[1]),
        "ray_2_actors_scans_per_min": per_min(runs[2]), "ray_init_s": round(ray_init_s, 2),
        "ray_overhead_per_scan_s": round((runs[1] - local_s) / scans, 3), "same_bytes": same,
    }


def bench_batch_main(args: argparse.Namespace) -> int:
    model = bench_model_dir(args.model)  # checked before the scans are made
    result = bench_batch(model, args.scans, args.steps)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0 if result["same_bytes"] else 1
