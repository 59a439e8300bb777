"""Imported LiDiff-family weights against MinkowskiEngine, on the real scans.

The published layer layout written with MinkowskiEngine's modules (``minkowski_reference``)
gets seeded random weights and BatchNorm statistics, is saved under the published state-dict
keys as a Lightning-style checkpoint, imported (``diffssc import lidiff``), and our torch nets
and the exported ONNX graphs are held equal to MinkowskiEngine's forward, per stage and per net:
max abs error <= 1e-4 of the output's RMS, nearest-voxel matching and slicing included.

Runs where MinkowskiEngine imports (``scripts/build_minkowski.sh``, run by ``.ci/run``);
skipped with the reason elsewhere, and failed instead when ``DIFFSSC_REQUIRE_MINKOWSKI=1``.
Slow (about 95 s on 2 cores): ``make test-slow``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

try:
    import MinkowskiEngine as ME  # noqa: F401
except ImportError as exc:
    if os.environ.get("DIFFSSC_REQUIRE_MINKOWSKI") == "1":
        raise RuntimeError(f"DIFFSSC_REQUIRE_MINKOWSKI=1 but MinkowskiEngine does not import ({exc}); "
                           "build it with scripts/build_minkowski.sh") from exc
    pytest.skip(f"MinkowskiEngine is not installed ({exc}); build it with scripts/build_minkowski.sh",
                allow_module_level=True)

from lidiff_helpers import HPARAMS, randomize_batchnorm
from minkowski_reference import MEDenoiser, MEEncoder, MERefiner, tensor_field

from diffssc.models.denoiser import maps_to_torch
from diffssc_export.lidiff_export import ImportOptions, import_lidiff, load_nets
from diffssc_runtime.io.kitti import read_scan
from diffssc_runtime.lidiff.inputs import STRIDES, denoiser_inputs, encoder_inputs, lidiff_levels
from diffssc_runtime.lidiff.pipeline import LidiffPipeline, farthest_point_sample
from diffssc_runtime.sparse.pyramid import pyramid_plans

pytestmark = pytest.mark.slow

OUT_DIM = 96  # the published width
PARTIAL = 1500  # farthest points per scan (LiDiff: 18 000), repeated 10 times
TOL = 1e-4  # of the output's RMS
PARTS = 2  # conv plan parts of the graphs: multi-part plans, graphs a quarter of the default's size
#: per real scan: the timestep and the noise around the repeated scan
CASES = ((999, 1.0), (500, 0.3), (20, 0.02))


def _check(ours: np.ndarray, ref: np.ndarray, what: str, report: dict) -> None:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (what, ours.shape, ref.shape)
    err, rms = float(np.abs(ours - ref).max()), float(np.sqrt((ref ** 2).mean()))
    report[what] = err / rms
    assert err <= TOL * rms, f"{what}: max abs error {err:.3g} > {TOL} x RMS {rms:.3g}"


def _sorted_rows(coords: np.ndarray, feats: np.ndarray) -> np.ndarray:
    """Features in lexicographic order of their voxel coordinates (base-voxel units)."""
    order = np.lexsort(coords.T[::-1])
    return feats[order], coords[order]


def _match(ours_c: np.ndarray, ours_f: np.ndarray, me_out) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    a, ca = _sorted_rows(ours_c, ours_f)
    b, cb = _sorted_rows(me_out.C[:, 1:].numpy().astype(np.int64), me_out.F.detach().numpy())
    np.testing.assert_array_equal(ca, cb)  # the same voxel set at this stride
    return a, b


def _hooks(net: torch.nn.Module, names: list[str], store: dict) -> list:
    handles = []
    for name in names:
        mod = net.get_submodule(name)
        handles.append(mod.register_forward_hook(lambda m, i, o, name=name: store.__setitem__(name, o)))
    return handles


ENC_STAGES = ["stem", "stage1", "stage2", "stage3", "stage4"]
DEN_STAGES = ENC_STAGES + ["up1.1", "up2.1", "up3.1", "up4.1"]
DEN_STRIDES = list(STRIDES) + [8, 4, 2, 1]


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory, kitti_full: Path) -> dict:
    torch.manual_seed(0)
    me = {"encoder": MEEncoder(OUT_DIM), "denoiser": MEDenoiser(OUT_DIM), "refiner": MERefiner()}
    for i, net in enumerate(me.values()):
        randomize_batchnorm(net, 10 + i)
    base = tmp_path_factory.mktemp("lidiff_me")
    state = {**{f"partial_enc.{k}": v for k, v in me["encoder"].state_dict().items()},
             **{f"model.{k}": v for k, v in me["denoiser"].state_dict().items()}}
    torch.save({"state_dict": state, "hyper_parameters": {**HPARAMS, "model": {"out_dim": OUT_DIM}}},
               base / "diff_net.ckpt")
    torch.save({"state_dict": {f"model_refine.{k}": v for k, v in me["refiner"].state_dict().items()},
                "hyper_parameters": {"train": {"up_factor": 6}}}, base / "refine_net.ckpt")
    nets = load_nets(base / "diff_net.ckpt", base / "refine_net.ckpt")
    model = import_lidiff(base / "diff_net.ckpt", base / "model", base / "refine_net.ckpt", ImportOptions(segmenter="none", plan_parts=PARTS))
    scans = []
    for f in sorted((kitti_full / "sequences" / "00" / "velodyne").glob("*.bin")):
        pipe = LidiffPipeline.from_dir(model)
        scan, _ = pipe.prepare(read_scan(f))
        scans.append(np.tile(scan[farthest_point_sample(scan[:, :3], PARTIAL), :3], (10, 1)))
    return {"me": me, "ours": nets, "pipe": LidiffPipeline.from_dir(model), "scans": scans, "report": {}}


def test_encoder_per_stage_and_onnx(imported: dict) -> None:
    me, ours, report = imported["me"]["encoder"], imported["ours"].encoder, imported["report"]
    for k, x_init in enumerate(imported["scans"]):
        got, ref = {}, {}
        hs = _hooks(ours, ENC_STAGES, got) + _hooks(me, ENC_STAGES, ref)
        enc = encoder_inputs(x_init, 0.05, PARTS)
        with torch.no_grad():
            ours(torch.from_numpy(x_init), maps_to_torch(enc.pyramid.tensors))
            me(tensor_field(x_init))
        for h in hs:
            h.remove()
        for i, (name, s) in enumerate(zip(ENC_STAGES, STRIDES)):
            a, b = _match(enc.pyramid.coords[i] * s, got[name].numpy(), ref[name])
            _check(a, b, f"scan{k}/encoder/{name}", report)
        _, onnx_feats = imported["pipe"].encode(x_init)
        a, b = _match(enc.pyramid.coords[-1] * 16, onnx_feats, ref["stage4"])
        _check(a, b, f"scan{k}/encoder/onnx", report)


def test_denoiser_per_stage_whole_net_and_onnx_with_guidance(imported: dict) -> None:
    me, ours, pipe, report = imported["me"]["denoiser"], imported["ours"].denoiser, imported["pipe"], imported["report"]
    rng = np.random.default_rng(0)
    for k, (x_init, (t, scale)) in enumerate(zip(imported["scans"], CASES)):
        x = (x_init + scale * rng.standard_normal(x_init.shape)).astype(np.float32)
        cond = encoder_inputs(x_init, 0.05, PARTS)
        null = encoder_inputs(np.zeros((1, 3), np.float32), 0.05, PARTS)
        with torch.no_grad():
            part_c = imported["me"]["encoder"](tensor_field(x_init))
            part_u = imported["me"]["encoder"](tensor_field(np.zeros_like(x_init)))
            _, feats_c = pipe.encode(x_init)
            _, feats_u = pipe.encode(np.zeros((1, 3), np.float32))
            got, ref = {}, {}
            hs = _hooks(ours, DEN_STAGES, got) + _hooks(me, DEN_STAGES, ref)
            field = tensor_field(x)
            x_sparse = field.sparse()  # once for both conditions, as LiDiff's classfree_forward
            tt = torch.tensor([t])
            ref_c = me(field, x_sparse, part_c, tt).numpy()
            feed = denoiser_inputs(x, [cond], 0.05, PARTS)
            ours_c = ours(torch.from_numpy(x), tt, torch.from_numpy(feats_c), maps_to_torch(feed)).numpy()
            for h in hs:
                h.remove()
            ref_u = me(field, x_sparse, part_u, tt).numpy()
        lv = lidiff_levels(x, 0.05)
        for name, s in zip(DEN_STAGES, DEN_STRIDES):
            a, b = _match(lv.coords[STRIDES.index(s)] * s, got[name].numpy(), ref[name])
            _check(a, b, f"scan{k}/denoiser/{name}", report)
        _check(ours_c, ref_c, f"scan{k}/denoiser/torch", report)
        both = denoiser_inputs(x, [cond, null], 0.05, PARTS)
        eps = pipe.sessions["denoiser"].run({"x_t": np.concatenate([x, x]), "t": np.array([t], np.int64),
                                             "part_feats": np.concatenate([feats_c, feats_u]), **both})["eps"]
        n = x.shape[0]
        _check(eps[:n], ref_c, f"scan{k}/denoiser/onnx-cond", report)
        _check(eps[n:], ref_u, f"scan{k}/denoiser/onnx-uncond", report)
        w = 6.0
        _check(eps[n:] + w * (eps[:n] - eps[n:]), ref_u + w * (ref_c - ref_u), f"scan{k}/denoiser/onnx-guided", report)


def test_refiner_whole_net_and_onnx(imported: dict) -> None:
    me, ours, pipe, report = imported["me"]["refiner"], imported["ours"].refiner, imported["pipe"], imported["report"]
    for k, x_init in enumerate(imported["scans"]):
        x = np.unique(x_init, axis=0)  # refinement runs on the (cropped) diffusion output: distinct points
        with torch.no_grad():
            ref = me(tensor_field(x)).numpy()
            tensors = pyramid_plans(lidiff_levels(x, 0.05), 1, PARTS).tensors
            got = ours(torch.from_numpy(x), maps_to_torch(tensors)).numpy()
        _check(got, ref, f"scan{k}/refiner/torch", report)
        names = pipe.sessions["refiner"].input_names
        onnx = pipe.sessions["refiner"].run({"points": x, **{n: tensors[n] for n in names if n != "points"}})["offsets"]
        _check(onnx, ref, f"scan{k}/refiner/onnx", report)


def test_report(imported: dict) -> None:
    """Prints the worst relative errors (run with -s); fails if a check above did not run."""
    report = imported["report"]
    assert len(report) == 3 * (6 + 13 + 2), sorted(report)
    worst = max(report.items(), key=lambda kv: kv[1])
    print(f"\nMinkowskiEngine parity: {len(report)} checks, worst {worst[0]} = {worst[1]:.2e} x RMS")
    for key in sorted(report):
        print(f"  {key}: {report[key]:.2e}")
