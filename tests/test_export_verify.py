"""Export-and-verify of the tiny model (runs in CI on every submission)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from safetensors.torch import load_file, save_file

from diffssc.cli import main
from diffssc_export.verify import VerifyError, verify_model
from diffssc_runtime.sessions import GRAPHS, MANIFEST_KEY


def _scan(seed: int = 0) -> np.ndarray:
    from diffssc_runtime.synth.lidar import LidarConfig
    from diffssc_runtime.synth.sequence import SynthConfig, synthetic_scan

    return synthetic_scan(cfg=SynthConfig(seed=seed, frames=1, lidar=LidarConfig(beams=16, azimuth_steps=400)))[0]


def test_export_writes_four_checked_graphs_with_manifest(tiny_model):
    model = tiny_model["model"]
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["format_version"] == 1 and set(manifest["graphs"]) == set(GRAPHS)
    for g in GRAPHS:
        proto = onnx.load(str(model / f"{g}.onnx"))
        onnx.checker.check_model(proto, full_check=True)
        assert proto.opset_import[0].version >= 18
        meta = {p.key: p.value for p in proto.metadata_props}
        assert json.loads(meta[MANIFEST_KEY])["weights_sha256"] == manifest["weights_sha256"]
        assert not {n.op_type for n in proto.graph.node} & {"ScatterND", "ScatterElements"}
    for key in ("diffusion", "sampler", "upsample", "class_names", "learning_map_inv", "configs"):
        assert key in manifest
    assert manifest["diffusion"]["sigma_s"] == 0.2 and manifest["num_classes"] == 20


def test_verify_passes_per_graph_and_full_loop(tiny_model):
    report = verify_model(tiny_model["model"], tiny_model["checkpoints"], scan=_scan())
    assert {r["graph"] for r in report.graphs} == set(GRAPHS) and all(r["ok"] for r in report.graphs)
    assert {(r["sampler"], r["steps"]) for r in report.loops} == {
        (s, n) for s in ("ddpm", "ddim", "dpmsolver++") for n in (1, 10, 50)
    }
    for r in report.loops:
        assert r["teacher_forced_eps_max_abs"] <= 1e-4 and r["teacher_forced_outlier_fraction"] == 0.0
        assert r["free_points_within_1mm"] >= 0.999 and r["free_class_agreement"] >= 0.999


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


def test_info_prints_manifest(tiny_model, capsys):
    assert main(["info", str(tiny_model["model"])]) == 0
    assert json.loads(capsys.readouterr().out)["format_version"] == 1
