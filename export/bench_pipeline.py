"""`diffssc bench step|pipeline`: the denoiser step and the whole completion, on the real scan.

``step``: one denoiser step on the real scan (synthetic fallback) with the model folder's
config: onnxruntime vs the same step in torch eager (same weights' shapes, same threads), and
the share of a step spent in numpy (voxelization, kernel maps and plans, closest-condition
queries). ``pipeline``: end-to-end ``Pipeline.complete`` with 20 steps in a fresh process:
seconds and peak RSS.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from .bench import THREADS, bench_scan, median_ms

DEFAULT_MODEL = Path("models/diffssc-synth-cpu")


def _step_inputs(pipe, scan: np.ndarray, seed: int = 0):  # noqa: ANN001, ANN202
    scan, _ = pipe.prepare_scan(scan, seed)
    anchor, cond_x = pipe.diffusion_inputs(scan, pipe.segment(scan), seed)
    feats, cond = pipe.encode_condition(cond_x)
    t = pipe.schedule.num_train_timesteps // 2
    rng = np.random.default_rng(seed)
    y_t = pipe.schedule.add_noise(anchor, t, rng.standard_normal(anchor.shape), pipe.w_diag).astype(np.float32)
    return y_t, t, feats, cond


def bench_step(model_dir: str | None, repeats: int = 10) -> dict:
    import torch

    from diffssc.config import Config
    from diffssc.models.denoiser import maps_to_torch
    from diffssc.train import build_model
    from diffssc_runtime.denoiser_inputs import denoiser_inputs
    from diffssc_runtime.pipeline import Pipeline

    torch.set_num_threads(THREADS)
    model = Path(model_dir) if model_dir else DEFAULT_MODEL
    pipe = Pipeline.from_dir(model, threads=THREADS)
    scan, source = bench_scan()
    y_t, t, feats, cond = _step_inputs(pipe, scan)
    g = pipe.graphs["denoiser"]

    def build() -> dict:
        return denoiser_inputs(y_t[:, :3], cond, g["voxel_size"], g["levels"])

    numpy_ms = median_ms(build, repeats)
    maps = build()
    feed = {"y_t": y_t, "t": np.array([t], np.int64), "cond_feats": feats, **maps}
    ort_ms = median_ms(lambda: pipe.sessions["denoiser"].run(feed), repeats)
    torch.manual_seed(0)
    net = build_model("diffusion", Config.from_dict(pipe.manifest["configs"]["diffusion"])).denoiser.eval()
    tmaps = maps_to_torch(maps)
    ty, tt, tf = torch.from_numpy(y_t), torch.tensor([t]), torch.from_numpy(feats)
    with torch.no_grad():
        torch_ms = median_ms(lambda: net(ty, tt, tf, tmaps), repeats)
    return {
        "ort_step_ms": round(ort_ms, 2), "torch_step_ms": round(torch_ms, 2),
        "numpy_step_ms": round(numpy_ms, 2), "numpy_share": round(numpy_ms / (numpy_ms + ort_ms), 3),
        "ort_speedup_vs_torch": round(torch_ms / ort_ms, 2), "points": int(y_t.shape[0]),
        "voxels_s1": int(maps["subm_s1_unperm"].shape[0]), "threads": THREADS, "source": source, "model": str(model),
    }


_PIPELINE_SCRIPT = """
import json, resource, sys, time
import numpy as np
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.pipeline import Pipeline
from diffssc_export.bench import bench_scan
scan, source = bench_scan()
pipe = Pipeline.from_dir(sys.argv[1], threads=int(sys.argv[2]))
t0 = time.perf_counter()
res = pipe.complete(scan, CompletionOptions(steps=int(sys.argv[3]), seed=0))
dt = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"pipeline_s": round(dt, 2), "peak_rss_mb": round(rss, 1), "steps": int(sys.argv[3]),
                  "points": int(res.points.shape[0]), "points_in": int(res.input_points.shape[0]),
                  "sampler": res.settings["sampler"], "timings": {k: round(v, 3) for k, v in res.timings.items()},
                  "source": source, "threads": int(sys.argv[2])}))
"""


def bench_pipeline(model_dir: str | None, steps: int = 20) -> dict:
    """End-to-end completion in a fresh process (so peak RSS is the pipeline's own)."""
    model = str(Path(model_dir) if model_dir else DEFAULT_MODEL)
    out = subprocess.run([sys.executable, "-c", _PIPELINE_SCRIPT, model, str(THREADS), str(steps)],
                         capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["model"] = model
    return result
