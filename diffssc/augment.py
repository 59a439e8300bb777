"""Training augmentations of a raw LiDAR scan, as LiDAR segmentation trains with them (the
segmenter's ``training.segmenter.augment``; every one is off by default, so runs without them
keep their bytes).

Geometry: a random yaw rotation, x / y flips, a global scale, a small roll / pitch tilt and a
global translation (the ground then sits at another height below the sensor, as a mount, a
road's camber or a slope puts it), random point dropout and beam dropout (whole rings, found
from the elevation angle). Remission: per-point jitter, a per-scan
gain, and dropout of the whole channel (the scan then reads 0, as a sensor without remission
does), so the net cannot lean on one channel that differs between sensors and worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffssc_runtime.config_base import ConfigSection
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.poses import rotation_rpy

#: Width of the elevation bins beam dropout treats as one ring (degrees): HDL-64E rings are
#: 0.33-0.5 deg apart.
RING_BIN_DEG = 0.4

#: Bounds of ``tilt`` (degrees) and ``translate`` (metres): beyond them the scan is no longer
#: one a vehicle's sensor sees.
MAX_TILT_DEG = 10.0

MAX_TRANSLATE_M = 2.0


@dataclass
class AugmentConfig(ConfigSection):
    """Augmentations of one training scan (all off by default).

    Attributes:
        rotate: yaw rotation about z, uniform in [0, 2 pi).
        flip: mirror x and y, each with probability 1/2.
        scale: global scale, uniform in [1 - scale, 1 + scale].
        tilt: roll and pitch, each uniform in [-tilt, tilt] degrees (about the sensor).
        translate: global shift of x, y and z, each Gaussian with this sigma (metres).
        point_dropout: drop a fraction of the points, uniform in [0, point_dropout].
        beam_dropout: drop each ring (elevation bin of ``RING_BIN_DEG``) with this probability.
        remission_noise: Gaussian sigma added to each point's remission (then clipped to [0, 1]).
        remission_gain: per-scan multiplicative gain, uniform in [1 - gain, 1 + gain].
        remission_dropout: probability of setting the whole scan's remission to 0.
    """

    rotate: bool = False
    flip: bool = False
    scale: float = 0.0
    tilt: float = 0.0
    translate: float = 0.0
    point_dropout: float = 0.0
    beam_dropout: float = 0.0
    remission_noise: float = 0.0
    remission_gain: float = 0.0
    remission_dropout: float = 0.0

    def __post_init__(self) -> None:
        for name in ("scale", "point_dropout", "beam_dropout", "remission_noise", "remission_gain", "remission_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise InputError(f"augment.{name} must be in [0, 1), got {v!r}")
        if not 0.0 <= self.tilt <= MAX_TILT_DEG:
            raise InputError(f"augment.tilt must be in [0, {MAX_TILT_DEG}] degrees, got {self.tilt!r}")
        if not 0.0 <= self.translate <= MAX_TRANSLATE_M:
            raise InputError(f"augment.translate must be in [0, {MAX_TRANSLATE_M}] m, got {self.translate!r}")

    @property
    def active(self) -> bool:
        return any(bool(v) for v in self.to_dict().values())


def ring_ids(xyz: np.ndarray) -> np.ndarray:
    """The ring (elevation bin of ``RING_BIN_DEG``) of each point ``[N]``."""
    dist = np.maximum(np.linalg.norm(xyz, axis=1), 1e-9)
    elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / dist, -1.0, 1.0)))  # [N]
    return np.floor(elev / RING_BIN_DEG).astype(np.int64)


def augment_scan(scan: np.ndarray, labels: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``scan [N, 4]`` and ``labels [N]`` augmented by ``cfg`` with draws from ``rng`` (none when
    ``cfg`` is all off). Dropout keeps at least one point."""
    if not cfg.active:
        return scan, labels
    scan = scan.astype(np.float32, copy=True)
    keep = _kept(scan, cfg, rng)  # [N]
    scan, labels = scan[keep], labels[keep]
    _move(scan, cfg, rng)
    if scan.shape[1] > 3:
        _remission(scan[:, 3], cfg, rng)
    return scan, labels


def _kept(scan: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """The points beam and point dropout keep ``[N]`` bool (at least one)."""
    keep = np.ones(len(scan), bool)  # [N]
    if cfg.beam_dropout:
        rings = ring_ids(scan[:, :3])
        uniq = np.unique(rings)
        keep &= ~np.isin(rings, uniq[rng.random(len(uniq)) < cfg.beam_dropout])
    if cfg.point_dropout:
        keep &= rng.random(len(scan)) >= rng.uniform(0.0, cfg.point_dropout)
    if not keep.any():
        keep[rng.integers(len(scan))] = True
    return keep


def _move(scan: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> None:
    """Rotation, flips, scale, tilt and translation of ``scan[:, :3]``, in place."""
    if cfg.rotate:
        a = rng.uniform(0.0, 2 * np.pi)
        c, s = np.cos(a), np.sin(a)
        x, y = scan[:, 0].copy(), scan[:, 1].copy()
        scan[:, 0], scan[:, 1] = c * x - s * y, s * x + c * y
    if cfg.flip:
        for axis in (0, 1):
            if rng.random() < 0.5:
                scan[:, axis] = -scan[:, axis]
    if cfg.scale:
        scan[:, :3] *= rng.uniform(1.0 - cfg.scale, 1.0 + cfg.scale)
    if cfg.tilt:
        roll, pitch = np.radians(rng.uniform(-cfg.tilt, cfg.tilt, 2))
        scan[:, :3] = scan[:, :3] @ rotation_rpy(roll, pitch, 0.0).T.astype(np.float32)  # [N, 3]
    if cfg.translate:
        scan[:, :3] += rng.normal(0.0, cfg.translate, 3).astype(np.float32)


def _remission(rem: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> None:
    """Gain, jitter and dropout of the remission channel ``[N]``, in place (clipped to [0, 1])."""
    if cfg.remission_gain:
        rem *= rng.uniform(1.0 - cfg.remission_gain, 1.0 + cfg.remission_gain)
    if cfg.remission_noise:
        rem += rng.normal(0.0, cfg.remission_noise, len(rem)).astype(np.float32)
    np.clip(rem, 0.0, 1.0, out=rem)
    if cfg.remission_dropout and rng.random() < cfg.remission_dropout:
        rem[:] = 0.0
