"""The manifest of an imported LiDiff-family model folder (``diffssc import lidiff``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import ModelError
from ..model.manifest import graph_table_errors, is_folder_file, json_type, load_manifest_json, type_errors

FORMAT = "diffssc-lidiff"
#: State-dict layouts ``diffssc import lidiff`` reads (``diffssc_export.lidiff_checkpoint.LAYOUTS``).
LAYOUTS = ("lidiff", "scorelidar")
FORMAT_VERSION = 1
#: Positional (non-index) inputs of each graph: the rest are the pyramid and match tensors.
GRAPH_LEADING = {"encoder": 1, "denoiser": 3, "refiner": 1}
#: The graphs every imported folder has (the refiner comes with ``--refine``).
REQUIRED_GRAPHS = ("encoder", "denoiser")
_NUMBER = (int, float)
#: Top-level entries the runtime reads, with their JSON types.
REQUIRED: dict[str, type | tuple[type, ...]] = {
    "layout": str, "solver": dict, "guidance": _NUMBER, "resolution": _NUMBER, "num_points": int,
    "max_range": _NUMBER, "min_range": _NUMBER, "widths": list, "graphs": dict, "files": dict, "weights_sha256": str,
    "plan_parts": int,
}
#: What to do about a damaged manifest of an imported folder.
FIX = "restore it or re-run `diffssc import lidiff`"

__all__ = ["FORMAT", "FORMAT_VERSION", "LAYOUTS", "GRAPH_LEADING", "check_lidiff_structure", "is_lidiff_model",
           "read_lidiff_manifest"]


def is_lidiff_model(model_dir: str | Path) -> bool:
    """Whether ``model_dir`` holds an imported LiDiff-family model."""
    path = Path(model_dir) / "manifest.json"
    try:
        return json.loads(path.read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _segmenter_errors(segmenter: object) -> list[str]:
    """``segmenter``: null, or the folder (inside the import) of the copied diffssc segmenter and its source."""
    if segmenter is None:
        return []
    if not isinstance(segmenter, dict):
        return [f"segmenter (expected null or an object naming the copied segmenter's folder, got {json_type(segmenter)})"]
    bad = [] if is_folder_file(segmenter.get("folder")) else ["segmenter.folder (expected a folder name in the model folder)"]
    if not isinstance(segmenter.get("source", ""), str):
        bad.append(f"segmenter.source (expected the source model's name, got {json_type(segmenter['source'])})")
    return bad


def check_lidiff_structure(manifest: dict[str, Any], path: Path) -> None:
    """Refuse an imported folder's manifest (``path``) the runtime cannot read as it is: format and
    version, the entries of ``REQUIRED`` and their types, the graph table
    (``model.manifest.graph_table_errors``), the layout and the segmenter entry. Each wrong entry
    is named (each graph's sha256 is checked when its session loads, ``sessions.GraphSession``)."""
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: not a {FORMAT} v{FORMAT_VERSION} manifest; re-run diffssc import lidiff")
    bad = type_errors(manifest, REQUIRED)
    if not bad:
        bad = [*graph_table_errors(manifest, tuple(GRAPH_LEADING), REQUIRED_GRAPHS),
               *_segmenter_errors(manifest.get("segmenter"))]
        if manifest["layout"] not in LAYOUTS:
            bad.append(f"layout (expected one of {', '.join(LAYOUTS)}, got {manifest['layout']!r})")
    if bad:
        raise ModelError(f"{path}: entries missing or of the wrong type: {'; '.join(bad)}; {FIX}")


def read_lidiff_manifest(model_dir: str | Path) -> dict[str, Any]:
    """The manifest of an imported folder, its structure checked (``check_lidiff_structure``)."""
    manifest = load_manifest_json(model_dir)
    check_lidiff_structure(manifest, Path(model_dir) / "manifest.json")
    return manifest
