"""The registries that make a change one entry: graphs (export) against the runtime's manifest
schema and the config sections, and the output kinds every writer and reader takes; the loaded
model bundle that the pipeline's stages read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diffssc.config import NETS, Config
from diffssc_export.graphs import GRAPH_DEFS
from diffssc_export.specs import pyramid_axes
from diffssc_runtime.errors import DiffsscError
from diffssc_runtime.io import npz
from diffssc_runtime.model.bundle import ModelBundle
from diffssc_runtime.model.manifest import GRAPH_SECTIONS, GRAPHS
from diffssc_runtime.outputs import KINDS, OUTPUTS, OutputKind, output_kinds, output_paths, write_outputs
from diffssc_runtime.pipeline import Completion, Pipeline
from diffssc_runtime.sparse.plan import ConvPlan
from diffssc_runtime.sparse.pyramid import PyramidLayout, pyramid_names


def test_graph_registry_is_the_runtime_schema_and_the_config_sections():
    assert tuple(d.name for d in GRAPH_DEFS) == GRAPHS == tuple(GRAPH_SECTIONS)
    assert {d.net for d in GRAPH_DEFS} == set(NETS)


def test_layout_of_each_graph_comes_from_its_sections_and_round_trips_the_manifest():
    cfg = Config()
    cond = cfg.layout("condition")
    assert (cond.voxel_size, cond.levels, cond.parts) == (
        cfg.denoiser.voxel_size, cfg.condition.unet.levels, cfg.condition.unet.plan_parts)
    assert cfg.layout("denoiser", parts=3).parts == 3
    for graph in GRAPHS:
        layout = cfg.layout(graph)
        assert PyramidLayout.from_manifest(layout.manifest_entry()) == layout


def _completion(n: int = 50) -> Completion:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    labels = rng.integers(0, 20, n)
    probs = np.eye(20, dtype=np.float32)[labels]
    return Completion(pts, labels, probs, pts, labels, None, settings={"sampler": "ddim", "steps": 1})


def test_the_conv_plan_names_its_parts_and_their_axes_once():
    """``ConvPlan`` is the one list of a conv's tensors: its fields, graph input names and symbolic
    axes; the export's axes and the pyramid's input names are read from it."""
    from dataclasses import fields

    assert len(ConvPlan.PARTS) == len(fields(ConvPlan)) and set(ConvPlan.AXES) == set(ConvPlan.PARTS)
    axes = pyramid_axes(2)
    names = pyramid_names(2)
    assert set(axes) == set(names)
    assert axes["subm_s1_gather"] == {0: "subm_s1_chunks", 1: "subm_s1_chunk"} and axes["subm_s1_blocks"] == {}
    plan = ConvPlan(*(np.full((2,) * len(ConvPlan.AXES[p]), i, np.int64) for i, p in enumerate(ConvPlan.PARTS)))
    arrays = plan.as_arrays()
    assert list(arrays) == list(ConvPlan.PARTS)
    assert [int(a.flat[0]) for a in arrays.values()] == list(range(len(ConvPlan.PARTS)))  # field order = PARTS order
    inputs = plan.as_inputs("down_s1s2")
    assert list(inputs) == [ConvPlan.input_name("down_s1s2", p) for p in ConvPlan.PARTS] == names[3 + 6 * 2: 3 + 6 * 3]
    assert [ConvPlan.conv_of(n, p) for n, p in zip(inputs, ConvPlan.PARTS)] == ["down_s1s2"] * len(ConvPlan.PARTS)
    assert ConvPlan.conv_of("subm_s1_chunks", "gather") is None and ConvPlan.conv_of("_gather", "gather") is None
    back = ConvPlan.from_inputs(inputs, "down_s1s2")
    assert all(np.array_equal(getattr(back, f.name), getattr(plan, f.name)) for f in fields(ConvPlan))


def test_output_paths_follow_the_registry(tmp_path):
    paths = output_paths(tmp_path, "08", "000007")
    assert list(paths) == list(KINDS)
    assert paths["pano"] == tmp_path / "sequences/08/predictions_pano/000007.label"
    assert paths["npz"] == tmp_path / "sequences/08/predictions/000007.npz"
    assert output_kinds(png=False) == tuple(k for k in KINDS if k != "png" and OUTPUTS[k].default)


def test_a_new_output_kind_is_one_entry(tmp_path, monkeypatch):
    """Registering a kind is all it takes for the paths and the writer to carry it."""
    def write_xyz(path, result):
        npz.write_npz(path, points=result.points)

    monkeypatch.setitem(OUTPUTS, "xyz", OutputKind("predictions_xyz", ".npz", write_xyz))
    paths = output_paths(tmp_path, "00", "000000", ("npz", "xyz"))
    assert write_outputs(_completion(), paths) == ["npz", "xyz"]
    assert npz.read_npz(paths["xyz"])["points"].shape == (50, 3)


def test_an_optional_output_that_fails_is_a_warning_and_a_required_one_raises(tmp_path, monkeypatch):
    def broken(path, result):
        raise DiffsscError("the extra this output needs is not installed")

    monkeypatch.setitem(OUTPUTS, "opt", OutputKind("predictions", ".opt", broken, optional=True))
    monkeypatch.setitem(OUTPUTS, "req", OutputKind("predictions", ".req", broken))
    with pytest.warns(UserWarning, match="not installed"):
        assert write_outputs(_completion(), output_paths(tmp_path, "00", "000000", ("ply", "opt"))) == ["ply"]
    with pytest.raises(DiffsscError):
        write_outputs(_completion(), output_paths(tmp_path, "00", "000000", ("req",)))


SHIPPED = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"


def test_the_model_bundle_holds_what_the_stages_read_and_the_pipeline_adds_the_stages():
    bundle = ModelBundle.from_dir(SHIPPED)
    m = bundle.manifest
    assert set(bundle.sessions) == set(GRAPHS) == set(bundle.layouts)
    assert bundle.support_gate is not None  # the folder's support_gate.json
    assert ModelBundle.from_dir(SHIPPED, load_gate=False).support_gate is None
    assert bundle.upsample_size() == (m["upsample"]["num_points"], m["upsample"]["repeats"])
    assert bundle.upsample_size(100, 2) == (100, 2)
    assert bundle.guidance_weight() == m["guidance"]["weight"] and bundle.guidance_weight(3.0) == 3.0
    smp = bundle.sampler(None, None)
    assert (smp.config.name, smp.num_steps) == (m["sampler"]["name"], m["sampler"]["steps"])
    assert bundle.sampler("ddpm", 7).num_steps == 7
    assert bundle.w_diag.shape == (3 + bundle.num_classes,) and bundle.schedule.num_timesteps == 50
    assert not hasattr(bundle, "complete") and not hasattr(bundle, "segment")  # loading, not running
    pipe = Pipeline.from_dir(SHIPPED, load_gate=False)
    assert isinstance(pipe, ModelBundle) and callable(pipe.complete)
