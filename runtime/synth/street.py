"""The street generator: a deterministic procedural street (:class:`SceneConfig` ->
:class:`~.scene.Scene` + the ego path), with every class of ``SYNTH_CLASSES`` near the start.

Road with lane markings, parking bands, sidewalks (raised by ``curb_height``), terrain,
other-ground driveways, buildings (or lots of shrubs and trees), fences, trees, bushes, hedges,
poles, traffic signs, parked and moving vehicles, bicycles, people and bicyclists. The options
added after the first world draw nothing at their defaults, so its scenes keep their bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config_base import ConfigSection
from .scene import RAW, EgoPath, Scene, SceneBuilder


@dataclass
class SceneConfig(ConfigSection):
    """Procedural street parameters (ranges are sampled per seed).

    Attributes:
        seed: scene seed.   length: metres of road the ego drives (the scene adds `margin`
        on both ends).   *_per_100m: mean object counts per 100 m and side.
        curb_height: the sidewalks stand this high above the road (m; 0: one flat ground, as
            the first world).   hedges_per_100m: hedges (rows of vegetation ellipsoids) on the terrain band.
        vegetation_lots: the share of building lots that hold shrubs and trees instead.
        These three draw nothing at 0, so the scene keeps its bytes.
    """

    seed: int = 0
    length: float = 100.0
    margin: float = 80.0
    road_half_width: tuple[float, float] = (3.5, 5.0)
    sidewalk_width: tuple[float, float] = (2.0, 4.0)
    terrain_width: tuple[float, float] = (1.0, 6.0)
    building_height: tuple[float, float] = (4.0, 16.0)
    speed: tuple[float, float] = (7.0, 11.0)
    trees_per_100m: float = 6.0
    poles_per_100m: float = 4.0
    parked_cars_per_100m: float = 5.0
    people_per_100m: float = 3.0
    moving_cars: int = 2
    curb_height: float = 0.0
    hedges_per_100m: float = 0.0
    vegetation_lots: float = 0.0


@dataclass
class _Ctx:
    b: SceneBuilder
    rng: np.random.Generator
    w: float  # road half width
    park: float  # parking band width (both sides)
    sw: float  # sidewalk width
    terr: float  # terrain width
    x0: float
    x1: float
    occupied: list[tuple[float, float, float, float]] = field(default_factory=list)

    @property
    def side_in(self) -> float:  # |y| where the sidewalk starts
        return self.w + self.park

    @property
    def building_y(self) -> float:
        return self.w + self.park + self.sw + self.terr

    def free(self, x0: float, x1: float, y0: float, y1: float) -> bool:
        """Reserve a footprint if it overlaps nothing placed so far."""
        for a0, a1, b0, b1 in self.occupied:
            if x0 < a1 and a0 < x1 and y0 < b1 and b0 < y1:
                return False
        self.occupied.append((x0, x1, y0, y1))
        return True


def _vehicle(ctx: _Ctx, kind: str, x: float, y: float, moving_vel: float = 0.0) -> bool:
    """Place a vehicle centred at (x, y), long axis along x. Two boxes (body + cabin) for cars."""
    r = ctx.rng
    dims = {"car": (r.uniform(3.9, 4.7), r.uniform(1.7, 1.9), r.uniform(1.4, 1.6)),
            "truck": (r.uniform(6.0, 9.0), r.uniform(2.3, 2.5), r.uniform(2.8, 3.5)),
            "other-vehicle": (r.uniform(10.0, 12.5), 2.5, r.uniform(3.0, 3.3)),
            "motorcycle": (r.uniform(1.9, 2.2), 0.7, r.uniform(1.1, 1.3)),
            "bicycle": (r.uniform(1.6, 1.8), 0.45, r.uniform(0.95, 1.1))}[kind]
    length, width, height = dims
    if moving_vel == 0.0 and not ctx.free(x - length / 2 - 0.3, x + length / 2 + 0.3,
                                          y - width / 2 - 0.2, y + width / 2 + 0.2):
        return False
    raw = RAW["moving-car"] if moving_vel else RAW[kind]
    inst = ctx.b.new_instance()
    vel = (moving_vel, 0.0, 0.0)
    lo = (x - length / 2, y - width / 2)
    hi = (x + length / 2, y + width / 2)
    if kind == "car":
        ctx.b.box((lo[0], lo[1], 0.25), (hi[0], hi[1], 0.95), raw, inst, vel)
        cab0 = lo[0] + 0.2 * length
        ctx.b.box((cab0, lo[1] + 0.1, 0.95), (cab0 + 0.55 * length, hi[1] - 0.1, height), raw, inst, vel)
    elif kind == "truck":
        cab = 2.0
        ctx.b.box((hi[0] - cab, lo[1], 0.4), (hi[0], hi[1], height * 0.85), raw, inst, vel)
        ctx.b.box((lo[0], lo[1], 0.8), (hi[0] - cab - 0.3, hi[1], height), raw, inst, vel)
    else:
        z0 = 0.3 if kind in ("other-vehicle", "motorcycle", "bicycle") else 0.25
        ctx.b.box((lo[0], lo[1], z0), (hi[0], hi[1], height), raw, inst, vel)
        if kind in ("motorcycle", "bicycle"):  # wheels touch the ground: a low thin box
            ctx.b.box((lo[0], y - 0.05, 0.0), (hi[0], y + 0.05, z0), raw, inst, vel)
    return True


def _person(ctx: _Ctx, x: float, y: float) -> bool:
    if not ctx.free(x - 0.4, x + 0.4, y - 0.4, y + 0.4):
        return False
    r = ctx.rng.uniform(0.22, 0.28)
    ctx.b.cylinder(x, y, r, 0.0, ctx.rng.uniform(1.6, 1.85), RAW["person"], ctx.b.new_instance())
    return True


def _bicyclist(ctx: _Ctx, x: float, y: float) -> bool:
    if not ctx.free(x - 1.1, x + 1.1, y - 0.5, y + 0.5):
        return False
    inst = ctx.b.new_instance()
    ctx.b.box((x - 0.85, y - 0.2, 0.0), (x + 0.85, y + 0.2, 1.0), RAW["bicyclist"], inst)
    ctx.b.cylinder(x - 0.1, y, 0.22, 1.0, ctx.rng.uniform(1.7, 1.85), RAW["bicyclist"], inst)
    return True


def _tree(ctx: _Ctx, x: float, y: float) -> bool:
    r = ctx.rng
    if not ctx.free(x - 0.5, x + 0.5, y - 0.5, y + 0.5):
        return False
    h = r.uniform(2.0, 4.0)
    ctx.b.cylinder(x, y, r.uniform(0.15, 0.3), 0.0, h + 0.5, RAW["trunk"])
    rad = r.uniform(1.5, 3.0)
    ctx.b.ellipsoid((x, y, h + rad * 0.8), (rad, rad, rad * r.uniform(0.7, 1.0)), RAW["vegetation"])
    return True


def _pole(ctx: _Ctx, x: float, y: float, sign: bool) -> bool:
    if not ctx.free(x - 0.3, x + 0.3, y - 0.3, y + 0.3):
        return False
    r = ctx.rng
    if sign:
        top = r.uniform(2.6, 3.2)
        ctx.b.cylinder(x, y, 0.05, 0.0, top, RAW["pole"])
        half = r.uniform(0.3, 0.45)
        ctx.b.box((x - 0.04 - 0.06, y - half, top - 2 * half), (x - 0.06 + 0.04, y + half, top),
                  RAW["traffic-sign"])
    else:
        ctx.b.cylinder(x, y, r.uniform(0.08, 0.15), 0.0, r.uniform(5.0, 8.0), RAW["pole"])
    return True


def _side_y(ctx: _Ctx, side: int, band: str) -> float:
    """A y inside a lateral band ('park', 'sidewalk', 'terrain') on side +1 (left) / -1 (right)."""
    lo, hi = {"park": (ctx.w, ctx.w + ctx.park),
              "sidewalk": (ctx.side_in + 0.5, ctx.side_in + ctx.sw - 0.5),
              "terrain": (ctx.side_in + ctx.sw + 0.7, ctx.building_y - 0.7)}[band]
    if hi <= lo:
        hi = lo
    return side * float(ctx.rng.uniform(lo, hi)) if band != "park" else side * (lo + hi) / 2


def _ground(ctx: _Ctx, cfg: SceneConfig) -> list[tuple[int, float, float]]:
    """Road, lane marking, parking patches, sidewalks, other-ground patches; the parking patches."""
    rng, b, x0, x1, w = ctx.rng, ctx.b, ctx.x0, ctx.x1, ctx.w
    b.ground(x0, x1, -w - ctx.park, w + ctx.park, RAW["road"])
    for xs in np.arange(x0, x1, 6.0):
        b.ground(xs, xs + 3.0, -0.08, 0.08, RAW["lane-marking"])
    for side in (1, -1):
        ys = sorted((side * ctx.side_in, side * (ctx.side_in + ctx.sw)))
        b.ground(x0, x1, ys[0], ys[1], RAW["sidewalk"])
    parking: list[tuple[int, float, float]] = [(1, 8.0, 30.0)]  # guaranteed, left side
    xs = 35.0
    while xs < x1:
        if rng.random() < 0.5:
            ln = float(rng.uniform(15, 40))
            parking.append((int(rng.choice([1, -1])), xs, xs + ln))
            xs += ln
        xs += float(rng.uniform(10, 40))
    for side, a, e in parking:
        ys = sorted((side * ctx.w, side * (ctx.w + ctx.park)))
        b.ground(a, e, ys[0], ys[1], RAW["parking"])
    og: list[tuple[int, float, float]] = [(-1, 12.0, 18.0)]  # guaranteed driveway, right side
    for xs in rng.uniform(x0, x1, int(cfg.length / 40) + 2):
        og.append((int(rng.choice([1, -1])), float(xs), float(xs + rng.uniform(4, 10))))
    for side, a, e in og:
        ys = sorted((side * (ctx.side_in + ctx.sw), side * ctx.building_y))
        b.ground(a, e, ys[0], ys[1], RAW["other-ground"])
    return parking


def _buildings(ctx: _Ctx, cfg: SceneConfig) -> None:
    """Buildings and fences along both sides, and a fence close to the start."""
    rng, b, x0, x1 = ctx.rng, ctx.b, ctx.x0, ctx.x1
    hmin, hmax = cfg.building_height
    for side in (1, -1):
        xs = x0 + float(rng.uniform(0, 10))
        while xs < x1:
            ln = float(rng.uniform(8, 30))
            depth = float(rng.uniform(8, 15))
            yb = ctx.building_y + float(rng.uniform(0, 2))
            ys = sorted((side * yb, side * (yb + depth)))
            height = float(rng.uniform(hmin, hmax))
            if cfg.vegetation_lots > 0 and rng.random() < cfg.vegetation_lots:  # a lot of trees and hedges
                _foliage(ctx, xs, xs + ln, side * (yb + 1.5), (1.2, 3.0), (2.0, 6.0))
            else:
                b.box((xs, ys[0], 0.0), (xs + ln, ys[1], height), RAW["building"])
            xs += ln
            gap = float(rng.uniform(2, 12))
            if gap > 4 or rng.random() < 0.3:  # fence across the gap
                yf = side * (ctx.building_y - 0.3)
                b.box((xs, yf - 0.06, 0.0), (xs + gap, yf + 0.06, float(rng.uniform(1.0, 2.0))),
                      RAW["fence"])
            xs += gap
    # guaranteed fence close to the start
    yf = -(ctx.side_in + ctx.sw + 0.3)
    b.box((4.0, yf - 0.06, 0.0), (16.0, yf + 0.06, 1.4), RAW["fence"])


def _guaranteed_objects(ctx: _Ctx) -> float:
    """One instance of every class within the first 45 m ahead of the start; the parking lane's y."""
    left_park = ctx.w + ctx.park / 2
    _vehicle(ctx, "car", 11.0, left_park)
    _vehicle(ctx, "motorcycle", 16.0, left_park)
    _vehicle(ctx, "truck", 24.0, left_park)
    _vehicle(ctx, "other-vehicle", 40.0, left_park + 0.0)
    _vehicle(ctx, "bicycle", 9.0, -(ctx.side_in + 0.6))
    _person(ctx, 13.0, -(ctx.side_in + 1.2))
    _bicyclist(ctx, 20.0, -(ctx.w - 0.4))
    _pole(ctx, 7.0, -(ctx.side_in + 0.3), sign=True)
    _pole(ctx, 18.0, ctx.side_in + 0.3, sign=False)
    _tree(ctx, 26.0, -(ctx.side_in + ctx.sw + min(1.0, ctx.terr / 2)))
    return left_park


def _random_objects(ctx: _Ctx, cfg: SceneConfig, parking: list[tuple[int, float, float]], left_park: float) -> None:
    """Trees, bushes, poles, parked vehicles, people and bicycles along the whole scene."""
    rng, b, x0, x1 = ctx.rng, ctx.b, ctx.x0, ctx.x1
    span = x1 - x0

    def count(rate: float) -> int:
        return int(rng.poisson(rate * span / 100.0))

    for _ in range(count(cfg.trees_per_100m) * 2):
        side = int(rng.choice([1, -1]))
        band = "terrain" if ctx.terr > 1.6 and rng.random() < 0.6 else "sidewalk"
        _tree(ctx, float(rng.uniform(x0, x1)), _side_y(ctx, side, band))
    for _ in range(count(cfg.trees_per_100m)):  # bushes on terrain
        side = int(rng.choice([1, -1]))
        y = side * (ctx.side_in + ctx.sw + ctx.terr / 2)
        x = float(rng.uniform(x0, x1))
        rad = float(rng.uniform(0.5, min(1.5, max(0.5, ctx.terr / 2))))
        if ctx.free(x - rad, x + rad, y - rad, y + rad):
            b.ellipsoid((x, y, rad * 0.5), (rad, rad, rad * 0.8), RAW["vegetation"])
    for _ in range(count(cfg.poles_per_100m) * 2):
        side = int(rng.choice([1, -1]))
        _pole(ctx, float(rng.uniform(x0, x1)), side * (ctx.side_in + 0.3), sign=rng.random() < 0.4)
    for side, a, e in parking:
        xs = a + float(rng.uniform(0.5, 3))
        while xs < e - 2.5:
            kind = str(rng.choice(["car", "car", "car", "car", "truck", "motorcycle", "other-vehicle"]))
            if rng.random() < min(1.0, cfg.parked_cars_per_100m / 6.0):
                _vehicle(ctx, kind, xs + 2.5, side * left_park)
            xs += float(rng.uniform(5.5, 9.0))
    for _ in range(count(cfg.people_per_100m) * 2):
        side = int(rng.choice([1, -1]))
        x = float(rng.uniform(x0, x1))
        u = rng.random()
        if u < 0.6:
            _person(ctx, x, _side_y(ctx, side, "sidewalk"))
        elif u < 0.8:
            _vehicle(ctx, "bicycle", x, _side_y(ctx, side, "sidewalk"))
        else:
            _bicyclist(ctx, x, -(ctx.w - 0.4))


def _ego_and_traffic(ctx: _Ctx, cfg: SceneConfig) -> EgoPath:
    """The ego path and the moving cars (one ahead in the ego lane, the others oncoming)."""
    rng, w = ctx.rng, ctx.w
    speed = float(rng.uniform(*cfg.speed))
    ego = EgoPath(start_x=0.0, lane_y=-w / 2, speed=speed, amp=float(rng.uniform(0.1, 0.3)),
                  period=float(rng.uniform(60, 150)))
    for k in range(cfg.moving_cars):
        if k == 0:
            _vehicle(ctx, "car", float(rng.uniform(14, 22)), -w / 2, moving_vel=speed)
        else:
            _vehicle(ctx, "car", float(rng.uniform(30, cfg.length + 40)), w / 2,
                     moving_vel=-float(rng.uniform(6, 12)))
    return ego


def generate_scene(cfg: SceneConfig) -> tuple[Scene, EgoPath]:
    """Build the scene and the ego path of `cfg.seed` (deterministic).

    The first 45 m ahead of the start hold one instance of every class of SYNTH_CLASSES close
    to the road, so even a short sequence sees most classes.
    """
    rng = np.random.default_rng(cfg.seed)
    w = float(rng.uniform(*cfg.road_half_width))
    ctx = _Ctx(SceneBuilder(), rng, w, 2.5, float(rng.uniform(*cfg.sidewalk_width)),
               float(rng.uniform(*cfg.terrain_width)), -cfg.margin, cfg.length + cfg.margin)
    parking = _ground(ctx, cfg)
    _buildings(ctx, cfg)
    left_park = _guaranteed_objects(ctx)
    _random_objects(ctx, cfg, parking, left_park)
    ego = _ego_and_traffic(ctx, cfg)
    _curbs_and_hedges(ctx, cfg)
    return ctx.b.build(), ego


def _foliage(ctx: _Ctx, x0: float, x1: float, y: float, radius: tuple[float, float], top: tuple[float, float]) -> None:
    """A row of overlapping vegetation ellipsoids from x0 to x1 around y (a hedge, a lot of
    shrubs and trees): blobby, unlike the planar walls of buildings and fences."""
    rng, x = ctx.rng, x0
    while x < x1:
        r = float(rng.uniform(*radius))
        h = float(rng.uniform(*top))
        ctx.b.ellipsoid((x + r, y + float(rng.uniform(-0.3, 0.3)) * r, h / 2), (r * 1.2, r, h / 2), RAW["vegetation"])
        x += r * float(rng.uniform(1.0, 1.8))


def _curbs_and_hedges(ctx: _Ctx, cfg: SceneConfig) -> None:
    """Raised sidewalks (one box per side) and hedges along the terrain band."""
    b, rng = ctx.b, ctx.rng
    for side in (1, -1):
        if cfg.curb_height > 0:  # 10 m boxes: each one's bounding sphere keeps the ray culling tight
            ys = sorted((side * ctx.side_in, side * (ctx.side_in + ctx.sw)))
            for xs in np.arange(ctx.x0, ctx.x1, 10.0):
                b.box((float(xs), ys[0], 0.0), (float(min(xs + 10.0, ctx.x1)), ys[1], cfg.curb_height), RAW["sidewalk"])
        if cfg.hedges_per_100m <= 0:
            continue
        for _ in range(int(rng.poisson(cfg.hedges_per_100m * (ctx.x1 - ctx.x0) / 100.0))):
            x, ln = float(rng.uniform(ctx.x0, ctx.x1)), float(rng.uniform(2.0, 12.0))
            depth, height = float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.8, 2.2))
            yc = side * (ctx.side_in + ctx.sw + max(ctx.terr, depth) / 2)
            if ctx.free(x, x + ln, yc - depth / 2, yc + depth / 2):
                _foliage(ctx, x, x + ln, yc, (depth / 2, depth / 2), (height, height))
