"""``--provider``: execution providers by name, refused when this onnxruntime lacks them; ``--cpu-arena``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from helpers import scan_folder

from diffssc_runtime.errors import InputError
from diffssc_runtime.model.sessions import PROVIDERS, SessionOptions, available_providers

MODEL = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"


def test_cpu_is_always_there_and_gpu_lists_fall_back_to_the_cpu() -> None:
    assert "cpu" in available_providers()
    assert SessionOptions(provider="cpu").providers == ["CPUExecutionProvider"]
    for name, eps in PROVIDERS.items():
        assert eps[-1] == "CPUExecutionProvider", name  # nodes a GPU provider lacks still run


def test_a_provider_is_offered_only_when_onnxruntime_has_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert available_providers() == ["cpu", "cuda"]
    assert SessionOptions(provider="cuda").providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(InputError, match=r"--provider tensorrt: this onnxruntime has no TensorrtExecutionProvider "
                                         r"\(available here: cpu, cuda\)"):
        SessionOptions(provider="tensorrt")
    with pytest.raises(InputError, match="is not one of cpu, cuda, tensorrt, openvino"):
        SessionOptions(provider="gpu")


@pytest.mark.skipif("CUDAExecutionProvider" in ort.get_available_providers(), reason="this onnxruntime has CUDA")
def test_complete_refuses_a_missing_provider_before_any_work(tmp_path) -> None:  # noqa: ANN001
    scans = scan_folder(tmp_path / "in", 1)
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "diffssc.cli", "complete", str(scans), "--model",
                          str(MODEL), "--out", str(out), "--provider", "cuda"],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert "--provider cuda: this onnxruntime has no CUDAExecutionProvider (available here: cpu" in run.stderr
    assert not out.exists()


@pytest.mark.slow
def test_cpu_arena_choices_give_the_same_outputs(tiny_model) -> None:  # noqa: ANN001
    """``--cpu-arena`` trades memory for speed and changes no output value."""
    from helpers import small_scan

    from diffssc_runtime.pipeline import Pipeline

    feeds = None
    outs = {}
    for arena in ("shared", "session", "off"):
        pipe = Pipeline.from_dir(tiny_model["model"], threads=2, cpu_arena=arena)
        feeds = feeds or pipe.graph_feeds(small_scan(2))
        outs[arena] = pipe.sessions["denoiser"].run(feeds["denoiser"])
    for arena in ("session", "off"):
        for name, value in outs[arena].items():
            assert (value == outs["shared"][name]).all(), (arena, name)
    with pytest.raises(InputError, match="cpu_arena 'pooled' is not one of shared, session, off"):
        SessionOptions(cpu_arena="pooled")


@pytest.mark.slow
def test_intra_op_threads_stop_spinning_when_a_run_returns(tiny_model) -> None:  # noqa: ANN001
    """Every graph's session stops its intra-op threads' spinning when a run returns, so they
    leave the cores to the numpy build of the next sampler step (``sessions.FORCE_SPINNING_STOP``)."""
    from diffssc_runtime.pipeline import Pipeline

    pipe = Pipeline.from_dir(tiny_model["model"], threads=2)
    for name, graph in pipe.sessions.items():
        opts = graph.session.get_session_options()
        assert opts.get_session_config_entry("session.force_spinning_stop") == "1", name


@pytest.mark.slow
def test_io_binding_is_on_for_gpu_providers_and_gives_the_same_completion(tiny_model, monkeypatch) -> None:  # noqa: ANN001
    """IOBinding (on by default for cuda / tensorrt) keeps the denoiser's condition rows on the
    device for the loop; run on the CPU through the same path, a completion is byte-identical."""
    from helpers import small_scan

    from diffssc_runtime.errors import ModelError
    from diffssc_runtime.model.sessions import DEVICES, IO_BINDING_PROVIDERS
    from diffssc_runtime.options import CompletionOptions
    from diffssc_runtime.pipeline import Pipeline

    assert set(DEVICES) == set(PROVIDERS) and set(IO_BINDING_PROVIDERS) <= set(PROVIDERS)
    assert not SessionOptions(provider="cpu").uses_io_binding and SessionOptions(io_binding=True).uses_io_binding
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert SessionOptions(provider="cuda").uses_io_binding and not SessionOptions(provider="cuda", io_binding=False).uses_io_binding
    monkeypatch.undo()

    scan, opts = small_scan(3), CompletionOptions(steps=2, seed=1, num_points=400, repeats=2)
    plain = Pipeline.from_dir(tiny_model["model"], threads=2, load_gate=False)
    bound = Pipeline.from_dir(tiny_model["model"], threads=2, load_gate=False, io_binding=True)
    assert bound.sessions["denoiser"].io_binding and not plain.sessions["denoiser"].io_binding
    a, b = plain.complete(scan, opts), bound.complete(scan, opts)
    for name in ("points", "labels", "probs"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    with pytest.raises(ModelError, match=r"denoiser.onnx has no inputs \['cond_feats'\]"):
        bound.sessions["denoiser"].resident({"cond_feats": np.zeros((1, 1), np.float32)})
