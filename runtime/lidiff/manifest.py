"""The manifest of an imported LiDiff-family model folder (``diffssc import lidiff``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import ModelError

FORMAT = "diffssc-lidiff"
#: State-dict layouts ``diffssc import lidiff`` reads (``diffssc_export.lidiff_checkpoint.LAYOUTS``).
LAYOUTS = ("lidiff", "scorelidar")
FORMAT_VERSION = 1
#: Positional (non-index) inputs of each graph: the rest are the pyramid and match tensors.
GRAPH_LEADING = {"encoder": 1, "denoiser": 3, "refiner": 1}
REQUIRED = ("layout", "solver", "guidance", "resolution", "num_points", "max_range", "min_range", "widths", "graphs",
            "files", "weights_sha256", "plan_parts")

__all__ = ["FORMAT", "FORMAT_VERSION", "LAYOUTS", "GRAPH_LEADING", "is_lidiff_model", "read_lidiff_manifest"]


def is_lidiff_model(model_dir: str | Path) -> bool:
    """Whether ``model_dir`` holds an imported LiDiff-family model."""
    path = Path(model_dir) / "manifest.json"
    try:
        return json.loads(path.read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def read_lidiff_manifest(model_dir: str | Path) -> dict[str, Any]:
    """The manifest, checked: format and version, required fields (each graph's sha256 is
    checked when its session loads, ``sessions.GraphSession``)."""
    path = Path(model_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: not a {FORMAT} v{FORMAT_VERSION} manifest; re-run diffssc import lidiff")
    missing = [k for k in REQUIRED if k not in manifest]
    if missing:
        raise ModelError(f"{path}: manifest lacks {', '.join(missing)}; re-run diffssc import lidiff")
    return manifest
