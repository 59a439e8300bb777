"""``diffssc bench pipeline``: one end-to-end completion of the benchmark scan (torch-free;
``--config NAME`` first exports a model of that config with random weights, which needs torch).

The completion runs in a fresh Python process (``python -m diffssc_commands.bench_pipeline
JSON``, the keyword arguments of :func:`measure`), so ``peak_rss_mb`` is the pipeline's own peak
and not the parent's. Reports wall seconds, peak RSS, the stage split (``timings``: segmentation,
condition, the loop's ORT and numpy seconds, refinement, filtering), the point counts and the
settings (sampler, steps, guidance weight: the model's defaults unless ``--sampler``, ``--steps``
or ``--guidance`` name others; a guidance weight other than 1 runs the denoiser on two copies).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from diffssc_runtime.benchmarks import BENCH_THREADS, reference_scan
from diffssc_runtime.errors import DiffsscError, InputError
from diffssc_runtime.model.sessions import SessionOptions
from diffssc_runtime.model.shipped import shipped_model
from diffssc_runtime.options import CompletionOptions

#: the child's exit code when it refused with a ``DiffsscError`` (its message alone on stderr)
CHILD_REFUSED = 2


def measure(model: str, threads: int, steps: int | None, provider: str = "cpu", precision: str = "fp32",
            cpu_arena: str = "shared", sampler: str | None = None, guidance: float | None = None) -> dict:
    """One completion of the benchmark scan in this process (the child's job)."""
    from diffssc_runtime.runs.dataset import open_model

    scan, source = reference_scan()
    pipe = open_model(model, threads, provider, precision=precision, cpu_arena=cpu_arena)
    t0 = time.perf_counter()
    res = pipe.complete(scan, CompletionOptions(steps=steps, seed=0, sampler=sampler, guidance=guidance))
    seconds = time.perf_counter() - t0
    numpy_s, ort_s = res.timings.get("numpy_s", 0.0), res.timings.get("ort_s", 0.0)
    return {"pipeline_s": round(seconds, 2),
            "numpy_share": round(numpy_s / (numpy_s + ort_s), 3) if numpy_s + ort_s else None,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "steps": res.settings["steps"], "points": int(res.points.shape[0]), "points_in": int(res.input_points.shape[0]),
            "sampler": res.settings["sampler"], "guidance": res.settings["guidance"],
            "timings": {k: round(v, 3) for k, v in res.timings.items()},
            "source": source, "threads": threads, "provider": provider, "precision": precision,
            "cpu_arena": cpu_arena, "model": model}


def bench_model_dir(model: str | None) -> Path:
    """``--model`` (default: the shipped model) as a model folder of any kind, its manifest
    checked (``model_folder``); refused naming the flag before a benchmark does any work (the
    graph files are checked when the model loads)."""
    from diffssc_runtime.model.folder import model_folder

    folder = shipped_model(model)
    if not folder.exists():
        what = "does not exist"
    elif not folder.is_dir():
        what = "is not a folder"
    elif not (folder / "manifest.json").is_file():
        what = "holds no manifest.json: not a model folder"
    else:
        model_folder(folder, flag="--model")
        return folder
    raise InputError(f"--model {folder}: {what}; pass a model folder (`diffssc export` or `diffssc import lidiff` "
                     "writes one), or leave --model out for the shipped model")


def bench_pipeline(model_dir: str | None, steps: int | None = None, threads: int = BENCH_THREADS, **settings: object) -> dict:
    """:func:`measure` in a fresh process (``settings``: its keyword arguments); its JSON line.
    The model folder is checked here, before the process starts; an error the child refuses
    with (a ``DiffsscError``) comes back as its one message line, exit code 2."""
    kwargs = {"model": str(bench_model_dir(model_dir)), "threads": threads, "steps": steps, **settings}
    out = subprocess.run([sys.executable, "-m", "diffssc_commands.bench_pipeline", json.dumps(kwargs)],
                         capture_output=True, text=True)
    if out.returncode < 0:
        raise DiffsscError(f"bench pipeline: the completion process was killed by signal {-out.returncode} "
                           "(SIGKILL: most likely out of memory; try fewer --steps or a smaller model)")
    if out.returncode == CHILD_REFUSED:
        raise DiffsscError(f"bench pipeline: {out.stderr.strip()}")
    if out.returncode != 0:
        raise DiffsscError(f"bench pipeline: the completion process failed (exit {out.returncode}):\n{out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _bench_model(args: argparse.Namespace) -> str | None:
    """``--model``, or with ``--config`` a model of that config with seeded random weights."""
    if args.config is None:
        return args.model
    try:
        from diffssc_export.bench_models import random_model

        return str(random_model(args.config, precision=args.precision))
    except ImportError as exc:  # torch or onnx missing (the base install)
        raise InputError("bench pipeline --config exports a model with random weights first: install the "
                         f"'export' extra (pip install 'diffssc[export]'): {exc}") from None


def bench_pipeline_main(args: argparse.Namespace) -> int:
    """``diffssc bench pipeline [--model M | --config NAME] [--steps S] [--sampler NAME] [--guidance W]
    [--precision P] [--cpu-arena A] [--json]``."""
    SessionOptions(BENCH_THREADS, args.provider)  # refuse an unavailable --provider before the export
    CompletionOptions(steps=args.steps, sampler=args.sampler, guidance=args.guidance)  # and bad settings
    result = bench_pipeline(_bench_model(args), args.steps, provider=args.provider, precision=args.precision,
                            cpu_arena=args.cpu_arena, sampler=args.sampler, guidance=args.guidance)
    result["config"] = args.config or "shipped"
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def _child_main(argv: list[str]) -> int:
    """The child process: :func:`measure`, its JSON on stdout; a refusal as one line on stderr."""
    try:
        print(json.dumps(measure(**json.loads(argv[0]))))
    except DiffsscError as exc:
        print(exc, file=sys.stderr)
        return CHILD_REFUSED
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
