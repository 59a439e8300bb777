"""Manifests and model folders at run time: a manifest's structure is checked before anything
reads it (a corpus of mis-typed entries, native and imported), a precision variant must hold
that precision's weights, and a command that cannot use a folder says what the folder is and what
the command needs. Every case is refused before any graph runs (fast)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import pytest
from helpers import refused, small_scan

from diffssc.cli import main
from diffssc_runtime.errors import ModelError
from diffssc_runtime.io import kitti
from diffssc_runtime.model.manifest import GRAPHS

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"
LIDIFF_GRAPHS = ("encoder", "denoiser")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _edit(folder: Path, change: Callable[[dict[str, Any]], None]) -> Path:
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))
    return folder


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scan") / "000000.bin"
    kitti.write_scan(path, small_scan(0))
    return path


@pytest.fixture
def native(tmp_path: Path) -> Path:
    """A copy of the shipped model's manifest and graphs (no checkpoints)."""
    model = tmp_path / "model"
    model.mkdir()
    for f in [SHIPPED / "manifest.json", *SHIPPED.glob("*.onnx")]:
        shutil.copy(f, model / f.name)
    return model


@pytest.fixture(scope="module")
def variants(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped graphs with their int8 and fp16 variants (``diffssc export --model``)."""
    model = tmp_path_factory.mktemp("variants") / "model"
    model.mkdir()
    for f in [SHIPPED / "manifest.json", *SHIPPED.glob("*.onnx")]:
        shutil.copy(f, model / f.name)
    assert main(["export", "--model", str(model), "--precision", "int8", "fp16"]) == 0
    return model


def _imported_manifest(folder: Path, segmenter: bool = True) -> dict[str, Any]:
    """The manifest ``diffssc import lidiff`` writes for a small import (out_dim 8), over
    placeholder graph files: every refusal here comes before a graph is read."""
    for g in LIDIFF_GRAPHS:
        (folder / f"{g}.onnx").write_bytes(f"placeholder {g} graph".encode())
    return {
        "format": "diffssc-lidiff", "format_version": 1, "layout": "lidiff", "guidance": 2.0, "resolution": 0.05,
        "num_points": 3000, "max_range": 50.0, "min_range": 3.5, "out_dim": 8, "plan_parts": 1,
        "widths": [2, 2, 5, 10, 21, 21, 10, 8, 8], "weights_sha256": "a" * 64,
        "solver": {"algorithm": "sde-dpmsolver++", "beta_end": 0.007, "beta_start": 3.5e-05,
                   "num_train_timesteps": 1000, "solver_order": 2, "steps": 4},
        "graphs": {g: {"file": f"{g}.onnx", "weights": f"{g}.safetensors", "inputs": [], "outputs": []}
                   for g in LIDIFF_GRAPHS},
        "files": {f"{g}.onnx": _sha(folder / f"{g}.onnx") for g in LIDIFF_GRAPHS},
        "segmenter": {"folder": "segmenter", "source": "diffssc-synth-cpu"} if segmenter else None,
    }


@pytest.fixture
def imported(tmp_path: Path) -> Path:
    folder = tmp_path / "imported"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps(_imported_manifest(folder)))
    return folder


def _complete(model: Path, scan: Path, out: Path, *extra: str, stages: str = "input") -> list[str]:
    return ["complete", str(scan), "--model", str(model), "--out", str(out), "--stages", stages, "--no-png", *extra]


# -- 1. the manifest's structure, before anything reads it -----------------------------------


def _set(*keys: str, value: Any) -> Callable[[dict[str, Any]], None]:  # noqa: ANN401
    def change(m: dict[str, Any]) -> None:
        for k in keys[:-1]:
            m = m[k]
        m[keys[-1]] = value
    return change


def _fp32_as(precision: str) -> Callable[[dict[str, Any]], None]:
    def change(m: dict[str, Any]) -> None:
        m["variants"] = {precision: {g: m["graphs"][g]["file"] for g in m["graphs"]}}
    return change


NATIVE_CORPUS = {  # id: (edit, words of the refusal)
    "files-list": (_set("files", value=[]), "files"),
    "files-sha-int": (_set("files", "segmenter.onnx", value=5), "files.segmenter.onnx"),
    "files-sha-short": (_set("files", "denoiser.onnx", value="abc"), "files.denoiser.onnx"),
    "graphs-encoder-str": (_set("graphs", value={"encoder": "x"}), "graphs.encoder"),
    "graphs-list": (_set("graphs", value=[]), "graphs"),
    "graph-str": (_set("graphs", "segmenter", value="x"), "graphs.segmenter"),
    "graph-file-int": (_set("graphs", "segmenter", "file", value=3), "graphs.segmenter.file"),
    "graph-file-path": (_set("graphs", "denoiser", "file", value="../denoiser.onnx"), "graphs.denoiser.file"),
    "variants-list": (_set("variants", value=[]), "variants"),
    "variant-int": (_set("variants", value={"int8": 3}), "variants.int8"),
    "variant-unknown": (_set("variants", value={"int4": {g: f"{g}.int4.onnx" for g in GRAPHS}}), "variants.int4"),
    "variant-incomplete": (_set("variants", value={"int8": {"segmenter": "segmenter.int8.onnx"}}),
                           "variants.int8.condition"),
    "num-classes-str": (_set("num_classes", value="20"), "num_classes"),
    "format-unknown": (_set("format", value="something-else"), "format"),
}

IMPORTED_CORPUS = {
    "files-list": (_set("files", value=[]), "files"),
    "files-sha-int": (_set("files", "encoder.onnx", value=3), "files.encoder.onnx"),
    "graphs-encoder-str": (_set("graphs", value={"encoder": "x"}), "graphs.encoder"),
    "graphs-list": (_set("graphs", value=[]), "graphs"),
    "graphs-no-denoiser": (_set("graphs", value={"encoder": {"file": "encoder.onnx"}}), "graphs.denoiser"),
    "graphs-unknown": (_set("graphs", "decoder", value={"file": "decoder.onnx"}), "graphs.decoder"),
    "graph-file-none": (_set("graphs", "encoder", "file", value=None), "graphs.encoder.file"),
    "variant-int": (_set("variants", value={"int8": 3}), "variants.int8"),
    "plan-parts-str": (_set("plan_parts", value="x"), "plan_parts"),
    "num-points-bool": (_set("num_points", value=True), "num_points"),
    "widths-int": (_set("widths", value=3), "widths"),
    "guidance-str": (_set("guidance", value="x"), "guidance"),
    "solver-list": (_set("solver", value=[]), "solver"),
    "segmenter-str": (_set("segmenter", value="x"), "segmenter"),
    "segmenter-folder-int": (_set("segmenter", value={"folder": 3}), "segmenter.folder"),
}


@pytest.mark.parametrize("case", list(NATIVE_CORPUS))
def test_a_mis_typed_native_manifest_entry_is_refused_naming_it(native, scan, tmp_path, capsys, case):
    edit, entry = NATIVE_CORPUS[case]
    _edit(native, edit)
    out = tmp_path / "out"
    err = refused(_complete(native, scan, out), capsys, str(native / "manifest.json"), entry, "restore")
    assert "re-export" in err or "diffssc export" in err
    assert not (out / "sequences").exists()


@pytest.mark.parametrize("case", list(IMPORTED_CORPUS))
def test_a_mis_typed_imported_manifest_entry_is_refused_naming_it(imported, scan, tmp_path, capsys, case):
    edit, entry = IMPORTED_CORPUS[case]
    _edit(imported, edit)
    out = tmp_path / "out"
    refused(_complete(imported, scan, out, stages="no-refine"), capsys, str(imported / "manifest.json"),
             entry, "restore", "diffssc import lidiff")
    assert not (out / "sequences").exists()


def test_info_checks_the_structure_of_an_imported_manifest(imported, capsys):
    _edit(imported, _set("files", value=[]))
    refused(["info", str(imported)], capsys, "files", str(imported / "manifest.json"))


# -- 2. a precision variant holds that precision's weights -----------------------------------


@pytest.mark.parametrize("precision", ["int8", "fp16"])
def test_a_variant_listed_over_the_fp32_files_isrefused(native, scan, tmp_path, capsys, precision):
    # variants.int8 naming the fp32 graphs ran them silently under --precision int8
    _edit(native, _fp32_as(precision))
    out = tmp_path / "out"
    refused(_complete(native, scan, out, "--precision", precision), capsys, str(native / "segmenter.onnx"),
             f"the {precision} variant", "float32", f"--precision {precision}")
    assert not (out / "sequences").exists()


def test_an_imported_variant_listed_over_the_fp32_files_isrefused(imported, scan, tmp_path, capsys):
    for g, source in zip(LIDIFF_GRAPHS, ("condition", "denoiser")):  # real fp32 graphs under the imported names
        shutil.copy(SHIPPED / f"{source}.onnx", imported / f"{g}.onnx")
    _edit(imported, lambda m: m.update(files={f"{g}.onnx": _sha(imported / f"{g}.onnx") for g in LIDIFF_GRAPHS}))
    _edit(imported, _fp32_as("int8"))
    refused(_complete(imported, scan, tmp_path / "out", "--precision", "int8", stages="no-refine"), capsys,
             str(imported / "encoder.onnx"), "the int8 variant", "float32")


def test_an_fp32_graph_replaced_by_its_int8_variant_isrefused(variants, tmp_path):
    from diffssc_runtime.model.bundle import ModelBundle

    model = tmp_path / "model"
    shutil.copytree(variants, model)
    shutil.copy(model / "denoiser.int8.onnx", model / "denoiser.onnx")  # same embedded manifest
    _edit(model, _set("files", "denoiser.onnx", value=_sha(model / "denoiser.onnx")))
    with pytest.raises(ModelError, match=r"denoiser\.onnx.*fp32.*int8 weights"):
        ModelBundle.from_dir(model, load_gate=False)


def test_the_written_variants_hold_their_precision_and_load(variants):
    from diffssc_runtime.model.bundle import ModelBundle
    from diffssc_runtime.model.onnx_file import graph_precision

    for g in GRAPHS:
        assert graph_precision(variants / f"{g}.onnx") == "fp32"
        assert graph_precision(variants / f"{g}.int8.onnx") == "int8"
        assert graph_precision(variants / f"{g}.fp16.onnx") == "fp16"
    bundle = ModelBundle.from_dir(variants, load_gate=False, precision="int8")
    assert bundle.sessions["denoiser"].path.name == "denoiser.int8.onnx"


# -- 3. a folder a command cannot use: what it is and what the command needs -----------------


IMPORTED_IS = ("an imported LiDiff-family model folder", "format diffssc-lidiff v1")
NEEDS_DIFFSSC = "e.g. models/diffssc-synth-cpu"


def test_evaluate_segmenter_of_an_imported_folder_names_its_segmenter_source(imported, tmp_path, capsys):
    refused(["evaluate-segmenter", str(tmp_path), "--model", str(imported)], capsys, f"--model {imported}",
             *IMPORTED_IS, "a copy of the segmenter of diffssc-synth-cpu", NEEDS_DIFFSSC)


def test_calibrate_of_an_imported_folder_is_refused_before_any_write(imported, tmp_path, capsys):
    before = sorted(p.name for p in imported.iterdir())
    refused(["calibrate", str(imported), "--data", str(tmp_path), "--sequences", "00"], capsys, *IMPORTED_IS,
             "support gate", NEEDS_DIFFSSC)
    assert sorted(p.name for p in imported.iterdir()) == before


def test_bench_step_of_an_imported_folder_points_to_bench_pipeline(imported, capsys):
    refused(["bench", "step", "--model", str(imported)], capsys, f"--model {imported}", *IMPORTED_IS,
             NEEDS_DIFFSSC, f"diffssc bench pipeline --model {imported}")


def test_verify_of_an_imported_folder_says_how_imports_are_checked(imported, tmp_path, capsys):
    refused(["verify", str(imported), "--checkpoints", str(tmp_path)], capsys, *IMPORTED_IS,
             "checked at import", "docs/lidiff.md")


@pytest.fixture(scope="module")
def lidiff_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny valid LiDiff diffusion checkpoint (out_dim 8)."""
    import torch

    from diffssc.models.lidiff import LidiffDenoiser, LidiffEncoder
    from diffssc_export.lidiff_checkpoint import minkowski_state

    torch.manual_seed(0)
    state = {**minkowski_state(LidiffEncoder(3, 8), "partial_enc."), **minkowski_state(LidiffDenoiser(3, 8), "model.")}
    hp = {"diff": {"t_steps": 1000, "s_steps": 4}, "train": {"uncond_w": 2.0}, "model": {"out_dim": 8},
          "data": {"resolution": 0.05, "num_points": 3000}}
    path = tmp_path_factory.mktemp("lidiff_ckpt") / "x.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": hp}, path)
    return path


def test_import_with_an_imported_folder_as_segmenter_isrefused(imported, lidiff_checkpoint, tmp_path, capsys):
    out = tmp_path / "m"
    refused(["import", "lidiff", "--plan-parts", "1", "--diffusion", str(lidiff_checkpoint), "--segmenter",
              str(imported), "--out", str(out)], capsys, f"--segmenter {imported}", *IMPORTED_IS, NEEDS_DIFFSSC)
    assert not out.exists()


def test_an_imported_folder_without_a_segmenter_says_so(tmp_path, capsys):
    folder = tmp_path / "imported"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps(_imported_manifest(folder, segmenter=False)))
    err = refused(["evaluate-segmenter", str(tmp_path), "--model", str(folder)], capsys, *IMPORTED_IS, NEEDS_DIFFSSC)
    assert "a copy of the segmenter" not in err


def test_a_diffssc_folder_and_a_student_are_what_they_say(native):
    from diffssc_runtime.model.folder import DIFFSSC, LIDIFF, STUDENT, model_folder

    assert model_folder(native).kind == DIFFSSC
    student = model_folder(SHIPPED / "students" / "s2")
    assert student.kind == STUDENT and "distilled student" in student.describe()
    with pytest.raises(ModelError, match="a diffssc model folder; this needs an imported"):
        model_folder(native, kinds=(LIDIFF,), needs="this needs an imported one")
