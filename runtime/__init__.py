"""Torch-free DiffSSC runtime (numpy + onnxruntime + scipy).

Sub-packages: ``sparse`` (voxels, kernel maps, conv plans, pyramids, the denoiser's inputs),
``io`` (SemanticKITTI, SSC, PLY and NPZ files, classes, atomic writes), ``model`` (the
manifest, onnxruntime sessions, the shipped model), ``sampling`` (noise schedules, samplers,
the reverse loop, distillation targets), ``scoring`` (SSC metrics, evaluation, ground truth,
the segmenter's scores, synthetic-against-real statistics), ``runs`` (dataset runs, their
journal and lock, Ray), ``lidiff`` (imported LiDiff-family models) and ``synth`` (the synthetic
world). The modules at the top are the completion pipeline and its stages (options, outputs,
logits, upsampling, refinement, visibility carving, the support gate and its calibration).

The Python API (README "Python API") is three functions here, each importing what it needs when
called (importing ``diffssc_runtime`` stays cheap): :func:`load_model` (a model folder or the
shipped model -> a pipeline whose ``complete(points, options)`` returns a ``Completion``),
:func:`read_points` (any registered scan format -> ``[N, 4]``) and :func:`write_completion`
(one output file, its kind from the suffix).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from .pipeline import Completion, Pipeline

__version__ = "0.1.0"


def load_model(model: str | Path | None = None, threads: int | None = None, provider: str = "cpu",
               precision: str = "fp32", gate: bool = True) -> Pipeline:
    """The pipeline of a model folder (``diffssc export``, a student, an imported LiDiff folder).

    Args:
        model: the folder; None takes the shipped model (``$DIFFSSC_MODEL``, else
            ``models/diffssc-synth-cpu`` under the current folder, the checkout's, the wheel's).
        threads: onnxruntime intra-op threads (None: onnxruntime's default).
        provider: onnxruntime execution provider (``cpu``, ``cuda``, ``tensorrt``, ``openvino``).
        precision: ``fp32`` or a variant of the folder (``int8``, ``fp16``).
        gate: apply the folder's per-class support gate (``support_gate.json``) when it has one.

    Returns a pipeline: ``complete(points [N, 4] or [N, 3], CompletionOptions(...)) -> Completion``.
    """
    from .model.shipped import shipped_model
    from .runs.dataset import open_model

    return open_model(shipped_model(str(model) if model is not None else None), threads, provider, load_gate=gate,
                      precision=precision)


def read_points(path: str | Path, intensity_scale: float | None = None) -> np.ndarray:
    """A scan file of any registered format (``io.readers``: ``.bin``, ``.pcd.bin``, ``.npy``,
    ``.npz``, ``.ply``, ``.pcd``, ``.las``, ``.laz``) as ``[N, 4]`` float32 x, y, z, remission
    (``[N, 3]`` without intensity); the intensity times ``intensity_scale``, or scaled to [0, 1]
    by its stored type when None (``io.cloud.remission_scale``)."""
    from .runs.scans import read_points as read_scan_points

    return read_scan_points(Path(path), intensity_scale)


def write_completion(result: Completion, path: str | Path, kind: str | None = None) -> Path:
    """Write one output file of ``result`` (atomically, parent folders created): the kind of
    ``outputs.OUTPUTS`` (``npz``, ``ply``, ``png``, ``kitti``, ``pano``, ...) its suffix names, or
    ``kind`` (needed for ``.label``: ``kitti`` or ``pano``). Returns the path."""
    from .errors import InputError
    from .outputs import OUTPUTS

    path = Path(path)
    if kind is None:
        kinds = [k for k, o in OUTPUTS.items() if path.name.endswith(o.suffix)]
        if len(kinds) != 1:
            suffixes = sorted({o.suffix for o in OUTPUTS.values()})
            raise InputError(f"{path}: " + (f"the suffix is that of {' and '.join(kinds)}; name one with kind=" if kinds
                             else f"no output kind has this suffix ({', '.join(suffixes)})"))
        kind = kinds[0]
    elif kind not in OUTPUTS:
        raise InputError(f"{path}: kind {kind!r} is not an output kind ({', '.join(OUTPUTS)})")
    OUTPUTS[kind].write(path, result)
    return path


__all__ = ["__version__", "load_model", "read_points", "write_completion"]
