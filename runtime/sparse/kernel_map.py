"""Kernel maps: the (input row, output row) pairs of a sparse conv, per kernel offset.

Kernel maps are **output-centric pair lists grouped by kernel offset**: for offset ``k`` the
slice ``splits[k]:splits[k+1]`` of ``in_idx`` / ``out_idx`` lists the (input row, output row)
pairs. Within one offset every output row appears at most once. "No neighbour" is expressed by
absence from the pair list; dense views (``dense_neighbors``) use the sentinel ``num_in`` (one
past the last row), which graphs map to a zero row. Submanifold maps leave out the centre
offset: it is the identity and the conv applies its centre weight to all rows directly
(``has_identity``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .keys import CENTER_3, check_coords, key_delta
from .voxelize import voxelize_coords


@dataclass(frozen=True)
class KernelMap:
    """Output-centric (input row, output row) pairs grouped by kernel offset.

    Attributes:
        in_idx: ``[P]`` int64 input rows.
        out_idx: ``[P]`` int64 output rows; unique within each offset group.
        splits: ``[K + 1]`` int64 group boundaries (offset ``k`` = ``splits[k]:splits[k+1]``).
        num_in: rows of the input feature matrix.
        num_out: rows of the output feature matrix.
        has_identity: submanifold maps omit the centre offset; the conv applies it to all rows.
    """

    in_idx: np.ndarray
    out_idx: np.ndarray
    splits: np.ndarray
    num_in: int
    num_out: int
    has_identity: bool = False

    @property
    def num_offsets(self) -> int:
        return int(self.splits.shape[0] - 1)

    def transposed(self) -> "KernelMap":
        """The same pairs with input and output swapped (transposed conv reuses encoder maps)."""
        return KernelMap(self.out_idx, self.in_idx, self.splits, self.num_out, self.num_in, self.has_identity)

    def tiled(self, times: int) -> "KernelMap":
        """The map of ``times`` stacked copies of the same voxel set (copy ``b`` of a tensor of
        ``R`` rows occupies rows ``b R .. (b + 1) R - 1``); offset groups stay contiguous."""
        if times == 1:
            return self
        ins, outs = [], []
        for k in range(self.num_offsets):
            a, b = self.splits[k], self.splits[k + 1]
            ins.append(np.concatenate([self.in_idx[a:b] + c * self.num_in for c in range(times)]))
            outs.append(np.concatenate([self.out_idx[a:b] + c * self.num_out for c in range(times)]))
        return _from_groups(ins, outs, times * self.num_in, times * self.num_out, self.has_identity)

    def dense_neighbors(self) -> np.ndarray:
        """``[num_out, K]`` input row per (output, offset), sentinel ``num_in`` where absent."""
        nbr = np.full((self.num_out, self.num_offsets), self.num_in, dtype=np.int64)
        for k in range(self.num_offsets):
            a, b = self.splits[k], self.splits[k + 1]
            nbr[self.out_idx[a:b], k] = self.in_idx[a:b]
        return nbr

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The three index tensors a graph takes."""
        return {"in": self.in_idx, "out": self.out_idx, "splits": self.splits}


def _from_groups(ins: list[np.ndarray], outs: list[np.ndarray], num_in: int, num_out: int, identity: bool) -> KernelMap:
    sizes = np.array([len(g) for g in ins], dtype=np.int64)
    splits = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    cat = lambda gs: np.concatenate(gs).astype(np.int64, copy=False) if gs else np.zeros(0, np.int64)  # noqa: E731
    return KernelMap(cat(ins), cat(outs), splits, num_in, num_out, identity)


def submanifold_map(keys: np.ndarray) -> KernelMap:
    """3x3x3 submanifold kernel map of a sorted voxel set (its ``keys``; centre omitted).

    For output voxel ``o`` and offset ``d`` the input is the voxel at ``o + d`` if active.
    Cost: one ``searchsorted`` per (dx, dy) column for the half-space of offsets with
    ``(dx, dy) > (0, 0)``; z-neighbours are found among the next sorted positions (keys of one
    column are contiguous in z), and the opposite offsets are the same pairs swapped. Pairs of
    one offset are in ascending output row.
    """
    keys = np.asarray(keys, dtype=np.int64)
    m = keys.shape[0]
    if m == 0:
        raise InputError("kernel map of an empty voxel set")
    ins: list[np.ndarray | None] = [None] * 27
    outs: list[np.ndarray | None] = [None] * 27
    padded = np.append(keys, np.full(3, np.iinfo(np.int64).max))  # [M + 3], guards for the +j probes
    for dx, dy in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        if dx == 0 and dy == 0:
            # Same column: o + (0,0,1) is the next key if active.
            below = np.flatnonzero(padded[1 : m + 1] == keys + 1)
            pairs = {1: (below + 1, below)}
        else:
            base = keys + (key_delta(np.array([dx, dy, 0])) - 1)  # [M] key of o + (dx, dy, -1)
            pos = np.searchsorted(keys, base)  # [M] first candidate row
            # keys are unique and ascending, so the candidates pos + j (j = 0, 1, 2) lie at
            # increasing key distances d_j >= j from base: z-offset dz = v - 1 hits at most one j <= v
            dist = [padded[pos + j] - base for j in range(3)]  # 3 x [M]
            pairs = {}
            for v in range(3):
                hit = np.full(m, -1, dtype=np.int64)
                for j in range(v, -1, -1):
                    hit[dist[j] == v] = j
                rows = np.flatnonzero(hit >= 0)
                pairs[v - 1] = (pos[rows] + hit[rows], rows)
        for dz, (inp, out) in pairs.items():
            k = 9 * (dx + 1) + 3 * (dy + 1) + (dz + 1)
            ins[k], outs[k] = inp, out
            kn = 26 - k  # the opposite offset: same pairs, roles swapped
            ins[kn], outs[kn] = out, inp
    order = [k for k in range(27) if k != CENTER_3]
    return _from_groups([ins[k] for k in order], [outs[k] for k in order], m, m, True)  # type: ignore[misc]


@dataclass(frozen=True)
class Downsample:
    """A stride-2 level: the coarse voxel set and the 2x2x2 stride-2 conv map fine -> coarse.

    Attributes:
        coords: ``[M_c, 3]`` coarse coordinates (``fine >> 1``), key-sorted.
        keys: ``[M_c]`` their keys.
        parent: ``[M_f]`` coarse row of each fine voxel.
        kmap: ``KernelMap`` with 8 offsets (``OFFSETS_2``), in = fine rows, out = coarse rows.
            ``kmap.transposed()`` is the transposed-conv (upsampling) map coarse -> fine.
    """

    coords: np.ndarray
    keys: np.ndarray
    parent: np.ndarray
    kmap: KernelMap


def downsample(coords: np.ndarray) -> Downsample:
    """Stride-2 downsampling of a key-sorted voxel set ``[M_f, 3]`` (kernel 2, stride 2)."""
    coords = check_coords(coords, "fine voxel coordinates")
    m_f = coords.shape[0]
    coarse = voxelize_coords(coords >> 1)  # arithmetic shift = floor division by 2
    child = coords & 1  # [M_f, 3] offset inside the parent
    k_of = child[:, 0] * 4 + child[:, 1] * 2 + child[:, 2]  # [M_f]
    fine_rows = np.arange(m_f, dtype=np.int64)
    order = np.argsort(k_of.astype(np.uint8), kind="stable")  # offsets 0..7: radix sort
    counts = np.bincount(k_of, minlength=8)
    splits = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    kmap = KernelMap(fine_rows[order], coarse.point_to_voxel[order], splits, m_f, coarse.num_voxels, False)
    return Downsample(coarse.coords, coarse.keys, coarse.point_to_voxel, kmap)
