"""Ground truth by aggregating labelled sweeps (paper, "Panoramic settings").

Per sequence:

1. Every labelled sweep is moved into the world frame with its LiDAR pose (inv(Tr) @ P @ Tr).
   Static points form one world map, thinned to one point per `map_voxel` cell. Points of moving
   classes (raw 252-259) are kept only for their own frame, so moving objects do not smear; the
   frame's own sweep is always added unthinned, so the GT holds every input voxel.
2. Free space: for every sweep, rays from the sensor origin to (a rotating subset of) its hits are
   sampled every `ray_step` (<= half a 0.2 m voxel) up to half a voxel before the hit, marking a
   world-aligned `free_voxel` grid as observed-free.
3. For every `every`-th frame: the map (plus the frame's own moving points) is moved into the
   frame's LiDAR coordinates and voxelized into V_pano at 0.2 m (majority raw label per voxel);
   V_kitti is its front half (x >= 0). A voxel is *invalid* (never observed) when it is neither
   occupied nor observed-free (its centre looked up in the world free grid), or when only
   unlabeled points fell into it. The points within V_sphere (60 m) are saved for training.

Outputs (atomic), for frame FFFFFF of sequence SS:
  sequences/SS/voxels/FFFFFF.{bin,label,invalid}       V_kitti 256x256x32
  sequences/SS/voxels_pano/FFFFFF.{bin,label,invalid}  V_pano 512x256x32
  sequences/SS/gt_points/FFFFFF.npz                    points [N,3] float32 (LiDAR frame),
                                                       labels [N] uint8 (learning classes),
                                                       raw_labels [N] uint16
`.bin` is the occupancy of the frame's own scan (the SSC input), `.label` uint16 raw ids,
`.invalid` bit-packed. `.occluded` is not produced (SSCBench-KITTI360 has none either).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config_base import ConfigSection
from ..errors import InputError
from ..io import classes, kitti, npz, ssc
from ..io.files import atomic_write_bytes
from ..io.poses import transform_points
from ..io.ssc import V_KITTI, V_PANO, Volume
from ..sparse.voxelize import grid_cells


@dataclass(frozen=True)
class GroundTruthConfig(ConfigSection):
    """Ground-truth generation settings (``to_dict`` / ``from_dict``; unknown keys refused).

    Attributes:
        every: write SSC files for frames whose index is a multiple of `every` (KITTI: 5).
        volumes: subset of ("kitti", "pano").
        sphere_radius: V_sphere radius in metres (paper: 60 m) of the saved points.
        map_voxel: thinning cell (m) of the aggregated world map.
        ray_step: free-space sampling step along a ray (m), <= voxel / 2.
        ray_stride: trace every ray_stride-th hit of each sweep (offset rotates per sweep).
        free_voxel: cell size (m) of the world-aligned free-space grid.
        max_ray_range: longest ray traced for free space (m).
        max_free_cells: refuse (InputError) a free grid larger than this many cells.
        write_points: also write gt_points/FFFFFF.npz.
    """

    every: int = 5
    volumes: tuple[str, ...] = ("kitti", "pano")
    sphere_radius: float = ssc.V_SPHERE_RADIUS
    map_voxel: float = 0.1
    ray_step: float = 0.1
    ray_stride: int = 8
    free_voxel: float = 0.2
    max_ray_range: float = 80.0
    max_free_cells: int = 1_500_000_000
    write_points: bool = True

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"--every must be >= 1, got {self.every}")
        for v in self.volumes:
            ssc.get_volume(v)


@dataclass(frozen=True)
class WorldMap:
    """Aggregated labelled sweeps.

    Attributes:
        points: [N, 3] float32 static map points (world frame).  raw: [N] uint16 raw ids.
        moving_points: per frame, [K, 3] float32 of its moving-class points (sensor frame).
        moving_raw: per frame, [K] uint16.
    """

    points: np.ndarray
    raw: np.ndarray
    moving_points: tuple[np.ndarray, ...]
    moving_raw: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class FreeSpace:
    """World-aligned boolean grid of observed-free cells (origin [3], cell size, grid [X, Y, Z])."""

    origin: np.ndarray
    voxel: float
    grid: np.ndarray

    def lookup(self, points_world: np.ndarray) -> np.ndarray:
        """[N] bool: True where the cell containing each [N, 3] point was observed free."""
        ijk, inside = grid_cells(points_world, self.origin, self.voxel, self.grid.shape)  # [N, 3], [N]
        out = np.zeros(len(points_world), bool)
        i = ijk[inside]
        out[inside] = self.grid[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def lookup_volume(self, pose: np.ndarray, volume: Volume) -> np.ndarray:
        """[X, Y, Z] bool: observed-free flag at every voxel centre of `volume` placed at the
        sensor pose [4, 4]. Separable: centre = base + i a + j b + k c, so no [X*Y*Z, 3] matmul."""
        rot, t = pose[:3, :3], pose[:3, 3]
        v = volume.voxel_size
        base = (rot @ np.asarray(volume.origin) + t - self.origin) / self.voxel  # [3] cell units
        steps = [(np.arange(n) + 0.5)[:, None] * (rot[:, d] * v / self.voxel)[None, :]
                 for d, n in enumerate(volume.shape)]  # 3 x [n_d, 3]
        flat = np.zeros(volume.shape, np.int64)
        inside = np.ones(volume.shape, bool)
        for axis in range(3):
            f = (base[axis] + steps[0][:, axis, None, None] + steps[1][None, :, axis, None]
                 + steps[2][None, None, :, axis]).astype(np.float32)  # [X, Y, Z]
            c = np.floor(f).astype(np.int64)
            inside &= (c >= 0) & (c < self.grid.shape[axis])
            flat = flat * self.grid.shape[axis] + c
        out = np.zeros(volume.shape, bool)
        out[inside] = self.grid.reshape(-1)[flat[inside]]
        return out


def _free_space_bounds(poses: np.ndarray, cfg: GroundTruthConfig) -> tuple[np.ndarray, np.ndarray]:
    """World box (lo, hi) covering V_pano and V_sphere around every sensor position."""
    pos = poses[:, :3, 3]  # [M, 3]
    reach = max(cfg.sphere_radius, float(np.linalg.norm([51.2, 25.6]))) + 1.0
    lo = pos.min(0) - np.array([reach, reach, 6.0])
    hi = pos.max(0) + np.array([reach, reach, 7.0])
    return lo, hi


def _mark_free(free: FreeSpace, origin: np.ndarray, hits: np.ndarray, cfg: GroundTruthConfig) -> None:
    """Sample rays origin -> hits [N, 3] (world) and set the traversed cells free (in place).

    Samples are `ray_step` apart (<= half a cell) and stop half a cell before the hit; rays are
    clipped to the grid box first, so no per-sample bounds test is needed.
    """
    shape = np.array(free.grid.shape)
    o_cell = (origin - free.origin) / free.voxel  # [3] cell units (inside the grid)
    vec = (hits - origin) / free.voxel  # [N, 3] cell units
    dist = np.linalg.norm(vec, axis=1)  # [N]
    ok = dist > 1e-3
    vec, dist = vec[ok], dist[ok]
    unit = vec / dist[:, None]  # [N, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        exit_t = np.where(unit > 0, (shape - 1e-3 - o_cell) / unit,
                          np.where(unit < 0, (1e-3 - o_cell) / unit, np.inf)).min(axis=1)  # [N]
    length = np.minimum(np.minimum(dist - 0.5, cfg.max_ray_range / free.voxel), exit_t)
    step = cfg.ray_step / free.voxel
    n = np.maximum(np.floor(length / step).astype(np.int64), 0)  # samples per ray
    unit32 = unit.astype(np.float32)
    o32 = o_cell.astype(np.float32)
    flat_grid = free.grid.reshape(-1)
    s1, s2 = int(shape[1]), int(shape[2])
    chunk = 3_000_000
    csum = np.cumsum(n)
    ray_lo = 0
    while ray_lo < len(n):  # chunk over rays to bound memory
        done = csum[ray_lo - 1] if ray_lo else 0
        ray_hi = int(np.searchsorted(csum, done + chunk, side="right"))
        ray_hi = min(max(ray_hi, ray_lo + 1), len(n))
        nn = n[ray_lo:ray_hi]
        total = int(nn.sum())
        rid = np.repeat(np.arange(ray_lo, ray_hi, dtype=np.int32), nn)  # [S]
        k = np.arange(1, total + 1, dtype=np.int32) - np.repeat(
            (np.cumsum(nn) - nn).astype(np.int32), nn)  # [S] 1..n per ray
        s = k.astype(np.float32) * np.float32(step)  # [S]
        u = unit32[rid]  # [S, 3]
        cx = (o32[0] + u[:, 0] * s).astype(np.int64)  # [S] (non-negative: floor == trunc)
        cy = (o32[1] + u[:, 1] * s).astype(np.int64)
        cz = (o32[2] + u[:, 2] * s).astype(np.int64)
        flat_grid[(cx * s1 + cy) * s2 + cz] = True
        ray_lo = ray_hi


def aggregate(seq: kitti.SequenceInfo, cfg: GroundTruthConfig) -> tuple[WorldMap, FreeSpace]:
    """Load every labelled sweep of `seq`: the thinned static world map and the free space."""
    lo, hi = _free_space_bounds(seq.poses, cfg)
    shape = np.ceil((hi - lo) / cfg.free_voxel).astype(np.int64)
    if int(np.prod(shape)) > cfg.max_free_cells:
        raise InputError(
            f"{seq.path}: the free-space grid would need {int(np.prod(shape))} cells "
            f"(trajectory box {np.round(hi - lo, 1).tolist()} m at {cfg.free_voxel} m); split the "
            f"sequence into shorter folders or raise GroundTruthConfig.max_free_cells")
    free = FreeSpace(lo, cfg.free_voxel, np.zeros(tuple(shape), bool))
    static_pts, static_raw, mov_pts, mov_raw = [], [], [], []
    for i, frame in enumerate(seq.frames):
        scan = seq.read_scan(frame)  # [N, 4]
        if not seq.label_path(frame).is_file():
            raise InputError(f"missing labels: {seq.label_path(frame)} (ground truth needs "
                             f"labels/FFFFFF.label for every scan)")
        sem, _ = seq.read_labels(frame, len(scan))
        world = transform_points(scan[:, :3], seq.poses[i])  # [N, 3]
        moving = classes.is_moving(sem)
        static_pts.append(world[~moving].astype(np.float32))
        static_raw.append(sem[~moving])
        mov_pts.append(scan[moving, :3].astype(np.float32))
        mov_raw.append(sem[moving])
        stride = max(int(cfg.ray_stride), 1)
        _mark_free(free, seq.poses[i][:3, 3], world[(i % stride)::stride], cfg)
    pts = np.concatenate(static_pts) if static_pts else np.zeros((0, 3), np.float32)
    raw = np.concatenate(static_raw) if static_raw else np.zeros(0, np.uint16)
    # thin: keep the first point (frame order) per map_voxel cell
    cell = np.floor((pts - lo.astype(np.float32)) / np.float32(cfg.map_voxel)).astype(np.int64)  # [N, 3]
    span = cell.max(0) + 1 if len(cell) else np.ones(3, np.int64)
    key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
    _, first = np.unique(key, return_index=True)
    first.sort()
    return WorldMap(pts[first], raw[first], tuple(mov_pts), tuple(mov_raw)), free


@dataclass(frozen=True)
class FrameGroundTruth:
    """Ground truth of one frame.

    Attributes:
        labels: [512, 256, 32] uint16 raw ids in V_pano (0 = empty).
        invalid: [512, 256, 32] bool.  input_occupancy: [512, 256, 32] bool (own scan).
        points: [N, 3] float32 within V_sphere (sensor frame).  raw: [N] uint16.
    """

    labels: np.ndarray
    invalid: np.ndarray
    input_occupancy: np.ndarray
    points: np.ndarray
    raw: np.ndarray

    def crop(self, volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(labels, invalid, input_occupancy) of V_pano or V_kitti (front half, x >= 0)."""
        if volume == V_PANO:
            return self.labels, self.invalid, self.input_occupancy
        if volume == V_KITTI:
            x0 = V_PANO.shape[0] - V_KITTI.shape[0]
            return self.labels[x0:], self.invalid[x0:], self.input_occupancy[x0:]
        raise InputError(f"unsupported volume {volume.name!r}")


def frame_ground_truth(world: WorldMap, free: FreeSpace, seq: kitti.SequenceInfo, index: int,
                       cfg: GroundTruthConfig) -> FrameGroundTruth:
    """Crop the world map into frame `index`'s V_pano and V_sphere (see module doc)."""
    pose = seq.poses[index]
    pos = pose[:3, 3].astype(np.float32)
    reach = max(cfg.sphere_radius, float(np.linalg.norm([51.2, 25.6, 4.4]))) + 0.5
    near = np.einsum("ij,ij->i", world.points - pos, world.points - pos) <= reach * reach  # [N]
    map_local = transform_points(world.points[near], np.linalg.inv(pose))  # [K, 3]
    map_raw = world.raw[near]
    # voxels: the map + the frame's own sweep, unthinned (so the GT holds every input voxel)
    scan = seq.read_scan(seq.frames[index])  # [S, 4]
    own_raw, _ = seq.read_labels(seq.frames[index], len(scan))
    labels, occupied = ssc.voxelize_labels(
        np.concatenate([map_local, scan[:, :3].astype(np.float64)]),
        np.concatenate([map_raw, own_raw]), V_PANO, unlabeled=0)
    observed_free = free.lookup_volume(pose, V_PANO)
    labelled = occupied & (labels != 0)
    invalid = ~labelled & (~observed_free | occupied)
    _, in_occ = ssc.voxelize_labels(scan[:, :3], np.zeros(len(scan), np.uint16), V_PANO, None)
    # points: the thinned map + the frame's own moving points, within V_sphere
    pts = np.concatenate([map_local, world.moving_points[index].astype(np.float64)])  # [P, 3]
    raw = np.concatenate([map_raw, world.moving_raw[index]])
    in_sphere = ssc.in_v_sphere(pts, cfg.sphere_radius)  # [P]
    return FrameGroundTruth(labels, invalid, in_occ, pts[in_sphere].astype(np.float32),
                            raw[in_sphere])


def write_frame(seq_dir: Path, frame: str, gt: FrameGroundTruth, cfg: GroundTruthConfig) -> None:
    """Write the SSC files of the configured volumes and the V_sphere points of one frame."""
    for name in cfg.volumes:
        vol = ssc.get_volume(name)
        labels, invalid, occ = gt.crop(vol)
        out = seq_dir / ssc.VOXEL_DIRS[name]
        ssc.write_voxel_label(out / f"{frame}.label", labels)
        ssc.write_voxel_bits(out / f"{frame}.invalid", invalid)
        ssc.write_voxel_bits(out / f"{frame}.bin", occ)
    if cfg.write_points:
        npz.write_npz(seq_dir / "gt_points" / f"{frame}.npz", points=gt.points,
                          labels=classes.learning_map(gt.raw), raw_labels=gt.raw)


def build_ground_truth(root: str | Path, sequence: str, cfg: GroundTruthConfig) -> dict[str, Any]:
    """Generate and write the ground truth of `root/sequences/<sequence>`; returns a summary.

    Everything is computed before the first file of a frame is written; each file is atomic.
    """
    t0 = time.perf_counter()
    seq = kitti.load_sequence(root, sequence)
    world, free = aggregate(seq, cfg)
    written = []
    for i, frame in enumerate(seq.frames):
        if int(frame) % cfg.every:
            continue
        gt = frame_ground_truth(world, free, seq, i, cfg)
        write_frame(seq.path, frame, gt, cfg)
        written.append(frame)
    summary = {"sequence": seq.path.name, "frames": len(seq.frames), "gt_frames": written,
               "map_points": int(len(world.points)), "seconds": round(time.perf_counter() - t0, 2),
               "config": cfg.to_dict()}
    atomic_write_bytes(seq.path / "gt_config.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary
