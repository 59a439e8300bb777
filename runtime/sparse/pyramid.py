"""The index tensors of a sparse UNet: voxelization, per-level conv plans, down/up plans.

One function, ``build_pyramid``, computes every index tensor a sparse-UNet graph needs from
the point positions; the torch training code and the onnxruntime pipeline both call it, so the
two sides can never disagree about a kernel map. It runs in two parts: ``pyramid_levels`` (the
voxel sets of every level, cheap) and ``pyramid_plans`` (the kernel maps and conv plans), so
that work needing only the voxel sets (the denoiser's nearest-condition queries) can run on
another thread while the plans are built. Names follow the stride of each level
(docs/design.md, habit 5): ``subm_s4_*`` is the submanifold conv at stride 4, ``down_s4s8_*`` the stride-2
conv from stride 4 to 8 and ``up_s8s4_*`` the decoder's transposed conv back, planned from the
transpose of the same kernel map. Each conv takes the ``ConvPlan.PARTS`` tensors.

Several scans are batched by shifting each scan's voxels along x by ``BATCH_STRIDE`` voxels,
far enough that no kernel ever reaches across scans at any level. Classifier-free guidance
runs identical copies: ``copies=2`` tiles the kernel maps of one build instead of searching
neighbours twice.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import InputError
from .kernel_map import Downsample, KernelMap, downsample, submanifold_map
from .plan import ConvPlan, conv_plan
from .voxelize import Voxelization, quantize, voxelize_coords

#: x-shift between batched scans, in base voxels (a multiple of every level's stride).
BATCH_STRIDE = 1 << 13
SUBM_GROUP_OFFSETS = [k for k in range(27) if k != 13]
DOWN_GROUP_OFFSETS = list(range(8))


def level_strides(levels: int) -> list[int]:
    """Strides of a pyramid with ``levels`` levels: [1, 2, 4, ...]."""
    return [1 << i for i in range(levels)]


def conv_names(levels: int) -> list[str]:
    """Prefixes of every conv plan of a ``levels``-level UNet, in a fixed order."""
    strides = level_strides(levels)
    names = [f"subm_s{s}" for s in strides]
    for fine, coarse in zip(strides[:-1], strides[1:]):
        names += [f"down_s{fine}s{coarse}", f"up_s{coarse}s{fine}"]
    return names


def pyramid_names(levels: int) -> list[str]:
    """Names of every graph input tensor ``build_pyramid`` returns, in a fixed order."""
    names = ["p2v_order", "p2v_offsets", "p2v_index"]
    for prefix in conv_names(levels):
        names += [ConvPlan.input_name(prefix, part) for part in ConvPlan.PARTS]
    return names


@dataclass(frozen=True)
class Pyramid:
    """Index tensors of one (possibly batched or tiled) cloud.

    Attributes:
        tensors: graph inputs by name (``pyramid_names``), int64.
        coords: voxel coordinates ``[M_s, 3]`` per level (of one copy), stride 1 first.
        voxel_size: base voxel edge in metres.
        keys: ``encode_keys`` of ``coords`` per level (ascending).
    """

    tensors: dict[str, np.ndarray]
    coords: list[np.ndarray]
    voxel_size: float
    keys: list[np.ndarray]

    @property
    def num_voxels(self) -> list[int]:
        return [int(c.shape[0]) for c in self.coords]


def _put(out: dict[str, np.ndarray], prefix: str, plan: ConvPlan) -> None:
    out.update(plan.as_inputs(prefix))


@dataclass(frozen=True)
class Levels:
    """The voxel sets of every level of a cloud, before any conv plan (``pyramid_levels``).

    Attributes:
        voxels: the stride-1 voxelization of the points.
        downs: the stride-2 step from each level to the next (one per level but the last).
        voxel_size: base voxel edge in metres.
    """

    voxels: Voxelization
    downs: list[Downsample]
    voxel_size: float

    @property
    def num_points(self) -> int:
        """N, the points voxelized."""
        return int(self.voxels.point_to_voxel.shape[0])

    @property
    def coords(self) -> list[np.ndarray]:
        """Voxel coordinates ``[M_s, 3]`` per level, stride 1 first (key-sorted)."""
        return [self.voxels.coords] + [d.coords for d in self.downs]

    @property
    def keys(self) -> list[np.ndarray]:
        """Their ``encode_keys`` per level (ascending)."""
        return [self.voxels.keys] + [d.keys for d in self.downs]


def pyramid_levels(points: np.ndarray, voxel_size: float, levels: int, batch: np.ndarray | None = None) -> Levels:
    """Voxelize ``points`` ``[N, >=3]`` and downsample ``levels - 1`` times (the cheap first part of
    :func:`build_pyramid`: its voxel sets are all the nearest-condition queries need)."""
    if levels < 1:
        raise InputError(f"levels must be >= 1, got {levels}")
    coords = quantize(points, voxel_size)  # [N, 3]
    if batch is not None:
        batch = np.asarray(batch, dtype=np.int64)
        if batch.shape != (coords.shape[0],):
            raise InputError(f"batch must have shape [{coords.shape[0]}], got {batch.shape}")
        coords = coords.copy()
        coords[:, 0] += batch * BATCH_STRIDE
    return coord_levels(coords, voxel_size, levels)


def coord_levels(coords: np.ndarray, voxel_size: float, levels: int) -> Levels:
    """The voxel sets of every level over integer point coordinates ``[N, 3]`` (already
    quantized, e.g. rounded as LiDiff does: ``diffssc_runtime.lidiff.inputs``)."""
    if levels < 1:
        raise InputError(f"levels must be >= 1, got {levels}")
    vox = voxelize_coords(coords)
    downs: list[Downsample] = []
    for _ in range(levels - 1):
        downs.append(downsample(downs[-1].coords if downs else vox.coords))
    return Levels(vox, downs, float(voxel_size))


def pyramid_plans(lv: Levels, copies: int = 1, parts: int = 1) -> Pyramid:
    """Every index tensor of the UNet over the voxel sets ``lv`` (the point-to-voxel tensors and
    each level's conv plans; see :func:`build_pyramid`)."""
    if copies < 1:
        raise InputError(f"copies must be >= 1, got {copies}")
    vox, n, m = lv.voxels, lv.num_points, lv.voxels.num_voxels
    out: dict[str, np.ndarray] = {
        "p2v_order": np.concatenate([vox.order + b * n for b in range(copies)]),
        "p2v_offsets": np.concatenate([vox.offsets[:-1] + b * n for b in range(copies)] + [[copies * n]]),
        "p2v_index": np.concatenate([vox.point_to_voxel + b * m for b in range(copies)]),
    }
    coords, keys = lv.coords, lv.keys
    strides = level_strides(len(coords))
    for i, s in enumerate(strides):
        subm: KernelMap = submanifold_map(keys[i]).tiled(copies)
        _put(out, f"subm_s{s}", conv_plan(subm, SUBM_GROUP_OFFSETS, parts=parts))
        if i + 1 < len(strides):
            dmap = lv.downs[i].kmap.tiled(copies)
            _put(out, f"down_s{s}s{strides[i + 1]}", conv_plan(dmap, DOWN_GROUP_OFFSETS, parts=parts))
            _put(out, f"up_s{strides[i + 1]}s{s}", conv_plan(dmap.transposed(), DOWN_GROUP_OFFSETS, parts=parts))
    return Pyramid({k: out[k] for k in pyramid_names(len(strides))}, coords, lv.voxel_size, keys)


def build_pyramid(
    points: np.ndarray,
    voxel_size: float,
    levels: int,
    batch: np.ndarray | None = None,
    copies: int = 1,
    parts: int = 1,
) -> Pyramid:
    """All index tensors of a ``levels``-level sparse UNet over ``points``
    (:func:`pyramid_levels`, then :func:`pyramid_plans`).

    Args:
        points: ``[N, >=3]`` float positions in metres (only xyz is used).
        voxel_size: base voxel edge in metres (stride 1).
        levels: number of resolutions (stride 1, 2, ..., 2**(levels-1)).
        batch: optional ``[N]`` int scan index for batched clouds.
        copies: tile the result for ``copies`` identical stacked copies of the cloud (point
            ``i`` of copy ``b`` is row ``b N + i``), reusing one neighbour search.
        parts: the parts of every conv plan (``conv_plan``; the graph's ``plan_parts``).
    """
    return pyramid_plans(pyramid_levels(points, voxel_size, levels, batch), copies, parts)


@dataclass(frozen=True)
class PyramidLayout:
    """The sparse layout of one graph: its base voxel edge (m), its pyramid levels and the parts
    of its conv plans. Config sections set it (``diffssc.config.Config.layout``), the manifest
    records it per graph (``graphs.NAME``), and every pyramid of the graph is built from it."""

    voxel_size: float
    levels: int
    parts: int = 1

    @classmethod
    def from_manifest(cls, graph: Mapping[str, Any]) -> "PyramidLayout":
        """The layout of a manifest's graph entry."""
        return cls(float(graph["voxel_size"]), int(graph["levels"]), int(graph.get("plan_parts", 1)))

    def manifest_entry(self) -> dict[str, Any]:
        """The entries of a manifest's graph record (``from_manifest`` reads them back)."""
        return {"voxel_size": self.voxel_size, "levels": self.levels, "plan_parts": self.parts,
                "voxel_size_per_level": [self.voxel_size * s for s in level_strides(self.levels)]}

    def build(self, points: np.ndarray, batch: np.ndarray | None = None, copies: int = 1) -> Pyramid:
        """``build_pyramid`` of ``points`` ``[N, >=3]`` in this layout."""
        return build_pyramid(points, self.voxel_size, self.levels, batch=batch, copies=copies, parts=self.parts)
