"""The README's "Python API" block runs as written (it is read from README.md, so it cannot drift),
and the API's helpers (``diffssc_runtime.load_model`` / ``read_points`` / ``write_completion``)
refuse what they cannot do by name."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pypcd4  # test-only: an independent PCD writer (the scan the README block reads)
import pytest
from helpers import small_scan

import diffssc_runtime
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import ply
from diffssc_runtime.pipeline import Completion

REPO = Path(__file__).resolve().parents[1]
STUDENT = REPO / "models" / "diffssc-synth-cpu" / "students" / "s2"


def readme_block(heading: str) -> str:
    """The first ```python block after ``heading`` in README.md."""
    text = (REPO / "README.md").read_text()
    start = text.index(f"\n{heading}\n")
    match = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert match, f"no python block under {heading}"
    return match.group(1)


def test_the_readme_python_api_block_runs_and_writes_the_completion(tmp_path, monkeypatch):
    code = readme_block("## Python API")
    lines = [ln for ln in code.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert len(lines) <= 10, lines  # the README promises ten lines
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DIFFSSC_MODEL", str(STUDENT))  # load_model() finds the shipped student: the fast one
    scan = small_scan(0)[::4]  # [N, 4], 1.6k points
    pypcd4.PointCloud.from_xyzi_points(scan).save(tmp_path / "scan.pcd")
    namespace: dict = {}
    exec(compile(code, "README.md (Python API)", "exec"), namespace)  # noqa: S102 - the README's own code
    result = namespace["result"]
    assert isinstance(result, Completion) and result.generated().any()
    written = ply.read_ply(tmp_path / "scan_completed.ply")
    assert np.array_equal(written["points"], result.points)


def test_write_completion_names_the_kind_from_the_suffix_or_refuses(tmp_path):
    result = Completion(np.zeros((3, 3), np.float32), np.zeros(3, np.int64), np.full((3, 20), 0.05, np.float32),
                        np.zeros((3, 3), np.float32), np.zeros(3, np.int64), None, observed=3)
    assert diffssc_runtime.write_completion(result, tmp_path / "a" / "x.npz").is_file()
    with pytest.raises(InputError, match=r"x\.label: the suffix is that of kitti and pano; name one with kind="):
        diffssc_runtime.write_completion(result, tmp_path / "x.label")
    assert diffssc_runtime.write_completion(result, tmp_path / "x.label", kind="kitti").is_file()
    with pytest.raises(InputError, match=r"x\.txt: no output kind has this suffix"):
        diffssc_runtime.write_completion(result, tmp_path / "x.txt")
    with pytest.raises(InputError, match=r"kind 'las' is not an output kind"):
        diffssc_runtime.write_completion(result, tmp_path / "x.las", kind="las")


def test_read_points_takes_a_fixed_intensity_scale(tmp_path):
    scan = small_scan(1)[:500]
    pypcd4.PointCloud.from_xyzi_points(scan * np.float32([1, 1, 1, 255])).save(tmp_path / "s.pcd")
    assert np.allclose(diffssc_runtime.read_points(tmp_path / "s.pcd"), scan, atol=1e-6)  # float up to 255: / 255
    assert np.array_equal(diffssc_runtime.read_points(tmp_path / "s.pcd", intensity_scale=1.0)[:, 3],
                          (scan[:, 3] * np.float32(255)))
