"""Scale-out of a dataset run on Ray (the optional ``cluster`` extra; never imported by the base
runtime).

One :class:`~diffssc_runtime.dataset_run.ScanWorker` per Ray actor: the onnxruntime sessions
load once per actor and every actor completes scans with ``--threads`` intra-op threads. Actors
write the outputs (atomically, on a file system the driver shares: the local disk, or NFS /
Lustre on a cluster); the driver alone writes the journal, so the files and the journal are
those of the single-process run. An actor that dies (killed, out of memory, node lost) is
restarted by Ray and its scan retried; what it left half-written is removed at the end.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any, Iterator

from .dataset_run import RunSpec, ScanOutcome, ScanWorker
from .errors import DiffsscError, InputError
from .scans import ScanItem

#: Restarts of a dead actor and retries of its scan before the scan is recorded as failed.
MAX_RETRIES = 3


@dataclass(frozen=True)
class RayOptions:
    """Where and how wide: ``address`` of a running cluster (``None``: start a local Ray with
    this machine's CPUs; ``"auto"``: the cluster this node belongs to) and the actor count
    (``None``: one per ``threads`` CPUs of the cluster)."""

    address: str | None = None
    actors: int | None = None

    def __post_init__(self) -> None:
        a = self.actors
        if a is not None and (isinstance(a, bool) or not isinstance(a, int) or a < 1):
            raise InputError(f"--actors must be an integer >= 1, got {a!r}")


def _ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise DiffsscError("--ray needs the 'cluster' extra (ray is not installed): "
                           "pip install 'diffssc[cluster]'") from None
    return ray


def _actor_count(ray: Any, spec: RunSpec, options: RayOptions) -> int:
    """Actors that can all run at once: one per ``--threads`` CPUs of the cluster, or ``--actors``
    when it fits (more would wait for a CPU that never frees: it is capped, with a warning)."""
    fit = max(1, int(ray.cluster_resources().get("CPU", 1)) // max(1, spec.threads or 1))
    if options.actors is None:
        return fit
    if options.actors > fit:
        warnings.warn(f"--actors {options.actors}: the cluster has CPUs for {fit} actor(s) of --threads "
                      f"{spec.threads or 1}; running {fit}", stacklevel=2)
        return fit
    return options.actors


def _init(ray: Any, options: RayOptions) -> bool:
    """Connect (or start a local instance); returns whether this call started it."""
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False, "include_dashboard": False}
    if options.address is None:
        kwargs["num_cpus"] = len(os.sched_getaffinity(0))
    else:
        kwargs = {"address": options.address, "log_to_driver": False}
    ray.init(**kwargs)
    return True


def ray_outcomes(spec: RunSpec, options: RayOptions):  # noqa: ANN201 - returns the run_scans callback
    """The ``outcomes`` callback of ``run_scans`` that completes the scans on Ray actors."""

    def outcomes(todo: list[ScanItem]) -> Iterator[ScanOutcome]:
        if not todo:
            return
        ray = _ray()
        started = _init(ray, options)
        try:
            yield from _complete_on_actors(ray, spec, options, todo)
        finally:
            if started:
                ray.shutdown()

    return outcomes


def _complete_on_actors(ray: Any, spec: RunSpec, options: RayOptions, todo: list[ScanItem]) -> Iterator[ScanOutcome]:
    """The driver's work queue: an actor gets its first scan once it has started (answered
    ``ready``) and its next one when it returns a result, so an actor that never gets a CPU
    never holds a scan. Scans no actor could take are returned failed."""
    cpus = float(max(1, spec.threads or 1))
    actor_cls = ray.remote(num_cpus=cpus, max_restarts=MAX_RETRIES, max_task_retries=MAX_RETRIES)(ScanWorker)
    actors = [actor_cls.remote(spec) for _ in range(min(_actor_count(ray, spec, options), len(todo)))]
    queue = list(reversed(todo))
    running: dict[Any, tuple[Any, ScanItem | None]] = {actor.ready.remote(): (actor, None) for actor in actors}

    def submit(actor: Any) -> None:
        if queue:
            item = queue.pop()
            running[actor.complete.remote(item)] = (actor, item)

    while True:
        refs = [r for r, (_, item) in running.items() if queue or item is not None]
        if not refs:
            break
        ready, _ = ray.wait(refs, num_returns=1)
        actor, item = running.pop(ready[0])
        try:
            result = ray.get(ready[0])
        except ray.exceptions.RayError as exc:  # the actor died more than MAX_RETRIES times
            if item is not None:
                yield ScanOutcome(item, error=f"{item.path}: Ray worker lost after {MAX_RETRIES} retries "
                                              f"({type(exc).__name__}: {str(exc).splitlines()[0]})")
            continue
        submit(actor)
        if item is not None:
            yield result
    for item in reversed(queue):
        yield ScanOutcome(item, error=f"{item.path}: no Ray actor could start (each needs {cpus:g} CPU(s))")
