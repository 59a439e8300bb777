"""Reduced-precision variants (``diffssc export --precision int8 fp16``): what the rewrite
computes, that the variants are listed, checked and loaded like the fp32 graphs, and that
verify holds them to their bars."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from unittest import mock

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from helpers import small_scan

from diffssc.cli import main
from diffssc.sparse import SparseConv3d
from diffssc_export.onnx_export import export_onnx
from diffssc_export.precision import WEIGHT_QMAX, variant_model
from diffssc_export.specs import GraphSpec, pyramid_axes
from diffssc_export.verify import VARIANT_BARS, verify_model
from diffssc_runtime.errors import ModelError
from diffssc_runtime.model.manifest import GRAPHS, MANIFEST_KEY, VARIANT_PRECISIONS
from diffssc_runtime.pipeline import Pipeline
from diffssc_runtime.sparse import plan as conv_plans
from diffssc_runtime.sparse.kernel_map import submanifold_map
from diffssc_runtime.sparse.keys import CENTER_3
from diffssc_runtime.sparse.plan import conv_plan
from diffssc_runtime.sparse.pyramid import SUBM_GROUP_OFFSETS
from diffssc_runtime.sparse.voxelize import voxelize_coords


@pytest.fixture(scope="module")
def variant_model_dir(tiny_model, tmp_path_factory) -> Path:
    """A copy of the tiny model with both variants, written through the CLI."""
    model = tmp_path_factory.mktemp("variants") / "model"
    shutil.copytree(tiny_model["model"], model)
    assert main(["export", "--model", str(model), "--precision", *VARIANT_PRECISIONS]) == 0
    return model


def _one_conv(tmp_path: Path, cin: int = 12, cout: int = 10, seed: int = 0, parts: int = 1):  # noqa: ANN202
    """One exported submanifold conv on random voxels: (torch module, feed, kernel map, onnx path);
    with ``parts`` > 1 its plan fills that many parts."""
    rng = np.random.default_rng(seed)
    coords = np.unique(rng.integers(0, 12, size=(700, 3)), axis=0)
    vox = voxelize_coords(coords)
    kmap = submanifold_map(vox.keys)
    with mock.patch.object(conv_plans, "PART_PAIRS", 1000):
        plan = {f"subm_s1_{k}": v for k, v in conv_plan(kmap, SUBM_GROUP_OFFSETS, parts=parts).as_arrays().items()}
    assert (np.diff(plan["subm_s1_spans"]) > 0).sum() == parts
    x = (rng.standard_normal((vox.num_voxels, cin)) * rng.uniform(0.01, 3.0, size=(vox.num_voxels, 1))).astype(np.float32)
    torch.manual_seed(seed)
    conv = SparseConv3d(cin, cout, "subm_s1").eval()
    spec = GraphSpec("subm_conv", ["x", *plan], ["y"], {"x": {0: "num_voxels"}, **{n: pyramid_axes(1)[n] for n in plan}})
    path = tmp_path / "conv.onnx"
    export_onnx(conv, spec, {"x": x, **plan}, path)
    return conv, {"x": x, **plan}, kmap, path


def _run(model: onnx.ModelProto, feed: dict[str, np.ndarray]) -> np.ndarray:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {i.name: feed[i.name] for i in sess.get_inputs()})[0]


@pytest.mark.slow
@pytest.mark.parametrize("parts", [1, 3])
def test_int8_conv_computes_the_documented_quantization(tmp_path, parts):
    """The int8 graph equals a numpy evaluation of the scheme: per-row symmetric uint8
    activations (zero point 128), 7-bit weights with one scale per output channel; with the
    plan in parts, every part's product is rewritten. On a CPU without VNNI this also catches
    int16 saturation of onnxruntime's uint8 x int8 kernel (full 8-bit weights failed it there
    by up to 0.77 absolute)."""
    conv, feed, kmap, path = _one_conv(tmp_path, parts=parts)
    variant, counts = variant_model(onnx.load(str(path)), "int8")
    assert counts == {"convs": parts, "linears": 0}
    ops = {n.op_type for n in variant.graph.node}
    assert "MatMulInteger" in ops and "MatMul" not in ops
    x, w = feed["x"].astype(np.float64), conv.weight.detach().numpy().astype(np.float64)  # [N, C_in], [27, C_in, C_out]
    rs = np.maximum(np.abs(x).max(1, keepdims=True).astype(np.float32) * np.float32(1 / 127), np.float32(1e-30))
    q = np.clip(np.rint(feed["x"] / rs), -128, 127).astype(np.float64)  # round half to even, as QuantizeLinear
    ws = (np.abs(w).max(axis=(0, 1)) / np.float32(WEIGHT_QMAX)).astype(np.float32)
    wq = np.clip(np.rint(w / ws), -WEIGHT_QMAX, WEIGHT_QMAX)
    out = np.zeros((kmap.num_out, w.shape[2]))
    pairs = [(kmap.in_idx[a:b], kmap.out_idx[a:b], k) for a, b, k in zip(kmap.splits[:-1], kmap.splits[1:], SUBM_GROUP_OFFSETS)]
    ident = np.arange(kmap.num_out)
    for ins, outs, k in pairs + [(ident, ident, CENTER_3)]:
        np.add.at(out, outs, (q[ins] @ wq[k]) * rs[ins].astype(np.float64))
    expected = out * ws
    got = _run(variant, feed)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())
    with torch.no_grad():
        ref = conv(torch.from_numpy(feed["x"]), {k: torch.from_numpy(v) for k, v in feed.items() if k != "x"}).numpy()
    assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 0.01  # and it is near the float32 conv


@pytest.mark.slow
def test_fp16_conv_runs_the_product_in_half_precision(tmp_path):
    conv, feed, _, path = _one_conv(tmp_path)
    variant, counts = variant_model(onnx.load(str(path)), "fp16")
    assert counts["convs"] == 1
    mm = [n for n in variant.graph.node if n.op_type == "MatMul"]
    weights = {t.name: t for t in variant.graph.initializer}
    assert len(mm) == 1 and any(t.data_type == onnx.TensorProto.FLOAT16 for t in weights.values())
    got = _run(variant, feed)
    with torch.no_grad():
        ref = conv(torch.from_numpy(feed["x"]), {k: torch.from_numpy(v) for k, v in feed.items() if k != "x"}).numpy()
    rel = np.linalg.norm(got - ref) / np.linalg.norm(ref)
    assert 1e-6 < rel < 2e-3  # half precision: not bit-equal, but close


@pytest.mark.slow
def test_variants_are_listed_with_sha256_and_embed_the_manifest(variant_model_dir):
    manifest = json.loads((variant_model_dir / "manifest.json").read_text())
    assert set(manifest["variants"]) == set(VARIANT_PRECISIONS)
    for precision, files in manifest["variants"].items():
        assert set(files) == set(GRAPHS)
        for g, name in files.items():
            assert name == f"{g}.{precision}.onnx" and name in manifest["files"]
            proto = onnx.load(str(variant_model_dir / name))
            embedded = json.loads({p.key: p.value for p in proto.metadata_props}[MANIFEST_KEY])
            assert embedded["weights_sha256"] == manifest["weights_sha256"]
            ops = {n.op_type for n in proto.graph.node}
            assert ("MatMulInteger" in ops) == (precision == "int8")
            assert not ops & {"ScatterND", "ScatterElements"}


@pytest.mark.slow
def test_variant_graphs_stay_within_their_bars(variant_model_dir):
    scan = small_scan(3)
    fp32 = Pipeline.from_dir(variant_model_dir, threads=2)
    feeds = fp32.graph_feeds(scan)
    for precision in VARIANT_PRECISIONS:
        pipe = Pipeline.from_dir(variant_model_dir, threads=2, precision=precision)
        assert pipe.precision == precision
        for g in GRAPHS:
            a = next(iter(pipe.sessions[g].run(feeds[g]).values()))
            b = next(iter(fp32.sessions[g].run(feeds[g]).values()))
            rel = np.linalg.norm(a - b) / np.linalg.norm(b)
            assert 0 < rel <= VARIANT_BARS[precision].graph_rel_rms, (precision, g, rel)


@pytest.mark.slow
def test_verify_holds_the_int8_variant_to_its_bars(variant_model_dir, tiny_model):
    report = verify_model(variant_model_dir, tiny_model["checkpoints"], scan=small_scan(), steps=(1, 10),
                          precision="int8")
    assert all(r["ok"] for r in report.graphs) and not report.failures
    assert all(0 < r["teacher_forced_eps_rel_rms"] <= VARIANT_BARS["int8"].eps_rel_rms for r in report.loops)


@pytest.mark.slow
def test_verify_of_several_precisions_runs_each_free_running_torch_loop_once(variant_model_dir, tiny_model,
                                                                              monkeypatch, capsys):
    import diffssc.diffusion as diffusion

    from diffssc_export.verify import verify_precisions

    calls = []
    real = diffusion.seeded_reference_sample
    monkeypatch.setattr(diffusion, "seeded_reference_sample", lambda *a, **k: calls.append(1) or real(*a, **k))
    reports = verify_precisions(variant_model_dir, tiny_model["checkpoints"], ("fp32", "int8", "fp16"),
                                scan=small_scan(), steps=(1, 2))
    assert list(reports) == ["fp32", "int8", "fp16"] and not any(r.failures for r in reports.values())
    assert len(calls) == 3 * 2  # samplers x step counts, shared by the three precisions
    assert all(len(r.loops) == 6 for r in reports.values())
    assert main(["verify", str(variant_model_dir), "--checkpoints", str(tiny_model["checkpoints"]), "--precision",
                 "int8", "fp16", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"int8", "fp16"} and all(r["passed"] for r in out.values())


@pytest.mark.slow
def test_missing_variant_is_refused_with_the_command_that_writes_it(tiny_model):
    with pytest.raises(ModelError, match=r"no int8 variant.*diffssc export --model .* --precision int8"):
        Pipeline.from_dir(tiny_model["model"], precision="int8")


@pytest.mark.slow
def test_changed_variant_file_is_refused(variant_model_dir, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(variant_model_dir, model)
    path = model / "denoiser.int8.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    Pipeline.from_dir(model)  # the fp32 graphs are untouched
    with pytest.raises(ModelError, match="denoiser.int8.onnx does not match the sha256"):
        Pipeline.from_dir(model, precision="int8")


@pytest.mark.slow
def test_export_flags_are_checked(tiny_model, capsys):
    assert main(["export", "--model", str(tiny_model["model"])]) == 2
    assert "--precision int8 fp16" in capsys.readouterr().err
    assert main(["export", "--checkpoints", str(tiny_model["checkpoints"])]) == 2
    assert "needs --out" in capsys.readouterr().err


@pytest.mark.slow
def test_completion_records_its_precision_and_a_rerun_at_another_is_refused(variant_model_dir, tmp_path, capsys):
    from diffssc_runtime.io import kitti

    scan = tmp_path / "000000.bin"
    kitti.write_scan(scan, small_scan(1))
    out = tmp_path / "out"
    argv = ["complete", str(scan), "--model", str(variant_model_dir), "--steps", "2", "--out", str(out)]
    assert main([*argv, "--precision", "int8"]) == 0
    header = json.loads((out / "journal.jsonl").read_text().splitlines()[0])
    assert header["model"]["precision"] == "int8"
    assert main(argv) != 0
    assert "precision" in capsys.readouterr().err


@pytest.mark.parametrize("integer", [False, True])
def test_gemm_bound_sessions_compute_the_dense_product(integer):
    """`bench step`'s GEMM bounds time a real dense product: float32 MatMul, and for the int8
    variant the uint8 x int8 MatMulInteger with 7-bit weights (exact int32 sums)."""
    from diffssc_export.bench import _gemm_session

    cin, cout = 12, 5
    sess = _gemm_session(cin, cout, integer=integer)
    dtype = np.uint8 if integer else np.float32
    w = sess.run(None, {"a": np.eye(cin, dtype=dtype)})[0]  # [C_in, C_out]: the weights themselves
    a = np.random.default_rng(0).integers(0, 256, (7, cin)).astype(dtype)
    y = sess.run(None, {"a": a})[0]
    if integer:
        assert w.dtype == y.dtype == np.int32 and np.abs(w).max() <= WEIGHT_QMAX and np.abs(w).max() > 0
        np.testing.assert_array_equal(y, a.astype(np.int64) @ w)
    else:
        np.testing.assert_allclose(y, a @ w, rtol=1e-5)
