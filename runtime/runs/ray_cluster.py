"""Scale-out of a dataset run on Ray (the optional ``cluster`` extra; never imported by the base
runtime).

One :class:`~diffssc_runtime.runs.dataset.ScanWorker` per Ray actor: the onnxruntime sessions
load once per actor and every actor completes scans with ``--threads`` intra-op threads. Actors
write the outputs (atomically, on a file system the driver shares: the local disk, or NFS /
Lustre on a cluster); the driver alone writes the journal, so the files and the journal are
those of the single-process run. An actor that dies (killed, out of memory, node lost) is
restarted by Ray and its scan retried; what it left half-written is removed at the end. A local
instance this run started is stopped with the run, and a watchdog process stops it if the
driver is killed (SIGKILL leaves Ray's agents running otherwise).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any, Iterator

from ..config_base import is_integer
from ..errors import DiffsscError, InputError
from .dataset import RunSpec, ScanOutcome, ScanWorker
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
        if a is not None and (not is_integer(a) or a < 1):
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
    before = set(_descendants(os.getpid()))
    ray.init(**kwargs)
    if options.address is None:  # the processes this call started, not the caller's own children
        _watch_local_ray([p for p in _descendants(os.getpid()) if p not in before])
    return True


#: The watchdog of a local Ray: it waits for its stdin to close (the driver's end, on any exit,
#: SIGKILL included) and then kills the processes the local instance started.
_WATCHDOG = """
import os, signal, sys
sys.stdin.read()
for pid in map(int, sys.argv[1:]):
    try:
        os.kill(pid, signal.SIGKILL)
    except OSError:
        pass
"""


def _descendants(root: int) -> list[int]:
    """Every process below ``root`` now (from ``/proc``; empty where it cannot be read)."""
    children: dict[int, list[int]] = {}
    try:
        entries = [e for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return []
    for e in entries:
        try:
            with open(f"/proc/{e}/stat", encoding="ascii", errors="replace") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(e))
    out, todo = [], [root]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _watch_local_ray(pids: list[int]) -> None:
    """Start the watchdog that stops the local Ray's processes ``pids`` when this driver ends
    without ``ray.shutdown`` (a SIGKILL leaves Ray's agents running otherwise)."""
    import subprocess
    import sys

    if not pids:
        return
    watchdog = subprocess.Popen([sys.executable, "-c", _WATCHDOG, *map(str, pids)], stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    _WATCHDOGS.append(watchdog)  # its stdin stays open for this process's lifetime


_WATCHDOGS: list[Any] = []


def _stop_watchdogs() -> None:
    """After ``ray.shutdown``: end the watchdogs without their kill (the pids are gone and may be
    reused)."""
    while _WATCHDOGS:
        w = _WATCHDOGS.pop()
        w.kill()
        w.wait()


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
                _stop_watchdogs()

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
