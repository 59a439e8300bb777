"""What one scan completion costs, known from the settings before any work starts.

``diffssc complete --points 100000000`` used to run for half a minute and take 8 GB before it
failed; the cost of a completion is a function of its settings, so it is checked up front:

* the sampler and step count (``1 <= S <= T``) are built once before the first scan;
* peak memory is estimated from the anchor size ``N* = num_points * repeats``, the guidance
  copies and the denoiser's widest layer, and a setting whose estimate exceeds the memory
  available is refused naming ``--points`` / ``--repeats`` and the estimate;
* one scan's outputs (two SSC volumes, the NPZ and the PLY) must fit on the output disk.

The memory model is a fit of measured peak RSS (docs/benchmarks.md, "Peak memory against the
anchor size"): the shipped model (widest layer 64 channels) takes 674 / 914 / 1314 MB at
N* = 48k / 96k / 192k, about 4.6 KB per anchor point over a base of about 460 MiB; the paper
configuration (256 channels, fp32, guidance folded) 2.85 GB at 180k, about 13 KB per point.
The two widths fix ``per point = 1.7 KB + 45 B x width`` (times the guidance copies).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from .errors import InputError

#: Peak memory of a completion that does not grow with the anchor (sessions, segmenter, numpy).
BASE_BYTES = 460 * 2**20
#: Per anchor point: a constant part and a part per channel of the denoiser's widest layer.
POINT_BYTES = 1700
POINT_CHANNEL_BYTES = 45
#: SSC volumes of every scan: V_kitti 256x256x32 and V_pano 512x256x32, uint16.
VOLUME_BYTES = (256 * 256 * 32 + 512 * 256 * 32) * 2
#: NPZ (xyz, label, fp16 probabilities) and PLY bytes per output point, excluding the classes.
OUTPUT_POINT_BYTES = 12 + 8 + 16
#: The largest input a completion keeps (``pipeline.MAX_INPUT_POINTS``), for the output bound.
INPUT_POINTS_BOUND = 250_000


@dataclass(frozen=True)
class ScanBudget:
    """The estimated cost of one completion: anchor points, peak memory and output bytes."""

    anchor_points: int
    peak_bytes: int
    output_bytes: int


def widest_layer(manifest: dict[str, Any]) -> int:
    """Channels of the denoiser's widest layer (U-Net stages, point MLP, fusion, condition)."""
    den = manifest["configs"]["diffusion"]["denoiser"]
    unet = den.get("unet", {})
    return int(max([*unet.get("enc", [0]), *unet.get("dec", [0]), den.get("point_hidden", 0),
                    den.get("fusion_hidden", 0), den.get("cond_width", 0)]))


def scan_budget(manifest: dict[str, Any], num_points: int, repeats: int, copies: int = 1) -> ScanBudget:
    """The cost of completing one scan with an anchor of ``num_points x repeats`` points and
    ``copies`` denoiser copies per pass (2 with classifier-free guidance, else 1)."""
    k = int(manifest.get("refiner", {}).get("k", 1))
    return anchor_budget(int(num_points) * int(repeats), widest_layer(manifest), copies, k, int(manifest["num_classes"]))


def anchor_budget(anchor: int, widest: int, copies: int, k: int, classes: int,
                  channel_bytes: int = POINT_CHANNEL_BYTES) -> ScanBudget:
    """The cost of a completion over ``anchor`` points with a denoiser whose widest layer has
    ``widest`` channels (``channel_bytes`` per point and channel), ``copies`` copies per pass,
    ``k`` refined points per point and ``classes`` classes in the outputs."""
    per_point = POINT_BYTES + channel_bytes * widest * copies
    out_points = INPUT_POINTS_BOUND + anchor * k
    return ScanBudget(anchor, BASE_BYTES + anchor * per_point, VOLUME_BYTES + out_points * (OUTPUT_POINT_BYTES + 2 * classes))


def available_memory() -> int | None:
    """Bytes of memory a new allocation can get now (``MemAvailable``; else the physical
    memory; None when neither can be read)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(budget: ScanBudget, available: int | None = None) -> ScanBudget:
    """``budget``, refused when its estimated peak memory exceeds the memory available."""
    from .io.disk import human_bytes

    available = available_memory() if available is None else available
    if available is not None and budget.peak_bytes > available:
        raise InputError(
            f"--points x --repeats = {budget.anchor_points} anchor points would need about "
            f"{human_bytes(budget.peak_bytes)} of memory per scan, {human_bytes(available)} is available; "
            "lower --points or --repeats (the model's defaults: leave them out)"
        )
    return budget
