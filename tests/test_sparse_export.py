"""A sparse net (the segmenter of the tiny config: point MLP -> sparse UNet -> point head) exports
to one self-contained ONNX file and onnxruntime (2 threads) equals torch on clouds of different
sizes, deterministically; with its conv plans in parts too (``plan_parts``)."""

from __future__ import annotations

from pathlib import Path
from unittest import mock

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from diffssc.config import Config, load_config
from diffssc.models import Segmenter
from diffssc_export.graphs import segmenter_spec
from diffssc_export.onnx_export import export_onnx
from diffssc_runtime.sparse import plan as conv_plans

CONFIG = load_config("tiny")


def _with_parts(parts: int) -> Config:
    d = CONFIG.to_dict()
    d["segmenter"]["unet"]["plan_parts"] = parts
    return Config.from_dict(d)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Segmenter, Path]:
    torch.manual_seed(0)
    net = Segmenter(CONFIG.segmenter, CONFIG.num_classes).eval()
    spec = segmenter_spec(CONFIG)
    path = tmp_path_factory.mktemp("onnx") / "segmenter.onnx"
    export_onnx(net, spec, spec.dummy(0), path, metadata={"test": "1"})
    return net, path


@pytest.mark.slow
def test_plan_in_parts_equals_one_part(exported, tmp_path):
    """The same weights exported with plans in 4 parts; with few pairs per part, the convs of a
    6000-point cloud fill 1-4 parts, and onnxruntime equals torch and the one-part graph."""
    net, one_path = exported
    config = _with_parts(4)
    spec = segmenter_spec(config)
    path = tmp_path / "segmenter.onnx"
    export_onnx(net, spec, spec.dummy(0), path)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess, one = (ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"]) for p in (path, one_path))
    with mock.patch.object(conv_plans, "PART_PAIRS", 2000):
        feed = spec.dummy(2, 6000)
    assert feed["subm_s1_blocks"].shape[0] == 4 and (np.diff(feed["subm_s1_spans"]) > 0).sum() == 4
    got = sess.run(None, feed)[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(feed["scan"]), {k: torch.from_numpy(v) for k, v in feed.items() if k != "scan"})
    assert np.abs(got - ref.numpy()).max() <= 1e-4
    one_feed = segmenter_spec(CONFIG).dummy(2, 6000)
    assert np.abs(got - one.run(None, one_feed)[0]).max() <= 1e-5


def test_single_file_valid_model_without_scatter(exported):
    _, path = exported
    assert sorted(p.name for p in path.parent.iterdir()) == ["segmenter.onnx"]  # no external data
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
    feed = segmenter_spec(CONFIG).dummy(seed, n)
    first = sess.run(None, feed)[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(feed["scan"]), {k: torch.from_numpy(v) for k, v in feed.items() if k != "scan"})
    assert np.abs(first - ref.numpy()).max() <= 1e-4
    for _ in range(3):
        np.testing.assert_array_equal(sess.run(None, feed)[0], first)
