"""The torch-free runtime: completion, deploy-time sampler choice, outputs, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import RecordingSession, small_scan

from diffssc.cli import main
from diffssc_runtime import pipeline
from diffssc_runtime.errors import InputError, ModelError
from diffssc_runtime.io import kitti
from diffssc_runtime.options import CompletionOptions
from diffssc_runtime.pipeline import Pipeline
from diffssc_runtime.sampling.schedules import NoiseSchedule, ScheduleConfig


@pytest.fixture(scope="module")
def pipe(tiny_model) -> Pipeline:
    return Pipeline.from_dir(tiny_model["model"], threads=2)


@pytest.mark.slow
def test_complete_with_torch_blocked(tiny_model, tmp_path):
    scan_path = tmp_path / "sequences" / "08" / "velodyne" / "000000.bin"
    kitti.write_scan(scan_path, small_scan())
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None
        from diffssc.cli import main
        rc = main(["complete", {str(scan_path)!r}, "--model", {str(tiny_model['model'])!r}, "--steps", "3",
                   "--out", {str(tmp_path / 'out')!r}])
        assert "torch" not in {{m.split(".")[0] for m, v in sys.modules.items() if v is not None}}
        sys.exit(rc)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    pred = tmp_path / "out" / "sequences" / "08" / "predictions"
    for name in ("000000.npz", "000000.ply", "000000.label", "000000.png"):
        assert (pred / name).is_file(), name
    assert (tmp_path / "out" / "sequences" / "08" / "predictions_pano" / "000000.label").stat().st_size == 512 * 256 * 32 * 2
    assert (pred / "000000.label").stat().st_size == 256 * 256 * 32 * 2


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "dpmsolver++"])
def test_steps_and_sampler_chosen_at_run_time(pipe, sampler):
    scan = small_scan()
    n_out = pipe.manifest["upsample"]["num_points"] * pipe.manifest["upsample"]["repeats"] * pipe.manifest["refiner"]["k"]
    for steps in (1, 7):
        res = pipe.complete(scan, CompletionOptions(steps=steps, sampler=sampler, seed=3, merge_input=False, carve=False))
        assert res.settings["steps"] == steps and res.settings["sampler"] == sampler
        assert res.points.shape == (n_out, 3) and np.isfinite(res.points).all()
        assert res.probs.shape == (n_out, 20) and np.allclose(res.probs.sum(1), 1, atol=1e-4)


@pytest.mark.slow
def test_full_chain_s_equals_t(pipe: Pipeline, monkeypatch: pytest.MonkeyPatch) -> None:
    """DDPM with S = T feeds the denoiser every timestep T-1..0 once, and every step is the VE
    ancestral step, written here in absolute coordinates (the anchor cancels):
    ``y_s = y_t - (sigma_t^2 - sigma_s^2) / sigma_t W eps + sigma_s sqrt(sigma_t^2 - sigma_s^2)
    / sigma_t W z_i`` (sigma_s = 0 after t = 0), with the documented noise ``z_i =
    default_rng([seed, i + 1])`` and start ``y_T = anchor + sigma_{T-1} W default_rng(seed)``.
    The tiny model's 1000-step table truncated to its first 40 steps keeps the loop short (a
    truncated table is a schedule with K steps to every sampler)."""
    truncated = {**pipe.manifest["diffusion"]["schedule"], "truncation": 40}
    monkeypatch.setattr(pipe, "schedule", NoiseSchedule(ScheduleConfig.from_dict(truncated)))
    T, seed, scan = pipe.schedule.num_timesteps, 5, small_scan()
    assert T == 40
    rec = RecordingSession(pipe.sessions["denoiser"], inputs=("t", "y_t"))
    monkeypatch.setitem(pipe.sessions, "denoiser", rec)
    opts = CompletionOptions(steps=T, sampler="ddpm", seed=seed, stages="no-refine", merge_input=False, carve=False)
    res = pipe.complete(scan, opts)
    assert [int(feed["t"][0]) for feed, _ in rec.calls] == list(range(T - 1, -1, -1))
    y = np.stack([feed["y_t"] for feed, _ in rec.calls]).astype(np.float64)  # [T, N, 3 + C]
    eps = np.stack([out["eps"] for _, out in rec.calls]).astype(np.float64)  # [T, N, 3 + C]
    d = pipe.manifest["diffusion"]
    w = np.array([d["sigma_p"]] * 3 + [d["sigma_s"]] * pipe.num_classes)  # diag of W
    sig = np.append(np.sqrt(1 - np.cumprod(1 - pipe.schedule.betas))[::-1], 0.0)  # [T + 1], step i -> t = T-1-i
    prepared, _ = pipe.prepare_scan(scan, seed)
    anchor, _ = pipe.diffusion_inputs(prepared, pipe.segment(prepared), seed)
    np.testing.assert_allclose(y[0], anchor + sig[0] * w * np.random.default_rng(seed).standard_normal(anchor.shape),
                               rtol=1e-5, atol=1e-5)
    for i in range(T):
        st, ss = sig[i], sig[i + 1]
        nxt = y[i] - (st**2 - ss**2) / st * w * eps[i]
        if ss > 0:
            nxt += ss * np.sqrt(st**2 - ss**2) / st * w * np.random.default_rng([seed, i + 1]).standard_normal(y[i].shape)
        got = y[i + 1] if i + 1 < T else res.diffusion_points
        np.testing.assert_allclose(got, nxt[:, : got.shape[1]], rtol=1e-5, atol=1e-4, err_msg=f"step {i}")
    assert np.isfinite(res.points).all() and res.settings["steps"] == T
    short = pipe.complete(scan, CompletionOptions(steps=10, sampler="ddpm", seed=seed, stages="no-refine"))
    assert np.abs(short.diffusion_points - res.diffusion_points).max() > 1e-3


@pytest.mark.slow
def test_guidance_batch_and_determinism(pipe):
    scan = small_scan()
    a = pipe.complete(scan, CompletionOptions(steps=4, sampler="ddim", seed=1, guidance=3.0))
    b = pipe.complete(scan, CompletionOptions(steps=4, sampler="ddim", seed=1, guidance=3.0))
    c = pipe.complete(scan, CompletionOptions(steps=4, sampler="ddim", seed=1, guidance=1.0))
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)


def _broken_copy(tiny_model, tmp_path: Path, edit) -> Path:  # noqa: ANN001
    model = tmp_path / "model"
    shutil.copytree(tiny_model["model"], model)
    edit(model)
    return model


def _tamper(path: Path) -> None:
    """Overwrite 4 KB in the middle of a file (the graph still loads: only weights change)."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 4096] = bytes(4096)
    path.write_bytes(bytes(data))


def _set_manifest(model: Path, fn) -> None:  # noqa: ANN001
    m = json.loads((model / "manifest.json").read_text())
    fn(m)
    (model / "manifest.json").write_text(json.dumps(m))


@pytest.mark.slow
@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda m: (m / "denoiser.onnx").unlink(), "ONNX file missing"),
        (lambda m: (m / "refiner.onnx").write_bytes((m / "refiner.onnx").read_bytes()[:1000]), "does not match the sha256"),
        (lambda m: _set_manifest(m, lambda d: d.update(format_version=99)), "format version 99"),
        (lambda m: _set_manifest(m, lambda d: d["graphs"]["refiner"].update(num_classes=19)), "differs from the manifest embedded"),
        (lambda m: _set_manifest(m, lambda d: d.update(num_classes=19)), "differs from the manifest embedded"),
        (lambda m: (m / "manifest.json").unlink(), "manifest.json is missing"),
        (lambda m: (m / "manifest.json").write_text("[]"), "a manifest is a JSON object"),
        (lambda m: _set_manifest(m, lambda d: d.update(graphs=None)), r"graphs \(expected a JSON dict, got NoneType\)"),
        (lambda m: _set_manifest(m, lambda d: d.pop("configs")), r"configs \(expected a JSON dict"),
        (lambda m: _set_manifest(m, lambda d: d.pop("files")), r"files \(expected a JSON dict"),
        (lambda m: _tamper(m / "denoiser.onnx"), "does not match the sha256"),
    ],
)
def test_bad_model_folders(tiny_model, tmp_path, capsys, edit, match):
    model = _broken_copy(tiny_model, tmp_path, edit)
    with pytest.raises(ModelError, match=match):
        Pipeline.from_dir(model)
    scan = tmp_path / "s.bin"
    kitti.write_scan(scan, small_scan())
    assert main(["complete", str(scan), "--model", str(model), "--out", str(tmp_path / "out")]) == 2
    assert match.split()[0] in capsys.readouterr().err
    assert not (tmp_path / "out" / "sequences").exists()  # no partial output
    if any(m in match for m in ("a manifest is", "expected a JSON", "format version")):
        assert main(["info", str(model)]) == 2  # `diffssc info` refuses it too, without a traceback
        assert match.split()[0] in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize(
    "kwargs,match",
    [({"steps": 0}, "steps"), ({"steps": 1001}, "steps"), ({"sampler": "euler"}, "unknown --sampler")],
)
def test_bad_sampler_settings(pipe, kwargs, match):
    with pytest.raises(InputError, match=match):
        pipe.complete(small_scan(), CompletionOptions(**kwargs))


@pytest.mark.slow
def test_bad_scans(pipe, tmp_path, monkeypatch, capsys):
    with pytest.raises(InputError, match="empty scan"):
        pipe.complete(np.zeros((0, 4), np.float32))
    bad = small_scan()
    bad[5, 1] = np.nan
    with pytest.raises(InputError, match="NaN/Inf"):
        pipe.complete(bad)
    # a 3-million-point scan: subsampled to the configured limit with a warning
    monkeypatch.setattr(pipeline, "MAX_INPUT_POINTS", 20_000)
    rng = np.random.default_rng(0)
    huge = np.concatenate([rng.uniform(-30, 30, (3_000_000, 2)), rng.uniform(-2, 2, (3_000_000, 2))], 1).astype(np.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = pipe.complete(huge, CompletionOptions(steps=1))
    assert any("subsampling to 20000" in str(w.message) for w in caught)
    assert res.input_points.shape[0] == 20_000
    # unwritable output folder: clear error, exit code 2
    blocker = tmp_path / "file"
    blocker.write_text("x")
    scan = tmp_path / "s.bin"
    kitti.write_scan(scan, small_scan())
    model = str(pipe.sessions["denoiser"].path.parent)
    assert main(["complete", str(scan), "--model", model, "--out", str(blocker / "out")]) == 2
    assert "not writable" in capsys.readouterr().err
    assert main(["complete", str(scan), "--model", model, "--steps", "0", "--out", str(tmp_path / "o")]) == 2


@pytest.mark.slow
def test_ablation_stages(pipe):
    scan = small_scan()
    up = pipe.manifest["upsample"]
    n_anchor, k = up["num_points"] * up["repeats"], pipe.manifest["refiner"]["k"]
    gen = {"merge_input": False, "carve": False}
    only = pipe.complete(scan, CompletionOptions(stages="input"))
    assert only.points.shape[0] == only.input_points.shape[0] and only.diffusion_points is None
    b = pipe.complete(scan, CompletionOptions(stages="no-diffusion", **gen))
    assert b.points.shape == (n_anchor * k, 3) and b.diffusion_points is None
    c = pipe.complete(scan, CompletionOptions(steps=2, stages="no-refine", **gen))
    assert c.points.shape == (n_anchor, 3) and np.array_equal(c.points, c.diffusion_points)
    more = pipe.complete(scan, CompletionOptions(steps=2, stages="no-refine", num_points=300, repeats=3, **gen))
    assert more.points.shape == (900, 3)
    with pytest.raises(InputError, match="unknown --stages"):
        pipe.complete(scan, CompletionOptions(stages="half"))


@pytest.mark.slow
def test_completed_scene_is_observation_plus_carved_generated_points(pipe):
    """Default output: the observed scan first (segmenter labels), then the generated points
    that survive visibility carving; none of those lies in the scan's observed free space."""
    from diffssc_runtime.visibility import free_space_mask

    scan = small_scan()
    res = pipe.complete(scan, CompletionOptions(steps=2))
    n_in = res.input_points.shape[0]
    np.testing.assert_array_equal(res.points[:n_in], res.input_points)
    np.testing.assert_array_equal(res.labels[:n_in], res.input_labels)
    assert res.settings["merge_input"] is True and res.settings["carve"] is True
    assert not free_space_mask(res.input_points, res.points[n_in:]).any()
    raw = pipe.complete(scan, CompletionOptions(steps=2, merge_input=False, carve=False))
    assert res.points.shape[0] - n_in == raw.points.shape[0] - res.settings["carved_points"]
    keep = ~free_space_mask(res.input_points, raw.points)
    np.testing.assert_array_equal(res.points[n_in:], raw.points[keep])


@pytest.mark.slow
def test_semantic_scan_maps_segmenter_classes_into_the_trained_logit_domain(pipe):
    """Condition and anchor carry the logit map of the segmenter's class (as in training),
    never the raw segmenter logits, whose scale the diffusion net never saw."""
    from diffssc_runtime.logits import labels_to_logits

    scan, _ = pipe.prepare_scan(small_scan(), 0)
    logits = pipe.segment(scan)
    sem = pipe.semantic_scan(scan, logits)
    lm = pipe.logit_map
    expect = labels_to_logits(logits.argmax(axis=1), pipe.num_classes, lm["smoothing"], lm["center"])
    np.testing.assert_array_equal(sem[:, :3], scan[:, :3])
    np.testing.assert_allclose(sem[:, 3:], expect, rtol=0, atol=1e-6)
    assert np.unique(sem[:, 3:]).size == 2  # l_on / l_off only
    assert (sem[:, 3:].argmax(axis=1) == logits.argmax(axis=1)).all()


@pytest.mark.slow
def test_nearest_observed_semantics(pipe):
    """``semantics="nearest-observed"``: every generated point takes the segmenter class of the
    closest observed point; geometry is unchanged."""
    from scipy.spatial import cKDTree

    scan = small_scan()
    a = pipe.complete(scan, CompletionOptions(steps=2, merge_input=False))
    b = pipe.complete(scan, CompletionOptions(steps=2, merge_input=False, semantics="nearest-observed"))
    np.testing.assert_array_equal(a.points, b.points)
    nearest = cKDTree(b.input_points).query(b.points)[1]
    np.testing.assert_array_equal(b.labels, b.input_labels[nearest])
    assert b.settings["semantics"] == "nearest-observed"
    with pytest.raises(InputError, match="unknown --semantics"):
        pipe.complete(scan, CompletionOptions(semantics="knn"))


@pytest.mark.slow
def test_bench_pipeline_runs_the_named_sampler_and_guidance(tiny_model, capsys):
    """`bench pipeline` completes the benchmark scan in a fresh process with the settings it is
    given (guidance 2: the denoiser on two copies) and reports them; bad settings are refused first."""
    from diffssc_commands.bench_pipeline import bench_pipeline

    res = bench_pipeline(str(tiny_model["model"]), steps=2, sampler="ddim", guidance=2.0)
    assert (res["sampler"], res["guidance"], res["steps"]) == ("ddim", 2.0, 2)
    assert res["peak_rss_mb"] > 0 and res["timings"]["ort_s"] > 0 and res["points"] > 0
    assert main(["bench", "pipeline", "--model", str(tiny_model["model"]), "--guidance", "-1"]) == 2
    assert "--guidance must be a finite number" in capsys.readouterr().err


def test_round_robin_timer_runs_the_functions_in_rounds():
    """`bench step` times ORT, numpy and torch in rounds (one call of each, in order), and its
    ratios are medians of the rounds' ratios."""
    from diffssc_runtime.benchmarks import median_ms, paired_ratio, round_robin_ms

    calls: list[str] = []
    ms = round_robin_ms({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3, warmup=1)
    assert calls == ["a", "b"] * 4
    assert sorted(ms) == ["a", "b"] and all(v.shape == (3,) and (v >= 0).all() for v in ms.values())
    assert paired_ratio(np.array([2.0, 9.0, 3.0]), np.array([1.0, 3.0, 2.0])) == 2.0  # ratios 2, 3, 1.5
    assert median_ms(lambda: None, repeats=2) >= 0
