"""Export-and-verify of the tiny model (runs in CI on every submission)."""

from __future__ import annotations

import json
import shutil

import onnx
import pytest
from helpers import small_scan as _scan
from safetensors.torch import load_file, save_file

from diffssc.cli import main
from diffssc_export.verify import VerifyError, verify_model
from diffssc_runtime.model.manifest import FORMAT_VERSION, GRAPHS, MANIFEST_KEY

#: The one ONNX opset the project specifies (docs/design.md: torch.onnx.export with opset 20).
SPECIFIED_OPSET = 20


@pytest.mark.slow
def test_export_writes_four_checked_graphs_with_manifest(tiny_model):
    model = tiny_model["model"]
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["format_version"] == FORMAT_VERSION and set(manifest["graphs"]) == set(GRAPHS)
    for g in GRAPHS:
        proto = onnx.load(str(model / f"{g}.onnx"))
        onnx.checker.check_model(proto, full_check=True)
        default_domain = [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")]
        assert default_domain == [SPECIFIED_OPSET], (g, default_domain)
        assert manifest["graphs"][g]["opset"] == SPECIFIED_OPSET
        meta = {p.key: p.value for p in proto.metadata_props}
        assert json.loads(meta[MANIFEST_KEY])["weights_sha256"] == manifest["weights_sha256"]
        assert not {n.op_type for n in proto.graph.node} & {"ScatterND", "ScatterElements"}
    for key in ("diffusion", "sampler", "upsample", "class_names", "learning_map_inv", "configs"):
        assert key in manifest
    assert manifest["diffusion"]["sigma_s"] == 0.2 and manifest["num_classes"] == 20


@pytest.mark.slow
def test_verify_passes_per_graph_and_full_loop(tiny_model):
    report = verify_model(tiny_model["model"], tiny_model["checkpoints"], scan=_scan())
    assert {r["graph"] for r in report.graphs} == set(GRAPHS) and all(r["ok"] for r in report.graphs)
    assert {(r["sampler"], r["steps"]) for r in report.loops} == {
        (s, n) for s in ("ddpm", "ddim", "dpmsolver++") for n in (1, 10, 50)
    }
    for r in report.loops:
        assert r["teacher_forced_eps_max_abs"] <= 1e-4 and r["teacher_forced_outlier_fraction"] == 0.0
        assert r["free_points_within_tol"] >= 0.999 and r["free_class_agreement"] >= 0.999


@pytest.mark.slow
def test_perturbed_weight_fails_naming_graph_and_diff(tiny_model, tmp_path):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(tiny_model["checkpoints"], ckpt)
    folder = max((ckpt / "refiner" / "checkpoints").glob("step_*"))
    weights_path = folder / "model.safetensors"
    from safetensors import safe_open

    with safe_open(str(weights_path), framework="pt") as f:
        meta = f.metadata()
    weights = load_file(str(weights_path))
    name = next(k for k in weights if k.endswith("head.3.weight"))
    weights[name] = weights[name] + 0.05
    save_file(weights, str(weights_path), metadata=meta)
    with pytest.raises(VerifyError, match=r"graph refiner .*max abs diff"):
        verify_model(tiny_model["model"], ckpt, scan=_scan(), steps=(1,))


@pytest.mark.slow
def test_info_prints_manifest(tiny_model, capsys):
    assert main(["info", str(tiny_model["model"])]) == 0
    assert json.loads(capsys.readouterr().out)["format_version"] == FORMAT_VERSION
