"""The manifest of an exported model folder: its schema, format version, graph files and checks
(docs/design.md, habit 8).

A model folder holds ``segmenter.onnx``, ``condition.onnx``, ``denoiser.onnx``,
``refiner.onnx`` and ``manifest.json``; the same manifest is embedded in every ONNX file's
metadata (key ``diffssc_manifest``), so a single file still says what it is. ``manifest.json``
adds ``files``: the sha256 of every ONNX file. Loading checks the manifest's structure and
format version, that every file exists with its recorded sha256 (a changed or corrupt file is
refused, not run), parses as ONNX and carries this very manifest (an edited ``manifest.json``
is refused), and that the graphs agree on the class count (``sessions.load_sessions``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from ..errors import ModelError

#: 2: conv plans in parts (``{conv}_spans``, ``blocks`` ``[B, K + 1]``, ``graphs.*.plan_parts``);
#: 3: the condition graph outputs every fusion stage's condition rows, ``cond_rows``
#: ``[S, M_c + 1, H]``, the denoiser's input (it took ``cond_feats`` ``[M_c, D]``)
FORMAT_VERSION = 3

MANIFEST_KEY = "diffssc_manifest"

#: The graphs of a model folder, each with the config sections that set its pyramid layout (the
#: section of its base voxel, the section whose ``unet`` sets its levels and plan parts): the
#: condition encoder voxelizes at the denoiser's voxel with its own UNet depth. The export's
#: graph registry (``diffssc_export.graphs.GRAPH_DEFS``) follows this order.
GRAPH_SECTIONS: dict[str, tuple[str, str]] = {
    "segmenter": ("segmenter", "segmenter"), "condition": ("denoiser", "condition"),
    "denoiser": ("denoiser", "denoiser"), "refiner": ("refiner", "refiner"),
}
GRAPHS = tuple(GRAPH_SECTIONS)

#: ``--precision`` names: ``fp32`` is the export itself, the others are variants written beside it
#: by ``diffssc export --precision`` (``diffssc_export.precision``) and listed under ``variants``.
PRECISIONS = ("fp32", "int8", "fp16")

VARIANT_PRECISIONS = PRECISIONS[1:]

#: manifest.json entries the embedded manifests do not carry (written after the graphs)
UNEMBEDDED = ("files", "variants")

#: Top-level manifest entries the runtime reads, with their JSON types.
REQUIRED: dict[str, type] = {
    "format_version": int, "weights_sha256": str, "num_classes": int, "diffusion": dict, "sampler": dict,
    "guidance": dict, "upsample": dict, "refiner": dict, "configs": dict, "graphs": dict, "files": dict,
}


def variant_file(fp32_file: str, precision: str) -> str:
    """File name of the ``precision`` variant of a graph file (``denoiser.onnx`` -> ``denoiser.int8.onnx``)."""
    return fp32_file if precision == "fp32" else f"{Path(fp32_file).stem}.{precision}.onnx"


def graph_files(manifest: dict[str, Any], model_dir: Path, precision: str,
                graphs: tuple[str, ...] = GRAPHS) -> dict[str, str]:
    """The file of every graph of ``graphs`` at ``precision`` (a ``PRECISIONS`` name,
    ``SessionOptions`` checks it); refuses a precision the folder has no variant of."""
    if precision == "fp32":
        return {g: manifest["graphs"][g]["file"] for g in graphs}
    variants = manifest.get("variants", {})
    entry = variants.get(precision) if isinstance(variants, dict) else None
    if not isinstance(entry, dict) or any(not isinstance(entry.get(g), str) for g in graphs):
        have = ", ".join(["fp32", *sorted(variants)]) if isinstance(variants, dict) else "fp32"
        raise ModelError(f"{model_dir} has no {precision} variant (it has: {have}); write it with "
                         f"`diffssc export --model {model_dir} --precision {precision}`")
    return {g: entry[g] for g in graphs}


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def check_recorded_sha256(path: Path, manifest: dict[str, Any]) -> None:
    """Refuse a graph file whose sha256 is not the one ``manifest['files']`` records for it."""
    expected = manifest["files"].get(path.name)
    if expected is None:
        raise ModelError(f"{path.parent / 'manifest.json'} records no sha256 for {path.name}; re-export the model")
    if file_sha256(path) != expected:
        raise ModelError(f"{path} does not match the sha256 in {path.parent / 'manifest.json'}: the file was "
                         "changed or is corrupt; restore it or re-export the model folder")


def _check_structure(manifest: object, path: Path) -> None:
    fix = "restore it or re-export the model with `diffssc export`"
    if not isinstance(manifest, dict):
        raise ModelError(f"{path}: a manifest is a JSON object, got {type(manifest).__name__}; {fix}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{path}: manifest format version {manifest.get('format_version')!r}, this runtime reads version "
            f"{FORMAT_VERSION}; re-export the model with this diffssc version"
        )
    bad = [f"{k} (expected a JSON {tp.__name__}, got {type(manifest.get(k)).__name__})"
           for k, tp in REQUIRED.items() if not isinstance(manifest.get(k), tp) or isinstance(manifest.get(k), bool)]
    if bad:
        raise ModelError(f"{path}: entries missing or of the wrong type: {', '.join(bad)}; {fix}")
    graphs = manifest["graphs"]
    missing = [g for g in GRAPHS if not isinstance(graphs.get(g), dict) or not isinstance(graphs[g].get("file"), str)]
    if missing:
        raise ModelError(f"{path}: graphs {missing} missing from the manifest (each needs a 'file'); {fix}")
    if not isinstance(manifest["configs"].get("diffusion"), dict):
        raise ModelError(f"{path}: configs.diffusion missing from the manifest; {fix}")


def read_manifest(model_dir: str | Path) -> dict[str, Any]:
    """``manifest.json`` of a model folder, validated (format version, graph list)."""
    path = Path(model_dir) / "manifest.json"
    if not Path(model_dir).is_dir():
        raise ModelError(f"model folder not found: {model_dir} (export one with `diffssc export`)")
    if not path.is_file():
        raise ModelError(f"{path} is missing: not a diffssc model folder (export one with `diffssc export`)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path} is not valid JSON ({exc}); re-export the model") from exc
    _check_structure(manifest, path)
    return manifest


def base_folder(manifest: dict[str, Any], model_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The base model folder of a folder that borrows graphs (a distilled student, whose
    ``manifest["base"]`` names the teacher's folder relative to its own and ``base_graphs`` the
    graphs it runs from there), with the base's manifest; None for a self-contained folder. The
    base must be the export the student was made beside (``base_weights_sha256``)."""
    rel = manifest.get("base")
    if rel is None:
        return None
    where = Path(model_dir) / "manifest.json"
    borrowed = manifest.get("base_graphs")
    if not isinstance(rel, str) or not isinstance(borrowed, list) or any(g not in GRAPHS for g in borrowed):
        raise ModelError(f"{where}: 'base' must be a relative folder and 'base_graphs' a list of {GRAPHS}; re-export it")
    base = (Path(model_dir) / rel).resolve()
    base_manifest = read_manifest(base)
    if base_manifest.get("weights_sha256") != manifest.get("base_weights_sha256"):
        raise ModelError(f"{where} was exported beside another export of {base} (base weights "
                         f"{str(manifest.get('base_weights_sha256'))[:12]}, the folder has "
                         f"{str(base_manifest.get('weights_sha256'))[:12]}); re-export it with `diffssc export --checkpoints CK --base "
                         f"{base} --out {model_dir}`")
    return base, base_manifest
