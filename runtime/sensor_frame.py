"""The sensor's frame and the model's: ``--extrinsics``, ``--sensor-height``, ``--output-frame``.

The model was trained in KITTI's velodyne frame: x forward, y left, z up, the origin at the
sensor, which rides :data:`KITTI_SENSOR_HEIGHT` (1.73 m) above the road. A :class:`SensorFrame`
holds the rigid transform ``M`` (4 x 4) from the input's frame (the sensor's) into the model's,
``p_model = R p + t``: in tf terms the pose of the sensor in the model's frame. A run maps every
scan with :meth:`SensorFrame.to_model` before the completion and the completed points back with
:meth:`SensorFrame.to_output` (the input's frame unless ``--output-frame model``). The SSC voxel
outputs are grids of the model's frame (V_kitti lies ahead of KITTI's sensor) and are always
made from the model-frame points.

``--extrinsics`` takes 16 numbers (``M`` row by row), 12 (its top three rows, ``[R | t]``), 6
(``x, y, z, roll, pitch, yaw``: metres and radians, ROS REP 103: roll about x, pitch about y, yaw
about z, ``R = Rz(yaw) Ry(pitch) Rx(roll)``) or a text file holding one of these (``#`` starts a
comment). ``--sensor-height H`` is the shortcut for a sensor mounted level, H metres above the
road: ``t = (0, 0, H - 1.73)``. Only rigid transforms are taken (the model reads metres; a
reflection, which a left-handed sensor frame needs, with a warning), and an offset beyond
:data:`MAX_OFFSET_M` is refused as no mounting offset.

Numpy only (no torch): ``diffssc complete`` (``runs.dataset``) and the ROS 2 node share it.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InputError
from .io.cloud import IntensityChoice, Scan, intensity_choice
from .io.poses import rotation_rpy

if TYPE_CHECKING:
    from .pipeline import Completion

#: The height of KITTI's (and the synthetic world's) LiDAR above the road, metres: the model's
#: frame puts the road at ``z = -KITTI_SENSOR_HEIGHT``.
KITTI_SENSOR_HEIGHT = 1.73
#: ``--output-frame``: the frame the point outputs are written in.
OUTPUT_FRAMES = ("input", "model")
#: The largest translation a sensor mounting may have (m); farther is a map or odometry pose.
MAX_OFFSET_M = 10.0
#: The highest ``--sensor-height`` (m): the model completes street scenes seen from a vehicle.
MAX_SENSOR_HEIGHT = 10.0
#: How far ``R^T R`` may be from the identity (printed matrices carry rounding; a larger error
#: scales or shears the scan, and the model reads metres).
RIGID_TOLERANCE = 1e-3
#: The forms of ``--extrinsics``, for messages.
FORMS = ("16 numbers (the 4 x 4 matrix row by row), 12 (its top three rows [R | t]) or 6 "
         "(x,y,z,roll,pitch,yaw in metres and radians, REP 103: R = Rz(yaw) Ry(pitch) Rx(roll)), "
         "or a text file holding them")

_IDENTITY = tuple(float(v) for v in np.eye(4).ravel())


def _numbers(text: str) -> list[float] | None:
    """The numbers of ``text`` (commas, spaces, semicolons, brackets between them; ``#`` to the
    end of a line is a comment), or None when a word is no number."""
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    words = [w for w in re.split(r"[\s,;\[\]()]+", body) if w]
    try:
        return [float(w) for w in words]
    except ValueError:
        return None


def _first_word(text: str) -> str:
    return next(w for w in re.split(r"[\s,;\[\]()]+", text) if w and _numbers(w) is None)


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name too long for a path: numbers mistyped
        return False


def _matrix(values: list[float], where: str) -> np.ndarray:
    """16, 12 or 6 numbers -> ``M`` ``[4, 4]`` float64 (not yet checked as rigid)."""
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{where}: a value is not finite ({', '.join(f'{v:g}' for v in values)}); give {FORMS}")
    m = np.eye(4)
    if len(values) == 16:
        return np.array(values, np.float64).reshape(4, 4)
    if len(values) == 12:
        m[:3] = np.array(values, np.float64).reshape(3, 4)
        return m
    if len(values) == 6:
        angles = values[3:]
        big = next((a for a in angles if abs(a) > 2 * math.pi), None)
        if big is not None:
            raise InputError(f"{where}: roll, pitch and yaw are radians; {big:g} is more than a turn (in degrees? "
                             f"{big:g} deg = {math.radians(big):.4f} rad)")
        m[:3, :3] = rotation_rpy(*angles)
        m[:3, 3] = values[:3]
        return m
    raise InputError(f"{where}: {len(values)} numbers; give {FORMS}")


def _check_rigid(m: np.ndarray, where: str) -> None:
    """Refuse a matrix that is not an isometry of a sensor mounting (a rotation, or a reflection
    of a left-handed frame, and a translation of at most ``MAX_OFFSET_M``)."""
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9, rtol=0.0):
        raise InputError(f"{where}: the bottom row is {' '.join(f'{v:g}' for v in m[3])}, not 0 0 0 1: not a rigid "
                         "transform (a projection?); give the sensor's rotation and translation only")
    r = m[:3, :3]
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    if error > RIGID_TOLERANCE:
        scales = np.linalg.norm(r, axis=0)
        raise InputError(f"{where}: not a rigid transform: its rotation part is not orthonormal (max |R^T R - I| = "
                         f"{error:.3g}; column lengths, the scale, {' '.join(f'{s:.4g}' for s in scales)}): the model "
                         "reads metres, so give a rotation and a translation only (or x,y,z,roll,pitch,yaw)")
    offset = float(np.linalg.norm(m[:3, 3]))
    if offset > MAX_OFFSET_M:
        raise InputError(f"{where}: moves the scan by {offset:.1f} m, not a mounting offset (at most "
                         f"{MAX_OFFSET_M:g} m): it maps the sensor's frame to the model's, which is centred on the "
                         "sensor; a map or odometry pose does not belong here")


def _warn_reflection(m: np.ndarray, where: str) -> None:
    """A mirror (det R < 0) is right for a left-handed sensor frame and a sign error otherwise: said."""
    det = float(np.linalg.det(m[:3, :3]))
    if det < 0:
        warnings.warn(f"{where}: a reflection (det R = {det:.3g}): it mirrors the scan, as a left-handed sensor frame "
                      "needs (y to the right, as CARLA's); for a right-handed sensor a sign is wrong", stacklevel=3)


def _read_numbers(path: Path, flag: str) -> list[float]:
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(f"{flag} {path}: cannot read it ({exc.strerror or exc}); give {FORMS}") from None
    values = _numbers(text)
    if values is None:
        raise InputError(f"{path}: not numbers ({_first_word(text)!r}); the {flag} file must hold {FORMS}")
    return values


def parse_extrinsics(text: str, flag: str = "--extrinsics") -> np.ndarray:
    """``--extrinsics`` (numbers, or the path of a text file holding them; :data:`FORMS`) ->
    ``M`` ``[4, 4]`` float64 from the input's frame to the model's, rigid (a reflection is taken
    with a warning); ``InputError`` naming ``flag`` (or the file) and the fix."""
    values = _numbers(text)
    where = f"{flag} {text!r}"
    if values:
        m = _matrix(values, where)
    else:
        path = Path(text)
        if not _is_file(path):
            word = repr(_first_word(text)) if values is None else "nothing"
            raise InputError(f"{flag} {text}: neither numbers ({word} is no number) nor a file (no such file); "
                             f"give {FORMS}")
        where = f"{flag} {path}"
        m = _matrix(_read_numbers(path, flag), str(path))
    _check_rigid(m, where)
    _warn_reflection(m, where)
    return m


def parse_sensor_height(text: str | float, flag: str = "--sensor-height") -> float:
    """``--sensor-height`` -> metres in (0, :data:`MAX_SENSOR_HEIGHT`]; ``InputError`` naming the flag."""
    try:
        height = float(text)
    except (TypeError, ValueError):
        height = math.nan
    if not math.isfinite(height):
        raise InputError(f"{flag} {text!r}: not a finite number; give the sensor's height in metres above the road "
                         f"(KITTI's is {KITTI_SENSOR_HEIGHT})")
    if not 0.0 < height <= MAX_SENSOR_HEIGHT:
        raise InputError(f"{flag} {height:g}: the sensor's height must be metres above the road, in (0, "
                         f"{MAX_SENSOR_HEIGHT:g}] (KITTI's is {KITTI_SENSOR_HEIGHT}); the model completes street "
                         "scenes seen from a vehicle")
    return height


@dataclass(frozen=True)
class SensorFrame:
    """The transform of a run between the input's frame and the model's (see the module docstring).

    Attributes:
        matrix: ``M`` row by row (16 floats), input -> model; the identity by default.
        output: ``"input"`` (default): point outputs go back to the input's frame; ``"model"``:
            they stay in the model's.
    """

    matrix: tuple[float, ...] = _IDENTITY
    output: str = "input"

    def __post_init__(self) -> None:
        if self.output not in OUTPUT_FRAMES:
            raise InputError(f"unknown --output-frame {self.output!r}; choose one of {', '.join(OUTPUT_FRAMES)}")
        if len(self.matrix) != 16:
            raise InputError(f"a SensorFrame's matrix is 16 numbers, got {len(self.matrix)}")
        _check_rigid(np.array(self.matrix, np.float64).reshape(4, 4), "--extrinsics")

    @classmethod
    def from_flags(cls, extrinsics: str | None = None, sensor_height: str | float | None = None,
                   output_frame: str = "input") -> "SensorFrame":
        """The frame named by ``--extrinsics``, ``--sensor-height`` (at most one of them) and
        ``--output-frame``; every value checked, refusals naming the flag."""
        if extrinsics is not None and sensor_height is not None:
            raise InputError(f"--sensor-height and --extrinsics both place the sensor; give one: the height as the "
                             f"translation's z = H - {KITTI_SENSOR_HEIGHT} in --extrinsics, or --sensor-height alone")
        if extrinsics is not None:
            m = parse_extrinsics(extrinsics)
        else:
            m = np.eye(4)
            if sensor_height is not None:
                m[2, 3] = parse_sensor_height(sensor_height) - KITTI_SENSOR_HEIGHT
        return cls(tuple(float(v) for v in m.ravel()), output_frame)

    @property
    def transform(self) -> np.ndarray:
        """``M`` ``[4, 4]`` float64: input -> model."""
        return np.array(self.matrix, np.float64).reshape(4, 4)

    @property
    def is_identity(self) -> bool:
        """Whether the input is already in the model's frame (nothing is moved)."""
        return self.matrix == _IDENTITY

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """Points ``[N, >=3]`` of the input's frame -> the model's (x, y, z moved; the other
        columns, remission, kept); float32. The identity returns ``points`` itself."""
        return points if self.is_identity else _apply(self.transform, points)

    def to_input(self, points: np.ndarray) -> np.ndarray:
        """Points ``[M, >=3]`` of the model's frame -> the input's (the inverse of :meth:`to_model`)."""
        return points if self.is_identity else _apply(np.linalg.inv(self.transform), points)

    def to_output(self, points: np.ndarray) -> np.ndarray:
        """Completed points ``[M, >=3]`` of the model's frame -> the frame the outputs are written in."""
        return self.to_input(points) if self.output == "input" else points

    def settings(self) -> dict[str, Any]:
        """What a run's journal and NPZ record: nothing for the identity (a run in the model's
        frame keeps the header of runs before this setting existed), else the matrix (row by
        row) and the output frame."""
        return {} if self.is_identity else {"extrinsics": list(self.matrix), "output_frame": self.output}

    def completion_in_output_frame(self, result: Completion) -> Completion:
        """``result`` (model frame) with its points, input points and diffusion points in the
        output frame and :meth:`settings` in its settings; ``result`` itself for the identity."""
        if self.is_identity:
            return result
        diffusion = None if result.diffusion_points is None else self.to_output(result.diffusion_points)
        return dataclasses.replace(result, points=self.to_output(result.points),
                                   input_points=self.to_output(result.input_points), diffusion_points=diffusion,
                                   settings={**result.settings, **self.settings()})


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    out = pts.astype(np.float32, copy=True)  # [N, >=3]
    out[:, :3] = pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return out


def model_points(scan: Scan, frame: SensorFrame, intensity_scale: float | None) -> tuple[np.ndarray, IntensityChoice]:
    """A decoded scan as the model reads it: ``[N, 4]`` (x, y, z in the model's frame, remission)
    or ``[N, 3]`` without intensity, and how the intensity was scaled (``io.cloud.intensity_choice``;
    ``intensity_scale`` None: auto)."""
    choice = intensity_choice(scan, intensity_scale)
    return frame.to_model(scan.as_array(choice.factor)), choice


__all__ = ["KITTI_SENSOR_HEIGHT", "OUTPUT_FRAMES", "SensorFrame", "model_points", "parse_extrinsics",
           "parse_sensor_height"]
