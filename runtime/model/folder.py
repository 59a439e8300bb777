"""What a model folder is, and the refusal of a folder a command cannot use.

Three kinds of folder hold a ``manifest.json``: a diffssc export (``diffssc export``: segmenter,
condition, denoiser and refiner graphs), a distilled student (an export whose ``base`` names the
teacher folder it borrows graphs from) and an imported LiDiff-family folder (``diffssc import
lidiff``: ``format`` ``diffssc-lidiff``, its own graphs). ``model_folder`` reads the manifest
once, finds the kind, checks the structure for that kind (``manifest.check_structure``,
``lidiff.manifest.check_lidiff_structure``) and refuses a kind the caller cannot use, saying what
the folder is and what the caller needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ModelError
from ..lidiff.manifest import FORMAT as LIDIFF_FORMAT
from ..lidiff.manifest import check_lidiff_structure
from .manifest import FIX, check_structure, load_manifest_json
from .shipped import SHIPPED

DIFFSSC, STUDENT, LIDIFF = "diffssc", "student", "lidiff"
KINDS = (DIFFSSC, STUDENT, LIDIFF)
#: The kinds the diffssc pipeline (``Pipeline``) runs: an export and a student beside its base.
DIFFSSC_KINDS = (DIFFSSC, STUDENT)
#: The diffssc model folder a refusal names as an example.
EXAMPLE = SHIPPED.as_posix()

__all__ = ["DIFFSSC", "DIFFSSC_KINDS", "EXAMPLE", "KINDS", "LIDIFF", "STUDENT", "ModelFolder", "manifest_kind",
           "model_folder"]


@dataclass(frozen=True)
class ModelFolder:
    """A model folder: its path, its kind (``KINDS``) and its manifest, checked for that kind."""

    path: Path
    kind: str
    manifest: dict[str, Any]

    def describe(self) -> str:
        """What the folder is, in words (for refusals)."""
        m = self.manifest
        if self.kind == LIDIFF:
            seg = m.get("segmenter")
            copy = f", with a copy of the segmenter of {seg['source']}" if isinstance(seg, dict) and seg.get("source") else ""
            return f"an imported LiDiff-family model folder (format {m['format']} v{m['format_version']}, " \
                   f"`diffssc import lidiff`{copy})"
        if self.kind == STUDENT:
            return f"a distilled student (it runs the {' and '.join(m['base_graphs'])} graphs of its base folder {m['base']})"
        return "a diffssc model folder"


def manifest_kind(manifest: dict[str, Any], path: Path) -> str:
    """The kind of folder ``manifest`` (of ``path``) describes; an unknown ``format`` is refused."""
    fmt = manifest.get("format")
    if fmt is None:
        return STUDENT if "base" in manifest else DIFFSSC
    if fmt == LIDIFF_FORMAT:
        return LIDIFF
    raise ModelError(f"{path}: format {fmt!r} is none this diffssc reads (a diffssc export has no 'format', an "
                     f"imported LiDiff-family folder {LIDIFF_FORMAT!r}); {FIX}")


def model_folder(model_dir: str | Path, kinds: tuple[str, ...] = KINDS, flag: str = "", needs: str = "") -> ModelFolder:
    """``model_dir`` as a :class:`ModelFolder`: its manifest read, its kind found and its structure
    checked for that kind. A kind not in ``kinds`` is refused naming ``flag`` (the argument that
    named the folder, if any), what the folder is and ``needs`` (what the caller needs and the fix;
    default: a diffssc model folder)."""
    path = Path(model_dir)
    manifest = load_manifest_json(path)
    folder = ModelFolder(path, manifest_kind(manifest, path / "manifest.json"), manifest)
    check = check_lidiff_structure if folder.kind == LIDIFF else check_structure
    check(manifest, path / "manifest.json")
    if folder.kind not in kinds:
        named = f"{flag} {path}" if flag else str(path)
        raise ModelError(f"{named}: {folder.describe()}; "
                         f"{needs or f'this needs a diffssc model folder (`diffssc export`), e.g. {EXAMPLE}'}")
    return folder
