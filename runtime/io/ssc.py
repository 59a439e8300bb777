"""SSC volumes and voxel files: V_sphere, V_kitti, V_pano, bit-packed and label grids, voting.

SSC voxels: `.bin` / `.invalid` / `.occluded` bit-packed MSB-first (np.packbits), C-order
[x, y, z] with z fastest; `.label` uint16 RAW ids. V_kitti = 256x256x32 at 0.2 m, origin
(0, -25.6, -2.0) (the paper's z in [-3.2, 3.2] is wrong); V_pano = 512x256x32, origin
(-51.2, -25.6, -2.0) (docs/design.md, "Data and evaluation facts").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..errors import InputError
from ..sparse.voxelize import grid_cells
from .classes import NUM_CLASSES
from .files import PathLike, atomic_write_bytes, read_bytes

V_SPHERE_RADIUS: float = 60.0
"""Radius (metres) of V_sphere, the paper's completion range around the sensor."""


def in_v_sphere(points: np.ndarray, radius: float = V_SPHERE_RADIUS) -> np.ndarray:
    """``[N]`` bool: the points ``[N, >=3]`` (sensor frame) within ``radius`` metres of the sensor."""
    xyz = np.asarray(points)[:, :3]  # [N, 3]
    return np.einsum("ij,ij->i", xyz, xyz) <= radius * radius


@dataclass(frozen=True)
class Volume:
    """An axis-aligned voxel volume in the LiDAR frame.

    Attributes:
        name: "kitti" or "pano" (or a custom name).
        origin: (3,) metres, the minimum corner of voxel [0, 0, 0].
        shape: (3,) voxels along x, y, z.
        voxel_size: edge length in metres.
    """

    name: str
    origin: tuple[float, float, float]
    shape: tuple[int, int, int]
    voxel_size: float

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def upper(self) -> tuple[float, float, float]:
        """(3,) maximum corner in metres."""
        return tuple(o + n * self.voxel_size for o, n in zip(self.origin, self.shape))  # type: ignore[return-value]

    def voxel_indices(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer voxel indices of points and a mask of those inside the volume.

        Args:
            points: [N, >=3] coordinates in this volume's frame.
        Returns:
            (ijk [N, 3] int64, inside [N] bool).
        """
        return grid_cells(points, np.asarray(self.origin), self.voxel_size, self.shape)

    def to_dict(self) -> dict:
        return {"name": self.name, "origin": list(self.origin), "shape": list(self.shape),
                "voxel_size": self.voxel_size}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Volume":
        return cls(str(d["name"]), tuple(float(v) for v in d["origin"]),  # type: ignore[arg-type]
                   tuple(int(v) for v in d["shape"]), float(d["voxel_size"]))  # type: ignore[arg-type]


V_KITTI = Volume("kitti", (0.0, -25.6, -2.0), (256, 256, 32), 0.2)

V_PANO = Volume("pano", (-51.2, -25.6, -2.0), (512, 256, 32), 0.2)

VOLUMES: dict[str, Volume] = {"kitti": V_KITTI, "pano": V_PANO}

VOXEL_DIRS: dict[str, str] = {"kitti": "voxels", "pano": "voxels_pano"}
"""Sub-folder of `sequences/SS/` holding the SSC files of each volume."""


def get_volume(name: str) -> Volume:
    """Volume by name ("kitti" or "pano")."""
    try:
        return VOLUMES[name]
    except KeyError:
        raise InputError(f"unknown volume {name!r}: use one of {sorted(VOLUMES)}") from None


def _check_voxel_size(path: PathLike, n_bytes: int, expected: int, volume: Volume, kind: str) -> None:
    if n_bytes != expected:
        raise InputError(
            f"{path}: {n_bytes} bytes, but a {kind} file of volume {volume.name!r} "
            f"{'x'.join(map(str, volume.shape))} must have {expected} bytes; wrong volume "
            f"(--volume kitti|pano) or a truncated file"
        )


def pack_bits(grid: np.ndarray) -> np.ndarray:
    """Bool/0-1 grid [X, Y, Z] -> packed uint8 [X*Y*Z/8], C order, MSB-first."""
    return np.packbits(np.asarray(grid, dtype=bool).reshape(-1), bitorder="big")


def unpack_bits(packed: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Packed uint8 -> bool grid of `shape` (MSB-first, C order, z fastest)."""
    return np.unpackbits(np.asarray(packed, dtype=np.uint8), bitorder="big").astype(bool).reshape(shape)


def read_voxel_bits(path: PathLike, volume: Volume = V_KITTI) -> np.ndarray:
    """Read a bit-packed `.bin` / `.invalid` / `.occluded` file -> [X, Y, Z] bool."""
    data = read_bytes(path, "voxel")
    _check_voxel_size(path, len(data), volume.num_voxels // 8, volume, "bit-packed voxel")
    return unpack_bits(np.frombuffer(data, np.uint8), volume.shape)


def write_voxel_bits(path: PathLike, grid: np.ndarray) -> None:
    """Write a [X, Y, Z] bool grid bit-packed MSB-first (atomic)."""
    if np.asarray(grid).size % 8:
        raise InputError(f"{path}: voxel count {np.asarray(grid).size} is not a multiple of 8")
    atomic_write_bytes(path, pack_bits(grid).tobytes())


def read_voxel_label(path: PathLike, volume: Volume = V_KITTI) -> np.ndarray:
    """Read an SSC `.label` file (uint16 RAW ids) -> [X, Y, Z] uint16."""
    data = read_bytes(path, "voxel label")
    _check_voxel_size(path, len(data), volume.num_voxels * 2, volume, "uint16 voxel .label")
    return np.frombuffer(data, "<u2").reshape(volume.shape).copy()


def write_voxel_label(path: PathLike, labels: np.ndarray) -> None:
    """Write a [X, Y, Z] grid of RAW ids as uint16 (atomic)."""
    atomic_write_bytes(path, np.asarray(labels).astype("<u2").tobytes())


def volume_flat_indices(points: np.ndarray, volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """Flat (C-order) voxel index ``[M]`` of the points of ``points [N, >=3]`` inside ``volume``,
    and the inside mask ``[N]``."""
    ijk, inside = volume.voxel_indices(points)
    ijk = ijk[inside]
    _, ny, nz = volume.shape
    return (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2], inside  # [M]


def majority_vote(flat: np.ndarray, labels: np.ndarray, unlabeled: int | None = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Sparse majority vote: the distinct voxels ``[U]`` (sorted) of ``flat [M]`` and the winning
    label ``[U]`` of each (highest count, ties -> smallest label; points labelled ``unlabeled``
    only win a voxel without any other label; None: they vote normally)."""
    flat = np.asarray(flat, np.int64)
    labels = np.asarray(labels, np.int64)
    if flat.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prio = np.zeros_like(labels) if unlabeled is None else (labels == unlabeled).astype(np.int64)
    key = (flat << 17) | (prio << 16) | labels  # [M] voxel, then priority, then label
    ukey, counts = np.unique(key, return_counts=True)  # sorted by voxel, prio, label
    vox, uprio, ulab = ukey >> 17, (ukey >> 16) & 1, ukey & 0xFFFF
    # best per voxel: lowest priority flag, then highest count, then smallest label
    order = np.lexsort((ulab, -counts, uprio, vox))
    vox_sorted = vox[order]
    first = np.ones(len(order), bool)
    first[1:] = vox_sorted[1:] != vox_sorted[:-1]
    return vox_sorted[first], ulab[order][first]


def voxelize_labels(points: np.ndarray, labels: np.ndarray, volume: Volume,
                    unlabeled: int | None = 0) -> tuple[np.ndarray, np.ndarray]:
    """Majority-vote labels of points per voxel of `volume`.

    Ties break towards the smallest label id (deterministic). Points labelled `unlabeled`
    only vote in voxels without any labelled point (pass None to let them vote normally).

    Args:
        points: [N, >=3] in the volume's frame.
        labels: [N] non-negative integer labels (raw ids or classes; < 65536).
        volume: target grid.
        unlabeled: label that votes with lowest priority.
    Returns:
        (grid [X, Y, Z] uint16 winning label (0 where no point),
         occupied [X, Y, Z] bool, True where at least one point fell).
    """
    labels = np.asarray(labels).astype(np.int64).reshape(-1)  # [N]
    flat, inside = volume_flat_indices(points, volume)  # [M], [N]
    grid = np.zeros(volume.num_voxels, np.uint16)
    occupied = np.zeros(volume.num_voxels, bool)
    occupied[flat] = True
    vox, winner = majority_vote(flat, labels[inside], unlabeled)
    grid[vox] = winner
    return grid.reshape(volume.shape), occupied.reshape(volume.shape)


def voxelize_prediction(points: np.ndarray, labels: np.ndarray, volume: Volume) -> np.ndarray:
    """Voxelize predicted points [N, 3] with learning classes [N] into `volume`.

    Majority class per voxel (ties -> smallest class); points of class 0 only occupy a voxel
    nobody else does, and such a voxel stays empty (0). Returns [X, Y, Z] uint8 SSC classes.
    """
    labels = np.asarray(labels).reshape(-1)
    if labels.size and (labels.min() < 0 or labels.max() >= NUM_CLASSES):
        raise InputError(f"point labels must be learning classes 0..{NUM_CLASSES - 1}, got "
                         f"range [{labels.min()}, {labels.max()}]")
    grid, _ = voxelize_labels(points, labels, volume, unlabeled=0)
    return grid.astype(np.uint8)
