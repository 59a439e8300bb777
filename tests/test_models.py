"""Tests of the DiffSSC nets (tiny config): shapes, CFG, batching, round-trips, Chamfer, export."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffssc.checkpoint import load_checkpoint, save_checkpoint
from diffssc.config import Config, config_names, load_config
from diffssc.models import DiffusionModel, Refiner, Segmenter, maps_to_torch, squared_chamfer_distance
from diffssc.models.denoiser import DenoiserAdapter
from diffssc.train import build_model
from diffssc_runtime.logits import labels_to_logits
from diffssc_runtime.refinement import propagate
from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs
from diffssc_runtime.sparse.pyramid import build_pyramid
from diffssc_runtime.upsample import upsample_scan

C = 20


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config("tiny")


def _scene(seed: int, n: int = 600) -> np.ndarray:
    """A small street-like cloud [n, 3 + C]: ground plane + two boxes, logits of random labels."""
    rng = np.random.default_rng(seed)
    g = np.c_[rng.uniform(-15, 15, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    b = np.c_[rng.uniform(2, 6, (n - n // 2, 1)), rng.uniform(-3, 3, (n - n // 2, 1)), rng.uniform(-1.7, 0.5, (n - n // 2, 1))]
    xyz = np.concatenate([g, b])
    labels = rng.integers(0, C, n)
    return np.concatenate([xyz, labels_to_logits(labels, C)], axis=1).astype(np.float32)


def _denoiser_call(model: DiffusionModel, cfg: Config, y: np.ndarray, cond_x: np.ndarray, t: list[int],
                   batch_y: np.ndarray | None = None, batch_c: np.ndarray | None = None, **kw) -> torch.Tensor:
    cond = condition_inputs(cond_x, cfg.layout("condition", parts=1), batch=batch_c)
    maps = denoiser_inputs(y, cond, cfg.layout("denoiser", parts=1), batch=batch_y, **kw)
    copies = kw.get("copies", 1)
    with torch.no_grad():
        rows = model.encode(torch.from_numpy(cond_x), maps_to_torch(cond.pyramid.tensors))
        return model.denoiser(torch.from_numpy(np.tile(y, (copies, 1))), torch.tensor(t), rows, maps_to_torch(maps))


def test_shapes_and_bounds(cfg: Config) -> None:
    torch.manual_seed(0)
    y, cond_x = _scene(0), _scene(1, 300)
    model = DiffusionModel(cfg)
    eps = _denoiser_call(model, cfg, y, cond_x, [10])
    assert eps.shape == (y.shape[0], 3 + C) and eps.dtype == torch.float32 and torch.isfinite(eps).all()
    ref = Refiner(cfg.refiner, C)
    x = torch.from_numpy(y)
    off = ref(x, maps_to_torch(build_pyramid(y, cfg.refiner.voxel_size, ref.levels).tensors))
    assert off.shape == (y.shape[0], cfg.refiner.k, 3)
    assert float(off.detach().abs().max()) < cfg.refiner.max_offset
    pts, probs = propagate(x[:, :3], torch.softmax(x[:, 3:], 1), off)
    assert pts.shape == (y.shape[0] * cfg.refiner.k, 3) and probs.shape == (y.shape[0] * cfg.refiner.k, C)
    assert torch.equal(probs[cfg.refiner.k - 1], torch.softmax(x[0, 3:], 0))
    seg = Segmenter(cfg.segmenter, C)
    scan = np.c_[y[:, :3], np.random.default_rng(0).uniform(size=(y.shape[0], 1))].astype(np.float32)
    logits = seg(torch.from_numpy(scan), maps_to_torch(build_pyramid(scan, cfg.segmenter.voxel_size, seg.levels).tensors))
    assert logits.shape == (y.shape[0], 20)


def test_cfg_null_condition_and_copies(cfg: Config) -> None:
    """copies=2 runs cond + uncond in one batch; the NULL copy equals an all-dropped call."""
    torch.manual_seed(0)
    model = DiffusionModel(cfg)
    y, cond_x = _scene(2), _scene(3, 300)
    n = y.shape[0]
    both = _denoiser_call(model, cfg, y, cond_x, [300], copies=2)
    cond_only = _denoiser_call(model, cfg, y, cond_x, [300])
    null_only = _denoiser_call(model, cfg, y, cond_x, [300], drop=np.array([True]))
    torch.testing.assert_close(both[:n], cond_only, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both[n:], null_only, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(cond_only, null_only)
    # the adapter with guidance w combines the two copies
    cond = condition_inputs(cond_x, cfg.layout("condition", parts=1))
    with torch.no_grad():
        rows = model.encode(torch.from_numpy(cond_x), maps_to_torch(cond.pyramid.tensors))
    ad = DenoiserAdapter(model.denoiser, rows, cond, cfg.layout("denoiser", parts=1), guidance=3.0)
    got = ad(torch.from_numpy(y).double(), 300)
    torch.testing.assert_close(got.float(), null_only + 3.0 * (cond_only - null_only), rtol=1e-4, atol=1e-4)


def test_batch_of_two_equals_separate(cfg: Config) -> None:
    torch.manual_seed(0)
    model = DiffusionModel(cfg)
    ya, yb, ca, cb = _scene(4), _scene(5, 500), _scene(6, 300), _scene(7, 250)
    sep_a = _denoiser_call(model, cfg, ya, ca, [100])
    sep_b = _denoiser_call(model, cfg, yb, cb, [900])
    by = np.r_[np.zeros(len(ya), np.int64), np.ones(len(yb), np.int64)]
    bc = np.r_[np.zeros(len(ca), np.int64), np.ones(len(cb), np.int64)]
    both = _denoiser_call(model, cfg, np.r_[ya, yb], np.r_[ca, cb], [100, 900], by, bc)
    torch.testing.assert_close(both[: len(ya)], sep_a, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both[len(ya):], sep_b, rtol=1e-5, atol=1e-5)


def test_fusion_layer_is_the_paper_formula() -> None:
    """The condition MLP runs once on the condition rows (``stage_condition_rows``, the condition
    graph's last step) and the fusion layer gathers its rows; that equals Fig. 3's
    ``F * MLP([MLP_c(C[idx]), MLP_t(tau)[batch]])``, in training mode too."""
    from diffssc.models.fusion import FusionLayer, stage_condition_rows

    torch.manual_seed(0)
    layers = [FusionLayer(cond_width=8, time_dim=6, hidden=5, width=4) for _ in range(2)]
    feats, cond, null, tau = torch.randn(50, 4), torch.randn(12, 8), torch.randn(1, 8), torch.randn(2, 6)
    idx, batch = torch.randint(0, 13, (50,)), torch.randint(0, 2, (50,))  # [M_s]; 12 = NULL
    rows = torch.cat([cond, null])  # [M_c + 1, D]
    for train in (True, False):
        for layer in layers:
            layer.train(train)
        hidden = stage_condition_rows(cond, null, [layer.cond_mlp for layer in layers])  # [S, M_c + 1, H]
        assert hidden.shape == (2, 13, 5)
        for s, layer in enumerate(layers):
            expected = feats * layer.out_mlp(torch.cat([layer.cond_mlp(rows[idx]), layer.time_mlp(tau)[batch]], dim=1))
            torch.testing.assert_close(layer(feats, hidden[s], idx, tau, batch), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("net", ["diffusion", "refiner", "segmenter"])
def test_checkpoint_config_roundtrip(cfg: Config, net: str, tmp_path) -> None:
    torch.manual_seed(1)
    model = build_model(net, cfg)
    opt = torch.optim.AdamW(model.parameters())
    folder = save_checkpoint(tmp_path, net, 3, model, opt, cfg)
    ck = load_checkpoint(folder)
    assert ck.config.to_dict() == cfg.to_dict() and ck.net == net and ck.step == 3
    again = build_model(net, ck.config)
    again.load_state_dict(ck.weights)
    y = _scene(8)

    def run(m: torch.nn.Module) -> torch.Tensor:
        with torch.no_grad():
            if net == "diffusion":
                return _denoiser_call(m, cfg, y, _scene(9, 300), [5])  # type: ignore[arg-type]
            if net == "refiner":
                return m(torch.from_numpy(y), maps_to_torch(build_pyramid(y, cfg.refiner.voxel_size, cfg.refiner.unet.levels).tensors))
            scan = np.ascontiguousarray(y[:, :4])
            return m(torch.from_numpy(scan), maps_to_torch(build_pyramid(scan, cfg.segmenter.voxel_size, cfg.segmenter.unet.levels).tensors))

    assert torch.equal(run(model), run(again))


def test_shipped_configs_roundtrip() -> None:
    assert {"tiny", "cpu", "paper"} <= set(config_names())
    for name in config_names():
        c = load_config(name)
        assert Config.from_json(c.to_json()).to_dict() == c.to_dict()
    paper = load_config("paper")
    assert paper.denoiser.unet.enc == [32, 32, 64, 128, 256] and paper.denoiser.unet.dec == [256, 128, 96, 96]
    assert paper.upsample.total == 180_000 and paper.diffusion.schedule.name == "cosine"


def test_chamfer_matches_bruteforce() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(211, 3))
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    ref = d.min(1).mean() + d.min(0).mean()
    got = squared_chamfer_distance(torch.from_numpy(a), torch.from_numpy(b), chunk=64)
    assert abs(float(got) - ref) < 1e-10
    ta = torch.from_numpy(a).requires_grad_()
    squared_chamfer_distance(ta, torch.from_numpy(b), chunk=64).backward()
    assert ta.grad is not None and torch.isfinite(ta.grad).all()


def test_upsample_deterministic() -> None:
    pts = _scene(0, 100)
    a = upsample_scan(pts, 150, 3, seed=4)
    assert a.shape == (450, 3 + C)
    assert np.array_equal(a, upsample_scan(pts, 150, 3, seed=4))
    assert np.array_equal(a[:150], a[150:300])
    sub = upsample_scan(pts, 40, 1, seed=1)
    assert len({tuple(r) for r in sub[:, :3]}) == 40  # no duplicates when subsampling


@pytest.mark.slow
def test_denoiser_overfits_one_scene(cfg: Config) -> None:
    """Tiny denoiser, one synthetic scene, fixed t and noise: loss falls by >= 5x."""
    from diffssc.diffusion import LocalAnisotropicDiffusion
    from diffssc.losses import diffusion_loss

    torch.manual_seed(0)
    diff = LocalAnisotropicDiffusion(cfg.diffusion)
    y = torch.from_numpy(_scene(10, 800))
    eps = torch.from_numpy(np.random.default_rng(1).standard_normal(y.shape).astype(np.float32))
    t = 500
    y_t = diff.schedule.add_noise(y, t, eps, torch.from_numpy(diff.w_diag).float()).float()
    cond_x = _scene(10, 800)[::3]
    cond = condition_inputs(cond_x, cfg.layout("condition", parts=1))
    maps = maps_to_torch(denoiser_inputs(y_t.numpy(), cond, cfg.layout("denoiser", parts=1)))
    cmaps = maps_to_torch(cond.pyramid.tensors)
    model = DiffusionModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    losses = []
    for _ in range(80):
        loss = diffusion_loss(model(y_t, torch.tensor([t]), torch.from_numpy(cond_x), cmaps, maps), eps, cfg.loss).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] * 5 < losses[0], losses[::10]


@pytest.mark.slow
def test_export_has_no_scatter(cfg: Config) -> None:
    """torch.export of the tiny denoiser: no index_add / scatter_add / accumulating index_put."""
    torch.manual_seed(0)
    model = DiffusionModel(cfg).eval()
    y, cond_x = _scene(11), _scene(12, 300)
    cond = condition_inputs(cond_x, cfg.layout("condition", parts=1))
    maps = maps_to_torch(denoiser_inputs(y, cond, cfg.layout("denoiser", parts=1)))
    with torch.no_grad():
        rows = model.encode(torch.from_numpy(cond_x), maps_to_torch(cond.pyramid.tensors))
    ep = torch.export.export(model.denoiser, (torch.from_numpy(y), torch.tensor([7]), rows, maps), strict=False)
    bad = []
    for node in ep.graph.nodes:
        name = str(node.target)
        if "index_add" in name or "scatter_add" in name or "scatter_reduce" in name:
            bad.append(name)
        if "index_put" in name and (len(node.args) > 3 and node.args[3] or node.kwargs.get("accumulate")):
            bad.append(name)
    assert not bad, bad
    out = ep.module()(torch.from_numpy(y), torch.tensor([7]), rows, maps)
    ref = model.denoiser(torch.from_numpy(y), torch.tensor([7]), rows, maps)
    torch.testing.assert_close(out, ref)


def test_condition_graph_is_encode_and_holds_only_its_weights(cfg: Config) -> None:
    """The exported condition graph's module computes ``DiffusionModel.encode`` and carries the
    condition encoder, the NULL row and the fusion layers' condition MLPs, no other weights."""
    from diffssc.models.denoiser import ConditionGraph

    torch.manual_seed(0)
    model = DiffusionModel(cfg).eval()
    cond_x = _scene(13, 300)
    cond = condition_inputs(cond_x, cfg.layout("condition", parts=1))
    maps = maps_to_torch(cond.pyramid.tensors)
    graph = ConditionGraph(model)
    with torch.no_grad():
        rows = model.encode(torch.from_numpy(cond_x), maps)
        torch.testing.assert_close(graph(torch.from_numpy(cond_x), maps), rows, rtol=0, atol=0)
    stages = len(model.denoiser.stage_names)
    assert rows.shape == (stages, cond.num_rows + 1, cfg.denoiser.fusion_hidden)
    expected = sum(p.numel() for p in model.condition.parameters()) + model.denoiser.null_cond.numel() + sum(
        p.numel() for name in model.denoiser.stage_names for p in model.denoiser.fusion[name].cond_mlp.parameters())
    assert sum(p.numel() for p in graph.parameters()) == expected
