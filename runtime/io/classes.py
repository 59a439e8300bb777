"""SemanticKITTI and SSCBench-KITTI360 class maps, names and colours as vectorised lookup tables.

Source (docs/design.md, "Data and evaluation facts"): semantic-kitti-api `config/semantic-kitti.yaml`
(`labels`, `learning_map`, `learning_map_inv`, `color_map`). The yaml's colour map is BGR; the
tables here are RGB and equal the paper's `\\definecolor` lines (the paper's figure legends, docs/paper.md).

Three maps from RAW SemanticKITTI ids (uint16, the low 16 bits of a `.label` value):

- point learning map (`learning_map`): raw -> 20 learning classes, 0 = unlabeled/empty; raw 0
  (unlabeled), 1 (outlier), 52 (other-structure), 99 (other-object) -> 0; moving 252-259 -> their
  static class; unknown raw ids -> 0.
- SSC scoring map (`ssc_map`), as semantic-kitti-api `evaluate_completion.py` builds it: the
  learning map with every 0 turned into 255 (= ignore), except raw 0 which stays 0 (= empty).
  So raw 1, 52, 99 (and unknown ids) are ignored in scoring.
- SSCBench-KITTI360 map (`kitti360_learning_map`): 19 classes (0 = empty + 18) in SSCBench's own
  order. Source: ai4ce/SSCBench `dataset/configs/kitti360.yaml` (read in the public repository at
  commit 535f0403fb3a9d8a1c0f852b17724688b1dd1c1d, not recalled from memory). Note that SSCBench
  maps bicyclist, motorcyclist and trunk to 0 and keeps other-structure (17) / other-object (18).

All tables are read-only numpy arrays (no global mutable state).
"""

from __future__ import annotations

import numpy as np

NUM_CLASSES: int = 20
"""Learning classes incl. 0 = unlabeled/empty (the paper; docs/design.md)."""

UNLABELED: int = 0
"""Learning class 0: unlabeled points (ignored by the segmentation loss), empty voxels."""

SSC_IGNORE: int = 255
"""Ignore value of the SSC scoring map (voxels of raw classes 1, 52, 99 and unknown ids)."""

LUT_SIZE: int = 65536
"""Raw semantic ids are uint16 (low 16 bits of a `.label` value)."""

MOVING_RAW_IDS: tuple[int, ...] = tuple(range(252, 260))

RAW_NAMES: dict[int, str] = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
    256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck", 259: "moving-other-vehicle",
}

_LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9,
    44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19,
    99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}

_LEARNING_MAP_INV: dict[int, int] = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44, 11: 48, 12: 49,
    13: 50, 14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}

CLASS_NAMES: tuple[str, ...] = (
    "unlabeled", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)
"""Learning-class names, index = class id (0 = unlabeled for points, empty for voxels)."""

# semantic-kitti.yaml color_map is BGR; stored here as given and flipped once below.
_COLOR_MAP_BGR: dict[int, tuple[int, int, int]] = {
    0: (0, 0, 0), 1: (0, 0, 255), 10: (245, 150, 100), 11: (245, 230, 100), 13: (250, 80, 100),
    15: (150, 60, 30), 16: (255, 0, 0), 18: (180, 30, 80), 20: (255, 0, 0), 30: (30, 30, 255),
    31: (200, 40, 255), 32: (90, 30, 150), 40: (255, 0, 255), 44: (255, 150, 255),
    48: (75, 0, 75), 49: (75, 0, 175), 50: (0, 200, 255), 51: (50, 120, 255), 52: (0, 150, 255),
    60: (170, 255, 150), 70: (0, 175, 0), 71: (0, 60, 135), 72: (80, 240, 150),
    80: (150, 240, 255), 81: (0, 0, 255), 99: (255, 255, 50), 252: (245, 150, 100),
    253: (200, 40, 255), 254: (30, 30, 255), 255: (90, 30, 150), 256: (255, 0, 0),
    257: (250, 80, 100), 258: (180, 30, 80), 259: (255, 0, 0),
}

KITTI360_NUM_CLASSES: int = 19
KITTI360_CLASS_NAMES: tuple[str, ...] = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "road",
    "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "terrain", "pole",
    "traffic-sign", "other-structure", "other-object",
)
_KITTI360_LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 0, 32: 0, 40: 7,
    44: 8, 48: 9, 49: 10, 50: 11, 51: 12, 52: 17, 60: 7, 70: 13, 71: 0, 72: 14, 80: 15, 81: 16,
    99: 18, 252: 1, 253: 0, 254: 6, 255: 0, 256: 5, 257: 5, 258: 4, 259: 5,
}


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _lut(mapping: dict[int, int], size: int, fill: int, dtype: type) -> np.ndarray:
    lut = np.full(size, fill, dtype=dtype)  # [size]
    lut[np.fromiter(mapping.keys(), np.int64)] = np.fromiter(mapping.values(), np.int64)
    return _readonly(lut)


LEARNING_MAP_LUT: np.ndarray = _lut(_LEARNING_MAP, LUT_SIZE, 0, np.uint8)  # [65536]
LEARNING_MAP_INV_LUT: np.ndarray = _lut(_LEARNING_MAP_INV, NUM_CLASSES, 0, np.uint16)  # [20]


def _ssc_lut(point_lut: np.ndarray) -> np.ndarray:
    """evaluate_completion.py: remap_lut[remap_lut == 0] = 255; remap_lut[0] = 0."""
    lut = point_lut.astype(np.uint8).copy()  # [65536]
    lut[lut == UNLABELED] = SSC_IGNORE
    lut[0] = 0
    return _readonly(lut)


SSC_MAP_LUT: np.ndarray = _ssc_lut(LEARNING_MAP_LUT)  # [65536]
KITTI360_LEARNING_MAP_LUT: np.ndarray = _lut(_KITTI360_LEARNING_MAP, LUT_SIZE, 0, np.uint8)
KITTI360_SSC_MAP_LUT: np.ndarray = _ssc_lut(KITTI360_LEARNING_MAP_LUT)

def _raw_colors() -> np.ndarray:
    lut = np.zeros((LUT_SIZE, 3), np.uint8)  # [65536, 3]
    keys = np.fromiter(_COLOR_MAP_BGR.keys(), np.int64)
    bgr = np.array(list(_COLOR_MAP_BGR.values()), np.uint8)  # [K, 3]
    lut[keys] = bgr[:, ::-1]  # BGR -> RGB
    return _readonly(lut)


RAW_COLORS_RGB_LUT: np.ndarray = _raw_colors()  # [65536, 3]
COLORS_RGB: np.ndarray = _readonly(RAW_COLORS_RGB_LUT[LEARNING_MAP_INV_LUT].copy())  # [20, 3]
"""RGB colour per learning class (class 0 black); equals the paper's \\definecolor lines (docs/paper.md)."""


def _semantic(raw: np.ndarray) -> np.ndarray:
    """Low 16 bits of raw ids (accepts full uint32 `.label` values)."""
    raw = np.asarray(raw)
    if raw.dtype.kind not in "ui":
        raise TypeError(f"raw ids must be integers, got dtype {raw.dtype}")
    if raw.dtype.kind == "u" and raw.dtype.itemsize <= 2:
        return raw
    return raw.astype(np.int64) & 0xFFFF


def learning_map(raw_ids: np.ndarray) -> np.ndarray:
    """Raw SemanticKITTI ids (uint16, or uint32 `.label` values) -> learning classes 0..19 (uint8)."""
    return LEARNING_MAP_LUT[_semantic(raw_ids)]


def ssc_map(raw_ids: np.ndarray) -> np.ndarray:
    """Raw ids -> SSC scoring classes: 0 empty, 1..19, 255 ignore (raw 1, 52, 99, unknown)."""
    return SSC_MAP_LUT[_semantic(raw_ids)]


def to_raw(classes: np.ndarray) -> np.ndarray:
    """Learning classes 0..19 -> raw SemanticKITTI ids (uint16, learning_map_inv)."""
    classes = np.asarray(classes)
    if classes.size and (classes.min() < 0 or classes.max() >= NUM_CLASSES):
        raise ValueError(f"learning classes must be in [0, {NUM_CLASSES - 1}]")
    return LEARNING_MAP_INV_LUT[classes]


def colors_rgb(classes: np.ndarray) -> np.ndarray:
    """Learning classes -> RGB uint8 colours, shape classes.shape + (3,)."""
    return COLORS_RGB[np.asarray(classes)]


def is_moving(raw_ids: np.ndarray) -> np.ndarray:
    """True where a raw id is a moving class (252-259)."""
    sem = _semantic(raw_ids)
    return (sem >= 252) & (sem <= 259)


def kitti360_learning_map(raw_ids: np.ndarray) -> np.ndarray:
    """Raw ids -> SSCBench-KITTI360 classes 0..18 (uint8)."""
    return KITTI360_LEARNING_MAP_LUT[_semantic(raw_ids)]


def kitti360_ssc_map(raw_ids: np.ndarray) -> np.ndarray:
    """Raw ids -> SSCBench-KITTI360 scoring classes (0 empty, 1..18, 255 ignore)."""
    return KITTI360_SSC_MAP_LUT[_semantic(raw_ids)]

