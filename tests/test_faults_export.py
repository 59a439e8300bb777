"""The output folder of ``diffssc import lidiff`` and ``diffssc export``, one test per defect: one
writer per model folder (its lock, temporaries named with their writer's pid, a dead writer's
temporaries removed by the next run), ``--out`` that is or holds a source, a file or a read-only
folder as ``--out``, a model folder of another kind, and variants of a student. Every refusal
comes before any net is loaded or graph exported, so the checkpoints here are placeholders unless
a case needs them read; the one real export (``--overwrite`` over another kind) is slow."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from helpers import read_only, refused

from diffssc.cli import main
from diffssc_runtime.lidiff.manifest import FORMAT as LIDIFF_FORMAT
from diffssc_runtime.runs.lock import RunLock

REPO = Path(__file__).resolve().parents[1]
STUDENT = REPO / "models" / "diffssc-synth-cpu" / "students" / "s2"
DEAD = "999999999"  # no such pid: the temporary of a killed writer


def _placeholder_checkpoint(path: Path) -> Path:
    """A file named like a checkpoint that no reader accepts: a run that reads it fails at once."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not a checkpoint")
    return path


def _import(diffusion: Path, out: Path, *extra: str) -> list[str]:
    return ["import", "lidiff", "--diffusion", str(diffusion), "--out", str(out), "--segmenter", "none",
            "--plan-parts", "1", *extra]


def _export(checkpoints: Path, out: Path, *extra: str) -> list[str]:
    return ["export", "--checkpoints", str(checkpoints), "--out", str(out), *extra]


def _model_folder(folder: Path, manifest: dict | None = None, *files: str) -> Path:
    """A folder that reads as a model folder of the kind ``manifest`` says (default: a diffssc export)."""
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps(manifest or {"format_version": 3, "graphs": {}}))
    for f in files:
        (folder / f).parent.mkdir(parents=True, exist_ok=True)
        (folder / f).write_bytes(b"old")
    return folder


def _contents(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- 1. one writer per model folder -------------------------------------------------------


def test_a_folder_lock_refuses_a_second_holder_and_leaves_no_file(tmp_path):
    out = tmp_path / "m"
    held = RunLock.acquire_folder(out, "--out")
    with pytest.raises(Exception, match=rf"--out {re.escape(str(out))}: another process .*pid {os.getpid()}"):
        RunLock.acquire_folder(out, "--out")
    held.release()
    assert list(tmp_path.iterdir()) == []  # the lock file goes with its holder
    RunLock.acquire_folder(out, "--out").release()


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_an_import_into_an_out_another_writer_holds_is_refused_naming_it(tmp_path, capsys, overwrite):
    # Two imports, the second started while the first runs: it was let in without --overwrite and
    # shared the first one's temporary folder.
    ckpt = _placeholder_checkpoint(tmp_path / "ck" / "x.ckpt")
    out = tmp_path / "m"
    held = RunLock.acquire_folder(out, "--out")
    try:
        refused(_import(ckpt, out, *overwrite), capsys, f"--out {out}", "another process", f"pid {os.getpid()}",
                 "wait for it to end")
    finally:
        held.release()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


def test_an_export_into_an_out_another_writer_holds_is_refused_naming_it(tmp_path, capsys):
    out = _model_folder(tmp_path / "m", None, "README.md")
    before = _contents(out)
    held = RunLock.acquire_folder(out, "--out")
    try:
        refused(_export(tmp_path / "ck", out), capsys, f"--out {out}", "another process", f"pid {os.getpid()}")
    finally:
        held.release()
    assert _contents(out) == before


def test_variants_written_into_a_folder_another_writer_holds_arerefused(tmp_path, capsys):
    # export --model M --precision int8 beside ... fp16: each rewrote manifest.json from its own read.
    model = _model_folder(tmp_path / "m")
    held = RunLock.acquire_folder(model, "--model")
    try:
        refused(["export", "--model", str(model), "--precision", "int8"], capsys, f"--model {model}",
                 "another process", f"pid {os.getpid()}")
    finally:
        held.release()


def test_overwrite_with_model_isrefused(tmp_path, capsys):
    # --overwrite replaces an export's --out; export --model only adds variants in place
    model = _model_folder(tmp_path / "m")
    refused(["export", "--model", str(model), "--precision", "int8", "--overwrite"], capsys, "drop --overwrite")


def test_the_import_builds_in_a_temporary_of_its_own_named_with_its_pid(tmp_path, capsys, monkeypatch):
    import torch

    from diffssc.models.lidiff import LidiffDenoiser, LidiffEncoder
    from diffssc_export import lidiff_export
    from diffssc_export.lidiff_checkpoint import minkowski_state
    from diffssc_runtime.errors import InputError

    torch.manual_seed(0)
    state = {**minkowski_state(LidiffEncoder(3, 8), "partial_enc."), **minkowski_state(LidiffDenoiser(3, 8), "model.")}
    ckpt = tmp_path / "x.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": {"model": {"out_dim": 8}}}, ckpt)
    seen: list[Path] = []

    def stop(tmp: Path, *args: object) -> None:
        seen.append(tmp)
        raise InputError("stopped before the export")

    monkeypatch.setattr(lidiff_export, "_write_folder", stop)
    refused(_import(ckpt, tmp_path / "m"), capsys, "stopped before the export")
    assert len(seen) == 1 and re.fullmatch(rf"\.m\.{os.getpid()}-[0-9a-f]{{12}}\.tmp", seen[0].name), seen
    assert seen[0].parent == tmp_path and not seen[0].exists() and not (tmp_path / "m").exists()


# -- 2. a killed writer's temporaries --------------------------------------------------------


def _temporaries(folder: Path, name: str) -> tuple[Path, Path]:
    """A dead writer's and a live writer's temporary folder of ``folder/name`` (5 MB left by a kill -9)."""
    dead, live = folder / f".{name}.{DEAD}-0123456789ab.tmp", folder / f".{name}.{os.getppid()}-0123456789ab.tmp"
    for t in (dead, live):
        t.mkdir(parents=True)
        (t / "denoiser.onnx").write_bytes(b"\0" * 1000)
    return dead, live


def test_the_next_export_removes_a_killed_exports_temporary_and_keeps_a_live_ones(tmp_path, capsys):
    dead, live = _temporaries(tmp_path, "E")
    main(_export(tmp_path / "ck", tmp_path / "E"))  # fails on the placeholder checkpoints, after the cleanup
    capsys.readouterr()
    assert not dead.exists() and live.is_dir()


def test_the_next_import_removes_a_killed_imports_temporary_and_keeps_a_live_ones(tmp_path, capsys):
    dead, live = _temporaries(tmp_path, "m")
    main(_import(_placeholder_checkpoint(tmp_path / "ck" / "x.ckpt"), tmp_path / "m"))
    capsys.readouterr()
    assert not dead.exists() and live.is_dir()


def test_variants_remove_a_killed_writers_temporary_inside_the_folder(tmp_path, capsys):
    model = _model_folder(tmp_path / "m")
    dead = model / f".denoiser.int8.onnx.{DEAD}-0123456789ab.tmp"
    live = model / f".denoiser.fp16.onnx.{os.getppid()}-0123456789ab.tmp"
    for t in (dead, live):
        t.write_bytes(b"\0" * 1000)
    main(["export", "--model", str(model), "--precision", "int8"])  # the placeholder manifest is refused
    capsys.readouterr()
    assert not dead.exists() and live.is_file()


# -- 3. --out that is or holds a source --------------------------------------------------------


@pytest.mark.parametrize("flag, where", [("--diffusion", "is"), ("--diffusion", "holds"), ("--refine", "is")])
@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_an_import_into_the_folder_of_its_checkpoint_isrefused(tmp_path, capsys, flag, where, overwrite):
    src = tmp_path / "ck" / ("x.ckpt" if where == "is" else "sub/x.ckpt")
    ckpt = _placeholder_checkpoint(src)
    other = _placeholder_checkpoint(tmp_path / "other.ckpt")
    diffusion, refine = (ckpt, other) if flag == "--diffusion" else (other, ckpt)
    relation = "is the folder of" if where == "is" else "holds"
    refused(_import(diffusion, tmp_path / "ck", "--refine", str(refine), *overwrite), capsys,
             f"--out {tmp_path / 'ck'} {relation} the {flag} {src}", "choose another --out")
    assert src.read_bytes() == b"not a checkpoint"


@pytest.mark.parametrize("where", ["is", "holds"])
@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_an_export_into_its_checkpoints_folder_isrefused(tmp_path, capsys, where, overwrite):
    # export --checkpoints MODEL/checkpoints --out MODEL rewrote the weights it was reading.
    out = _model_folder(tmp_path / "m", None, "checkpoints/diffusion/model.safetensors")
    ck = out if where == "is" else out / "checkpoints"
    before = _contents(out)
    refused(_export(ck, out, *overwrite), capsys, f"--out {out}", f"{where} the --checkpoints folder {ck}")
    assert _contents(out) == before


# -- 4. a file or a read-only folder as --out -----------------------------------------------


def test_an_import_over_a_file_is_refused_at_once(tmp_path, capsys):
    # --out FILE --overwrite failed after the export with NotADirectoryError and left a temporary
    target = tmp_path / "model.onnx"
    target.write_bytes(b"x")
    ckpt = _placeholder_checkpoint(tmp_path / "ck" / "x.ckpt")
    refused(_import(ckpt, target, "--overwrite"), capsys, f"--out {target} is a file", "model folder")
    assert target.read_bytes() == b"x" and sorted(p.name for p in tmp_path.iterdir()) == ["ck", "model.onnx"]


def test_an_export_over_a_file_is_refused_at_once(tmp_path, capsys):
    target = tmp_path / "model.onnx"
    target.write_bytes(b"x")
    refused(_export(tmp_path / "ck", target), capsys, f"--out {target} is a file")
    assert target.read_bytes() == b"x"


@pytest.mark.parametrize("command", ["import", "export", "variants"])
def test_a_read_only_out_is_refused_before_any_work(tmp_path, capsys, command):
    model = _model_folder(tmp_path / "m")
    argv = {"import": _import(_placeholder_checkpoint(tmp_path / "ck" / "x.ckpt"), model, "--overwrite"),
            "export": _export(tmp_path / "ck", model),
            "variants": ["export", "--model", str(model), "--precision", "int8"]}[command]
    flag = "--model" if command == "variants" else "--out"
    with read_only(model):
        refused(argv, capsys, f"{flag} {model} is not writable", f"choose another {flag}")


def test_an_out_in_a_read_only_folder_is_refused_before_any_work(tmp_path, capsys):
    parent = tmp_path / "ro"
    parent.mkdir()
    ckpt = _placeholder_checkpoint(tmp_path / "ck" / "x.ckpt")
    with read_only(parent):
        refused(_import(ckpt, parent / "m"), capsys, f"--out {parent / 'm'}", f"{parent} is not writable")


# -- 5. a model folder of another kind ---------------------------------------------------------


@pytest.mark.parametrize("kind, manifest, base", [
    ("an imported LiDiff-family model", {"format": LIDIFF_FORMAT, "graphs": {}}, False),
    ("a distilled student", {"format_version": 3, "base": "../..", "graphs": {}}, False),
    ("a diffssc model", {"format_version": 3, "graphs": {}}, True),  # a student over its teacher's export
])
def test_an_export_over_a_model_folder_of_another_kind_needs_overwrite(tmp_path, capsys, kind, manifest, base):
    out = _model_folder(tmp_path / "m", manifest, "encoder.onnx", "segmenter/segmenter.onnx")
    before = _contents(out)
    extra = ["--base", str(_model_folder(tmp_path / "teacher"))] if base else []
    refused(_export(tmp_path / "ck", out, *extra), capsys, f"--out {out} holds {kind}", "--overwrite")
    assert _contents(out) == before


def test_an_import_over_a_folder_that_is_not_a_model_folder_is_refused_even_with_overwrite(tmp_path, capsys):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "todo.txt").write_text("mine")
    ckpt = _placeholder_checkpoint(tmp_path / "ck" / "x.ckpt")
    refused(_import(ckpt, out, "--overwrite"), capsys, f"--out {out}", "not a model folder")
    assert (out / "todo.txt").read_text() == "mine"


@pytest.mark.slow
def test_export_overwrite_replaces_a_folder_of_another_kind_whole(tiny_model, tmp_path, monkeypatch):
    # export --checkpoints CK --out IMPORTED_DIR replaced the LiDiff model without --overwrite and
    # left its files mixed in with the export's.
    from diffssc_export import onnx_export

    out = _model_folder(tmp_path / "m", {"format": LIDIFF_FORMAT, "graphs": {}}, "encoder.onnx",
                        "segmenter/segmenter.onnx", "encoder.safetensors")
    written: list[Path] = []
    real = onnx_export.export_onnx
    monkeypatch.setattr(onnx_export, "export_onnx",
                        lambda m, s, e, path, *a: written.append(Path(path)) or real(m, s, e, path, *a))
    assert main(_export(tiny_model["checkpoints"], out, "--overwrite")) == 0
    temporary = written[0].parent
    assert re.fullmatch(rf"\.m\.{os.getpid()}-[0-9a-f]{{12}}\.tmp", temporary.name) and temporary.parent == tmp_path
    nets, graphs = ("segmenter", "diffusion", "refiner"), ("segmenter", "condition", "denoiser", "refiner")
    assert set(_contents(out)) == {"manifest.json", *(f"{g}.onnx" for g in graphs), *(f"config_{n}.json" for n in nets),
                                   *(f"checkpoints/{n}/{f}" for n in nets for f in ("model.safetensors", "config.json"))}
    assert json.loads((out / "manifest.json").read_text())["weights_sha256"] == \
        json.loads((tiny_model["model"] / "manifest.json").read_text())["weights_sha256"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no temporary, no lock file left


def test_a_reexport_into_a_model_folder_of_its_kind_replaces_its_files_and_keeps_the_others(tmp_path):
    # the re-export flow (no --overwrite): the export's files moved in one by one, the manifest
    # last; the folder's model card stays
    from diffssc_export.model_folder import ModelFolderWriter

    out = _model_folder(tmp_path / "m", None, "denoiser.onnx", "README.md")
    with ModelFolderWriter.open(out, "diffssc", {"--checkpoints": tmp_path / "ck"}, overwrite=False,
                                update=True) as writer:
        with writer.staging() as staged:
            (staged / "checkpoints" / "diffusion").mkdir(parents=True)
            for name in ("denoiser.onnx", "manifest.json", "checkpoints/diffusion/model.safetensors"):
                (staged / name).write_bytes(b"new")
            writer.publish(staged, ["manifest.json", "denoiser.onnx", "checkpoints/diffusion/model.safetensors"])
    assert _contents(out) == {"README.md": b"old", "checkpoints/diffusion/model.safetensors": b"new",
                              "denoiser.onnx": b"new", "manifest.json": b"new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


# -- 6. variants of a student ----------------------------------------------------------------


def test_variants_of_a_student_are_refused_naming_its_base(tmp_path, capsys):
    student = tmp_path / "students" / "s2"
    student.mkdir(parents=True)
    shutil.copy2(STUDENT / "manifest.json", student / "manifest.json")
    err = refused(["export", "--model", str(student), "--precision", "int8"], capsys, f"--model {student}",
                   "distilled student", "takes no precision variants", "--precision")
    assert "records no sha256" not in err
    assert sorted(p.name for p in student.iterdir()) == ["manifest.json"]
