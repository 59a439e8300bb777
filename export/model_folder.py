"""One writer per model folder: what ``diffssc import lidiff`` and ``diffssc export`` check before
any work, the lock they hold while they write, the temporary folder they build in, and how the
result is put in place.

Before any net is loaded (:meth:`ModelFolderWriter.open`): ``--out`` must not be a file, nor be
or hold a source of the command (a checkpoint's folder, the checkpoints folder, the ``--base``
or ``--segmenter`` folder), and it and the folder beside it must be writable. Then the folder's
lock is taken (``RunLock.acquire_folder``: ``.NAME.lock`` beside it, gone with its holder, even
after a ``kill -9``): a second writer is refused naming the first. Under the lock the existing
folder is judged by its kind (``MODEL_KINDS``), and the temporaries dead writers left beside it
and inside it are removed (``remove_stale_temporaries``: a live writer's are kept).

The folder is built in ``.NAME.PID-XXXXXXXXXXXX.tmp`` beside it (``temporary_path``: one per
writer, named with its pid) and published (:meth:`ModelFolderWriter.publish`) whole - a new
folder, an import, or ``--overwrite``: the old folder goes, nothing of it stays mixed in - or,
for a re-export into a model folder of the same kind, file by file with the manifest last (a
reader that catches the folder half-replaced gets a clear weights-hash mismatch; the folder's
other files, a model card or a support gate, are kept). :meth:`ModelFolderWriter.existing`
holds the lock of a folder whose files are added in place (the precision variants).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from types import TracebackType
from typing import Iterator, Mapping

from diffssc_runtime.errors import InputError, ModelError
from diffssc_runtime.io.files import check_writable_dir, remove_stale_temporaries, temporary_path
from diffssc_runtime.model.folder import DIFFSSC, LIDIFF, STUDENT, manifest_kind
from diffssc_runtime.model.manifest import load_manifest_json
from diffssc_runtime.runs.lock import RunLock

__all__ = ["MODEL_KINDS", "ModelFolderWriter", "model_kind"]

UNKNOWN, EMPTY = "unknown", "empty"

#: What a folder judged as an output holds, in words, by ``model_kind``.
MODEL_KINDS = {DIFFSSC: "a diffssc model", STUDENT: "a distilled student", LIDIFF: "an imported LiDiff-family model",
               UNKNOWN: "a manifest.json of no known model", EMPTY: "an empty folder"}


def model_kind(folder: Path) -> str | None:
    """What ``folder`` holds, a key of ``MODEL_KINDS``: the kind its manifest names
    (``folder.manifest_kind``; its structure is not checked: a damaged model folder can still
    be replaced), ``unknown`` for a manifest.json that reads as none, ``empty``; None for a
    folder with files but no manifest.json (not a model folder)."""
    path = folder / "manifest.json"
    if not path.is_file():
        return EMPTY if not any(folder.iterdir()) else None
    try:
        return manifest_kind(load_manifest_json(folder), path)
    except (ModelError, OSError):
        return UNKNOWN


def _check_not_a_source(out: Path, flag: str, source_flag: str, source: Path) -> None:
    """Refuse ``out`` when it is the folder of ``source`` (a file or a folder) or holds it."""
    o, s = out.resolve(), source.resolve()
    is_folder = s.is_dir()
    what = f"the {source_flag} folder {source}" if is_folder else f"the {source_flag} {source}"
    if is_folder and s == o:
        relation = "is"
    elif s.is_file() and s.parent == o:
        relation = "is the folder of"
    elif s.is_relative_to(o):
        relation = "holds"
    else:
        return
    raise InputError(f"{flag} {out} {relation} {what}: the model folder would be written over its own source; "
                     f"choose another {flag}")


def _check_writable(folder: Path, flag: str) -> None:
    """``folder`` (when it exists) and the folder beside it (its lock and temporaries) writable."""
    try:
        check_writable_dir(folder.parent, flag)
    except InputError as exc:
        why = getattr(exc.__cause__, "strerror", None) or "cannot write there"
        raise InputError(f"{flag} {folder}: {folder.parent} is not writable ({why}); the folder's writer keeps its "
                         f"lock and its temporary folder beside it; choose another {flag}") from None
    if folder.is_dir():
        check_writable_dir(folder, flag)


def _replace_whole(folder: Path, staged: Path) -> None:
    """Rename ``staged`` onto ``folder``; an old ``folder`` is moved aside first and removed after."""
    old = temporary_path(folder) if folder.exists() else None
    if old is not None:
        os.rename(folder, old)
    try:
        os.rename(staged, folder)
    except BaseException:
        if old is not None:
            os.rename(old, folder)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _update_files(folder: Path, staged: Path, files: list[str]) -> None:
    """Move ``files`` (relative names) of ``staged`` into ``folder``, each by an atomic rename,
    ``manifest.json`` last."""
    for name in sorted(files, key=lambda n: n == "manifest.json"):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        os.replace(staged / name, folder / name)


class ModelFolderWriter:
    """The one writer of a model folder while it is open (its lock held; a context manager that
    releases it): build in :meth:`staging`, put in place with :meth:`publish`."""

    def __init__(self, folder: Path, lock: RunLock, whole: bool) -> None:
        self.folder, self.lock, self.whole = folder, lock, whole

    @classmethod
    def open(cls, folder: str | os.PathLike, kind: str, sources: Mapping[str, Path], overwrite: bool,
             update: bool = False, flag: str = "--out") -> "ModelFolderWriter":
        """Check ``folder`` (the ``flag`` of a command writing a model of ``kind``, a key of
        ``MODEL_KINDS``, from ``sources``: flag -> path), lock it and remove dead writers'
        temporaries; raises ``InputError`` naming the flag and the fix.

        ``overwrite``: an existing model folder may be replaced whole. ``update``: one of the
        same ``kind`` is updated file by file without it (a re-export); otherwise any existing
        folder needs ``overwrite``. A folder with files but no manifest.json is never replaced."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise InputError(f"{flag} {folder} is a file; name the model folder to write (a file is never replaced)")
        for source_flag, source in sources.items():
            _check_not_a_source(folder, flag, source_flag, Path(source))
        _check_writable(folder, flag)
        lock = RunLock.acquire_folder(folder, flag)
        try:
            whole = cls._judge(folder, flag, kind, overwrite, update)
            remove_stale_temporaries(paths=[folder])  # beside: the builds of killed writers
            remove_stale_temporaries(folder=folder)  # inside: killed atomic writes
        except BaseException:
            lock.release()
            raise
        return cls(folder, lock, whole)

    @staticmethod
    def _judge(folder: Path, flag: str, kind: str, overwrite: bool, update: bool) -> bool:
        """Whether the model is published whole (else file by file), or raise for a folder it may not replace."""
        if not folder.exists():
            return True
        existing = model_kind(folder)
        if existing is None:
            raise InputError(f"{flag} {folder} holds files but no manifest.json: it is not a model folder, and "
                             f"--overwrite replaces only a model folder; choose another {flag}")
        if update and existing in (kind, EMPTY):
            return overwrite or existing == EMPTY
        if overwrite:
            return True
        if update:
            raise InputError(f"{flag} {folder} holds {MODEL_KINDS[existing]}, not {MODEL_KINDS[kind]}; pass --overwrite "
                             f"to replace the whole folder, or choose another {flag}")
        raise InputError(f"{flag} {folder} exists ({MODEL_KINDS[existing]}); pass --overwrite to replace it, or "
                         f"choose another {flag}")

    @classmethod
    def existing(cls, folder: str | os.PathLike, flag: str = "--model") -> "ModelFolderWriter":
        """Lock the existing model folder ``folder`` to add files to it in place (checked
        writable first; dead writers' temporaries in it are removed)."""
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"{flag} {folder}: model folder not found (export one with `diffssc export`)")
        _check_writable(folder, flag)
        lock = RunLock.acquire_folder(folder, flag)
        try:
            remove_stale_temporaries(folder=folder)
        except BaseException:
            lock.release()
            raise
        return cls(folder, lock, whole=False)

    @contextlib.contextmanager
    def staging(self) -> Iterator[Path]:
        """A new temporary folder beside the model folder (``.NAME.PID-XXXXXXXXXXXX.tmp``),
        removed on leaving (whatever :meth:`publish` did not move)."""
        staged = temporary_path(self.folder)
        try:
            staged.mkdir()
            yield staged
        finally:
            shutil.rmtree(staged, ignore_errors=True)

    def publish(self, staged: Path, files: list[str] | None = None) -> None:
        """Put ``staged`` in place: whole, or (updating a model folder of the same kind) its
        ``files``, relative names, one by one with ``manifest.json`` last."""
        if self.whole:
            _replace_whole(self.folder, staged)
        elif files is None:
            raise ValueError("publish: a file-by-file update needs the list of files")
        else:
            _update_files(self.folder, staged, files)

    def __enter__(self) -> "ModelFolderWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.lock.release()
