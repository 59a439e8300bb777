"""The manifest of an exported model folder: its schema, format version, graph files and checks
(docs/design.md, habit 8).

A model folder holds ``segmenter.onnx``, ``condition.onnx``, ``denoiser.onnx``,
``refiner.onnx`` and ``manifest.json``; the same manifest is embedded in every ONNX file's
metadata (key ``diffssc_manifest``), so a single file still says what it is. ``manifest.json``
adds ``files``: the sha256 of every ONNX file. Loading checks the manifest's structure and
format version, that every file exists with its recorded sha256 (a changed or corrupt file is
refused, not run), holds the weights of its precision (``onnx_file.graph_precision``), parses as
ONNX and carries this very manifest (an edited ``manifest.json`` is refused), and that the graphs
agree on the class count (``sessions.load_sessions``). What kind of folder a manifest belongs to
(an export, a distilled student, an imported LiDiff-family folder) is ``folder.model_folder``'s.
"""

from __future__ import annotations

import hashlib
import json
import re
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

#: What to do about a damaged manifest of a diffssc export.
FIX = "restore it or re-export the model with `diffssc export`"

_SHA256 = re.compile(r"[0-9a-f]{64}")


def variant_file(fp32_file: str, precision: str) -> str:
    """File name of the ``precision`` variant of a graph file (``denoiser.onnx`` -> ``denoiser.int8.onnx``)."""
    return fp32_file if precision == "fp32" else f"{Path(fp32_file).stem}.{precision}.onnx"


def graph_files(manifest: dict[str, Any], model_dir: Path, precision: str,
                graphs: tuple[str, ...] = GRAPHS) -> dict[str, str]:
    """The file of every graph of ``graphs`` at ``precision`` (a ``PRECISIONS`` name,
    ``SessionOptions`` checks it); refuses a precision the folder has no variant of."""
    if precision == "fp32":
        return {g: manifest["graphs"][g]["file"] for g in graphs}
    variants = manifest.get("variants") or {}  # its structure checked on reading (``graph_table_errors``)
    entry = variants.get(precision)
    if entry is None:
        have = ", ".join(["fp32", *sorted(variants)])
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


def json_type(value: object) -> str:
    """The type of a parsed JSON value, by its Python name (``dict``, ``list``, ``str``, ...)."""
    return type(value).__name__


def _shown(value: object) -> str:
    """A value as its JSON text, cut to 40 characters."""
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def is_folder_file(value: object, suffix: str = "") -> bool:
    """Whether ``value`` is the name of a file in the model folder itself (no folder part) ending
    in ``suffix``."""
    return (isinstance(value, str) and value not in ("", ".", "..") and "/" not in value and "\\" not in value
            and value.endswith(suffix))


def type_errors(manifest: dict[str, Any], table: dict[str, type | tuple[type, ...]]) -> list[str]:
    """The entries of ``table`` that ``manifest`` lacks or holds with another JSON type (a
    boolean is no number)."""
    def names(tp: type | tuple[type, ...]) -> str:
        return " or ".join(t.__name__ for t in (tp if isinstance(tp, tuple) else (tp,)))

    return [f"{k} (expected a JSON {names(tp)}, got {json_type(manifest.get(k))})" for k, tp in table.items()
            if not isinstance(manifest.get(k), tp) or isinstance(manifest.get(k), bool)]


def _graph_entry_errors(graphs: dict[str, Any], known: tuple[str, ...], required: tuple[str, ...]) -> list[str]:
    """``graphs``: every graph of ``required`` present, each an object naming its ``.onnx`` file."""
    bad = [f"graphs.{g} (missing)" for g in required if g not in graphs]
    for name, entry in graphs.items():
        if name not in known:
            bad.append(f"graphs.{name} (not a graph of this model; its graphs are {', '.join(known)})")
        elif not isinstance(entry, dict):
            bad.append(f"graphs.{name} (expected an object with the graph's file, got {json_type(entry)})")
        elif not is_folder_file(entry.get("file"), ".onnx"):
            bad.append(f"graphs.{name}.file (expected the name of an .onnx file in the folder, got "
                       f"{_shown(entry.get('file'))})")
    return bad


def _files_errors(files: dict[str, Any]) -> list[str]:
    """``files``: file names of the folder, each with its sha256 (64 hex digits)."""
    bad = []
    for name, sha in files.items():
        if not is_folder_file(name):
            bad.append(f"files.{name} (not a file name in the folder)")
        elif not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            bad.append(f"files.{name} (expected its sha256, 64 hex digits, got {_shown(sha)})")
    return bad


def _variant_errors(variants: object, graphs: tuple[str, ...]) -> list[str]:
    """``variants`` (optional): per ``VARIANT_PRECISIONS`` name, the ``.onnx`` file of every graph."""
    if variants is None:
        return []
    if not isinstance(variants, dict):
        return [f"variants (expected an object: precision -> the file of each graph, got {json_type(variants)})"]
    bad = []
    for precision, entry in variants.items():
        if precision not in VARIANT_PRECISIONS:
            bad.append(f"variants.{precision} (not a variant precision; they are {', '.join(VARIANT_PRECISIONS)})")
        elif not isinstance(entry, dict):
            bad.append(f"variants.{precision} (expected an object: graph -> file, got {json_type(entry)})")
        else:
            bad += [f"variants.{precision}.{g} (expected the name of an .onnx file in the folder, got "
                    f"{_shown(entry.get(g))})" for g in graphs if not is_folder_file(entry.get(g), ".onnx")]
            bad += [f"variants.{precision}.{g} (not a graph of this model)" for g in entry if g not in graphs]
    return bad


def graph_table_errors(manifest: dict[str, Any], known: tuple[str, ...], required: tuple[str, ...]) -> list[str]:
    """What is wrong with the ``graphs``, ``files`` and ``variants`` entries of a manifest whose
    ``graphs`` and ``files`` are objects (``type_errors``): graphs from ``known``, those of
    ``required`` present, each naming its ``.onnx`` file in the folder; ``files`` a sha256 per
    file; ``variants`` (optional) a file for every graph per precision."""
    graphs = manifest["graphs"]
    expected = tuple(g for g in known if g in graphs or g in required)  # the graphs a variant has a file of
    return [*_graph_entry_errors(graphs, known, required), *_files_errors(manifest["files"]),
            *_variant_errors(manifest.get("variants"), expected)]


def _student_errors(manifest: dict[str, Any]) -> list[str]:
    """A distilled student's ``base`` (its teacher's folder, relative to its own) and ``base_graphs``."""
    if "base" not in manifest:
        return []
    borrowed = manifest.get("base_graphs")
    bad = [] if isinstance(manifest["base"], str) else [f"base (expected the relative folder of the base model, "
                                                         f"got {json_type(manifest['base'])})"]
    if not isinstance(borrowed, list) or any(g not in GRAPHS for g in borrowed):
        bad.append(f"base_graphs (expected a list of graphs from {', '.join(GRAPHS)}, got {_shown(borrowed)})")
    return bad


def check_structure(manifest: dict[str, Any], path: Path) -> None:
    """Refuse a diffssc manifest (``path``) the runtime cannot read as it is: its format version,
    the entries of ``REQUIRED`` and their types, the graph table (``graph_table_errors``), a
    student's base, ``configs.diffusion``. Each wrong entry is named."""
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{path}: manifest format version {manifest.get('format_version')!r}, this runtime reads version "
            f"{FORMAT_VERSION}; re-export the model with this diffssc version"
        )
    bad = type_errors(manifest, REQUIRED) or [*graph_table_errors(manifest, GRAPHS, GRAPHS), *_student_errors(manifest)]
    if not bad and not isinstance(manifest["configs"].get("diffusion"), dict):
        bad = ["configs.diffusion (missing)"]
    if bad:
        raise ModelError(f"{path}: entries missing or of the wrong type: {'; '.join(bad)}; {FIX}")


def load_manifest_json(model_dir: str | Path) -> dict[str, Any]:
    """``model_dir/manifest.json`` parsed, a JSON object; its structure is not checked here."""
    path = Path(model_dir) / "manifest.json"
    if not Path(model_dir).is_dir():
        raise ModelError(f"model folder not found: {model_dir} (export one with `diffssc export`)")
    if not path.is_file():
        raise ModelError(f"{path} is missing: not a diffssc model folder (export one with `diffssc export`)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path} is not valid JSON ({exc}); re-export the model") from exc
    if not isinstance(manifest, dict):
        raise ModelError(f"{path}: a manifest is a JSON object, got {json_type(manifest)}; {FIX}")
    return manifest


def read_manifest(model_dir: str | Path) -> dict[str, Any]:
    """``manifest.json`` of a diffssc model folder (an export or a distilled student), its
    structure checked; any other folder is refused saying what it is (``folder.model_folder``)."""
    from .folder import DIFFSSC_KINDS, model_folder  # folder.py reads manifests with this module's checks

    return model_folder(model_dir, DIFFSSC_KINDS).manifest


def base_folder(manifest: dict[str, Any], model_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The base model folder of a folder that borrows graphs (a distilled student, whose
    ``manifest["base"]`` names the teacher's folder relative to its own and ``base_graphs`` the
    graphs it runs from there), with the base's manifest; None for a self-contained folder.
    ``manifest``: as ``read_manifest`` returns it (``base`` and ``base_graphs`` checked). The
    base must be the export the student was made beside (``base_weights_sha256``)."""
    rel = manifest.get("base")
    if rel is None:
        return None
    where = Path(model_dir) / "manifest.json"
    base = (Path(model_dir) / rel).resolve()
    base_manifest = read_manifest(base)
    if base_manifest.get("weights_sha256") != manifest.get("base_weights_sha256"):
        raise ModelError(f"{where} was exported beside another export of {base} (base weights "
                         f"{str(manifest.get('base_weights_sha256'))[:12]}, the folder has "
                         f"{str(base_manifest.get('weights_sha256'))[:12]}); re-export it with `diffssc export --checkpoints CK --base "
                         f"{base} --out {model_dir}`")
    return base, base_manifest
