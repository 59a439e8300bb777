"""The report of ``diffssc data compare SYNTH_ROOT REAL_ROOT --out DIR``: the statistics of
:mod:`.scan_statistics` for both sets side by side, as ``compare.json``, a markdown table
(``compare.md``) and a plot (``compare.png``: remission per class, points per range bin, the
beam pattern, class shares). Every file is written atomically.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DiffsscError
from ..io.files import atomic_path, atomic_write_bytes
from ..render import MISSING_MATPLOTLIB
from .scan_statistics import ELEVATION_BINS, REMISSION_BINS

#: The classes the plot draws remission distributions for (the most frequent real ones).
PLOT_CLASSES = ("road", "sidewalk", "building", "vegetation", "terrain", "car", "pole", "trunk")


def _cell(summary: dict[str, Any], name: str, key: str, fmt: str) -> str:
    c = summary["classes"].get(name)
    return "-" if c is None or c.get(key) is None else format(c[key], fmt)


def _size(summary: dict[str, Any], name: str) -> str:
    c = summary["classes"].get(name)
    if c is None or not c.get("size_median_lwh"):
        return "-"
    return "x".join(f"{v:.1f}" for v in c["size_median_lwh"]) + f" ({c['objects']})"


def compare_table(synth: dict[str, Any], real: dict[str, Any]) -> str:
    """Markdown: the scan-level figures, then one row per class present in either set."""
    lines = ["| figure | real | synthetic |", "|---|---|---|",
             f"| scans | {real['scans']} | {synth['scans']} |",
             f"| points per scan | {real['points_per_scan']:.0f} | {synth['points_per_scan']:.0f} |",
             f"| rings per scan (point order) | {real['rings']:.0f} | {synth['rings']:.0f} |",
             f"| ring spacing above / below -8.5 deg | {real['spacing_upper_deg']:.2f} / "
             f"{real['spacing_lower_deg']:.2f} deg | {synth['spacing_upper_deg']:.2f} / {synth['spacing_lower_deg']:.2f} deg |",
             f"| elevation range | {real['elevation_min_deg']:.1f} .. {real['elevation_max_deg']:.1f} deg | "
             f"{synth['elevation_min_deg']:.1f} .. {synth['elevation_max_deg']:.1f} deg |"]
    bins = real["range_bins_m"]
    for i in range(len(bins) - 1):
        lines.append(f"| points {bins[i]:g}-{bins[i + 1]:g} m | {100 * real['range_share'][i]:.1f} % | "
                     f"{100 * synth['range_share'][i]:.1f} % |")
    lines += ["", "| class | points real / synth | remission real | remission synth | height real / synth (m) "
                  "| object l x w x h real (n) | synth (n) |", "|---|---|---|---|---|---|---|"]
    names = sorted(set(real["classes"]) | set(synth["classes"]),
                   key=lambda n: -real["classes"].get(n, {}).get("points_share", 0.0))
    for name in names:
        share = f"{_cell(real, name, 'points_share', '.1%')} / {_cell(synth, name, 'points_share', '.1%')}"
        rem = [f"{_cell(s, name, 'remission_mean', '.2f')} ± {_cell(s, name, 'remission_std', '.2f')}" for s in (real, synth)]
        height = f"{_cell(real, name, 'height_mean', '.2f')} / {_cell(synth, name, 'height_mean', '.2f')}"
        lines.append(f"| {name} | {share} | {rem[0]} | {rem[1]} | {height} | {_size(real, name)} | {_size(synth, name)} |")
    return "\n".join(lines) + "\n"


def plot_compare(path: Path, synth: dict[str, Any], real: dict[str, Any]) -> None:
    """``compare.png``: remission per class, range shares, elevation histograms, class shares."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise DiffsscError(MISSING_MATPLOTLIB) from exc

    fig = Figure(figsize=(16, 10))
    axes = fig.subplots(3, 4)
    centres = 0.5 * (REMISSION_BINS[1:] + REMISSION_BINS[:-1])
    for ax, name in zip(axes.flat[:8], PLOT_CLASSES):
        for s, style, label in ((real, "-", "real"), (synth, "--", "synthetic")):
            c = s["classes"].get(name)
            if c is not None:
                h = np.asarray(c["remission_hist"], np.float64)
                ax.plot(centres, h / max(h.sum(), 1), style, label=label)
        ax.set_title(f"remission: {name}")
        ax.set_xlim(0, 1)
    axes.flat[0].legend()
    bins = real["range_bins_m"]
    x = np.arange(len(bins) - 1)
    ax = axes.flat[8]
    ax.bar(x - 0.2, real["range_share"], 0.4, label="real")
    ax.bar(x + 0.2, synth["range_share"], 0.4, label="synthetic")
    ax.set_xticks(x, [f"{bins[i]:g}-{bins[i + 1]:g}" for i in x], rotation=45)
    ax.set_title("points per range bin (m)")
    ax = axes.flat[9]
    ec = 0.5 * (ELEVATION_BINS[1:] + ELEVATION_BINS[:-1])
    for s, style, label in ((real, "-", "real"), (synth, "--", "synthetic")):
        h = np.asarray(s["elevation_hist"], np.float64)
        ax.plot(ec, h / max(h.sum(), 1), style, lw=0.7, label=label)
    ax.set_title("elevation (deg): the beam rings")
    ax = axes.flat[10]
    names = [n for n in sorted(real["classes"], key=lambda n: -real["classes"][n]["points_share"])][:10]
    y = np.arange(len(names))
    ax.barh(y - 0.2, [real["classes"][n]["points_share"] for n in names], 0.4, label="real")
    ax.barh(y + 0.2, [synth["classes"].get(n, {}).get("points_share", 0.0) for n in names], 0.4, label="synthetic")
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_title("share of points per class")
    axes.flat[11].axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)


def write_report(out: Path, synth: dict[str, Any], real: dict[str, Any], png: bool = True) -> list[Path]:
    """Write ``compare.json``, ``compare.md`` and (``png``) ``compare.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "compare.json", (json.dumps({"synthetic": synth, "real": real}, indent=1) + "\n").encode())
    atomic_write_bytes(out / "compare.md", compare_table(synth, real).encode())
    written = [out / "compare.json", out / "compare.md"]
    if png:
        plot_compare(out / "compare.png", synth, real)
        written.append(out / "compare.png")
    return written
