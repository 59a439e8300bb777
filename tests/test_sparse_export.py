"""The sparse test network exports to one self-contained ONNX file and onnxruntime (2 threads)
equals torch on clouds of different sizes, deterministically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from diffssc.sparse import PointUNet
from diffssc_export.onnx_export import export_onnx
from diffssc_export.specs import point_unet_spec

LEVELS, CIN, VOXEL = 4, 4, 0.25


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[PointUNet, Path]:
    torch.manual_seed(0)
    net = PointUNet(CIN, 5, [8, 8, 16, 16], [16, 8, 8]).eval()
    spec = point_unet_spec(LEVELS, CIN, VOXEL)
    path = tmp_path_factory.mktemp("onnx") / "point_unet.onnx"
    export_onnx(net, spec, spec.dummy(0), path, metadata={"test": "1"})
    return net, path


def test_single_file_valid_model_without_scatter(exported):
    _, path = exported
    assert sorted(p.name for p in path.parent.iterdir()) == ["point_unet.onnx"]  # no external data
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"ScatterND", "ScatterElements", "Scatter"}, ops
    assert {p.key: p.value for p in model.metadata_props}["test"] == "1"
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param == "num_points"


@pytest.mark.parametrize("seed,n", [(1, 1500), (2, 6000)])
def test_ort_equals_torch_two_threads_deterministic(exported, seed, n):
    net, path = exported
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = point_unet_spec(LEVELS, CIN, VOXEL).dummy(seed, n)
    first = sess.run(None, feed)[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(feed["feats"]), {k: torch.from_numpy(v) for k, v in feed.items() if k != "feats"})
    assert np.abs(first - ref.numpy()).max() <= 1e-4
    for _ in range(3):
        np.testing.assert_array_equal(sess.run(None, feed)[0], first)
