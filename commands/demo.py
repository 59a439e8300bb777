"""`diffssc demo`: the README's main job on an embedded default, torch-free, no download.

Generates a short synthetic sequence of the validation seed (SemanticKITTI layout, with its
aggregated ground truth), completes its first scan with the shipped ONNX model, writes the PNG,
PLY, NPZ and SSC voxel files, and scores the completion against the ground truth in V_kitti and
V_pano (IoU / mIoU, %), also saved as ``metrics.json`` next to the outputs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from diffssc_runtime.io.files import atomic_write_bytes
from diffssc_runtime.io.kitti import read_scan
from diffssc_runtime.model.shipped import shipped_model
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.outputs import output_paths, write_outputs
from diffssc_runtime.pipeline import Pipeline
from diffssc_runtime.scoring.evaluate import evaluate
from diffssc_runtime.scoring.groundtruth import GroundTruthConfig, build_ground_truth
from diffssc_runtime.synth import SPLIT_SEEDS
from diffssc_runtime.synth.sequence import SynthConfig, write_sequence


def run_demo(out: Path, model: Path, frames: int = 10, steps: int | None = None, seed: int = 0) -> dict:
    """Synthesize, complete, write and score; returns the metrics dict."""
    t0 = time.perf_counter()
    seq, synth_seed = next(iter(SPLIT_SEEDS["val"].items()))
    data = out / "data"
    write_sequence(data, seq, SynthConfig(seed=synth_seed, frames=frames))
    build_ground_truth(data, seq, GroundTruthConfig(every=frames))  # GT for frame 0 only
    t_data = time.perf_counter() - t0
    pipe = Pipeline.from_dir(model)
    scan = read_scan(data / "sequences" / seq / "velodyne" / "000000.bin")
    result = pipe.complete(scan, CompletionOptions(steps=steps, seed=seed))
    paths = output_paths(out / "prediction", seq, "000000")
    write_outputs(result, paths)
    scores = {vol: evaluate(out / "prediction", data, vol) for vol in ("kitti", "pano")}
    metrics = {
        "sequence": seq, "synth_seed": synth_seed, "frames": frames, "settings": result.settings,
        "points_in": int(result.input_points.shape[0]), "points_out": int(result.points.shape[0]),
        "seconds": {"data": round(t_data, 2), **{k: round(v, 2) for k, v in result.timings.items()}},
        "V_kitti": {k: scores["kitti"][k] for k in ("iou", "miou", "precision", "recall")},
        "V_pano": {k: scores["pano"][k] for k in ("iou", "miou", "precision", "recall")},
        "outputs": {k: str(p) for k, p in paths.items()},
    }
    atomic_write_bytes(out / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode())
    return metrics


def demo_main(args: argparse.Namespace) -> int:
    m = run_demo(Path(args.out), shipped_model(args.model), args.frames, args.steps, args.seed)
    s = m["settings"]
    print(f"scan completion of synthetic sequence {m['sequence']} frame 000000 "
          f"({m['points_in']} points in -> {m['points_out']} out; {s.get('sampler')} S={s.get('steps')})")
    for vol in ("V_kitti", "V_pano"):
        print(f"  {vol:8s} IoU {m[vol]['iou']:.1f} %  mIoU {m[vol]['miou']:.1f} %  "
              f"(precision {m[vol]['precision']:.1f}, recall {m[vol]['recall']:.1f})")
    print(f"  seconds: {m['seconds']}")
    for k, p in m["outputs"].items():
        print(f"  {k:5s} {p}")
    print(f"  metrics {Path(args.out) / 'metrics.json'}")
    return 0
