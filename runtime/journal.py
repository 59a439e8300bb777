"""The journal of a dataset run: which scans are done, with which settings, and which failed.

An append-only JSON-lines file in the output folder (``journal.jsonl``; a shard writes
``journal.shard-I-of-N.jsonl`` so that array jobs never share a file). Its first record is the
run's header: the model (``weights_sha256``, the support gate's sha256) and the completion
settings. Every later record is one scan's outcome::

    {"kind": "done", "scan": "08/000123", "input": {...size, mtime_ns, sha256}, "outputs": {...}}
    {"kind": "failed", "scan": "08/000124", "input": "...", "error": "..."}

A scan counts as done only when its record exists AND its outputs are there with the recorded
sizes AND its input is unchanged, so a run killed at any point resumes to the same bytes. A
record is appended (flushed and fsync'ed) only after every output file is in place; a torn last
line from a kill is ignored. A rerun with other settings is refused unless ``overwrite``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InputError

FORMAT = 1
PATTERN = "journal*.jsonl"


def file_identity(path: Path, sha256: str | None = None) -> dict[str, Any]:
    """What identifies an input file: size, mtime and (computed unless given) its sha256."""
    st = path.stat()
    if sha256 is None:
        sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256}


def _same_input(recorded: dict[str, Any], path: Path) -> bool:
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


def _differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


@dataclass
class Journal:
    """The journal of one run (or shard) in ``out``; see the module docstring."""

    path: Path
    header: dict[str, Any]
    done: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def open(cls, out: Path, header: dict[str, Any], shard_name: str = "", overwrite: bool = False) -> "Journal":
        """Open (or start) the journal of this run in ``out``. Every journal already there must
        carry the same header; one with other settings is refused (``overwrite``: removed and
        its scans redone). Done records of all of them (other shards' included) count."""
        header = {"kind": "run", "format": FORMAT, **header}
        out.mkdir(parents=True, exist_ok=True)
        path = out / (f"journal.{shard_name}.jsonl" if shard_name else "journal.jsonl")
        done: dict[str, dict[str, Any]] = {}
        for other in sorted(out.glob(PATTERN)):
            records = _read_records(other)
            if not records:
                continue
            diff = _differences(records[0], header)
            if diff and not overwrite:
                raise InputError(
                    f"{out} holds completions made with other settings ({'; '.join(diff[:4])}; see {other.name}); "
                    "complete into another --out, or pass --overwrite to redo them with these settings"
                )
            if diff:
                other.unlink()
                continue
            done.update({r["scan"]: r for r in records[1:] if r.get("kind") == "done" and "scan" in r})
        journal = cls(path, header, done)
        if not path.is_file() or not _read_records(path):
            journal._append(header, truncate=True)
        elif not path.read_bytes().endswith(b"\n"):
            with open(path, "a", encoding="utf-8") as f:  # end a line torn by a kill before appending
                f.write("\n")
        return journal

    def is_done(self, key: str, input_path: Path, outputs: dict[str, Path]) -> bool:
        """Whether scan ``key`` was completed from this very input, all its outputs intact."""
        rec = self.done.get(key)
        if rec is None or not _same_input(rec.get("input", {}), input_path):
            return False
        for kind, size in rec.get("outputs", {}).items():
            p = outputs.get(kind)
            if p is None or not p.is_file() or p.stat().st_size != size:
                return False
        return True

    def record_done(self, key: str, input_id: dict[str, Any], outputs: dict[str, Path], seconds: float) -> None:
        """Append the done record of ``key`` (call it after every output file is in place)."""
        rec = {"kind": "done", "scan": key, "input": input_id, "seconds": round(seconds, 3),
               "outputs": {k: p.stat().st_size for k, p in outputs.items()}}
        self._append(rec)
        self.done[key] = rec

    def record_failed(self, key: str, input_path: Path, error: str) -> None:
        self._append({"kind": "failed", "scan": key, "input": str(input_path), "error": error})
        self.done.pop(key, None)

    def _append(self, record: dict[str, Any], truncate: bool = False) -> None:
        line = json.dumps(record, sort_keys=True) + "\n"
        with open(self.path, "w" if truncate else "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
