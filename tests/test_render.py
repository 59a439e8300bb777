"""PNG previews (runtime.render): valid, deterministic, atomic, clear error without matplotlib."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from diffssc_runtime import render  # noqa: E402
from diffssc_runtime.errors import DiffsscError, InputError  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A small street-like cloud: road (9), sidewalk (11), building (13) walls, cars (1), trees (15).

    Returns ([n, 3] float32 points, [n] uint8 learning classes).
    """
    rng = np.random.default_rng(seed)
    k = n // 5
    road = np.c_[rng.uniform(-50, 50, k), rng.uniform(-5, 5, k), rng.normal(-1.7, 0.02, k)]
    side = np.c_[rng.uniform(-50, 50, k), rng.choice([-1, 1], k) * rng.uniform(5, 8, k),
                 rng.normal(-1.55, 0.02, k)]
    wall = np.c_[rng.uniform(-50, 50, k), rng.choice([-1, 1], k) * rng.uniform(12, 13, k),
                 rng.uniform(-1.6, 4.0, k)]
    car = np.c_[rng.uniform(5, 9.5, k), rng.uniform(-3, -1.2, k), rng.uniform(-1.7, -0.2, k)]
    m = n - 4 * k
    tree = np.c_[rng.normal(-20, 1.0, m), rng.normal(9.5, 1.0, m), rng.normal(2.0, 0.8, m)]
    points = np.concatenate([road, side, wall, car, tree]).astype(np.float32)  # [n, 3]
    labels = np.repeat(np.array([9, 11, 13, 1, 15], np.uint8), [k, k, k, k, m])  # [n]
    return points, labels


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_render_completion_png(tmp_path: Path) -> None:
    inp = _cloud(3000, 0)
    out = _cloud(8000, 1)
    target = tmp_path / "sub" / "completion.png"
    result = render.render_completion(target, *inp, *out, render.RenderOptions(title="seq 08 scan 000000", max_points=5000))
    assert result == target
    data = target.read_bytes()
    assert data[:8] == PNG_MAGIC
    w, h = _png_size(data)
    assert 1500 <= w <= 4000 and 600 <= h <= 3000, (w, h)
    assert w > h  # two columns of wide panels
    assert 10_000 < len(data) < 5_000_000
    assert not list(target.parent.glob("*.tmp"))  # the temp file was renamed away


@pytest.mark.slow
def test_render_is_deterministic(tmp_path: Path) -> None:
    pts, lab = _cloud(4000, 2)
    a = render.render_completion(tmp_path / "a.png", pts, lab, pts, lab, render.RenderOptions(max_points=1000, seed=3))
    b = render.render_completion(tmp_path / "b.png", pts, lab, pts, lab, render.RenderOptions(max_points=1000, seed=3))
    assert a.read_bytes() == b.read_bytes()
    c = render.render_completion(tmp_path / "c.png", pts, lab, pts, lab, render.RenderOptions(max_points=1000, seed=4))
    assert c.read_bytes() != a.read_bytes()  # the seed picks the subsample


def test_render_one_cloud_single_column(tmp_path: Path) -> None:
    pts, lab = _cloud(2000, 5)
    target = render.render_clouds(tmp_path / "scan.png", [("scan", pts, lab)], render.RenderOptions(title="one scan"))
    w, h = _png_size(target.read_bytes())
    two = render.render_completion(tmp_path / "two.png", pts, lab, pts, lab, render.RenderOptions(title="one scan"))
    w2, h2 = _png_size(two.read_bytes())
    assert w < w2 and abs(h - h2) <= 0.25 * h2


def test_render_empty_cloud(tmp_path: Path) -> None:
    pts, lab = _cloud(500, 6)
    empty = (np.zeros((0, 3), np.float32), np.zeros(0, np.uint8))
    target = render.render_completion(tmp_path / "e.png", *empty, pts, lab)
    assert target.read_bytes()[:8] == PNG_MAGIC


def test_missing_matplotlib_gives_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(sys.modules):
        if name == "matplotlib" or name.startswith("matplotlib."):
            monkeypatch.setitem(sys.modules, name, None)  # `import matplotlib...` now fails
    pts, lab = _cloud(100, 7)
    target = tmp_path / "x.png"
    with pytest.raises(DiffsscError, match=r"needs matplotlib: pip install 'diffssc\[viz\]'"):
        render.render_clouds(target, [("scan", pts, lab)])
    assert not target.exists()


@pytest.mark.parametrize(
    "labels",
    [np.zeros((100, 2), np.uint8), np.zeros(99, np.uint8), np.full(100, 20, np.uint8),
     np.zeros(100, np.float32)],
    ids=["2d", "short", "class-20", "float"],
)
def test_bad_labels_raise_and_write_nothing(tmp_path: Path, labels: np.ndarray) -> None:
    pts, _ = _cloud(100, 8)
    target = tmp_path / "bad.png"
    with pytest.raises(InputError):
        render.render_completion(target, pts, labels, pts, np.zeros(100, np.uint8))
    assert not target.exists()
    assert not list(tmp_path.iterdir())


def test_failure_while_writing_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from matplotlib.figure import Figure

    def broken_savefig(self: Figure, fname: Path, **kwargs: object) -> None:
        Path(fname).write_bytes(PNG_MAGIC + b"partial")
        raise OSError("disk full")

    target = tmp_path / "keep.png"
    target.write_bytes(b"old")
    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    pts, lab = _cloud(100, 9)
    with pytest.raises(OSError, match="disk full"):
        render.render_clouds(target, [("scan", pts, lab)])
    assert target.read_bytes() == b"old"  # untouched
    assert [p.name for p in tmp_path.iterdir()] == ["keep.png"]  # no temp file left
