"""Synthetic SemanticKITTI-layout data: procedural street scenes (scene.py), a simulated
HDL-64E with exact occlusion (lidar.py), sequence writing (sequence.py) and `diffssc data synth`
(cli.py). Torch-free, deterministic per seed.

SPLIT_SEEDS is the fixed seed split used for the synthetic benchmark (docs/data.md): it mirrors
the SemanticKITTI folder split (train 00-05, val 08, test 11).
"""

from __future__ import annotations

SPLIT_SEEDS: dict[str, dict[str, int]] = {
    "train": {"00": 0, "01": 1, "02": 2, "03": 3, "04": 4, "05": 5},
    "val": {"08": 100},
    "test": {"11": 200},
}
"""split -> {sequence folder: seed}."""

__all__ = ["SPLIT_SEEDS"]
