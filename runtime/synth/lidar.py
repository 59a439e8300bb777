"""A simulated Velodyne HDL-64E: vectorised ray casting against an analytic Scene.

64 beams from +2.0 deg to -24.8 deg (uniform), ~2000 azimuth steps, 120 m max range, Gaussian
range noise (~2 cm) and per-class remission with noise (defaults of `LidarConfig`). Occlusion is
exact: every ray keeps its nearest hit over the ground plane and all primitives.

Speed: each primitive's bounding sphere is projected into the sensor frame and only the rays of
the azimuth columns x beam rows it can cover are tested (sector culling), so a frame costs a
few hundred thousand ray/primitive tests instead of rays x primitives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config_base import ConfigSection
from ..errors import InputError
from ..sensor_frame import KITTI_SENSOR_HEIGHT
from .scene import RAW, Scene

# mean remission per raw id (rough HDL-64E-like values, reflective signs/markings bright): the
# "flat" model of the first synthetic world (LUT + Gaussian noise of ``remission_noise``)
_REMISSION_MEAN: dict[int, float] = {
    RAW["road"]: 0.22, RAW["lane-marking"]: 0.65, RAW["parking"]: 0.24, RAW["sidewalk"]: 0.30,
    RAW["other-ground"]: 0.27, RAW["terrain"]: 0.38, RAW["building"]: 0.30, RAW["fence"]: 0.26,
    RAW["vegetation"]: 0.45, RAW["trunk"]: 0.35, RAW["pole"]: 0.32, RAW["traffic-sign"]: 0.85,
    RAW["car"]: 0.20, RAW["moving-car"]: 0.20, RAW["truck"]: 0.25, RAW["other-vehicle"]: 0.25,
    RAW["bicycle"]: 0.18, RAW["motorcycle"]: 0.20, RAW["person"]: 0.28, RAW["bicyclist"]: 0.24,
}

# remission per raw id as the real SemanticKITTI scans show it (the "measured" model): the share
# of returns that read exactly 0, then the mean and std of the others (the three real scans of
# sequence 00, docs/data.md, `diffssc data compare`). Vehicles take the car's figures; classes
# absent there keep their flat mean with the median real figures (5 % zeros, spread 0.11). Only
# statistics of the real scans shape the world; no real label trains a net.
_CAR = (0.45, 0.27, 0.18)
_REMISSION_MEASURED: dict[int, tuple[float, float, float]] = {
    RAW["road"]: (0.13, 0.24, 0.086), RAW["parking"]: (0.018, 0.305, 0.073),
    RAW["sidewalk"]: (0.016, 0.306, 0.070), RAW["building"]: (0.024, 0.438, 0.137),
    RAW["fence"]: (0.041, 0.311, 0.107), RAW["lane-marking"]: (0.022, 0.40, 0.159),
    RAW["vegetation"]: (0.036, 0.343, 0.112), RAW["trunk"]: (0.063, 0.329, 0.120),
    RAW["terrain"]: (0.043, 0.324, 0.096), RAW["pole"]: (0.273, 0.273, 0.140),
    RAW["traffic-sign"]: (0.10, 0.40, 0.24), RAW["car"]: _CAR, RAW["moving-car"]: _CAR,
    RAW["truck"]: _CAR, RAW["other-vehicle"]: _CAR,
}
_MEDIAN_REAL = (0.05, 0.11)
#: real remission is stored in steps of 0.01
REMISSION_STEP = 0.01


def _remission_lut() -> np.ndarray:
    lut = np.full(260, 0.3, np.float64)  # [260]
    lut[list(_REMISSION_MEAN)] = list(_REMISSION_MEAN.values())
    lut.setflags(write=False)
    return lut


def _measured_luts() -> np.ndarray:
    lut = np.stack([np.full(260, _MEDIAN_REAL[0]), _remission_lut(), np.full(260, _MEDIAN_REAL[1])], axis=1)  # [260, 3]
    for raw, figures in _REMISSION_MEASURED.items():
        lut[raw] = figures
    lut.setflags(write=False)
    return lut


REMISSION_LUT: np.ndarray = _remission_lut()
#: [260, 3]: zero share, mean and std of the non-zero returns, per raw id
REMISSION_MEASURED: np.ndarray = _measured_luts()
REMISSION_MODELS = ("measured", "flat")
BEAM_LAYOUTS = ("uniform", "hdl64e")
#: Where the HDL-64E's upper block of lasers ends (degrees).
HDL64E_SPLIT_DEG = -8.33


def draw_remission(raw: np.ndarray, z: np.ndarray, model: str = "measured", noise: float = 0.05) -> np.ndarray:
    """Remission ``[N]`` in [0, 1] of points of raw ids ``raw [N]`` from standard normals ``z [N]``.

    ``measured``: by the quantile ``u`` of ``z``, a return reads 0 when ``u`` falls in the class's
    zero share, else the gamma distribution with the class's non-zero mean and std (skewed as
    real remission is), in steps of 0.01 as the real scans store it. ``flat``: the class mean +
    ``noise`` * z."""
    if model == "flat":
        return np.clip(REMISSION_LUT[raw] + noise * z, 0.0, 1.0)
    from scipy.special import gammaincinv, ndtr

    zero, m, s = REMISSION_MEASURED[raw].T  # [N] each
    u = ndtr(z)  # [N] in (0, 1)
    v = np.clip((u - zero) / (1.0 - zero), 1e-12, 1.0 - 1e-12)  # the quantile among the non-zero returns
    r = gammaincinv((m / s) ** 2, v) * (s * s / m)
    r = np.maximum(np.round(r / REMISSION_STEP) * REMISSION_STEP, REMISSION_STEP)  # a non-zero return reads >= 0.01
    return np.where(u < zero, 0.0, np.clip(r, 0.0, 1.0))


@dataclass
class LidarConfig(ConfigSection):
    """Simulated sensor (defaults: Velodyne HDL-64E as in KITTI).

    Attributes:
        beams: vertical channels, uniform from elev_max_deg down to elev_min_deg.
        azimuth_steps: horizontal samples per revolution.
        max_range / min_range: metres; farther/closer hits give no return.
        range_noise: Gaussian sigma (m) along the ray.
        remission: ``flat`` (class mean + Gaussian ``remission_noise``: the world the shipped
            model was trained in) or ``measured`` (per-class distributions of real scans,
            :func:`draw_remission`).
        layout: beam elevations, ``uniform`` or ``hdl64e`` (two blocks, as the real sensor).
        vegetation_depth: mean depth (m, exponential) a ray travels into foliage before it
            returns (0: foliage is a hard surface, as the first world; draws nothing).
        height: sensor height above the ground (m), KITTI 1.73.
    """

    beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.8
    azimuth_steps: int = 2000
    max_range: float = 120.0
    min_range: float = 1.0
    range_noise: float = 0.02
    remission_noise: float = 0.05
    remission: str = "flat"
    layout: str = "uniform"
    vegetation_depth: float = 0.0

    def __post_init__(self) -> None:
        if self.layout not in BEAM_LAYOUTS:
            raise InputError(f"lidar.layout must be one of {', '.join(BEAM_LAYOUTS)}, got {self.layout!r}")
        if self.remission not in REMISSION_MODELS:
            raise InputError(f"lidar.remission must be one of {', '.join(REMISSION_MODELS)}, got {self.remission!r}")
    height: float = KITTI_SENSOR_HEIGHT

    def elevations(self) -> np.ndarray:
        """[B] beam elevations in radians, descending: uniform, or (``layout`` ``hdl64e``) the
        HDL-64E's two blocks, the upper half of the beams at a third of the lower half's spacing
        down to ``HDL64E_SPLIT_DEG`` (64 beams: 1/3 deg above -8.33 deg, 1/2 deg below -8.83 deg)."""
        if self.layout == "uniform":
            return np.deg2rad(np.linspace(self.elev_max_deg, self.elev_min_deg, self.beams))
        upper = self.beams // 2
        top = np.linspace(self.elev_max_deg, HDL64E_SPLIT_DEG, upper)
        gap = (HDL64E_SPLIT_DEG - self.elev_min_deg) / max(self.beams - upper, 1)
        bottom = np.linspace(HDL64E_SPLIT_DEG - gap, self.elev_min_deg, self.beams - upper)
        return np.deg2rad(np.concatenate([top, bottom]))

    def azimuths(self) -> np.ndarray:
        """[A] column azimuths in radians, -pi + (a + 0.5) * 2 pi / A."""
        return -np.pi + (np.arange(self.azimuth_steps) + 0.5) * (2 * np.pi / self.azimuth_steps)

    def directions(self) -> np.ndarray:
        """[B * A, 3] unit ray directions in the sensor frame, beam-major (ray = b * A + a)."""
        el = self.elevations()[:, None]  # [B, 1]
        az = self.azimuths()[None, :]  # [1, A]
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                      np.sin(el) * np.ones_like(az)], axis=-1)  # [B, A, 3]
        return d.reshape(-1, 3)


@dataclass(frozen=True)
class RayHits:
    """Per-ray result of `raycast` (rays beam-major, length B * A).

    Attributes:
        range: [R] metres (inf where no return).  raw: [R] uint16 raw id.  inst: [R] uint16.
    """

    range: np.ndarray
    raw: np.ndarray
    inst: np.ndarray


def _bounding_spheres(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Centres [P, 3] and radii [P] over boxes, cylinders, ellipsoids (in that order)."""
    bc = (scene.box_lo + scene.box_hi) / 2  # [B, 3]
    br = np.linalg.norm(scene.box_hi - scene.box_lo, axis=1) / 2  # [B]
    c = scene.cyl
    cc = np.stack([c[:, 0], c[:, 1], (c[:, 3] + c[:, 4]) / 2], axis=1)  # [C, 3]
    cr = np.hypot(c[:, 2], (c[:, 4] - c[:, 3]) / 2)  # [C]
    e = scene.ell
    return (np.concatenate([bc, cc, e[:, :3]]),
            np.concatenate([br, cr, e[:, 3:6].max(axis=1) if len(e) else np.zeros(0)]))


def _candidate_pairs(centers_s: np.ndarray, radii: np.ndarray, cfg: LidarConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(ray [K], primitive [K]) pairs whose ray may hit the primitive's bounding sphere.

    centers_s are the sphere centres in the sensor frame [P, 3].
    """
    n_b, n_a = cfg.beams, cfg.azimuth_steps
    daz = 2 * np.pi / n_a
    elev = cfg.elevations()  # [B] descending
    dbeam = float(np.abs(np.diff(elev)).max()) if n_b > 1 else 0.0  # the widest gap (uniform: the spacing)
    dxy = np.hypot(centers_s[:, 0], centers_s[:, 1])  # [P]
    dist = np.linalg.norm(centers_s, axis=1)  # [P]
    r = radii * 1.02 + 1e-3
    visible = dist - r < cfg.max_range
    az = np.arctan2(centers_s[:, 1], centers_s[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        half_az = np.where(dxy > r, np.arcsin(np.clip(r / np.maximum(dxy, 1e-9), 0, 1)), np.pi)
        el = np.arctan2(centers_s[:, 2], dxy)
        half_el = np.where(dist > r, np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0, 1)), np.pi)
    c0 = np.floor((az - half_az + np.pi) / daz - 0.5 - 1).astype(np.int64)  # [P]
    c1 = np.ceil((az + half_az + np.pi) / daz - 0.5 + 1).astype(np.int64)
    ncol = np.minimum(c1 - c0 + 1, n_a)
    ncol[half_az >= np.pi] = n_a
    c0[half_az >= np.pi] = 0
    el_hi, el_lo = el + half_el + dbeam / 2, el - half_el - dbeam / 2
    b0 = (elev[None, :] > el_hi[:, None]).sum(axis=1)  # first beam below el_hi
    b1 = (elev[None, :] >= el_lo[:, None]).sum(axis=1) - 1
    nbeam = np.maximum(b1 - b0 + 1, 0)
    n = np.where(visible, ncol * nbeam, 0)  # [P]
    total = int(n.sum())
    pid = np.repeat(np.arange(len(n)), n)  # [K]
    start = np.cumsum(n) - n
    local = np.arange(total) - np.repeat(start, n)  # [K]
    nb = nbeam[pid]
    col = (c0[pid] + local // nb) % n_a
    beam = b0[pid] + local % nb
    return beam * n_a + col, pid


def _t_boxes(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Slab test: entry distance of rays (o, d [K, 3]) into boxes lo/hi [K, 3]; inf on miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d  # [K, 3]
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    tmin = np.fmax.reduce(np.fmin(t1, t2), axis=1)  # [K]
    tmax = np.fmin.reduce(np.fmax(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def _t_cylinders(o: np.ndarray, d: np.ndarray, cyl: np.ndarray) -> np.ndarray:
    """Vertical cylinders cyl [K, 5] (cx, cy, r, z0, z1): side wall and caps; inf on miss."""
    ox, oy = o[0] - cyl[:, 0], o[1] - cyl[:, 1]  # [K]
    r, z0, z1 = cyl[:, 2], cyl[:, 3], cyl[:, 4]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox ** 2 + oy ** 2 - r ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-b - np.sqrt(disc)) / (2 * a)
        zs = o[2] + ts * d[:, 2]
        side = (disc >= 0) & (a > 1e-12) & (ts > 0) & (zs >= z0) & (zs <= z1)
        t = np.where(side, ts, np.inf)
        for zc in (z0, z1):
            tc = (zc - o[2]) / d[:, 2]
            px, py = ox + tc * d[:, 0], oy + tc * d[:, 1]
            cap = (tc > 0) & (px * px + py * py <= r * r)
            t = np.where(cap & (tc < t), tc, t)
    return t


def _t_ellipsoids(o: np.ndarray, d: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """Axis-aligned ellipsoids ell [K, 6] (centre, radii): first intersection; inf on miss."""
    oc = (o - ell[:, :3]) / ell[:, 3:6]  # [K, 3]
    dd = d / ell[:, 3:6]  # [K, 3]
    a = (dd * dd).sum(1)
    b = 2 * (oc * dd).sum(1)
    c = (oc * oc).sum(1) - 1
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def raycast(scene: Scene, pose: np.ndarray, cfg: LidarConfig) -> RayHits:
    """Cast all B * A rays of the sensor at world pose [4, 4]; nearest hit wins.

    Returns per-ray ranges (inf = no return within [min_range, max_range]) with raw/instance ids.
    """
    rot, o = pose[:3, :3], pose[:3, 3]
    dirs_s = cfg.directions()  # [R, 3] sensor frame
    dirs = np.einsum("rj,ij->ri", dirs_s, rot)  # [R, 3] world frame
    n_rays = len(dirs)
    # ground plane z = 0
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -o[2] / dirs[:, 2], np.inf)  # [R]
    centers, radii = _bounding_spheres(scene)
    n_box, n_cyl = len(scene.box_lo), len(scene.cyl)
    ray, pid = _candidate_pairs((centers - o) @ rot, radii, cfg)  # sensor-frame centres
    t = np.full(len(ray), np.inf)  # [K]
    m = pid < n_box
    if m.any():
        t[m] = _t_boxes(o, dirs[ray[m]], scene.box_lo[pid[m]], scene.box_hi[pid[m]])
    m = (pid >= n_box) & (pid < n_box + n_cyl)
    if m.any():
        t[m] = _t_cylinders(o, dirs[ray[m]], scene.cyl[pid[m] - n_box])
    m = pid >= n_box + n_cyl
    if m.any():
        t[m] = _t_ellipsoids(o, dirs[ray[m]], scene.ell[pid[m] - n_box - n_cyl])
    hit = t < t_ground[ray]
    ray, pid, t = ray[hit], pid[hit], t[hit]
    t_best = t_ground.copy()
    np.minimum.at(t_best, ray, t)
    win = t == t_best[ray]
    n_prim = len(radii)
    p_best = np.full(n_rays, n_prim, np.int64)  # n_prim = ground
    np.minimum.at(p_best, ray[win], pid[win])
    raw_all = np.concatenate([scene.box_raw, scene.cyl_raw, scene.ell_raw, [0]]).astype(np.uint16)
    inst_all = np.concatenate([scene.box_inst, scene.cyl_inst, scene.ell_inst, [0]]).astype(np.uint16)
    raw = raw_all[p_best]  # [R]
    inst = inst_all[p_best]
    ground = p_best == n_prim
    if ground.any():
        xy = o[:2] + dirs[ground, :2] * t_best[ground, None]  # [G, 2]
        raw[ground] = scene.ground_label(xy)
    valid = (t_best >= cfg.min_range) & (t_best <= cfg.max_range)
    return RayHits(np.where(valid, t_best, np.inf), raw, inst)


def simulate_scan(scene: Scene, pose: np.ndarray, cfg: LidarConfig, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One sweep: (scan [N, 4] float32 x, y, z, remission in the sensor frame,
    label [N] uint32 raw semantic | instance << 16). Rays without a return are dropped."""
    hits = raycast(scene, pose, cfg)
    keep = np.isfinite(hits.range)  # [R]
    rng_m = hits.range[keep] + rng.normal(0.0, cfg.range_noise, int(keep.sum()))  # [N]
    raw = hits.raw[keep]
    if cfg.vegetation_depth > 0:  # foliage is porous: a ray ends somewhere inside the crown or hedge
        veg = raw == RAW["vegetation"]
        rng_m[veg] += rng.exponential(cfg.vegetation_depth, int(veg.sum()))
    pts = cfg.directions()[keep] * rng_m[:, None]  # [N, 3]
    rem = draw_remission(raw, rng.normal(0.0, 1.0, len(raw)), cfg.remission, cfg.remission_noise)  # [N]
    scan = np.concatenate([pts, rem[:, None]], axis=1).astype(np.float32)  # [N, 4]
    label = raw.astype(np.uint32) | (hits.inst[keep].astype(np.uint32) << 16)  # [N]
    return scan, label
