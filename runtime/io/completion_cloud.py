"""The fields of a completed scan as a robot stack reads them: one column set for PointCloud2
messages (bags, the ROS 2 node) and PCD files.

Columns, in order: ``x``, ``y``, ``z`` float32; ``label`` uint16, the SemanticKITTI raw id
(``learning_map_inv``); ``rgb`` float32 holding the class colour packed as PCL does
(``0x00RRGGBB`` as uint32, reinterpreted as float32: what RViz and PCL's ``PointXYZRGB`` read);
``prob`` float32, the probability of that class; ``generated`` uint8, 1 for a generated point and
0 for an observed one merged in.
"""

from __future__ import annotations

import numpy as np

from . import classes

#: The column names, in order.
COLUMNS = ("x", "y", "z", "label", "rgb", "prob", "generated")


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """``[N, 3]`` uint8 colours -> ``[N]`` float32 packed as PCL's ``rgb`` field."""
    c = np.asarray(rgb, np.uint32)  # [N, 3]
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4")  # [N]


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """The inverse of :func:`pack_rgb`: ``[N]`` float32 -> ``[N, 3]`` uint8."""
    u = np.ascontiguousarray(packed, "<f4").view("<u4")  # [N]
    return np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1).astype(np.uint8)


def completion_columns(points: np.ndarray, labels: np.ndarray, probs: np.ndarray,
                       generated: np.ndarray) -> dict[str, np.ndarray]:
    """The :data:`COLUMNS` of a completion: ``points [M, 3]``, learning-class ``labels [M]``,
    class probabilities ``probs [M, C]`` and the ``generated [M]`` mask."""
    pts = np.asarray(points, np.float32)  # [M, 3]
    lab = np.asarray(labels, np.int64)  # [M]
    prob = np.take_along_axis(np.asarray(probs, np.float32), lab[:, None], axis=1)[:, 0]  # [M]
    return {"x": pts[:, 0].copy(), "y": pts[:, 1].copy(), "z": pts[:, 2].copy(),
            "label": classes.to_raw(lab).astype(np.uint16), "rgb": pack_rgb(classes.colors_rgb(lab)),
            "prob": prob.astype(np.float32), "generated": np.asarray(generated, bool).astype(np.uint8)}


__all__ = ["COLUMNS", "completion_columns", "pack_rgb", "unpack_rgb"]
