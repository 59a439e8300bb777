"""What a segmenter and the diffusion see in a set of scans, to compare the synthetic world with
real SemanticKITTI (``diffssc data compare SYNTH_ROOT REAL_ROOT``).

Per learning class (where labels exist): the share of points, the remission distribution (a
40-bin histogram, mean, std), the height above the ground and the visible size of each object
(the extent of one instance's points). Per scan: points, points per range bin, and the beam
pattern: the elevation histogram, and the rings of each scan found in its point order (a
SemanticKITTI ``.bin`` stores the points ring by ring, each ring one turn of azimuth, as the
simulator does), with their median elevation and spacing above and below the HDL-64E's block
split at -8.5 deg. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io import classes, kitti

RANGE_BINS = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 80.0])  # metres
REMISSION_BINS = np.linspace(0.0, 1.0, 41)
ELEVATION_BINS = np.arange(-26.0, 4.0 + 1e-9, 0.05)  # degrees
#: Learning classes whose points are the ground the height of every point is measured from.
GROUND_CLASSES = tuple(classes.CLASS_NAMES.index(n) for n in ("road", "parking", "sidewalk", "other-ground", "terrain"))
#: Classes whose instances are objects with a size (SemanticKITTI "things").
THING_CLASSES = tuple(range(1, 9))


def ground_height(xyz: np.ndarray, labels: np.ndarray | None) -> float:
    """z of the ground under the sensor: the median z of ground-class points within 20 m, or
    (unlabelled) the 5th percentile of z there."""
    near = np.hypot(xyz[:, 0], xyz[:, 1]) < 20.0  # [N]
    if labels is not None:
        ground = near & np.isin(labels, GROUND_CLASSES)
        if ground.sum() >= 50:
            return float(np.median(xyz[ground, 2]))
    return float(np.percentile(xyz[near, 2], 5)) if near.any() else float(np.percentile(xyz[:, 2], 5))


@dataclass
class ScanStatistics:
    """Accumulated statistics of a set of scans (:meth:`add` one scan at a time)."""

    num_classes: int = classes.NUM_CLASSES
    scans: int = 0
    points: int = 0
    labelled: bool = False
    class_points: np.ndarray = field(default=None)  # type: ignore[assignment]  # [C]
    remission_hist: np.ndarray = field(default=None)  # type: ignore[assignment]  # [C, 40]
    moments: np.ndarray = field(default=None)  # type: ignore[assignment]  # [C, 4]: sum r, r^2, h, h^2
    range_hist: np.ndarray = field(default=None)  # type: ignore[assignment]  # [8]
    elevation_hist: np.ndarray = field(default=None)  # type: ignore[assignment]  # [E]
    sizes: dict[int, list[list[float]]] = field(default_factory=dict)
    ring_counts: list[int] = field(default_factory=list)
    ring_elevations: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        c = self.num_classes
        self.class_points = np.zeros(c, np.int64)
        self.remission_hist = np.zeros((c, len(REMISSION_BINS) - 1), np.int64)
        self.moments = np.zeros((c, 4), np.float64)
        self.range_hist = np.zeros(len(RANGE_BINS) - 1, np.int64)
        self.elevation_hist = np.zeros(len(ELEVATION_BINS) - 1, np.int64)

    def add(self, scan: np.ndarray, raw_labels: np.ndarray | None = None) -> None:
        """Add one scan ``[N, 4]`` with its raw ``.label`` values ``[N]`` (None: unlabelled; every
        point then counts as class 0)."""
        xyz, rem = scan[:, :3].astype(np.float64), np.clip(scan[:, 3].astype(np.float64), 0.0, 1.0)  # [N, 3], [N]
        labels = None if raw_labels is None else classes.learning_map(raw_labels).astype(np.int64)  # [N]
        cls = np.zeros(len(xyz), np.int64) if labels is None else labels
        self.labelled |= labels is not None
        self.scans += 1
        self.points += len(xyz)
        dist = np.linalg.norm(xyz, axis=1)  # [N]
        self.range_hist += np.histogram(dist, RANGE_BINS)[0]
        elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(dist, 1e-9), -1.0, 1.0)))  # [N]
        self.elevation_hist += np.histogram(elev, ELEVATION_BINS)[0]
        self._add_rings(xyz, elev)
        height = xyz[:, 2] - ground_height(xyz, labels)  # [N]
        rbin = np.clip(np.searchsorted(REMISSION_BINS, rem, side="right") - 1, 0, len(REMISSION_BINS) - 2)
        np.add.at(self.remission_hist, (cls, rbin), 1)
        self.class_points += np.bincount(cls, minlength=self.num_classes)
        for k, v in enumerate((rem, rem * rem, height, height * height)):
            self.moments[:, k] += np.bincount(cls, weights=v, minlength=self.num_classes)
        if raw_labels is not None:
            self._add_sizes(xyz, cls, np.asarray(raw_labels).astype(np.int64) >> 16)

    def _add_sizes(self, xyz: np.ndarray, cls: np.ndarray, inst: np.ndarray) -> None:
        for c in THING_CLASSES:
            m = (cls == c) & (inst > 0)
            for i in np.unique(inst[m]):
                pts = xyz[m & (inst == i)]
                if len(pts) >= 10:
                    ext = pts.max(axis=0) - pts.min(axis=0)  # [3]
                    self.sizes.setdefault(c, []).append([float(max(ext[:2])), float(min(ext[:2])), float(ext[2])])

    def _add_rings(self, xyz: np.ndarray, elev: np.ndarray) -> None:
        """Rings of one scan: a new ring starts where the azimuth wraps back by more than pi."""
        if len(xyz) < 2:
            return
        az = np.arctan2(xyz[:, 1], xyz[:, 0])  # [N]
        ring = np.concatenate([[0], np.cumsum(np.diff(az) < -np.pi)])  # [N]
        counts = np.bincount(ring)
        big = np.flatnonzero(counts >= 50)  # a ring holds hundreds of points; a few strays are not one
        self.ring_counts.append(int(len(big)))
        self.ring_elevations.append(np.sort([np.median(elev[ring == r]) for r in big])[::-1])

    def rings(self) -> dict[str, float]:
        """Median over scans of the ring count and of the ring spacing (degrees) above and below
        -8.5 deg."""
        if not self.ring_counts:
            return {"rings": 0, "spacing_upper_deg": 0.0, "spacing_lower_deg": 0.0}
        upper, lower = [], []
        for el in self.ring_elevations:
            gaps, mid = -np.diff(el), 0.5 * (el[1:] + el[:-1])
            upper += gaps[mid > -8.5].tolist()
            lower += gaps[mid <= -8.5].tolist()
        return {"rings": float(np.median(self.ring_counts)),
                "spacing_upper_deg": float(np.median(upper)) if upper else 0.0,
                "spacing_lower_deg": float(np.median(lower)) if lower else 0.0}

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: per scan and per class (classes without points are left out)."""
        n = np.maximum(self.class_points, 1)[:, None]
        mean = self.moments / n  # [C, 4]
        rings = self.rings()
        per_class = {}
        for c in np.flatnonzero(self.class_points):
            sizes = np.array(self.sizes.get(int(c), []), np.float64).reshape(-1, 3)
            per_class[classes.CLASS_NAMES[c]] = {
                "points_share": float(self.class_points[c] / max(self.points, 1)),
                "remission_mean": float(mean[c, 0]), "remission_std": float(np.sqrt(max(mean[c, 1] - mean[c, 0] ** 2, 0))),
                "height_mean": float(mean[c, 2]), "height_std": float(np.sqrt(max(mean[c, 3] - mean[c, 2] ** 2, 0))),
                "remission_hist": self.remission_hist[c].tolist(),
                "objects": int(len(sizes)),
                "size_median_lwh": np.median(sizes, axis=0).round(2).tolist() if len(sizes) else None,
            }
        return {"scans": self.scans, "points_per_scan": self.points / max(self.scans, 1), "labelled": self.labelled,
                "range_bins_m": RANGE_BINS.tolist(), "range_share": (self.range_hist / max(self.points, 1)).tolist(),
                **rings,
                "elevation_min_deg": _elevation_quantile(self.elevation_hist, 0.001),
                "elevation_max_deg": _elevation_quantile(self.elevation_hist, 0.999),
                "elevation_hist": self.elevation_hist.tolist(), "classes": per_class}


def _elevation_quantile(hist: np.ndarray, q: float) -> float:
    cdf = np.cumsum(hist) / max(int(hist.sum()), 1)
    return float(ELEVATION_BINS[min(int(np.searchsorted(cdf, q)), len(ELEVATION_BINS) - 1)])


def dataset_scans(root: Path, max_scans: int) -> list[tuple[Path, Path | None]]:
    """Up to ``max_scans`` scans of a dataset root (evenly spaced over all of its sequences), each
    with its ``labels/`` file when there is one."""
    scans = sorted((root / "sequences").glob("*/velodyne/*.bin"))
    if max_scans > 0 and len(scans) > max_scans:
        scans = [scans[int(i)] for i in np.linspace(0, len(scans) - 1, max_scans).round()]
    out = []
    for p in scans:
        lab = p.parent.parent / "labels" / f"{p.stem}.label"
        out.append((p, lab if lab.is_file() else None))
    return out


def root_statistics(root: Path, max_scans: int = 0) -> ScanStatistics:
    """:class:`ScanStatistics` of (up to ``max_scans``) scans of a dataset root."""
    from ..errors import InputError

    items = dataset_scans(Path(root), max_scans)
    if not items:
        raise InputError(f"{root}: no scans (sequences/SS/velodyne/*.bin)")
    stats = ScanStatistics()
    for scan_path, label_path in items:
        scan = kitti.read_scan(scan_path)
        stats.add(scan, None if label_path is None else kitti.read_label(label_path, len(scan)))
    return stats
