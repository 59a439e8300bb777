"""Completing many scans: one file, a folder or a whole dataset, resumable, fault-tolerant.

``run_scans`` drives a run: it skips the scans the journal (:mod:`.journal`) holds as done with
these settings, removes what a killed run left half-written, completes the others and records
each outcome, going on past a scan that fails (``keep_going``) so one bad file never stops a
dataset. Completing is done by a :class:`ScanWorker` (one loaded ``Pipeline``), in this process
or, with :mod:`.ray_cluster`, one per Ray actor; both write the same bytes and the same journal.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from ..errors import DiffsscError, InputError
from ..io import kitti
from ..io.cloud import IntensityChoice, no_intensity_warning
from ..io.disk import DiskFullError, check_free_space
from ..io.files import remove_stale_temporaries
from ..lidiff.manifest import FORMAT as LIDIFF_FORMAT
from ..lidiff.manifest import is_lidiff_model
from ..options import CompletionOptions
from ..outputs import OUTPUTS, output_kinds, output_paths, remove_outputs, write_outputs
from ..pipeline import Pipeline
from ..sensor_frame import SensorFrame, model_points
from ..support_gate import read_gate
from .journal import Journal, file_identity, message_identity
from .scans import ScanItem, read_item


@dataclass(frozen=True)
class RunSpec:
    """What every worker of a run needs: the model, the settings and where outputs go.

    Attributes:
        model_dir: exported model folder.  out: output root.  options: completion settings.
        threads: onnxruntime intra-op threads per worker (None: onnxruntime's default).
        provider: onnxruntime execution provider (``--provider``: cpu, cuda, tensorrt, openvino).
        precision: graph files, fp32 or a variant of the model folder (``--precision``: int8, fp16).
        cpu_arena: onnxruntime's CPU memory arena (``--cpu-arena``: shared, session, off).
        gate: ``"model"`` (the model folder's ``support_gate.json`` if any), ``"none"``, or the
            path of another gate JSON (``--support-gate``).
        labels: external labels / logits file (a single-scan run only).
        png: render the PNG (it is skipped with a warning when matplotlib is missing).
        formats: the output kinds written only when asked for (``--format pcd``).
        progress: draw a progress bar of the denoiser steps on stderr.
        frame: the sensor's frame (``--extrinsics`` / ``--sensor-height``, ``--output-frame``):
            scans are moved into the model's frame before the completion, point outputs back.
        intensity_scale: remission = intensity x this (``--intensity-scale F``); None: auto, from
            the stored type and range (``io.cloud.intensity_choice``).
        Both are settings of the run's reading and writing, not of ``Pipeline.complete`` (which
        takes model-frame points): they live here and the journal header lists them.
    """

    model_dir: Path
    out: Path
    options: CompletionOptions = CompletionOptions()
    threads: int | None = None
    provider: str = "cpu"
    precision: str = "fp32"
    cpu_arena: str = "shared"
    gate: str = "model"
    labels: Path | None = None
    png: bool = True
    formats: tuple[str, ...] = ()
    progress: bool = False
    frame: SensorFrame = SensorFrame()
    intensity_scale: float | None = None


@dataclass
class ScanOutcome:
    """How one scan went: done (with the kinds written) or failed (with the message); a
    ``fatal`` failure (the disk is full) is not the scan's fault and stops the run."""

    item: ScanItem
    input_id: dict[str, Any] | None = None
    outputs: list[str] = field(default_factory=list)
    seconds: float = 0.0
    error: str | None = None
    summary: str = ""
    fatal: bool = False


def open_model(model_dir: str | Path, threads: int | None = None, provider: str = "cpu", load_gate: bool = True,
               precision: str = "fp32", cpu_arena: str = "shared") -> Pipeline:
    """The pipeline of a model folder: a ``Pipeline`` for a diffssc export, a ``LidiffPipeline``
    (the same interface) for imported LiDiff-family weights (``diffssc import lidiff``)."""
    if is_lidiff_model(model_dir):
        from ..lidiff.pipeline import LidiffPipeline

        return LidiffPipeline.from_dir(model_dir, threads, provider, precision=precision,  # type: ignore[return-value]
                                       cpu_arena=cpu_arena)
    return Pipeline.from_dir(model_dir, threads, provider, load_gate=load_gate, precision=precision, cpu_arena=cpu_arena)


def load_pipeline(spec: RunSpec) -> Pipeline:
    """The run's pipeline (``open_model``) with the support gate ``spec.gate`` chose."""
    pipe = open_model(spec.model_dir, spec.threads, spec.provider, spec.gate == "model", spec.precision, spec.cpu_arena)
    if spec.gate not in ("model", "none"):
        if pipe.manifest.get("format") == LIDIFF_FORMAT:
            raise InputError("--support-gate: imported LiDiff models have no support gate; leave it out")
        pipe.support_gate = read_gate(spec.gate, str(pipe.manifest.get("weights_sha256", "")))
    return pipe


def run_header(pipe: Pipeline, spec: RunSpec) -> dict[str, Any]:
    """The journal header: what identifies the model and the settings of a run."""
    gate = pipe.support_gate
    gate_sha = hashlib.sha256(json.dumps(gate.to_dict(), sort_keys=True).encode()).hexdigest() if gate else None
    labels = file_identity(spec.labels)["sha256"] if spec.labels is not None else None
    model = {"weights_sha256": pipe.manifest.get("weights_sha256"), "support_gate_sha256": gate_sha}
    if pipe.precision != "fp32":  # fp32 runs keep the header of journals written before variants existed
        model["precision"] = pipe.precision
    sensor = {**spec.frame.settings(), **({} if spec.intensity_scale is None else {"intensity_scale": spec.intensity_scale})}
    # a run in the model's frame with the auto scale keeps the header of journals before these settings
    return {"model": model, "settings": {**spec.options.to_dict(), "labels_sha256": labels, **sensor}}


def read_external_labels(path: Path) -> np.ndarray:
    """Per-point labels ``[N]`` or logits ``[N, C]`` of ``--labels`` (``.npy`` or ``.label``)."""
    if path.suffix != ".npy":
        return kitti.read_label(path)
    if not path.is_file():
        raise InputError(f"--labels {path}: file not found")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InputError(f"--labels {path}: not a readable .npy array ({exc})") from None


def _progress_bar(name: str) -> Callable[[int, int], None]:
    def show(i: int, total: int) -> None:
        bar = "#" * int(30 * i / total)
        sys.stderr.write(f"\r{name} [{bar:<30}] {i}/{total} denoiser steps")
        if i == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _message(item: ScanItem, exc: BaseException) -> str:
    text = str(exc) if isinstance(exc, DiffsscError) else f"{type(exc).__name__}: {exc}"
    return text if item.where in text else f"{item.where}: {text}"


def _input(item: ScanItem) -> Path | dict[str, Any]:
    """What the journal compares ``item``'s input by: the file, or the message's identity."""
    m = item.message
    return item.path if m is None else message_identity(item.path, m.topic, m.stamp_ns, m.size, m.sha256)


def input_identity(item: ScanItem) -> dict[str, Any]:
    """The input identity a done record of ``item`` holds (``journal.file_identity`` or
    ``journal.message_identity``)."""
    found = _input(item)
    return found if isinstance(found, dict) else file_identity(found)


class ScanWorker:
    """One loaded pipeline completing scans of a run; ``complete`` never raises for a bad scan."""

    def __init__(self, spec: RunSpec) -> None:
        self.spec = spec
        self.pipe = load_pipeline(spec)
        self.external = read_external_labels(spec.labels) if spec.labels is not None else None
        self.said: set[str] = set()  # the intensity rules this worker announced

    def say(self, item: ScanItem, choice: IntensityChoice) -> None:
        """Announce the intensity rule the first time a scan of this run takes it: a line, or
        the warning (with its cost) for a scan without intensity."""
        if choice.rule in self.said:
            return
        self.said.add(choice.rule)
        if choice.factor is None:
            warnings.warn(no_intensity_warning(item.where), stacklevel=2)
            return
        mode = "auto" if self.spec.intensity_scale is None else f"{self.spec.intensity_scale:g}"
        print(f"intensity: --intensity-scale {mode} chose {choice.rule} for {item.name} ({choice.why}); each "
              "scan's line repeats it", flush=True)

    def complete(self, item: ScanItem) -> ScanOutcome:
        """Complete ``item`` and write its outputs; a failure is returned, not raised."""
        t0 = time.perf_counter()
        try:
            points, choice = model_points(read_item(item), self.spec.frame, self.spec.intensity_scale)
            self.say(item, choice)
            input_id = input_identity(item)
            progress = _progress_bar(item.name) if self.spec.progress else None
            result = self.pipe.complete(points, self.spec.options, labels=self.external, progress=progress)
            written = write_outputs(self.spec.frame.completion_in_output_frame(result), _paths(self.spec, item), result)
        except DiskFullError as exc:
            return ScanOutcome(item, error=str(exc), seconds=time.perf_counter() - t0, fatal=True)
        except Exception as exc:  # noqa: BLE001 - recorded per scan; KeyboardInterrupt still stops the run
            if not isinstance(exc, DiffsscError):
                traceback.print_exc(file=sys.stderr)
            return ScanOutcome(item, error=_message(item, exc), seconds=time.perf_counter() - t0)
        t = result.timings["total_s"]
        return ScanOutcome(item, input_id, written, time.perf_counter() - t0,
                           summary=f"{result.input_points.shape[0]} points in ({choice}) -> {result.points.shape[0]} out "
                                   f"in {t:.2f} s")

    def ready(self) -> bool:
        """Answered once the worker is loaded (a Ray actor that started)."""
        return True

    def identity(self) -> dict[str, Any]:
        """The journal header of this worker's run."""
        return run_header(self.pipe, self.spec)


@dataclass
class RunSummary:
    """Counts of a run and the failed scans with their messages."""

    completed: int = 0
    skipped: int = 0
    failed: list[tuple[ScanItem, str]] = field(default_factory=list)

    def report(self) -> str:
        lines = [f"completed {self.completed} scan(s), skipped {self.skipped} (done before), "
                 f"failed {len(self.failed)}"]
        lines += [f"  failed {item.key}: {msg}" for item, msg in self.failed]
        return "\n".join(lines)


def _paths(spec: RunSpec, item: ScanItem) -> dict[str, Path]:
    return output_paths(spec.out, item.sequence, item.frame, output_kinds(spec.png, spec.formats))


def _required(spec: RunSpec) -> tuple[str, ...]:
    """The kinds a done scan must have recorded: all this run writes but the optional ones."""
    return tuple(k for k in output_kinds(spec.png, spec.formats) if not OUTPUTS[k].optional)


def plan_run(items: list[ScanItem], spec: RunSpec, journal: Journal) -> tuple[list[ScanItem], int]:
    """The scans still to do (not done with these settings, outputs intact) and how many are
    skipped; removes every temporary file a killed writer left for this run's scans."""
    remove_stale_temporaries([p for it in items for p in output_paths(spec.out, it.sequence, it.frame).values()])
    todo = [it for it in items if not journal.is_done(it.key, _input(it), _paths(spec, it), _required(spec))]
    return todo, len(items) - len(todo)


def record(journal: Journal, spec: RunSpec, outcome: ScanOutcome, summary: RunSummary) -> None:
    """Journal one outcome, count it and print its line. A failed scan keeps no outputs (of this
    run or an older one); a fatal failure (disk full) raises ``DiskFullError`` unrecorded."""
    item = outcome.item
    paths = output_paths(spec.out, item.sequence, item.frame)
    if outcome.error is None:
        journal.record_done(item.key, outcome.input_id or {}, {k: paths[k] for k in outcome.outputs}, outcome.seconds)
        summary.completed += 1
        print(f"{item.name}: {outcome.summary} -> {paths['npz'].parent}", flush=True)
        return
    remove_outputs(paths)
    if outcome.fatal:
        raise DiskFullError(outcome.error)
    journal.record_failed(item.key, item.where, outcome.error)
    summary.failed.append((item, outcome.error))
    print(f"{item.name}: FAILED: {outcome.error}", file=sys.stderr, flush=True)


def preflight(worker: ScanWorker) -> None:
    """Refuse the run's settings before the first scan: the sampler, steps and memory of one
    completion (``Pipeline.check_options``) and the disk space of one scan's outputs."""
    budget = worker.pipe.check_options(worker.spec.options)
    check_free_space(worker.spec.out, budget.output_bytes, "one scan's outputs")


def run_scans(items: list[ScanItem], spec: RunSpec, shard_name: str = "", overwrite: bool = False,
              keep_going: bool = True, outcomes: Callable[[list[ScanItem]], Iterable[ScanOutcome]] | None = None,
              ) -> RunSummary:
    """Complete ``items`` into ``spec.out`` with a journal (see the module docstring).

    ``outcomes(todo)`` yields one ``ScanOutcome`` per scan to do, in any order (default: a
    ``ScanWorker`` in this process, in order). Without ``keep_going`` the first failure raises
    ``InputError`` after it is journaled. The journal's lock is held until the run ends."""
    worker = ScanWorker(spec)
    preflight(worker)
    journal = Journal.open(spec.out, worker.identity(), shard_name, overwrite)
    stream: Iterator[ScanOutcome] = iter(())
    try:
        todo, skipped = plan_run(items, spec, journal)
        summary = RunSummary(skipped=skipped)
        stream = iter(outcomes(todo) if outcomes is not None else map(worker.complete, todo))
        for outcome in stream:
            record(journal, spec, outcome, summary)
            if outcome.error is not None and not keep_going:
                raise InputError(outcome.error)
        # a worker killed mid-write (another process, a Ray actor) leaves temporaries behind
        remove_stale_temporaries([p for it in todo for p in output_paths(spec.out, it.sequence, it.frame).values()])
    finally:
        getattr(stream, "close", lambda: None)()  # stops the Ray actors of a run that raised
        journal.close()
    return summary
