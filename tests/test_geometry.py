"""Kernel maps, down/up maps, conv plans and closest-voxel queries vs brute force."""

from __future__ import annotations

import itertools
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffssc_runtime.errors import InputError
from diffssc_runtime.sparse import kernel_map, neighbours, voxelize
from diffssc_runtime.sparse import plan as conv_plans
from diffssc_runtime.sparse.keys import CENTER_3, MAX_ABS_COORD, OFFSETS_2, OFFSETS_3, decode_keys, encode_keys
from diffssc_runtime.sparse.plan import ConvPlan, conv_plan, slot_rows
from diffssc_runtime.sparse.pyramid import PyramidLayout, build_pyramid, pyramid_names


def brute_subm(coords: np.ndarray) -> np.ndarray:
    """[M, 27] neighbour rows (sentinel M) by dictionary lookup."""
    table = {tuple(c): i for i, c in enumerate(coords)}
    m = len(coords)
    return np.array([[table.get(tuple(c + d), m) for d in OFFSETS_3] for c in coords], dtype=np.int64)


def dense_from_map(kmap: kernel_map.KernelMap, offsets: list[int], k_total: int) -> np.ndarray:
    nbr = np.full((kmap.num_out, k_total), kmap.num_in, dtype=np.int64)
    dense = kmap.dense_neighbors()
    for col, k in enumerate(offsets):
        nbr[:, k] = dense[:, col]
    if kmap.has_identity:
        nbr[:, CENTER_3] = np.arange(kmap.num_out)
    return nbr


coord_lists = st.lists(
    st.tuples(st.integers(-6, 6), st.integers(-6, 6), st.integers(-3, 3)), min_size=1, max_size=120
)


def _unique_sorted(points: list[tuple[int, int, int]]) -> voxelize.Voxelization:
    return voxelize.voxelize_coords(np.array(points, dtype=np.int64).reshape(-1, 3))


@settings(max_examples=60, deadline=None)
@given(coord_lists)
def test_submanifold_map_matches_brute_force(points):
    vox = _unique_sorted(points)  # duplicates in `points` collapse here
    kmap = kernel_map.submanifold_map(vox.keys)
    others = [k for k in range(27) if k != CENTER_3]
    np.testing.assert_array_equal(dense_from_map(kmap, others, 27), brute_subm(vox.coords))
    for k in range(kmap.num_offsets):  # output rows unique within an offset group
        o = kmap.out_idx[kmap.splits[k] : kmap.splits[k + 1]]
        assert len(np.unique(o)) == len(o)


@settings(max_examples=60, deadline=None)
@given(coord_lists)
def test_downsample_and_transposed_maps_match_brute_force(points):
    vox = _unique_sorted(points)
    down = kernel_map.downsample(vox.coords)
    parents = np.floor_divide(vox.coords, 2)
    expect_coarse = np.unique(parents, axis=0)
    # coarse set = unique parents, in key order
    assert {tuple(c) for c in down.coords} == {tuple(c) for c in expect_coarse}
    np.testing.assert_array_equal(np.sort(encode_keys(down.coords)), encode_keys(down.coords))
    table = {tuple(c): i for i, c in enumerate(vox.coords)}
    nbr = down.kmap.dense_neighbors()  # [M_c, 8]
    for row, c in enumerate(down.coords):
        for k, o in enumerate(OFFSETS_2):
            assert nbr[row, k] == table.get(tuple(2 * c + o), len(vox.coords))
    up = down.kmap.transposed().dense_neighbors()  # [M_f, 8]: exactly one parent per fine voxel
    assert ((up < down.coords.shape[0]).sum(axis=1) == 1).all()
    for f, c in enumerate(vox.coords):
        k = int(((c - 2 * parents[f]) * [4, 2, 1]).sum())
        assert tuple(down.coords[up[f, k]]) == tuple(parents[f])


def _run_plan(plan: ConvPlan, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A plan's steps 1-4 in numpy, part by part, exactly as the graphs run them."""
    cout, out = w.shape[2], []
    for b in range(plan.blocks.shape[0]):
        s0, s1 = plan.spans[b], plan.spans[b + 1]
        contrib = np.einsum("scd,sde->sce", x[plan.gather[s0:s1]], w[plan.chunk_offset[s0:s1]]).reshape(-1, cout)
        for c in range(1, plan.blocks.shape[1]):
            lo, hi = plan.blocks[b, c - 1], plan.blocks[b, c]
            out.append(contrib[plan.pairs[lo:hi]].reshape(-1, c, cout).sum(1))
    return np.concatenate(out)[plan.unperm]


@settings(max_examples=40, deadline=None)
@given(coord_lists, st.integers(1, 7), st.integers(1, 5), st.integers(1, 80))
def test_conv_plan_reproduces_pair_sums(points, chunk, parts, part_pairs):
    vox = _unique_sorted(points)
    kmap = kernel_map.submanifold_map(vox.keys)
    others = [k for k in range(27) if k != CENTER_3]
    with mock.patch.object(conv_plans, "PART_PAIRS", part_pairs):
        plan = conv_plan(kmap, others, chunk=chunk, parts=parts)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(vox.num_voxels, 2))
    w = rng.normal(size=(27, 2, 2))
    expect = x @ w[CENTER_3]
    nbr = dense_from_map(kmap, others, 27)
    for k in others:
        ok = nbr[:, k] < vox.num_voxels
        expect[ok] += x[nbr[ok, k]] @ w[k]
    np.testing.assert_allclose(_run_plan(plan, x, w), expect, atol=1e-12)
    # the parts: B of them, pairs only in the first ceil(P / PART_PAIRS) (at most B), in block
    # order (one of those stays empty when a row has more pairs than a part's share of P)
    pairs_in = plan.blocks[:, -1] - plan.blocks[:, 0]
    used = min(parts, -(-plan.pairs.size // part_pairs))
    assert plan.blocks.shape == (parts, 28) and plan.spans.shape == (parts + 1,)
    assert pairs_in[0] > 0 and (pairs_in[used:] == 0).all() and (np.diff(plan.spans)[used:] == 0).all()
    if part_pairs >= 2 * 27:  # each part spans >= 27 pairs of the block order: all get a row
        assert (pairs_in[:used] > 0).all()
    assert plan.blocks[0, 0] == 0 and (plan.blocks[1:, 0] == plan.blocks[:-1, -1]).all()
    # training's segment sum over all parts' slots is the same conv
    rows = slot_rows(plan)  # [S]
    contrib = np.einsum("scd,sde->sce", x[plan.gather], w[plan.chunk_offset]).reshape(-1, 2)
    seg = np.zeros((vox.num_voxels + 1, 2))
    np.add.at(seg, rows, contrib)
    np.testing.assert_allclose(seg[:-1], expect, atol=1e-12)
    # within the chunks of one (part, offset), the real slots come block after block
    count = np.bincount(rows, minlength=vox.num_voxels + 1)[: vox.num_voxels]  # [M] pairs per row
    part = np.searchsorted(plan.spans, np.arange(plan.chunk_offset.size), side="right") - 1  # [num_chunks]
    run = np.repeat(part * 27 + plan.chunk_offset, plan.gather.shape[1])  # [S]
    real = rows < vox.num_voxels
    block_of = count[rows[real]]  # [P] the block c of each real slot's row
    same_run = run[real][1:] == run[real][:-1]
    assert (np.diff(block_of)[same_run] >= 0).all()


def test_conv_plan_in_parts_sums_in_the_same_order():
    """Parts change which GEMM a pair's product comes from, not the order a row sums its
    products in: the output of a plan in parts equals the one-part plan's bit for bit."""
    rng = np.random.default_rng(3)
    keys = voxelize.voxelize_coords(np.floor(rng.normal(size=(3000, 3)) * 4).astype(np.int64)).keys
    kmap = kernel_map.submanifold_map(keys)
    others = [k for k in range(27) if k != CENTER_3]
    x = rng.normal(size=(kmap.num_in, 5)).astype(np.float32)
    w = rng.normal(size=(27, 5, 3)).astype(np.float32)
    one = _run_plan(conv_plan(kmap, others), x, w)
    with mock.patch.object(conv_plans, "PART_PAIRS", 1000):
        plan = conv_plan(kmap, others, parts=8)
    assert (np.diff(plan.spans) > 0).sum() > 1
    assert np.array_equal(_run_plan(plan, x, w), one)
    with pytest.raises(InputError, match="parts"):
        conv_plan(kmap, others, parts=0)


def test_adversarial_clouds():
    # single voxel: no neighbours, identity only
    vox = voxelize.voxelize(np.array([[0.01, 0.02, 0.03]] * 5), 0.1)
    assert vox.num_voxels == 1 and vox.counts.tolist() == [5]
    kmap = kernel_map.submanifold_map(vox.keys)
    assert kmap.in_idx.size == 0 and kmap.has_identity
    # negative and huge coordinates near the range limit
    big = MAX_ABS_COORD - 1
    coords = np.array([[-big, big, -big], [-big + 1, big, -big], [big, -big, big], [-1, -1, -1], [0, 0, 0]])
    vox = voxelize.voxelize_coords(coords)
    np.testing.assert_array_equal(dense_from_map(kernel_map.submanifold_map(vox.keys), [k for k in range(27) if k != 13], 27),
                                  brute_subm(vox.coords))
    np.testing.assert_array_equal(decode_keys(encode_keys(coords)), coords)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(InputError, match="empty"):
        voxelize.voxelize(np.zeros((0, 3)), 0.1)
    with pytest.raises(InputError, match="NaN/Inf"):
        voxelize.voxelize(np.array([[0.0, np.nan, 0.0]]), 0.1)
    with pytest.raises(InputError, match="exceed"):
        voxelize.voxelize(np.array([[1e9, 0.0, 0.0]]), 0.05)
    with pytest.raises(InputError, match="range"):
        encode_keys(np.array([[MAX_ABS_COORD + 10, 0, 0]]))
    with pytest.raises(InputError, match="non-empty"):
        neighbours.NearestIndex(np.zeros((0, 3)))


def test_voxelization_is_deterministic_and_order_independent():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(2000, 3))
    a = voxelize.voxelize(pts, 0.5)
    perm = rng.permutation(len(pts))
    b = voxelize.voxelize(pts[perm], 0.5)
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.point_to_voxel[perm], b.point_to_voxel)
    # CSR groups exactly the points of each voxel, stably
    for v in range(0, a.num_voxels, 37):
        members = a.order[a.offsets[v] : a.offsets[v + 1]]
        np.testing.assert_array_equal(members, np.flatnonzero(a.point_to_voxel == v))


@settings(max_examples=40, deadline=None)
@given(coord_lists, coord_lists)
def test_nearest_index_matches_brute_force(q_points, t_points):
    q = _unique_sorted(q_points).coords.astype(np.float64)
    t = _unique_sorted(t_points).coords.astype(np.float64)
    idx, dist = neighbours.NearestIndex(t).query(q)
    d_brute = np.sqrt(((q[:, None, :] - t[None, :, :]) ** 2).sum(-1)).min(axis=1)
    d_got = np.sqrt(((q - t[idx]) ** 2).sum(-1))
    np.testing.assert_allclose(d_got, d_brute)  # ties may pick any of the equidistant voxels
    np.testing.assert_allclose(dist, d_brute)


def test_query_queue_answers_as_one_query():
    """Chunks answered by several threads, some enqueued while the helpers already run, give
    the rows of one query; a closed, empty queue lets every helper return."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(5)
    index = neighbours.NearestIndex(rng.normal(size=(300, 3)))
    first, second = rng.normal(size=(1000, 3)), rng.normal(size=(77, 3))
    queue = neighbours.QueryQueue(index, chunk=13)
    rows_a = queue.add(first)
    with ThreadPoolExecutor(3) as pool:
        helpers = [pool.submit(queue.drain) for _ in range(3)]
        rows_b = queue.add(second)
        queue.close()
        queue.drain()
        for h in helpers:
            h.result(timeout=30)
    np.testing.assert_array_equal(rows_a, index.query(first)[0])
    np.testing.assert_array_equal(rows_b, index.query(second)[0])


def test_denoiser_inputs_bad_points_raise_while_queries_run():
    """Non-finite points are refused by the voxelization while the helper threads answer the
    point queries: the error comes out and no helper is left waiting."""
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs

    rng = np.random.default_rng(6)
    cond = condition_inputs(rng.uniform(-3, 3, (200, 3)), PyramidLayout(0.2, 3), workers=3)
    pts = rng.uniform(-3, 3, (500, 3))
    pts[7, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        denoiser_inputs(pts, cond, PyramidLayout(0.2, 3))


@pytest.mark.parametrize("seed, chunk", [(0, None), (1, None), (2, 50)])
def test_condition_alignment_is_the_exact_nearest_voxel(seed, chunk, monkeypatch):
    """``denoiser_inputs``' closest condition voxel of every point and of every fused voxel
    equals a brute-force argmin in doubled voxel units with the tie-break offset (the nearest
    is unique), and the point offsets follow from it: at every step of a sequence of moving
    clouds, where the condition's memo answers the voxels active at the step before (some
    stay, some move, a third of the cloud jumps) and the KD-tree the rest (in one chunk, or in
    chunks of 50 shared by the threads)."""
    from diffssc_runtime.sparse.denoiser_inputs import TIE_BREAK, condition_inputs, denoiser_inputs, fusion_strides

    if chunk is not None:
        monkeypatch.setattr(neighbours, "QUERY_CHUNK", chunk)
    rng = np.random.default_rng(seed)
    vs, levels = 0.2, 3
    cond_pts = rng.uniform(-3, 3, (400, 3))
    cond = condition_inputs(cond_pts, PyramidLayout(vs, levels), workers=2)
    centres = (2 * cond.pyramid.coords[0] + 1).astype(np.float64)  # [M_c, 3] doubled units

    def brute(q: np.ndarray) -> np.ndarray:
        return (((q[:, None, :] + TIE_BREAK) - centres[None]) ** 2).sum(-1).argmin(axis=1)

    pts = rng.uniform(-4, 4, (900, 3))
    for step in range(4):
        maps = denoiser_inputs(pts, cond, PyramidLayout(vs, levels))
        nearest = brute(2 * pts / vs)
        expected = ((pts / vs - (cond.pyramid.coords[0][nearest] + 0.5)) * vs).astype(np.float32)
        np.testing.assert_array_equal(maps["cond_offset"], expected)
        pyr = build_pyramid(pts, vs, levels)
        for i, s in enumerate(fusion_strides(levels)):
            want = brute(((2 * pyr.coords[i] + 1) * s).astype(np.float64))
            np.testing.assert_array_equal(maps[f"cond_idx_s{s}"], want, err_msg=f"step {step}, stride {s}")
        assert set(cond.memo) == set(fusion_strides(levels))
        pts = pts + rng.normal(0, 0.05, pts.shape)  # most voxels stay active
        pts[: 300] = rng.uniform(-4, 4, (300, 3))  # new voxels


def test_condition_memo_changes_no_input():
    """A condition index that has seen other clouds (copies, batches, another cloud) gives every
    denoiser input exactly as a fresh one."""
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs

    rng = np.random.default_rng(3)
    vs, levels = 0.2, 4
    batch_c = np.repeat([0, 1], 300)
    cond_pts = rng.uniform(-3, 3, (600, 3))
    used = condition_inputs(cond_pts, PyramidLayout(vs, levels), batch=batch_c)
    for _ in range(3):
        pts = rng.uniform(-4, 4, (800, 3))
        batch = np.repeat([0, 1], 400)
        for kwargs in ({"batch": batch}, {"batch": batch, "copies": 2}, {"batch": batch, "drop": np.array([False, True])}):
            got = denoiser_inputs(pts, used, PyramidLayout(vs, levels), **kwargs)
            want = denoiser_inputs(pts, condition_inputs(cond_pts, PyramidLayout(vs, levels), batch=batch_c), PyramidLayout(vs, levels), **kwargs)
            assert got.keys() == want.keys()
            for k in want:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_grid_cells_floor_and_bounds():
    pts = np.array([[0.0, 0.0, 0.0], [0.19, -0.01, 0.5], [1.1, 0.0, 0.0], [-0.1, 0.3, 0.3]])
    ijk, inside = voxelize.grid_cells(pts, np.array([-0.2, -0.2, 0.0]), 0.2, (6, 3, 3))
    np.testing.assert_array_equal(ijk, [[1, 1, 0], [1, 0, 2], [6, 1, 0], [0, 2, 1]])
    np.testing.assert_array_equal(inside, [True, True, False, True])  # x index 6 is past the end


def test_pyramid_copies_tile_one_build():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 3
    one = build_pyramid(pts, 0.5, 3)
    two = build_pyramid(pts, 0.5, 3, copies=2)
    assert list(two.tensors) == pyramid_names(3)
    m = one.num_voxels[0]
    n = len(pts)
    np.testing.assert_array_equal(two.tensors["p2v_index"], np.concatenate([one.tensors["p2v_index"], one.tensors["p2v_index"] + m]))
    np.testing.assert_array_equal(two.tensors["p2v_order"][:n], one.tensors["p2v_order"])
    batched = build_pyramid(np.concatenate([pts, pts]), 0.5, 3, batch=np.repeat([0, 1], n))
    for name in ("p2v_index",) + tuple(k for k in two.tensors if k.endswith("_unperm")):
        assert two.tensors[name].shape == batched.tensors[name].shape


def test_offsets_tables() -> None:
    """The offset tables against their documented layout, and the pairs of a submanifold map
    against a brute-force search that does not use the tables."""
    deltas = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    assert {tuple(o) for o in OFFSETS_3.tolist()} == set(deltas) and len(OFFSETS_3) == 27
    for dx, dy, dz in deltas:  # documented index k = 9 (dx+1) + 3 (dy+1) + (dz+1)
        assert tuple(OFFSETS_3[9 * (dx + 1) + 3 * (dy + 1) + (dz + 1)]) == (dx, dy, dz)
    assert CENTER_3 == 13 and not OFFSETS_3[CENTER_3].any()
    np.testing.assert_array_equal(OFFSETS_3[::-1], -OFFSETS_3)  # offset 26 - k is -offset k
    for ox, oy, oz in itertools.product((0, 1), repeat=3):  # documented k = 4 ox + 2 oy + oz
        assert tuple(OFFSETS_2[4 * ox + 2 * oy + oz]) == (ox, oy, oz)
    assert len(OFFSETS_2) == 8 and OFFSETS_2.dtype == OFFSETS_3.dtype == np.int64
    rng = np.random.default_rng(7)
    for _ in range(3):
        vox = voxelize.voxelize_coords(rng.integers(-3, 4, size=(60, 3)))
        kmap = kernel_map.submanifold_map(vox.keys)
        pairs: dict[tuple[int, ...], set[tuple[int, int]]] = {}  # offset -> {(out, in)}
        others = [k for k in range(27) if k != CENTER_3]
        for group, k in enumerate(others):
            a, b = kmap.splits[group], kmap.splits[group + 1]
            pairs[deltas[k]] = set(zip(kmap.out_idx[a:b].tolist(), kmap.in_idx[a:b].tolist()))
        c = vox.coords.tolist()
        for d in deltas:  # brute force: input voxel = output voxel + d
            if d == (0, 0, 0):
                continue
            want = {(o, i) for o in range(len(c)) for i in range(len(c))
                    if all(c[i][a] == c[o][a] + d[a] for a in range(3))}
            assert pairs[d] == want, d
            assert pairs[d] == {(i, o) for o, i in pairs[tuple(-v for v in d)]}  # the opposite pair
