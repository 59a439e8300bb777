"""Per-class support gate: how far from the observed scan a generated point of each class may lie.

The local diffusion spreads the upsampled scan about a metre in every direction. Far from the
observation that spread is right for some classes and wrong for others: road, sidewalk and
terrain continue between the scan rings, so generated ground points are mostly true even metres
away from any return, while a generated car or pole point half a metre off the observed surface
is mostly empty space (measured on the synthetic benchmark: 83 % of the generated road voxels
are road in the ground truth, 11 % of the generated car voxels are car). mIoU weighs every class
equally, so one blurred car costs as much as a whole road gained.

The gate keeps a generated point of class ``c`` only where its distance to the nearest observed
point is at most ``r_c`` metres (``None``: no limit; ``0``: the class is never added; distances are
``metrics.nearest_distances``, exact). The radii
are not chosen by hand: ``diffssc calibrate`` picks, per class, the radius that maximises that
class's SSC IoU on ground-truth frames of the *training* sequences (:mod:`.calibrate`) and writes
them, with their provenance, to ``support_gate.json`` in the model folder. The pipeline applies
the gate after visibility carving; observed points are never gated.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config_base import ConfigSection, is_number
from .errors import InputError
from .io.classes import CLASS_NAMES
from .io.files import atomic_write_bytes

__all__ = ["SupportGateConfig", "GATE_FILE", "support_mask", "read_gate", "write_gate"]

#: File name of the calibrated gate inside a model folder.
GATE_FILE = "support_gate.json"


@dataclass(frozen=True)
class SupportGateConfig(ConfigSection):
    """Support radius per learning class.

    Args:
        radii: ``{class name: metres or None}`` for classes 1..19 (``None`` = unlimited; a
            class left out is unlimited; class 0 / unlabeled is never gated).
        weights_sha256: the export the radii were calibrated for (``manifest.json``'s
            ``weights_sha256``); a gate of another export is refused.
        calibration: provenance and scores of the calibration run (free-form, saved as is).
    """

    radii: dict[str, float | None]
    weights_sha256: str = ""
    calibration: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.calibration, dict):
            raise InputError(f"SupportGateConfig.calibration must be an object, got {type(self.calibration).__name__}")
        if not isinstance(self.radii, dict):
            raise InputError(f"SupportGateConfig.radii must be an object {{class name: metres}}, got {self.radii!r}")
        unknown = sorted(set(self.radii) - set(CLASS_NAMES[1:]))
        if unknown:
            raise InputError(f"SupportGateConfig.radii: unknown classes {unknown}; known: {list(CLASS_NAMES[1:])}")
        for name, r in self.radii.items():
            if r is not None and (not is_number(r) or not math.isfinite(r) or r < 0):
                raise InputError(f"SupportGateConfig.radii[{name!r}] must be >= 0 metres or null "
                                 f"(unlimited), got {r!r}")

    def radius_table(self) -> np.ndarray:
        """``[C]`` float64 radius per class index (``inf`` = unlimited)."""
        table = np.full(len(CLASS_NAMES), np.inf)
        for c, name in enumerate(CLASS_NAMES):
            r = self.radii.get(name) if c else None
            table[c] = np.inf if r is None else float(r)
        return table

    @classmethod
    def from_table(cls, table: np.ndarray, weights_sha256: str = "",
                   calibration: dict[str, Any] | None = None) -> "SupportGateConfig":
        """Inverse of :meth:`radius_table` (``inf`` -> ``None``)."""
        radii = {CLASS_NAMES[c]: (None if not np.isfinite(table[c]) else float(table[c]))
                 for c in range(1, len(CLASS_NAMES))}
        return cls(radii, weights_sha256, dict(calibration or {}))


def support_mask(distances: np.ndarray, labels: np.ndarray, gate: SupportGateConfig) -> np.ndarray:
    """``[M]`` bool: True where a generated point of class ``labels [M]`` at ``distances [M]``
    from the observed scan lies within its class's support radius."""
    labels = np.asarray(labels, np.int64).reshape(-1)
    if labels.size and (labels.min() < 0 or labels.max() >= len(CLASS_NAMES)):
        raise InputError(f"support gate: labels must be learning classes 0..{len(CLASS_NAMES) - 1}")
    return np.asarray(distances) <= gate.radius_table()[labels]


def read_gate(path: str | Path, weights_sha256: str | None = None) -> SupportGateConfig:
    """Load a gate JSON written by ``diffssc calibrate``; checks it belongs to the export."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{path}: support gate file not found (run `diffssc calibrate`)") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable support gate JSON ({exc}); re-run `diffssc calibrate` "
                         "or delete the file to complete without the gate") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: a support gate must be a JSON object, got {type(data).__name__}")
    try:
        gate = SupportGateConfig.from_dict(data)
    except (InputError, TypeError) as exc:
        raise InputError(f"{path}: {exc}") from exc
    if weights_sha256 is not None and gate.weights_sha256 != weights_sha256:
        raise InputError(f"{path} was calibrated for another export (weights {gate.weights_sha256[:12] or '?'}, "
                         f"model {weights_sha256[:12]}); re-run `diffssc calibrate` on this model or delete the file")
    return gate


def write_gate(path: str | Path, gate: SupportGateConfig) -> None:
    """Write ``gate`` as JSON, atomically."""
    atomic_write_bytes(path, (json.dumps(gate.to_dict(), indent=2, sort_keys=True) + "\n").encode())
