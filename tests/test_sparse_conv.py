"""Sparse convs equal dense conv3d at the active sites; gradients match finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from diffssc.sparse import (
    ResBlock,
    SparseConv3d,
    SparseUNet,
    sparse_conv_eager,
    training_maps,
    voxel_mean,
    voxel_to_points,
)
from diffssc_runtime.sparse.keys import OFFSETS_2, OFFSETS_3
from diffssc_runtime.sparse.plan import ConvPlan
from diffssc_runtime.sparse.pyramid import build_pyramid


def _cloud(seed: int, n: int = 400, extent: int = 10) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, extent, size=(n, 3)).astype(np.float64) + 0.5  # voxel centres at size 1


def _maps(points: np.ndarray, levels: int, dtype=torch.float32) -> tuple[dict[str, torch.Tensor], list[np.ndarray]]:
    py = build_pyramid(points, 1.0, levels)
    return {k: torch.from_numpy(v) for k, v in py.tensors.items()}, py.coords


def _dense(feats: torch.Tensor, coords: np.ndarray, size: int) -> torch.Tensor:
    grid = torch.zeros(1, feats.shape[1], size, size, size, dtype=feats.dtype)
    c = torch.from_numpy(coords)
    grid[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.T
    return grid


def _at(grid: torch.Tensor, coords: np.ndarray) -> torch.Tensor:
    c = torch.from_numpy(coords)
    return grid[0, :, c[:, 0], c[:, 1], c[:, 2]].T


@torch.no_grad()
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_submanifold_conv_equals_dense_conv3d(seed):
    maps, coords = _maps(_cloud(seed), 1)
    torch.manual_seed(seed)
    conv = SparseConv3d(5, 7, "subm_s1")
    x = torch.randn(coords[0].shape[0], 5)
    w = torch.zeros(7, 5, 3, 3, 3)
    for k, (dx, dy, dz) in enumerate(OFFSETS_3):
        w[:, :, dx + 1, dy + 1, dz + 1] = conv.weight[k].T
    dense = F.conv3d(_dense(x, coords[0], 10), w, padding=1)
    np.testing.assert_allclose(conv(x, maps).detach(), _at(dense, coords[0]), atol=1e-5)


@torch.no_grad()
@pytest.mark.parametrize("seed", [0, 3])
def test_strided_and_transposed_conv_equal_dense(seed):
    maps, coords = _maps(_cloud(seed, 300, 12), 2)
    torch.manual_seed(seed)
    down, up = SparseConv3d(4, 6, "down_s1s2"), SparseConv3d(6, 3, "up_s2s1")
    x = torch.randn(coords[0].shape[0], 4)
    wd = torch.zeros(6, 4, 2, 2, 2)
    wu = torch.zeros(6, 3, 2, 2, 2)
    for k, (ox, oy, oz) in enumerate(OFFSETS_2):
        wd[:, :, ox, oy, oz] = down.weight[k].T
        wu[:, :, ox, oy, oz] = up.weight[k]
    y = down(x, maps)  # [M_s2, 6]
    dense_y = F.conv3d(_dense(x, coords[0], 12), wd, stride=2)
    np.testing.assert_allclose(y.detach(), _at(dense_y, coords[1]), atol=1e-5)
    z = up(y, maps)  # [M_s1, 3]
    dense_z = F.conv_transpose3d(_dense(y.detach(), coords[1], 6), wu, stride=2)
    np.testing.assert_allclose(z.detach(), _at(dense_z, coords[0]), atol=1e-5)


def test_voxel_mean_and_slicing():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 4, size=(1000, 3))
    maps, coords = _maps(pts, 1)
    feats = torch.from_numpy(rng.normal(size=(1000, 3)) * 50 + 1000).float()  # large offset: precision
    mean = voxel_mean(feats, maps["p2v_order"], maps["p2v_offsets"])
    idx = maps["p2v_index"].numpy()
    expect = np.stack([feats.numpy()[idx == v].astype(np.float64).mean(0) for v in range(coords[0].shape[0])])
    np.testing.assert_allclose(mean.numpy(), expect, rtol=1e-6)
    np.testing.assert_array_equal(voxel_to_points(mean, maps["p2v_index"]).numpy(), mean.numpy()[idx])


@pytest.mark.slow
def test_gradients_match_finite_differences():
    maps, coords = _maps(_cloud(5, 60, 4), 2)
    torch.manual_seed(0)
    m1 = coords[0].shape[0]
    x = torch.randn(m1, 2, dtype=torch.float64, requires_grad=True)
    for module in (SparseConv3d(2, 3, "subm_s1"), SparseConv3d(2, 3, "down_s1s2")):
        module = module.double()
        w = module.weight.detach().clone().requires_grad_(True)
        prefix = module.key
        parts = [maps[f"{prefix}_{p}"] for p in ConvPlan.PARTS]
        assert torch.autograd.gradcheck(lambda a, b: sparse_conv_eager(a, b, parts), (x, w))
    up = SparseConv3d(2, 3, "up_s2s1").double()
    xc = torch.randn(coords[1].shape[0], 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: up(a, maps), (xc,))
    block = ResBlock(2, 3, "s1").double()
    assert torch.autograd.gradcheck(lambda a: block(a, maps), (x,))
    pts = torch.randn(80, 2, dtype=torch.float64, requires_grad=True)
    pmaps, _ = _maps(np.random.default_rng(1).uniform(0, 3, (80, 3)), 1)
    assert torch.autograd.gradcheck(
        lambda a: voxel_to_points(voxel_mean(a, pmaps["p2v_order"], pmaps["p2v_offsets"]), pmaps["p2v_index"]), (pts,)
    )


def test_point_voxel_net_shapes_and_batch_independence():
    from diffssc.models.blocks import PointVoxelNet

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(700, 3)) * 3, rng.normal(size=(500, 3)) * 3 + 1
    torch.manual_seed(0)
    net = PointVoxelNet(2, 4, [4, 8, 8], [8, 4], 0.5, 8, 0.1).eval()

    def run(pts, batch=None):
        py = build_pyramid(pts, 0.5, 3, batch=batch)
        xyz = torch.from_numpy(pts).float()
        return net(xyz[:, :2], xyz, {k: torch.from_numpy(v) for k, v in py.tensors.items()})

    with torch.no_grad():
        both = run(np.concatenate([a, b]), np.repeat([0, 1], [700, 500]))
        np.testing.assert_allclose(both[:700], run(a), atol=1e-5)
        np.testing.assert_allclose(both[700:], run(b), atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_training_path_equals_plan_values_and_gradients(seed, monkeypatch):
    """The index_add training conv (maps with ``*_slots``) equals the export plan on the same
    inputs: UNet outputs and the gradients of input and every weight; the convs really switch."""
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.normal(size=(900, 3)) * 4, rng.uniform(-2, 2, (300, 3))])
    batch = np.repeat([0, 1], [700, 500])
    py = build_pyramid(pts, 0.5, 3, batch=batch)
    plan = {k: torch.from_numpy(v) for k, v in py.tensors.items()}
    train = {k: torch.from_numpy(v) for k, v in training_maps(py.tensors, 3).items()}
    assert {k for k in train if k.endswith("_slots")} == {k[: -len("_gather")] + "_slots" for k in plan if k.endswith("_gather")}
    torch.manual_seed(seed)
    net = SparseUNet(5, [6, 8, 12], [8, 6]).double()
    x = torch.randn(py.num_voxels[0], 5, dtype=torch.float64)

    def run(maps):
        xi = x.clone().requires_grad_(True)
        net.zero_grad()
        y = net(xi, maps)
        (y * torch.linspace(-1, 1, y.numel(), dtype=y.dtype).reshape(y.shape)).sum().backward()
        return y.detach(), xi.grad, {n: p.grad.clone() for n, p in net.named_parameters()}

    import diffssc.sparse as sp

    calls = []
    real = sp.sparse_conv_train
    monkeypatch.setattr(sp, "sparse_conv_train", lambda *a: calls.append(1) or real(*a))
    y_p, gx_p, gw_p = run(plan)
    assert not calls
    y_t, gx_t, gw_t = run(train)
    assert len(calls) == 2 * 5 + 2 * 2  # 5 ResBlocks x 2 submanifold convs + 2 down + 2 up
    torch.testing.assert_close(y_t, y_p, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gx_t, gx_p, rtol=1e-10, atol=1e-10)
    for n in gw_p:
        torch.testing.assert_close(gw_t[n], gw_p[n], rtol=1e-10, atol=1e-10, msg=n)
    slots = train["subm_s1_slots"]
    assert slots.shape[0] == plan["subm_s1_gather"].numel() and int((slots < py.num_voxels[0]).sum()) == plan["subm_s1_pairs"].shape[0]
