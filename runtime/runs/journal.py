"""The journal of a dataset run: which scans are done, with which settings, and which failed.

An append-only JSON-lines file in the output folder (``journal.jsonl``; a shard writes
``journal.shard-I-of-N.jsonl`` so that array jobs never share a file). Its first record is the
run's header: the model (``weights_sha256``, the support gate's sha256) and the completion
settings. Every later record is one scan's outcome::

    {"kind": "done", "scan": "08/000123", "input": {...size, mtime_ns, sha256}, "outputs": {...}}
    {"kind": "failed", "scan": "08/000124", "input": "...", "error": "..."}

The input of a message of a bag is ``{bag, topic, stamp_ns, size, sha256}``: the message's own
bytes, never the whole bag's (:func:`message_identity`). A scan counts as done only when its
record exists AND every output this run writes is recorded and there with its recorded size AND
its input is unchanged, so a run killed at any point resumes to the same bytes. A
record is appended (flushed and fsync'ed) only after every output file is in place; a torn last
line from a kill is ignored, and so is a record of the wrong shape (edited by hand: its scan is
redone). A rerun with other settings is refused unless ``overwrite``; a journal that holds no
completed scan locks nothing (it is replaced). A journal whose first record is not its header is
refused: the settings its scans were made with are unknown.

One run at a time writes a journal: :mod:`.lock` holds ``JOURNAL.lock`` from :meth:`Journal.open`
to :meth:`Journal.close`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config_base import differences
from ..errors import InputError
from ..io.disk import disk_full_error, is_disk_full
from ..io.files import atomic_write_bytes
from .lock import RunLock, holder, is_locked

FORMAT = 1
PATTERN = "journal*.jsonl"


def file_identity(path: Path, sha256: str | None = None) -> dict[str, Any]:
    """What identifies an input file: size, mtime and (computed unless given) its sha256."""
    st = path.stat()
    if sha256 is None:
        sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256}


def message_identity(bag: Path, topic: str, stamp_ns: int, size: int, sha256: str) -> dict[str, Any]:
    """What identifies a message of a bag: its topic, header stamp, size and the sha256 of its
    serialized bytes (the bag's path is recorded for the reader, not compared: a moved bag is
    the same input)."""
    return {"bag": str(bag), "topic": topic, "stamp_ns": int(stamp_ns), "size": int(size), "sha256": sha256}


#: The keys a recorded message identity is compared on.
_MESSAGE_KEYS = ("topic", "stamp_ns", "size", "sha256")


def _same_input(recorded: dict[str, Any], path: Path | dict[str, Any]) -> bool:
    if isinstance(path, dict):  # a message: its identity, made when the bag was listed
        return all(recorded.get(k) == path.get(k) for k in _MESSAGE_KEYS)
    try:
        st = path.stat()
    except OSError:
        return False
    if recorded.get("size") != st.st_size:
        return False
    if recorded.get("mtime_ns") == st.st_mtime_ns:
        return True
    return recorded.get("sha256") == file_identity(path)["sha256"]  # touched or copied: compare contents


def _read_records(path: Path) -> list[dict[str, Any]]:
    records = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a kill mid-append
        if isinstance(rec, dict):
            records.append(rec)
    return records


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _valid_input(inp: Any) -> bool:
    """A file identity (size, mtime_ns, sha256) or a message identity (topic, stamp_ns, size, sha256)."""
    if not isinstance(inp, dict) or not _is_count(inp.get("size")) or not isinstance(inp.get("sha256"), str):
        return False
    if "topic" in inp:
        return isinstance(inp["topic"], str) and isinstance(inp.get("stamp_ns"), int)
    return _is_count(inp.get("mtime_ns"))


def valid_done(rec: dict[str, Any]) -> bool:
    """Whether ``rec`` is a done record of the shape :meth:`Journal.record_done` writes (a
    record edited into another shape is ignored: its scan is redone)."""
    outs = rec.get("outputs")
    return (rec.get("kind") == "done" and isinstance(rec.get("scan"), str) and _valid_input(rec.get("input"))
            and isinstance(outs, dict) and all(isinstance(k, str) and _is_count(v) for k, v in outs.items()))


@dataclass
class Journal:
    """The journal of one run (or shard) in ``out``; see the module docstring."""

    path: Path
    header: dict[str, Any]
    done: dict[str, dict[str, Any]] = field(default_factory=dict)
    lock: RunLock | None = None

    @classmethod
    def open(cls, out: Path, header: dict[str, Any], shard_name: str = "", overwrite: bool = False) -> "Journal":
        """Lock and open (or start) the journal of this run in ``out``. Every journal already there
        must carry the same header; one with other settings and completed scans is refused
        (``overwrite``: removed and its scans redone). Done records of all of them (other
        shards' included) count. Call :meth:`close` when the run ends."""
        header = {"kind": "run", "format": FORMAT, **header}
        out.mkdir(parents=True, exist_ok=True)
        path = out / (f"journal.{shard_name}.jsonl" if shard_name else "journal.jsonl")
        lock = RunLock.acquire(path)
        try:
            journal = cls(path, header, _done_records(out, path, header, overwrite), lock)
            journal._start()
        except BaseException:
            lock.release()
            raise
        return journal

    def close(self) -> None:
        """Release the run's lock (idempotent)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _start(self) -> None:
        if not self.path.is_file() or not _read_records(self.path):  # atomic: a full disk leaves no 0-byte journal
            atomic_write_bytes(self.path, (json.dumps(self.header, sort_keys=True) + "\n").encode())
        elif not self.path.read_bytes().endswith(b"\n"):
            self._write("\n")  # end a line torn by a kill before appending

    def is_done(self, key: str, input_path: Path | dict[str, Any], outputs: dict[str, Path],
                required: tuple[str, ...] = ()) -> bool:
        """Whether scan ``key`` was completed from this very input (a file's path, or a message's
        :func:`message_identity`), every kind of ``required`` recorded (a run that adds an output
        kind redoes the scans without it) and all its recorded outputs intact."""
        rec = self.done.get(key)
        if rec is None or not _same_input(rec["input"], input_path):
            return False
        if any(kind not in rec["outputs"] for kind in required):
            return False
        for kind, size in rec["outputs"].items():
            p = outputs.get(kind)
            if p is None or not p.is_file() or p.stat().st_size != size:
                return False
        return True

    def record_done(self, key: str, input_id: dict[str, Any], outputs: dict[str, Path], seconds: float) -> None:
        """Append the done record of ``key`` (call it after every output file is in place)."""
        rec = {"kind": "done", "scan": key, "input": input_id, "seconds": round(seconds, 3),
               "outputs": {k: p.stat().st_size for k, p in outputs.items()}}
        self._write(json.dumps(rec, sort_keys=True) + "\n")
        self.done[key] = rec

    def record_failed(self, key: str, input_path: Path | str, error: str) -> None:
        self._write(json.dumps({"kind": "failed", "scan": key, "input": str(input_path), "error": error},
                               sort_keys=True) + "\n")
        self.done.pop(key, None)

    def _write(self, text: str) -> None:
        try:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            if is_disk_full(exc):
                raise disk_full_error(self.path, exc) from None
            raise


def _done_records(out: Path, path: Path, header: dict[str, Any], overwrite: bool) -> dict[str, dict[str, Any]]:
    """The done records of every journal in ``out`` whose header is ``header``; journals of other
    settings are refused, or removed when they hold no completed scan or ``overwrite``."""
    done: dict[str, dict[str, Any]] = {}
    for other in sorted(out.glob(PATTERN)):
        records = _read_records(other)
        if not records:
            continue
        if records[0].get("kind") != "run" and not overwrite:
            raise InputError(
                f"{other}: its first record is not the run header (a {records[0].get('kind')!r} record): the "
                "journal was edited or damaged, so the settings of its scans are unknown; move it away (its "
                "scans are then redone) or pass --overwrite to redo them with these settings"
            )
        scans = [r for r in records[1:] if valid_done(r)]
        diff = differences(records[0], header) if records[0].get("kind") == "run" else ["header: missing"]
        if not diff:
            done.update({r["scan"]: r for r in scans})
            continue
        if other != path and is_locked(other):
            raise InputError(f"{out}: another run with other settings is completing into this folder "
                             f"({holder(other)}; {other.name}: {'; '.join(diff[:4])}); complete into another --out")
        if scans and not overwrite:
            raise InputError(
                f"{out} holds completions made with other settings ({'; '.join(diff[:4])}; see {other.name}); "
                "complete into another --out, or pass --overwrite to redo them with these settings"
            )
        other.unlink()  # other settings, and nothing completed with them (or --overwrite)
    return done
