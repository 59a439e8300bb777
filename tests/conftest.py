"""Shared test fixtures.

Real SemanticKITTI data lives outside the repository (non-commercial licence), in
`$DIFFSSC_SHARED_DATA` (default: `shared/data` beside the checkout). Tests that need it use the `kitti_full` / `kitti_sample` fixtures: they
skip locally when the data is absent but FAIL when CI=true, so CI cannot silently skip them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("DIFFSSC_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _data_dir(name: str) -> Path:
    path = SHARED_DATA / name
    if not (path / "sequences").is_dir():
        msg = f"real SemanticKITTI sample data missing: {path} (set DIFFSSC_SHARED_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def kitti_full() -> Path:
    """Dataset root of the 3 full real scans of sequence 00 (labels, poses, calib, times)."""
    return _data_dir("semantickitti-full-sample")


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """Dataset root of the 50-point real scan subset."""
    return _data_dir("semantickitti-sample")


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny checkpoints (a few training steps per net on a tiny synthetic dataset) and their
    export: {"data": dataset root, "checkpoints": folder of the three runs, "model": model dir}."""
    from helpers import small_config, synth_root

    from diffssc.checkpoint import latest_checkpoint
    from diffssc.train import TrainOptions, train
    from diffssc_export.onnx_export import export_model

    base = tmp_path_factory.getbasetemp()
    data = synth_root(base)
    ckpt = base / "tiny_checkpoints"
    for net in ("segmenter", "diffusion", "refiner"):
        if latest_checkpoint(ckpt / net) is None:
            train(net, small_config(net, steps=3), data, ckpt / net, TrainOptions(progress=False))
    model = base / "tiny_model"
    if not (model / "manifest.json").is_file():
        export_model(ckpt, model)
    return {"data": data, "checkpoints": ckpt, "model": model}
