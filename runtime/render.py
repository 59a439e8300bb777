"""PNG previews of semantic point clouds: a LiDAR scan and its DiffSSC completion.

Each cloud is drawn twice: a bird's-eye view (x-y) and a side view (x-z), in metres, with equal
aspect, on a dark background, points coloured by their SemanticKITTI learning class
(`classes.colors_rgb`). A legend row at the bottom lists only the classes present.

matplotlib is an optional dependency (extra `viz`) and is imported inside the functions only, so
importing this module needs numpy alone (and never torch). The figure is built with
`matplotlib.figure.Figure` + the Agg canvas directly, so no pyplot / global backend state is
touched. Output is deterministic: subsampling uses `numpy.random.default_rng(seed)` and the PNG
carries no "Software" metadata (Agg writes no timestamp), so the same inputs give byte-identical
files. Files are written atomically (`io.files.atomic_path`): an error leaves no partial file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .errors import DiffsscError, InputError
from .io.classes import CLASS_NAMES, NUM_CLASSES, colors_rgb
from .io.files import atomic_path

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes

PathLike = str | os.PathLike

DEFAULT_EXTENT: tuple[float, float, float, float] = (-51.2, 51.2, -25.6, 25.6)
"""(x_min, x_max, y_min, y_max) in metres: the V_pano volume footprint."""

DEFAULT_Z_RANGE: tuple[float, float] = (-2.0, 4.4)
"""(z_min, z_max) in metres: the SSC volume height."""

MISSING_MATPLOTLIB = "PNG rendering needs matplotlib: pip install 'diffssc[viz]'"

_BACKGROUND = "#101014"
_AXES_BACKGROUND = "#000000"
_FOREGROUND = "#d8d8d8"
_GRID = "#2a2a30"
_UNLABELED_RGB = np.array([110, 110, 110], np.uint8)
"""Class 0 is black in the SemanticKITTI colour map (invisible on a dark background): grey here."""

_MARKER_SIZE = 0.3  # points^2 (~1.1 px squares at 150 dpi)
_DPI = 150
_FIG_WIDTH_PER_COLUMN = 8.0  # inches


@dataclass(frozen=True)
class _Cloud:
    """One validated, subsampled cloud ready to plot.

    Attributes:
        name: panel name ("input scan", "completion", ...).
        points: [K, 3] float64 subsampled points, K <= max_points.
        labels: [K] int64 learning classes of `points`.
        total: N, the number of points before subsampling.
        present: sorted class ids present in the full (not subsampled) labels.
    """

    name: str
    points: np.ndarray  # [K, 3]
    labels: np.ndarray  # [K]
    total: int
    present: np.ndarray  # [C]


def _validate(name: str, points: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Check shapes, dtypes and class range; return ([N, 3] float64, [N] int64)."""
    pts = np.asarray(points)
    lab = np.asarray(labels)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"{name}: points must have shape [N, 3], got {pts.shape}")
    if pts.dtype.kind not in "fiu":
        raise InputError(f"{name}: points must be numeric, got dtype {pts.dtype}")
    if lab.ndim != 1 or lab.shape[0] != pts.shape[0]:
        raise InputError(
            f"{name}: labels must have shape [N] = [{pts.shape[0]}] to match the points, "
            f"got {lab.shape}"
        )
    if lab.dtype.kind not in "iu":
        raise InputError(f"{name}: labels must be integer learning classes, got dtype {lab.dtype}")
    lab = lab.astype(np.int64)  # [N]
    if lab.size and (lab.min() < 0 or lab.max() >= NUM_CLASSES):
        raise InputError(
            f"{name}: labels must be learning classes 0..{NUM_CLASSES - 1} (map raw ids with "
            f"classes.learning_map), got range [{lab.min()}, {lab.max()}]"
        )
    return pts[:, :3].astype(np.float64), lab


def _prepare(name: str, points: np.ndarray, labels: np.ndarray, max_points: int, seed: int) -> _Cloud:
    """Validate one cloud and subsample it deterministically to at most `max_points` points."""
    pts, lab = _validate(name, points, labels)  # [N, 3], [N]
    n = pts.shape[0]
    present = np.unique(lab)  # [C]
    if n > max_points:
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(n, size=max_points, replace=False))  # [max_points]
        pts, lab = pts[keep], lab[keep]
    return _Cloud(name=name, points=pts, labels=lab, total=n, present=present)


def _colors(labels: np.ndarray) -> np.ndarray:
    """[K] learning classes -> [K, 3] float RGB in [0, 1] (class 0 drawn grey)."""
    rgb = colors_rgb(labels).copy()  # [K, 3] uint8
    rgb[labels == 0] = _UNLABELED_RGB
    return rgb.astype(np.float64) / 255.0


def _style_axes(ax: Axes) -> None:
    """Dark theme for one axes, set explicitly (no global rcParams)."""
    ax.set_facecolor(_AXES_BACKGROUND)
    for spine in ax.spines.values():
        spine.set_color(_FOREGROUND)
    ax.tick_params(colors=_FOREGROUND, labelsize=7)
    ax.xaxis.label.set_color(_FOREGROUND)
    ax.yaxis.label.set_color(_FOREGROUND)
    ax.title.set_color(_FOREGROUND)
    ax.grid(True, color=_GRID, linewidth=0.4)
    ax.set_axisbelow(True)


def _count_text(cloud: _Cloud) -> str:
    shown = cloud.points.shape[0]
    if shown < cloud.total:
        return f"{cloud.total:,} points, {shown:,} shown"
    return f"{cloud.total:,} points"


def _plot_cloud(
    ax_bev: Axes,
    ax_side: Axes,
    cloud: _Cloud,
    extent: tuple[float, float, float, float],
    z_range: tuple[float, float],
) -> None:
    """Draw one cloud: bird's-eye view (x-y) on `ax_bev`, side view (x-z) on `ax_side`.

    In the bird's-eye view higher points are drawn last (on top, as seen from above); in the side
    view, seen from -y, points with smaller y are drawn last (in front).
    """
    x0, x1, y0, y1 = extent
    z0, z1 = z_range
    pts = cloud.points  # [K, 3]
    rgb = _colors(cloud.labels)  # [K, 3]
    common = dict(s=_MARKER_SIZE, marker="s", linewidths=0, rasterized=True)

    panels = (  # axes, vertical axis of the view, its limits, draw order, view name
        (ax_bev, 1, (y0, y1), np.argsort(pts[:, 2], kind="stable"), "bird's-eye view (x-y)"),  # low -> high
        (ax_side, 2, (z0, z1), np.argsort(-pts[:, 1], kind="stable"), "side view (x-z)"),  # far (large y) -> near
    )
    for ax, dim, (v0, v1), order, view in panels:
        ax.scatter(pts[order, 0], pts[order, dim], c=rgb[order], **common)
        ax.set_xlim(x0, x1)
        ax.set_ylim(v0, v1)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel(f"{'xyz'[dim]} [m]", fontsize=8)
        ax.set_title(f"{cloud.name}: {view}, {_count_text(cloud)}", fontsize=9)

    _style_axes(ax_bev)
    _style_axes(ax_side)


def _check_ranges(
    extent: Sequence[float], z_range: Sequence[float], max_points: int
) -> tuple[tuple[float, float, float, float], tuple[float, float]]:
    ext = tuple(float(v) for v in extent)
    zr = tuple(float(v) for v in z_range)
    if len(ext) != 4 or not (ext[0] < ext[1] and ext[2] < ext[3]):
        raise InputError(f"extent must be (x_min, x_max, y_min, y_max) with min < max, got {extent}")
    if len(zr) != 2 or not zr[0] < zr[1]:
        raise InputError(f"z_range must be (z_min, z_max) with z_min < z_max, got {z_range}")
    if int(max_points) < 1:
        raise InputError(f"max_points must be >= 1, got {max_points}")
    return ext, zr  # type: ignore[return-value]


@dataclass(frozen=True)
class RenderOptions:
    """How a PNG is drawn.

    Attributes:
        title: optional figure title.
        extent: (x_min, x_max, y_min, y_max) view limits in metres.
        z_range: (z_min, z_max) side-view height limits in metres.
        max_points: each cloud is subsampled (without replacement) to at most this many points.
        seed: subsampling seed; equal inputs and seed give a byte-identical PNG.
    """

    title: str | None = None
    extent: tuple[float, float, float, float] = DEFAULT_EXTENT
    z_range: tuple[float, float] = DEFAULT_Z_RANGE
    max_points: int = 200_000
    seed: int = 0


def render_clouds(
    path: PathLike, clouds: Sequence[tuple[str, np.ndarray, np.ndarray]], options: RenderOptions | None = None
) -> Path:
    """Render semantic clouds ``(panel name, [N, 3] metres, [N] learning classes 0..19)`` to a
    PNG, one column per cloud (row 0 bird's-eye view x-y, row 1 side view x-z), with a legend
    row of the classes present. Written atomically (parent folders are created).

    Raises:
        DiffsscError: matplotlib is not installed.
        InputError: bad shapes, dtypes, class ids or ranges (no file is written).
    """
    opts = options or RenderOptions()
    title, max_points, seed = opts.title, opts.max_points, opts.seed
    try:
        import matplotlib  # noqa: F401  (checks the parent package first)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError as exc:
        raise DiffsscError(MISSING_MATPLOTLIB) from exc

    ext, zr = _check_ranges(opts.extent, opts.z_range, max_points)
    prepared = [_prepare(name, p, l, int(max_points), seed) for name, p, l in clouds]
    present = np.unique(np.concatenate([c.present for c in prepared]))  # [C] union of classes

    ncols = len(prepared)
    bev_h = ext[3] - ext[2]
    side_h = zr[1] - zr[0]
    width = _FIG_WIDTH_PER_COLUMN * ncols
    # Panel heights follow the data aspect; fixed allowance for titles, labels and the legend.
    data_w_in = _FIG_WIDTH_PER_COLUMN * 0.85
    panels_in = data_w_in * (bev_h + side_h) / (ext[1] - ext[0])
    n_legend_rows = int(np.ceil(len(present) / (5 * ncols))) if len(present) else 0
    height = panels_in + 1.5 + 0.22 * n_legend_rows + (0.35 if title else 0.0)

    fig = Figure(figsize=(width, height), dpi=_DPI, facecolor=_BACKGROUND, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, ncols, height_ratios=[bev_h, max(side_h, 1e-6)])
    for col, cloud in enumerate(prepared):
        _plot_cloud(fig.add_subplot(grid[0, col]), fig.add_subplot(grid[1, col]), cloud, ext, zr)

    if title:
        fig.suptitle(title, color=_FOREGROUND, fontsize=11)
    if len(present):
        handles = [
            Patch(facecolor=_colors(np.array([c]))[0], edgecolor="none", label=CLASS_NAMES[c])
            for c in present
        ]
        legend = fig.legend(
            handles=handles, loc="outside lower center", ncol=min(len(handles), 5 * ncols),
            frameon=False, fontsize=8, handlelength=1.2, columnspacing=1.2,
        )
        for text in legend.get_texts():
            text.set_color(_FOREGROUND)

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=_DPI, facecolor=_BACKGROUND, metadata={"Software": None})
    return Path(path)


def render_completion(
    path: PathLike,
    input_points: np.ndarray,
    input_labels: np.ndarray,
    output_points: np.ndarray,
    output_labels: np.ndarray,
    options: RenderOptions | None = None,
) -> Path:
    """An input scan (left) and its completion (right) side by side: :func:`render_clouds`
    with the panels "input scan" and "completion" (the ``[N, 3]`` / ``[M, 3]`` points in metres
    and their ``[N]`` / ``[M]`` learning classes); subplot titles give the point counts."""
    return render_clouds(
        path, [("input scan", input_points, input_labels), ("completion", output_points, output_labels)], options
    )
