"""Write a synthetic sequence in the full SemanticKITTI layout.

`sequences/SS/velodyne/FFFFFF.bin`, `labels/FFFFFF.label` (RAW ids, instance in the high 16 bits),
`poses.txt` (camera frame, such that inv(Tr) @ P @ Tr is the LiDAR pose), `calib.txt` (P0..P3 and a
realistic, synthetic Tr: KITTI axis convention plus a small rotation and offset), `times.txt`
(10 Hz) and `synth_config.json` (the SynthConfig used, so the data can be regenerated).
Poses are relative to the first LiDAR pose, as in KITTI (pose 0 = identity).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config_base import ConfigSection
from ..errors import InputError
from ..io import kitti, poses
from ..io.files import atomic_write_bytes
from .lidar import LidarConfig, simulate_scan
from .scene import EgoPath, Scene
from .street import SceneConfig, generate_scene


@dataclass(frozen=True)
class SynthConfig(ConfigSection):
    """One synthetic sequence (``to_dict`` / ``from_dict``; unknown keys refused).

    Attributes:
        seed: scene + noise seed.  frames: number of sweeps.  frame_dt: seconds between sweeps.
        lidar: sensor model.  scene: street generator (its seed and length are set from here).
    """

    seed: int = 0
    frames: int = 100
    frame_dt: float = 0.1
    lidar: LidarConfig = field(default_factory=LidarConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise InputError(f"--frames must be >= 1, got {self.frames}")
        if self.frame_dt <= 0:
            raise InputError(f"frame_dt must be > 0 s, got {self.frame_dt}")

    def resolved_scene(self) -> SceneConfig:
        """Scene config with this sequence's seed and a road long enough for all frames."""
        s = SceneConfig.from_dict(self.scene.to_dict())
        s.seed = self.seed
        s.length = max(s.length, self.frames * self.frame_dt * s.speed[1] + 10.0)
        return s


def synthetic_tr() -> np.ndarray:
    """A realistic LiDAR->camera transform [4, 4]: KITTI axes (camera x right, y down, z forward)
    composed with a 0.4 deg / 0.3 deg mounting rotation and a (-0.01, -0.06, -0.28) m offset."""
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    a, b = np.deg2rad(0.4), np.deg2rad(0.3)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    tr = np.eye(4)
    tr[:3, :3] = rx @ ry @ axes
    tr[:3, 3] = (-0.01, -0.06, -0.28)
    return tr


def _projection(fx: float, cx: float, cy: float, bx: float) -> np.ndarray:
    return np.array([[fx, 0, cx, -fx * bx], [0, fx, cy, 0], [0, 0, 1, 0]])


def build_sequence(cfg: SynthConfig) -> tuple[Scene, EgoPath, np.ndarray, np.ndarray]:
    """(scene, ego path, times [M], world LiDAR poses [M, 4, 4]) of `cfg` without writing."""
    scene, ego = generate_scene(cfg.resolved_scene())
    ego = EgoPath(ego.start_x, ego.lane_y, ego.speed, ego.amp, ego.period, cfg.lidar.height)
    times = np.arange(cfg.frames) * cfg.frame_dt  # [M]
    return scene, ego, times, ego.poses(times, seed=cfg.seed)


def write_sequence(root: str | Path, sequence: str, cfg: SynthConfig) -> Path:
    """Simulate and write `root/sequences/<sequence>/` (see module doc). Returns its path.

    Byte-identical for the same cfg. Each file is written atomically.
    """
    seq_dir = Path(root) / "sequences" / sequence
    scene, _, times, poses_world = build_sequence(cfg)
    rel = np.linalg.inv(poses_world[0]) @ poses_world  # [M, 4, 4] pose 0 = identity
    tr = synthetic_tr()
    for i in range(cfg.frames):
        rng = np.random.default_rng([cfg.seed, i])
        scan, label = simulate_scan(scene.at(times[i]), poses_world[i], cfg.lidar, rng)
        kitti.write_scan(seq_dir / "velodyne" / f"{i:06d}.bin", scan)
        kitti.write_label(seq_dir / "labels" / f"{i:06d}.label", label)
    p = _projection(718.856, 607.1928, 185.2157, 0.0)
    poses.write_calib(seq_dir / "calib.txt", {
        "P0": p, "P1": _projection(718.856, 607.1928, 185.2157, 0.54), "P2": p, "P3": p, "Tr": tr})
    poses.write_poses(seq_dir / "poses.txt", poses.lidar_to_camera_poses(rel, tr))
    poses.write_times(seq_dir / "times.txt", times)
    atomic_write_bytes(seq_dir / "synth_config.json",
                       (json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n").encode())
    return seq_dir


def synthetic_scan(seed: int = 0, frame: int = 0, cfg: SynthConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One simulated sweep ``(scan [N, 4] float32, label [N] uint32)`` of sequence ``seed``,
    identical to frame ``frame`` that ``write_sequence`` writes for the same config."""
    cfg = cfg or SynthConfig(seed=seed, frames=frame + 1)
    scene, _, times, poses_world = build_sequence(cfg)
    rng = np.random.default_rng([cfg.seed, frame])
    return simulate_scan(scene.at(times[frame]), poses_world[frame], cfg.lidar, rng)
