"""onnxruntime sessions of an exported model folder: providers, threads, memory arenas, IOBinding.

``load_sessions`` opens every graph the manifest (``manifest.py``) lists, after its checks.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config_base import is_integer
from ..errors import InputError, ModelError
from .manifest import (
    GRAPHS,
    MANIFEST_KEY,
    PRECISIONS,
    UNEMBEDDED,
    base_folder,
    check_recorded_sha256,
    graph_files,
    read_manifest,
)
from .onnx_file import graph_precision

#: ``--provider`` -> the onnxruntime execution providers a session asks for, in priority order
#: (nodes a GPU provider cannot run fall back to the next one, the CPU last).
PROVIDERS: dict[str, tuple[str, ...]] = {
    "cpu": ("CPUExecutionProvider",),
    "cuda": ("CUDAExecutionProvider", "CPUExecutionProvider"),
    "tensorrt": ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"),
    "openvino": ("OpenVINOExecutionProvider", "CPUExecutionProvider"),
}

#: onnxruntime's ``session.force_spinning_stop``: "1" stops the intra-op threads' spinning as
#: soon as a run returns (they still spin between the nodes of a run). Left spinning, they burned
#: 40 ms of CPU during the 82-88 ms numpy build that follows each denoiser step, on the cores that
#: build runs on: a shipped completion's numpy took 1.70 s with spinning and 1.35 s with this
#: setting, its ORT time 5.38 / 5.44 s (medians of 4 alternated runs; docs/benchmarks.md, "Slot
#: order of the conv plans").
FORCE_SPINNING_STOP = "1"

#: ``--provider`` -> the device of its inputs and outputs (``onnxruntime.OrtValue`` names).
DEVICES = {"cpu": "cpu", "cuda": "cuda", "tensorrt": "cuda", "openvino": "cpu"}

#: Providers whose sessions run through IOBinding by default: their graphs read the device's
#: memory, so an input a loop reuses (the denoiser's condition rows) is uploaded once, not at
#: every step. On the CPU a numpy input is read in place and there is nothing to save.
IO_BINDING_PROVIDERS = ("cuda", "tensorrt")

CPU_ARENAS = ("shared", "session", "off")

_SHARED_ARENA: list[bool] = []  # registered once per process


def _use_shared_cpu_arena(opts: Any) -> None:
    """Register the process-wide CPU arena (once) and let the session ``opts`` allocate from it."""
    import onnxruntime as ort

    if not _SHARED_ARENA:
        info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
        # max_mem 0 = no cap; extend strategy 0 = kNextPowerOfTwo (exact-size regions, strategy 1,
        # fragmented as the point count changes from step to step and grew every step); the rest
        # onnxruntime's defaults
        ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 0, -1, -1))
        _SHARED_ARENA.append(True)
    opts.add_session_config_entry("session.use_env_allocators", "1")


def available_providers() -> list[str]:
    """The ``--provider`` names this onnxruntime build can run."""
    import onnxruntime as ort

    have = set(ort.get_available_providers())
    return [name for name, eps in PROVIDERS.items() if eps[0] in have]


@dataclass(frozen=True)
class SessionOptions:
    """onnxruntime settings: intra-op threads (None = onnxruntime's default), the execution
    provider by its ``--provider`` name (``cpu``, ``cuda``, ``tensorrt``, ``openvino``) and the
    CPU memory arena: ``shared`` (default: one arena for every session of the process),
    ``session`` (onnxruntime's default: one arena per session) or ``off``; arenas grow in powers
    of two. An arena keeps what it allocated for reuse and never returns it, so per-session
    arenas hold the sum of the four graphs' peaks (measured in docs/benchmarks.md, "Memory").
    ``precision`` picks the graph files (``fp32`` or a variant, ``PRECISIONS``). ``io_binding``:
    run through onnxruntime's IOBinding, with the inputs a sampler loop reuses kept on the
    provider's device (``GraphSession.resident``); None = on for the GPU providers
    (``IO_BINDING_PROVIDERS``), off on the others, where it has nothing to save."""

    threads: int | None = None
    provider: str = "cpu"
    cpu_arena: str = "shared"
    precision: str = "fp32"
    io_binding: bool | None = None

    def __post_init__(self) -> None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        t = self.threads
        if t is not None and (not is_integer(t) or not 1 <= t <= cpus):
            raise InputError(f"--threads must be an integer between 1 and {cpus} (the CPUs this process may use; "
                             f"more threads than CPUs only slow onnxruntime down), got {t!r}")
        if self.precision not in PRECISIONS:
            raise InputError(f"--precision {self.precision!r} is not one of {', '.join(PRECISIONS)}")
        if self.cpu_arena not in CPU_ARENAS:
            raise InputError(f"cpu_arena {self.cpu_arena!r} is not one of {', '.join(CPU_ARENAS)}")
        if self.provider not in PROVIDERS:
            raise InputError(f"--provider {self.provider!r} is not one of {', '.join(PROVIDERS)}")
        have = available_providers()
        if self.provider not in have:
            raise InputError(f"--provider {self.provider}: this onnxruntime has no {PROVIDERS[self.provider][0]} "
                             f"(available here: {', '.join(have)}); install the onnxruntime build for it "
                             "(onnxruntime-gpu for cuda/tensorrt, onnxruntime-openvino) or choose one of those")

    @property
    def providers(self) -> list[str]:
        """The onnxruntime provider list of :attr:`provider`."""
        return list(PROVIDERS[self.provider])

    @property
    def uses_io_binding(self) -> bool:
        return self.provider in IO_BINDING_PROVIDERS if self.io_binding is None else bool(self.io_binding)


#: the weights of each precision, in words
_WEIGHTS = {"fp32": "float32", "int8": "int8", "fp16": "float16"}


def check_graph_precision(path: Path, precision: str) -> None:
    """Refuse a graph file whose weights are not of ``precision`` (``onnx_file.graph_precision``):
    a ``variants`` entry naming the fp32 files, or a variant copied over an fp32 file, would
    otherwise run at another precision than the one asked for, silently."""
    try:
        held = graph_precision(path)
    except (ValueError, IndexError):
        raise ModelError(f"cannot load {path}: not an ONNX model (file corrupt? re-export it)") from None
    if held == precision:
        return
    manifest = path.parent / "manifest.json"
    if precision == "fp32":
        raise ModelError(f"{path} is listed as the fp32 graph in {manifest} but holds {_WEIGHTS[held]} weights (a "
                         "variant copied over it?); restore the file or re-export the model folder")
    raise ModelError(f"{path} is listed as the {precision} variant in {manifest} but holds {_WEIGHTS[held]} weights: "
                     f"`--precision {precision}` would not run {precision}; restore {manifest} or rewrite the variant "
                     f"with `diffssc export --model {path.parent} --precision {precision}`")


class GraphSession:
    """One ONNX graph: ``run(feed) -> dict`` of named outputs, inputs checked by name."""

    def __init__(self, path: Path, manifest: dict[str, Any], options: SessionOptions, precision: str = "fp32") -> None:
        """Load ``path`` after its checks: the sha256 ``manifest`` records, weights of ``precision``
        (a ``PRECISIONS`` name: the file's role in the folder), the embedded manifest."""
        import onnxruntime as ort

        if not path.is_file():
            raise ModelError(f"ONNX file missing: {path} (re-export the model folder)")
        check_recorded_sha256(path, manifest)
        check_graph_precision(path, precision)
        opts = ort.SessionOptions()
        if options.threads is not None:
            opts.intra_op_num_threads = int(options.threads)
        opts.inter_op_num_threads = 1
        opts.add_session_config_entry("session.force_spinning_stop", FORCE_SPINNING_STOP)
        opts.enable_cpu_mem_arena = options.cpu_arena != "off"
        if options.cpu_arena == "shared":
            _use_shared_cpu_arena(opts)
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=options.providers)
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises several types
            raise ModelError(f"cannot load {path}: {str(exc).splitlines()[0]} (file corrupt? re-export it)") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        embedded = meta.get(MANIFEST_KEY)
        if embedded is None:
            raise ModelError(f"{path} has no embedded diffssc manifest: not exported by `diffssc export`")
        embedded = json.loads(embedded)
        if embedded.get("weights_sha256") != manifest.get("weights_sha256"):
            raise ModelError(f"{path} belongs to another export than {path.parent / 'manifest.json'}; re-export the folder")
        edited = sorted(k for k in (set(embedded) | set(manifest)) - set(UNEMBEDDED) if embedded.get(k) != manifest.get(k))
        if edited:
            raise ModelError(f"{path.parent / 'manifest.json'} differs from the manifest embedded in {path.name} "
                             f"(entries {edited}): it was edited; restore it or re-export the model "
                             "(sampler, steps and guidance are chosen per run with `diffssc complete` flags)")
        self.path = path
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.io_binding = options.uses_io_binding
        self.device = DEVICES[options.provider]

    def resident(self, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
        """Inputs for many :meth:`run` calls (``run(feed, resident)``): with IOBinding, copies on
        the session's device (``OrtValue``), made once; without, the arrays themselves."""
        unknown = sorted(set(arrays) - set(self.input_names))
        if unknown:
            raise ModelError(f"{self.path.name} has no inputs {unknown}")
        if not self.io_binding:
            return dict(arrays)
        import onnxruntime as ort

        return {n: ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(a), self.device, 0) for n, a in arrays.items()}

    def run(self, feed: dict[str, np.ndarray], resident: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
        """The graph's outputs (host arrays) for ``feed`` plus the ``resident`` inputs."""
        given = {**feed, **(resident or {})}
        missing = [n for n in self.input_names if n not in given]
        if missing:
            raise ModelError(f"{self.path.name}: inputs {missing[:5]} not provided")
        if not self.io_binding:
            outs = self.session.run(self.output_names, {n: given[n] for n in self.input_names})
            return dict(zip(self.output_names, outs))
        binding = self.session.io_binding()
        for n in self.input_names:
            if isinstance(given[n], np.ndarray):  # copied to the device when the provider needs it there
                binding.bind_cpu_input(n, np.ascontiguousarray(given[n]))
            else:
                binding.bind_ortvalue_input(n, given[n])
        for n in self.output_names:
            binding.bind_output(n, "cpu")
        self.session.run_with_iobinding(binding)
        return dict(zip(self.output_names, binding.copy_outputs_to_cpu()))


def load_sessions(model_dir: str | Path, options: SessionOptions | None = None) -> tuple[dict[str, Any], dict[str, GraphSession]]:
    """The manifest and one ``GraphSession`` per graph (the files of ``options.precision``);
    checks class counts agree. Graphs a student borrows (:func:`base_folder`) load from its base
    folder and are checked against the base's manifest."""
    options = options or SessionOptions()
    manifest = read_manifest(model_dir)
    if "base" in manifest and options.precision != "fp32":
        raise ModelError(f"{model_dir} is a distilled student: it has fp32 graphs only in this release "
                         f"(--precision {options.precision} is not written for students); run it with --precision fp32")
    files = graph_files(manifest, Path(model_dir), options.precision)
    where = {g: (Path(model_dir), manifest) for g in GRAPHS}
    base = base_folder(manifest, model_dir)
    if base is not None:
        base_files = graph_files(base[1], base[0], options.precision)
        for g in manifest["base_graphs"]:
            files[g], where[g] = base_files[g], base
    sessions = {g: GraphSession(where[g][0] / files[g], where[g][1], options, options.precision) for g in GRAPHS}
    classes = {g: manifest["graphs"][g].get("num_classes") for g in GRAPHS}
    classes["manifest"] = manifest["num_classes"]
    if len(set(classes.values())) != 1:
        raise ModelError(f"{model_dir}: graphs disagree on the class count {classes}; re-export from one training run")
    for g, sess in sessions.items():
        out = sess.session.get_outputs()[0]
        expect = manifest["graphs"][g].get("output_channels")
        got = out.shape[-1] if out.shape else None
        if expect is not None and isinstance(got, int) and got != expect:
            raise ModelError(f"{sess.path}: output has {got} channels, the manifest says {expect}")
    return manifest, sessions
