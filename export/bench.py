"""`diffssc bench {sparse,step}`: torch-side benchmarks whose ratios are measured in one run
(``bench pipeline`` and ``bench batch`` are torch-free: ``diffssc_commands``).

``sparse``: one 3x3x3 submanifold conv on the real scan (synthetic fallback) voxelized at
0.1 m and 0.05 m, C in {32, 64}: onnxruntime (2 threads), torch eager (2 threads), spconv
2.3.8 CPU (when installed: cached index pairs, and its index build), a dense GEMM doing the
same useful FLOPs in onnxruntime (the bound), and our numpy kernel-map + conv-plan build from
the voxel keys (``kmap_ms``, the counterpart of spconv's index build, which also starts from
voxel coordinates) with the point voxelization timed apart (``voxelize_ms``). Medians.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np

from diffssc_runtime.benchmarks import BENCH_THREADS as THREADS
from diffssc_runtime.benchmarks import median_ms, paired_ratio, reference_scan, round_robin_ms
from diffssc_runtime.model.shipped import shipped_model


def _session(path: Path | bytes):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = THREADS
    opts.inter_op_num_threads = 1
    src = str(path) if isinstance(path, Path) else path
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


def _gemm_session(cin: int, cout: int | None = None, integer: bool = False):
    """A session of one dense ``[rows, cin] x [cin, cout]`` product (the GEMM bound): a float32
    MatMul, or with ``integer`` the uint8 x int8 MatMulInteger of the int8 variant's convs
    (7-bit weights, ``precision.WEIGHT_QMAX``; int32 out)."""
    from onnx import TensorProto, helper, numpy_helper

    from .precision import WEIGHT_QMAX

    cout = cin if cout is None else cout
    rng = np.random.default_rng(0)
    if integer:
        w = rng.integers(-WEIGHT_QMAX, WEIGHT_QMAX + 1, (cin, cout)).astype(np.int8)
        node = helper.make_node("MatMulInteger", ["a", "w"], ["y"])
        a_type, y_type = TensorProto.UINT8, TensorProto.INT32
    else:
        w = rng.standard_normal((cin, cout)).astype(np.float32)
        node = helper.make_node("MatMul", ["a", "w"], ["y"])
        a_type, y_type = TensorProto.FLOAT, TensorProto.FLOAT
    graph = helper.make_graph(
        [node], "gemm",
        [helper.make_tensor_value_info("a", a_type, ["rows", cin])],
        [helper.make_tensor_value_info("y", y_type, ["rows", cout])],
        [numpy_helper.from_array(w, "w")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    return _session(model.SerializeToString())


def _spconv_times(coords: np.ndarray, feats_np: np.ndarray, repeats: int) -> tuple[float | None, float | None]:
    try:
        import spconv.pytorch as spconv
        import torch
    except Exception:  # noqa: BLE001 - optional benchmark dependency
        return None, None
    c = feats_np.shape[1]
    shifted = coords - coords.min(axis=0)
    idx = torch.from_numpy(np.concatenate([np.zeros((len(shifted), 1), np.int64), shifted], 1)).int()
    feats = torch.from_numpy(feats_np)
    shape = (shifted.max(axis=0) + 1).tolist()
    conv_a = spconv.SubMConv3d(c, c, 3, bias=False, indice_key="bench")
    conv_b = spconv.SubMConv3d(c, c, 3, bias=False, indice_key="bench")
    with torch.no_grad():
        def first() -> object:
            return conv_a(spconv.SparseConvTensor(feats, idx, shape, 1))

        full_ms = median_ms(first, repeats)
        prepared = first()
        cached_ms = median_ms(lambda: conv_b(prepared), repeats)
    return cached_ms, max(full_ms - cached_ms, 0.0)


def _subm_sessions(scan: np.ndarray, spec, folder: Path) -> tuple[dict, dict]:  # noqa: ANN001 - a GraphSpec
    """``({C: torch conv}, {C: its ORT session})`` of the submanifold conv at C in {32, 64}."""
    import torch

    from diffssc.sparse import SparseConv3d
    from diffssc_export.onnx_export import export_onnx
    from diffssc_runtime.sparse.kernel_map import submanifold_map
    from diffssc_runtime.sparse.plan import conv_plan
    from diffssc_runtime.sparse.pyramid import SUBM_GROUP_OFFSETS
    from diffssc_runtime.sparse.voxelize import voxelize

    convs, sessions = {}, {}
    for c in (32, 64):
        torch.manual_seed(0)
        convs[c] = SparseConv3d(c, c, "subm_s1").eval()
        vox = voxelize(scan, 0.2)
        plan = conv_plan(submanifold_map(vox.keys), SUBM_GROUP_OFFSETS).as_arrays()
        example = {"x": np.zeros((vox.num_voxels, c), np.float32), **{f"subm_s1_{k}": v for k, v in plan.items()}}
        path = folder / f"subm_{c}.onnx"
        export_onnx(convs[c], spec, example, path)
        sessions[c] = _session(path)
    return convs, sessions


def bench_sparse(repeats: int = 10) -> list[dict]:
    """One submanifold conv at 0.1 m / 0.05 m and C in {32, 64}; see the module docstring."""
    import torch

    from diffssc_export.specs import GraphSpec, pyramid_axes
    from diffssc_runtime.sparse.kernel_map import submanifold_map
    from diffssc_runtime.sparse.plan import ConvPlan, conv_plan
    from diffssc_runtime.sparse.pyramid import SUBM_GROUP_OFFSETS
    from diffssc_runtime.sparse.voxelize import voxelize

    torch.set_num_threads(THREADS)
    scan, source = reference_scan()
    rows = []
    plan_names = [f"subm_s1_{p}" for p in ConvPlan.PARTS]
    axes = {"x": {0: "num_voxels"}, **{n: pyramid_axes(1)[n] for n in plan_names}}
    spec = GraphSpec("subm_conv", ["x", *plan_names], ["y"], axes)
    with tempfile.TemporaryDirectory() as tmp:
        convs, sessions = _subm_sessions(scan, spec, Path(tmp))
        for res in (0.1, 0.05):
            vox = voxelize(scan, res)

            def build() -> dict[str, np.ndarray]:  # from voxel keys, like spconv's index build
                return conv_plan(submanifold_map(vox.keys), SUBM_GROUP_OFFSETS).as_arrays()

            voxelize_ms = median_ms(lambda: voxelize(scan, res), repeats)
            kmap_ms = median_ms(build, repeats)
            plan = build()
            useful_rows = int(plan["pairs"].shape[0])  # pairs incl. the centre = useful GEMM rows
            for c in (32, 64):
                x = np.random.default_rng(1).standard_normal((vox.num_voxels, c)).astype(np.float32)
                feed = {"x": x, **{f"subm_s1_{k}": v for k, v in plan.items()}}
                ort_ms = median_ms(lambda: sessions[c].run(None, feed), repeats)
                tfeed = {k: torch.from_numpy(v) for k, v in feed.items()}
                with torch.no_grad():
                    torch_ms = median_ms(lambda: convs[c](tfeed["x"], tfeed), repeats)
                gemm = _gemm_session(c)
                a = np.random.default_rng(2).standard_normal((useful_rows, c)).astype(np.float32)
                gemm_ms = median_ms(lambda: gemm.run(None, {"a": a}), repeats)
                spconv_ms, spconv_kmap_ms = _spconv_times(vox.coords, x, repeats)
                rows.append({
                    "voxels": vox.num_voxels, "channels": c, "resolution": res,
                    "pairs_per_voxel": round(useful_rows / vox.num_voxels, 2),
                    "ort_ms": round(ort_ms, 2), "torch_ms": round(torch_ms, 2),
                    "spconv_ms": None if spconv_ms is None else round(spconv_ms, 2),
                    "spconv_kmap_ms": None if spconv_kmap_ms is None else round(spconv_kmap_ms, 2),
                    "gemm_bound_ms": round(gemm_ms, 2), "kmap_ms": round(kmap_ms, 2),
                    "voxelize_ms": round(voxelize_ms, 2),
                    "source": source, "threads": THREADS,
                })
    return rows


def _useful_gemm_ms(net, maps: dict[str, np.ndarray], repeats: int, integer: bool = False) -> float:  # noqa: ANN001
    """The GEMM bound of a net's convs: each conv's useful product ``[pairs, C_in] x [C_in, C_out]``
    (pairs incl. the centre = the rows a perfect sparse conv multiplies) as one dense MatMul in
    onnxruntime, timed and summed over the convs; ``integer``: as uint8 x int8 MatMulInteger
    (the products of a perfect int8 conv, quantization not counted)."""
    from diffssc.sparse import SparseConv3d

    sessions: dict[tuple[int, int], object] = {}
    timed: dict[tuple[int, int, int], float] = {}  # [rows, C_in, C_out] -> ms (repeated convs timed once)
    rng = np.random.default_rng(2)
    total = 0.0
    for conv in (m for m in net.modules() if isinstance(m, SparseConv3d)):
        shape = (int(maps[f"{conv.key}_pairs"].shape[0]), conv.cin, conv.cout)
        if shape not in timed:
            gemm = sessions.setdefault(shape[1:], _gemm_session(*shape[1:], integer=integer))
            a = (rng.integers(0, 256, shape[:2]).astype(np.uint8) if integer
                 else rng.standard_normal(shape[:2]).astype(np.float32))  # [pairs, C_in]
            timed[shape] = median_ms(lambda: gemm.run(None, {"a": a}), repeats)
        total += timed[shape]
    return total


def op_profile(onnx_path: Path, feed: dict[str, np.ndarray], runs: int = 3) -> dict:
    """onnxruntime's profiler on ``runs`` runs of one graph: node time by op type (share of the
    node total), node executions per run and the share of nodes under 20 us."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = THREADS, 1
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = str(Path(tmp) / "step")
        sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        names = [i.name for i in sess.get_inputs()]
        for _ in range(runs):
            sess.run(None, {n: feed[n] for n in names})
        events = json.loads(Path(sess.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    by_op: dict[str, float] = {}
    for e in nodes:
        by_op[e["args"]["op_name"]] = by_op.get(e["args"]["op_name"], 0.0) + e["dur"]
    total = sum(by_op.values()) or 1.0
    top = sorted(by_op.items(), key=lambda kv: -kv[1])[:8]
    return {"node_ms_per_run": round(total / runs / 1e3, 1), "node_executions_per_run": len(nodes) // runs,
            "share_by_op": {k: round(v / total, 3) for k, v in top},
            "share_of_nodes_under_20us": round(sum(e["dur"] for e in nodes if e["dur"] < 20) / total, 3)}


def _step_times(pipe, feeds: dict, repeats: int, integer: bool) -> tuple[dict, float, float | None]:  # noqa: ANN001
    """Rounds of the denoiser step in ORT, its numpy inputs and torch (``{name: [ms]}``), and the
    float32 (and with ``integer`` the uint8 x int8) GEMM bound of its useful products."""
    import torch

    from diffssc.config import Config
    from diffssc.models.denoiser import maps_to_torch
    from diffssc.tasks import build_model
    from diffssc_runtime.sparse.denoiser_inputs import condition_inputs, denoiser_inputs

    feed, t = feeds["denoiser"], int(feeds["denoiser"]["t"][0])
    cond = condition_inputs(feeds["condition"]["cond_x"], pipe.layouts["condition"], workers=THREADS)

    def numpy_step() -> None:  # a step with nothing kept from a step before (a completion's first)
        cond.memo.clear()
        denoiser_inputs(feed["y_t"][:, :3], cond, pipe.layouts["denoiser"])

    torch.manual_seed(0)
    net = build_model("diffusion", Config.from_dict(pipe.manifest["configs"]["diffusion"])).denoiser.eval()
    tmaps = maps_to_torch({k: v for k, v in feed.items() if k not in ("y_t", "t", "cond_rows")})
    args = (torch.from_numpy(feed["y_t"]), torch.tensor([t]), torch.from_numpy(feed["cond_rows"]), tmaps)
    with torch.no_grad():
        ms = round_robin_ms({"ort": lambda: pipe.sessions["denoiser"].run(feed), "numpy": numpy_step,
                             "torch": lambda: net(*args)}, repeats)  # numpy after ORT, as in a completion
        gemm_ms = _useful_gemm_ms(net, feed, repeats)
        int8_ms = _useful_gemm_ms(net, feed, repeats, integer=True) if integer else None
    return ms, gemm_ms, int8_ms


def bench_step(model_dir: str | None, repeats: int = 10, config: str | None = None,
               points: int | None = None, provider: str = "cpu", profile: bool = False,
               precision: str = "fp32", cpu_arena: str = "shared") -> dict:
    """One denoiser step on the benchmark scan: ORT vs torch eager (the same plan) vs the numpy
    map build, timed in rounds that run the three one after another (the numpy build after the
    ORT step, as in a completion; the ratios are medians over the rounds), next to the
    dense-GEMM bound of the step's useful conv FLOPs (float32; for ``precision`` int8 also the
    uint8 x int8 bound, ``int8_gemm_bound_ms``). ``config``: a model of that config with seeded
    random weights (``bench_models``); ``points``: the denoiser's point count (the anchor of
    ``points x 1``; default the model's); ``precision``: the ORT graphs (a variant of a
    ``config`` model is written on first use); torch runs float32; ``cpu_arena``:
    ``SessionOptions.cpu_arena``."""
    import onnx
    import torch

    from diffssc_runtime.model.folder import DIFFSSC_KINDS, EXAMPLE, model_folder
    from diffssc_runtime.pipeline import Pipeline

    from .bench_models import random_model

    torch.set_num_threads(THREADS)
    model = random_model(config, precision=precision) if config else shipped_model(model_dir)
    model_folder(model, DIFFSSC_KINDS, "--model", "`diffssc bench step` times a step of the diffssc denoiser: name a "
                 f"diffssc model folder, e.g. {EXAMPLE}; time an imported model with `diffssc bench pipeline --model {model}`")
    pipe = Pipeline.from_dir(model, THREADS, provider, precision=precision, cpu_arena=cpu_arena)
    scan, source = reference_scan()
    feeds = pipe.graph_feeds(scan, num_points=points, repeats=1 if points else None)
    feed = feeds["denoiser"]
    denoiser_file = pipe.sessions["denoiser"].path.name
    ms, gemm_ms, int8_ms = _step_times(pipe, feeds, repeats, precision == "int8")
    numpy_ms, ort_ms, torch_ms = (float(np.median(ms[k])) for k in ("numpy", "ort", "torch"))
    result = {  # the ratios: medians over rounds that run ORT, numpy and torch one after another
        "ort_step_ms": round(ort_ms, 2), "torch_step_ms": round(torch_ms, 2), "gemm_bound_ms": round(gemm_ms, 2),
        "ort_over_gemm_bound": round(ort_ms / gemm_ms, 2), "numpy_step_ms": round(numpy_ms, 2),
        "numpy_share": round(paired_ratio(ms["numpy"], ms["numpy"] + ms["ort"]), 3),
        "ort_speedup_vs_torch": round(paired_ratio(ms["torch"], ms["ort"]), 2),
        "points": int(feed["y_t"].shape[0]), "voxels_s1": int(feed["subm_s1_unperm"].shape[0]),
        "nodes": len(onnx.load(str(Path(model) / denoiser_file)).graph.node),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "threads": THREADS, "provider": provider, "precision": precision, "source": source, "model": str(model),
        "config": config or "shipped",
    }
    if int8_ms is not None:  # the int8 graphs against the products of a perfect int8 conv
        result["int8_gemm_bound_ms"] = round(int8_ms, 2)
        result["ort_over_int8_gemm_bound"] = round(ort_ms / int8_ms, 2)
    if profile:
        result["profile"] = op_profile(Path(model) / denoiser_file, feed)
    return result


def _print_table(rows: list[dict]) -> None:
    keys = ["resolution", "voxels", "channels", "ort_ms", "torch_ms", "spconv_ms", "spconv_kmap_ms", "gemm_bound_ms", "kmap_ms"]
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(str(r[k]) for k in keys))
    for r in rows:
        if r["spconv_ms"]:
            print(f"res {r['resolution']} C {r['channels']}: ort/spconv {r['ort_ms'] / r['spconv_ms']:.2f}, "
                  f"ort/gemm {r['ort_ms'] / r['gemm_bound_ms']:.2f}, kmap/spconv_kmap {r['kmap_ms'] / max(r['spconv_kmap_ms'], 1e-9):.2f}")


def bench_main(args: argparse.Namespace) -> int:
    repeats = args.repeats or 10
    if args.what == "sparse":
        result: object = bench_sparse(repeats)
    else:
        result = bench_step(args.model, repeats, args.config, args.points, args.provider, args.profile, args.precision,
                            args.cpu_arena)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    elif isinstance(result, list):
        _print_table(result)
    else:
        for k, v in result.items():  # type: ignore[union-attr]
            print(f"{k}: {v}")
    return 0
