"""An exported model folder, loaded: what every stage of a completion reads and nothing it runs.

``ModelBundle`` holds the manifest, one onnxruntime session per graph, the calibrated support
gate, and what the manifest fixes for every stage: the class count, the noise schedule, the
anisotropic scale W (paper Eq. local diffusion), the logit map, each graph's pyramid layout and
the sampler defaults. ``diffssc_runtime.pipeline.Pipeline`` is a bundle plus the stage runners
(segmentation, upsampling, diffusion, refinement, output filters).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ..sampling.loop import make_w_diag
from ..sampling.samplers import SamplerConfig, make_sampler
from ..sampling.schedules import NoiseSchedule, ScheduleConfig
from ..sparse.pyramid import PyramidLayout
from ..support_gate import GATE_FILE, SupportGateConfig, read_gate
from .sessions import GraphSession, SessionOptions, load_sessions

_Bundle = TypeVar("_Bundle", bound="ModelBundle")


class ModelBundle:
    """The loaded model: manifest, sessions, gate and the manifest's per-stage settings."""

    def __init__(self, manifest: dict[str, Any], sessions: dict[str, GraphSession],
                 support_gate: SupportGateConfig | None = None, threads: int | None = None,
                 precision: str = "fp32") -> None:
        self.manifest = manifest
        #: threads of the numpy side's parallel parts (the condition queries of every step)
        self.threads = int(threads or 1)
        #: the calibrated per-class support gate (``support_gate.json`` of the model folder)
        self.support_gate = support_gate
        self.sessions = sessions
        self.num_classes = int(manifest["num_classes"])
        diff = manifest["diffusion"]
        self.schedule = NoiseSchedule(ScheduleConfig.from_dict(diff["schedule"]))
        self.w_diag = make_w_diag(self.num_classes, diff["sigma_p"], diff["sigma_s"])  # [3 + C]
        self.logit_map = diff["logit_map"]
        self.graphs = manifest["graphs"]
        #: each graph's voxel size, levels and conv plan parts, as exported
        self.layouts = {name: PyramidLayout.from_manifest(g) for name, g in self.graphs.items()}
        #: which graph files the sessions run (``sessions.PRECISIONS``)
        self.precision = precision

    @classmethod
    def from_dir(cls: type[_Bundle], model_dir: str | Path, threads: int | None = None, provider: str = "cpu",
                 load_gate: bool = True, precision: str = "fp32", cpu_arena: str = "shared",
                 io_binding: bool | None = None) -> _Bundle:
        """Load ``model_dir`` (checks files, format version, manifest and class counts) and, with
        ``load_gate``, its support gate when the folder has one (``diffssc calibrate``; a gate
        of another export is refused). ``load_gate=False`` ignores the file (calibration, or
        runs that bring their own gate or none). ``provider``: ``--provider`` (``sessions.PROVIDERS``);
        ``precision``: the graph files, fp32 or a variant (``sessions.PRECISIONS``); ``cpu_arena``:
        ``SessionOptions.cpu_arena`` (memory against speed; no output byte changes); ``io_binding``:
        ``SessionOptions.io_binding`` (default: on for the GPU providers)."""
        import scipy.spatial  # noqa: F401 - the KD-trees of every completion (0.3-0.5 s): loaded with the model, not in the first scan

        options = SessionOptions(threads, provider, cpu_arena, precision, io_binding)
        manifest, sessions = load_sessions(model_dir, options)
        gate_path = Path(model_dir) / GATE_FILE
        gate = None
        if load_gate and gate_path.is_file():
            gate = read_gate(gate_path, str(manifest.get("weights_sha256", "")))
        return cls(manifest, sessions, gate, threads, precision)

    def pyramid(self, graph: str, points: np.ndarray) -> dict[str, np.ndarray]:
        """The pyramid tensors of ``graph`` (``segmenter`` or ``refiner``) over ``points``: its
        layout (voxel size, levels and conv plan parts), as exported."""
        return self.layouts[graph].build(points).tensors

    def upsample_size(self, num_points: int | None = None, repeats: int | None = None) -> tuple[int, int]:
        """``(num_points, repeats)`` of the anchor: the arguments, else the manifest's (as trained)."""
        up = self.manifest["upsample"]
        return (int(up["num_points"] if num_points is None else num_points),
                int(up["repeats"] if repeats is None else repeats))

    def guidance_weight(self, guidance: float | None = None) -> float:
        """The classifier-free guidance weight: ``guidance``, else the manifest's."""
        return float(self.manifest["guidance"]["weight"] if guidance is None else guidance)

    def sampler(self, name: str | None, steps: int | None):  # noqa: ANN201
        """A sampler from the manifest's defaults, overridden by ``name`` / ``steps``."""
        return make_sampler(self.schedule, SamplerConfig.from_dict(self.manifest["sampler"]).override(name, steps))
