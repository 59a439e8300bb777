"""Where the shipped model is found without ``--model`` (``runtime/model/shipped.py``): from any
folder with a checkout's editable install, from a regular install's ``diffssc_models`` package,
and what that package carries (``pyproject.toml``'s package data: every file a shipped
manifest lists, none of the training files)."""

from __future__ import annotations

import glob
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from diffssc_runtime.errors import InputError
from diffssc_runtime.model import shipped
from diffssc_runtime.model.shipped import model_search_path, shipped_model

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "diffssc-synth-cpu"
#: The console script of the interpreter running the tests (the dev venv's editable install).
DIFFSSC = Path(sys.executable).with_name("diffssc")


@pytest.fixture
def elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The current folder is an empty folder outside the checkout; no ``$DIFFSSC_MODEL``."""
    monkeypatch.delenv("DIFFSSC_MODEL", raising=False)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _model_folder(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_text("{}")
    return folder


def test_the_checkouts_model_is_found_from_another_folder(elsewhere: Path) -> None:
    assert shipped_model() == SHIPPED


def test_diffssc_model_then_the_current_folder_come_first(elsewhere: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    here = _model_folder(elsewhere / "models" / "diffssc-synth-cpu")
    assert shipped_model() == here
    env = _model_folder(elsewhere / "env")
    monkeypatch.setenv("DIFFSSC_MODEL", str(env))
    assert shipped_model() == env
    assert model_search_path()[:3] == [env, here, SHIPPED]


def test_a_regular_installs_copy_is_found(elsewhere: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A wheel installs the model as package data of ``diffssc_models`` (a namespace package
    in site-packages); found when no checkout is beside the source."""
    site = elsewhere / "site-packages"
    installed = _model_folder(site / "diffssc_models" / "diffssc-synth-cpu")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    monkeypatch.setattr(shipped, "_checkout_root", lambda: site)
    assert shipped_model() == installed


def test_nothing_found_names_every_folder_tried_and_the_fix(elsewhere: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shipped, "_checkout_root", lambda: elsewhere)
    monkeypatch.setattr(shipped, "_installed_copies", lambda: [])
    with pytest.raises(InputError, match="no model folder found") as err:
        shipped_model()
    assert str(elsewhere / "models" / "diffssc-synth-cpu") in str(err.value) and "--model MODEL_DIR" in str(err.value)


# -- what the wheel carries -----------------------------------------------------------------------

def _wheel_model_files() -> set[str]:
    """The files of ``models/`` that ``pyproject.toml``'s package data puts in the wheel, as
    setuptools matches them (``glob`` relative to the package's folder), relative to it."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "diffssc_models" in setup["packages"] and setup["package-dir"]["diffssc_models"] == "models"
    root = REPO / "models"
    return {str(Path(f).relative_to(root)) for pattern in setup["package-data"]["diffssc_models"]
            for f in glob.glob(str(root / pattern), recursive=True) if Path(f).is_file()}


def _runtime_files(manifest: Path) -> set[str]:
    """What loading a model folder reads: its manifest, every file the manifest lists, its gate."""
    folder = manifest.parent
    listed = json.loads(manifest.read_text())["files"]
    gate = [folder / "support_gate.json"] if (folder / "support_gate.json").is_file() else []
    return {str(p.relative_to(REPO / "models")) for p in [manifest, *gate, *(folder / f for f in listed)]}


def test_the_wheel_carries_every_file_a_shipped_manifest_lists() -> None:
    manifests = [m for m in (REPO / "models").rglob("manifest.json") if "checkpoints" not in m.parts]
    assert SHIPPED / "manifest.json" in manifests and SHIPPED / "students" / "s2" / "manifest.json" in manifests
    carried = _wheel_model_files()
    for manifest in manifests:
        assert _runtime_files(manifest) <= carried, (manifest, _runtime_files(manifest) - carried)


def test_the_wheel_leaves_the_training_files_out() -> None:
    training = [f for f in _wheel_model_files()
                if {"checkpoints", "configs"} & set(Path(f).parts) or f.endswith((".sh", ".safetensors", ".pt"))
                or Path(f).name.startswith(("config_", "world_"))]
    assert not training


# -- the console script from another folder (editable install) -----------------------------------

def _diffssc(cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "DIFFSSC_MODEL"}
    return subprocess.run([str(DIFFSSC), *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow  # a completion of a synthetic scan (about 4 s)
def test_demo_runs_from_another_folder(tmp_path: Path) -> None:
    run = _diffssc(tmp_path, "demo", "--out", "demo", "--frames", "1", "--steps", "1")
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "demo" / "metrics.json").is_file()


@pytest.mark.slow  # exports a tiny LiDiff import's two graphs (about 13 s)
def test_import_lidiff_from_another_folder_copies_the_shipped_segmenter(tmp_path: Path) -> None:
    from lidiff_helpers import fabricate

    fabricate(tmp_path, out_dim=8)
    run = _diffssc(tmp_path, "import", "lidiff", "--plan-parts", "1", "--diffusion", "diff_net.ckpt", "--out", "m")
    assert run.returncode == 0, run.stderr
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert (manifest.get("segmenter") or {}).get("source") == SHIPPED.name, manifest.get("segmenter")
    assert (tmp_path / "m" / "segmenter" / "segmenter.onnx").is_file()
