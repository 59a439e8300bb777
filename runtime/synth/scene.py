"""Deterministic procedural street scenes, represented analytically.

A scene is a set of primitives in a world frame (x along the road, y to the left, z up, ground
at z = 0): axis-aligned boxes (buildings, fences, vehicles, bikes, sign plates), vertical
cylinders (poles, trunks, people, riders), axis-aligned ellipsoids (tree crowns, bushes) and
labelled rectangles of the ground plane (road, lane marking, parking, sidewalk, terrain,
other-ground). Every primitive carries a RAW SemanticKITTI id and an instance id, so the
simulated LiDAR (lidar.py) can ray-cast them with true occlusion and write SemanticKITTI labels.

Boxes may move (velocity in m/s; raw ids 252+ for moving classes); `Scene.at(t)` places them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..io.poses import rotation_rpy
from ..sensor_frame import KITTI_SENSOR_HEIGHT

# raw SemanticKITTI ids used by the generator
RAW = {
    "car": 10, "bicycle": 11, "motorcycle": 15, "truck": 18, "other-vehicle": 20, "person": 30,
    "bicyclist": 31, "road": 40, "parking": 44, "sidewalk": 48, "other-ground": 49,
    "building": 50, "fence": 51, "lane-marking": 60, "vegetation": 70, "trunk": 71,
    "terrain": 72, "pole": 80, "traffic-sign": 81, "moving-car": 252,
}

SYNTH_CLASSES: tuple[str, ...] = (
    "road", "sidewalk", "parking", "terrain", "other-ground", "building", "fence", "vegetation",
    "trunk", "pole", "traffic-sign", "car", "truck", "other-vehicle", "bicycle", "motorcycle",
    "person", "bicyclist",
)
"""Learning-class names every 100-frame synthetic sequence contains."""


@dataclass(frozen=True)
class Scene:
    """Analytic primitives of one scene (world frame, metres).

    Attributes:
        box_lo, box_hi: [B, 3] box corners at t = 0.   box_vel: [B, 3] m/s.
        box_raw, box_inst: [B] raw id / instance id.
        cyl: [C, 5] (cx, cy, radius, z0, z1) vertical cylinders.   cyl_raw, cyl_inst: [C].
        ell: [E, 6] (cx, cy, cz, rx, ry, rz) axis-aligned ellipsoids.   ell_raw, ell_inst: [E].
        ground_rects: [G, 4] (x0, x1, y0, y1) labelled ground rectangles; later rows win.
        ground_raw: [G] raw id per rectangle.   ground_default: raw id elsewhere on z = 0.
    """

    box_lo: np.ndarray
    box_hi: np.ndarray
    box_vel: np.ndarray
    box_raw: np.ndarray
    box_inst: np.ndarray
    cyl: np.ndarray
    cyl_raw: np.ndarray
    cyl_inst: np.ndarray
    ell: np.ndarray
    ell_raw: np.ndarray
    ell_inst: np.ndarray
    ground_rects: np.ndarray
    ground_raw: np.ndarray
    ground_default: int = RAW["terrain"]

    def at(self, t: float) -> "Scene":
        """The scene at time t seconds (moving boxes displaced by velocity * t)."""
        if not np.any(self.box_vel):
            return self
        shift = self.box_vel * t  # [B, 3]
        return replace(self, box_lo=self.box_lo + shift, box_hi=self.box_hi + shift)

    def ground_label(self, xy: np.ndarray) -> np.ndarray:
        """Raw ground id at [N, 2] positions on z = 0 -> [N] uint16."""
        out = np.full(len(xy), self.ground_default, np.uint16)  # [N]
        for (x0, x1, y0, y1), raw in zip(self.ground_rects, self.ground_raw):
            m = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
            out[m] = raw
        return out


class SceneBuilder:
    """Collects primitives, then `build()` returns an immutable Scene."""

    def __init__(self, ground_default: int = RAW["terrain"]) -> None:
        self._boxes: list[tuple[float, ...]] = []
        self._cyls: list[tuple[float, ...]] = []
        self._ells: list[tuple[float, ...]] = []
        self._ground: list[tuple[float, ...]] = []
        self._ground_default = ground_default
        self._next_inst = 1

    def new_instance(self) -> int:
        """A fresh instance id (for 'thing' classes)."""
        self._next_inst += 1
        return self._next_inst - 1

    def box(self, lo: tuple[float, float, float], hi: tuple[float, float, float], raw: int,
            inst: int = 0, vel: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self._boxes.append((*lo, *hi, *vel, raw, inst))

    def cylinder(self, cx: float, cy: float, r: float, z0: float, z1: float, raw: int,
                 inst: int = 0) -> None:
        self._cyls.append((cx, cy, r, z0, z1, raw, inst))

    def ellipsoid(self, c: tuple[float, float, float], radii: tuple[float, float, float],
                  raw: int, inst: int = 0) -> None:
        self._ells.append((*c, *radii, raw, inst))

    def ground(self, x0: float, x1: float, y0: float, y1: float, raw: int) -> None:
        self._ground.append((x0, x1, y0, y1, raw))

    def build(self) -> Scene:
        b = np.array(self._boxes, np.float64).reshape(-1, 11)  # [B, 11]
        c = np.array(self._cyls, np.float64).reshape(-1, 7)  # [C, 7]
        e = np.array(self._ells, np.float64).reshape(-1, 8)  # [E, 8]
        g = np.array(self._ground, np.float64).reshape(-1, 5)  # [G, 5]
        return Scene(
            box_lo=b[:, 0:3], box_hi=b[:, 3:6], box_vel=b[:, 6:9],
            box_raw=b[:, 9].astype(np.uint16), box_inst=b[:, 10].astype(np.uint16),
            cyl=c[:, :5], cyl_raw=c[:, 5].astype(np.uint16), cyl_inst=c[:, 6].astype(np.uint16),
            ell=e[:, :6], ell_raw=e[:, 6].astype(np.uint16), ell_inst=e[:, 7].astype(np.uint16),
            ground_rects=g[:, :4], ground_raw=g[:, 4].astype(np.uint16),
            ground_default=self._ground_default,
        )


@dataclass(frozen=True)
class EgoPath:
    """Ego trajectory along the road: x = start_x + speed * t, y = lane_y + amp sin(2 pi x / period).

    Attributes are metres, m/s; the sensor rides at `height` above the ground.
    """

    start_x: float
    lane_y: float
    speed: float
    amp: float
    period: float
    height: float = KITTI_SENSOR_HEIGHT

    def poses(self, times: np.ndarray, seed: int = 0, tilt_deg: float = 0.3) -> np.ndarray:
        """World-frame LiDAR poses [M, 4, 4] at `times` (yaw follows the path tangent, small
        deterministic roll/pitch wobble of +-tilt_deg)."""
        t = np.asarray(times, np.float64)  # [M]
        x = self.start_x + self.speed * t
        w = 2 * np.pi / self.period
        y = self.lane_y + self.amp * np.sin(w * x)
        yaw = np.arctan(self.amp * w * np.cos(w * x))  # [M]
        rng = np.random.default_rng([seed, 7])
        phase = rng.uniform(0, 2 * np.pi, 2)
        roll = np.deg2rad(tilt_deg) * np.sin(0.9 * t + phase[0])
        pitch = np.deg2rad(tilt_deg) * np.sin(0.7 * t + phase[1])
        poses = np.tile(np.eye(4), (len(t), 1, 1))  # [M, 4, 4]
        poses[:, :3, :3] = rotation_rpy(roll, pitch, yaw)
        poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = x, y, self.height
        return poses
