"""The KITTI object-detection layout: calibration, label lines, boxes, and a frame reader/writer.

Layout of a split folder (``training/`` or ``testing/``), one file per frame id ``NNNNNN``::

    velodyne/NNNNNN.bin   float32 little-endian N×4 (x, y, z, reflectance), LiDAR frame
    calib/NNNNNN.txt      P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    label_2/NNNNNN.txt    one object per line (absent in the testing split)
    rings/NNNNNN.npy      optional, ours: int16[N] laser id per point (written by the simulator)

Frames. KITTI labels live in the *rectified camera frame* (x right, y down, z forward, metres):
``location`` is the BOTTOM centre of the box, ``rotation_y`` ∈ [−π, π] the rotation around the
camera's y axis, 0 when the object's length points along the camera's +x. The project works in the
*LiDAR frame* (x forward, y left, z up; see ``service.boxes``), with :class:`Box3D` centred in the
middle of the box volume and its heading counter-clockwise from +x. Every conversion goes through
the calibration matrices (nothing hard-codes "heading = −rotation_y − π/2", which only holds for an
ideal calibration): a point maps as ``x_rect = R0_rect · (Tr_velo_to_cam · [x_velo; 1])``.

A KITTI box is upright in the camera frame, which is tilted by about 0.8° against the LiDAR (0.80° and
0.85° in the calibrations of ``../shared/data/kitti``); :class:`Box3D` is upright in the LiDAR frame. The
conversion keeps the box's centre exactly and its heading exactly (as the heading of the box's length
axis seen from above), and ignores the tilt, which moves a car's corners by up to about 3 cm in height
(8 cm for a 12 m truck) against the devkit's box; the points counted inside differ by at most a few.

Classes: KITTI types map to the project's classes by :data:`KITTI_CLASS_MAP`. ``DontCare`` entries
are 2D image regions without 3D boxes; they become :class:`IgnoreRegions`. Every other type
(``Tram``, ``Misc``, or a type KITTI does not define) is an *ignored object*: it has a 3D box and
is kept (``KittiObject.cls is None``), and an evaluation must count a detection matching it as
neither a true nor a false positive, and never count it as missed.

Numbers are float64 throughout this module (labels are written to 0.01, calibrations to 13
significant digits); points may come in as float32 and are converted.

The module is numpy-only (no torch), so the simulator and the evaluation run in a serving install.
"""

from __future__ import annotations

import enum
import math
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from service.boxes import box_corners, wrap_angle
from service.errors import InvalidSweepError, LaserNetError, quoted
from service.files import simulation_meta
from service.sweep import LOCAL_MAX_POINTS, Sweep, read_ring_file, read_sweep, write_kitti_bin

__all__ = [
    "CLASS_NAMES",
    "CLASS_TO_KITTI",
    "DONTCARE",
    "KITTI_CLASS_MAP",
    "KITTI_TYPES",
    "NO_BBOX",
    "Box3D",
    "Calibration",
    "DatasetError",
    "Difficulty",
    "IgnoreRegions",
    "KittiDataset",
    "KittiFrame",
    "KittiObject",
    "LabelFormatError",
    "LabelObject",
    "box_to_label",
    "boxes_to_array",
    "count_points_in_boxes",
    "difficulty",
    "format_label_line",
    "kitti_class",
    "label_to_box",
    "parse_label_line",
    "points_in_boxes",
    "read_calib",
    "read_label_file",
    "write_calib",
    "write_frame",
    "write_label_file",
]

PathLike = str | os.PathLike[str]

#: The project's object classes (background is implicit), in the network's channel order.
CLASS_NAMES = ("vehicle", "pedestrian", "bike")
#: KITTI type → project class. Types not listed (except DontCare) are ignored objects.
KITTI_CLASS_MAP = {
    "Car": "vehicle",
    "Van": "vehicle",
    "Truck": "vehicle",
    "Pedestrian": "pedestrian",
    "Person_sitting": "pedestrian",
    "Cyclist": "bike",
}
#: The KITTI type each project class is written as (by the simulator, or when exporting detections).
CLASS_TO_KITTI = {"vehicle": "Car", "pedestrian": "Pedestrian", "bike": "Cyclist"}
DONTCARE = "DontCare"
#: Every type the KITTI object benchmark defines.
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", DONTCARE)
_TYPES_BY_LOWER = {name.lower(): name for name in KITTI_TYPES}
#: The 2D box :func:`box_to_label` writes for a box no part of which is seen by the camera.
NO_BBOX = (-1.0, -1.0, -1.0, -1.0)
#: KITTI's default image size (width, height) in pixels; the calibration files do not carry it.
DEFAULT_IMAGE_SIZE = (1242, 375)

# Corners closer to camera 2's image plane than this (metres of depth) are clipped away before
# projecting: the projection of a point at depth → 0 runs off to infinity.
_NEAR_DEPTH = 1e-3
# The 12 edges of a box in corners_3d order (bottom b1..b4, top b1..b4).
_BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
# Keys read_calib accepts, with the KITTI tracking benchmark's spellings as aliases.
_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_CALIB_SHAPES = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}
# The numeric fields of a label line, after the type, for error messages.
_LABEL_NUMBER_FIELDS = (
    *("truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l"),
    *("x", "y", "z", "rotation_y", "score"),
)
_FRAME_ID = re.compile(r"^[A-Za-z0-9_\-]+$")


class DatasetError(LaserNetError):
    """A dataset folder or file is missing or malformed; the message names the path."""


class LabelFormatError(DatasetError, ValueError):
    """A label line is malformed; the message gives the file and line number when known."""


def _read_text(path: Path, what: str) -> str:
    """The text of a KITTI ``what`` file; DatasetError naming the path when missing or unreadable."""
    try:
        # utf-8-sig: a byte-order mark (an editor's "UTF-8 with BOM") would stick to the first word, and
        # a first label of type "\ufeffCar" is an ignored object, silently
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: cannot read the {what} file ({error})") from None


# --------------------------------------------------------------------------------------------------
# Calibration


def _matrix(value: npt.ArrayLike, shape: tuple[int, int], name: str) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if array.shape != shape:
        if array.size == shape[0] * shape[1] and array.ndim == 1:
            array = array.reshape(shape)
        else:
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
    array.flags.writeable = False
    return array


def _homogeneous(matrix: np.ndarray) -> np.ndarray:
    """A [3, 3] or [3, 4] matrix as the [4, 4] homogeneous transform it stands for."""
    out = np.eye(4)
    out[:3, : matrix.shape[1]] = matrix
    return out


def _points3(xyz: npt.ArrayLike, name: str = "xyz") -> np.ndarray:
    array = np.asarray(xyz, dtype=np.float64)
    if array.ndim < 1 or array.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [..., 3], got {list(array.shape)}")
    return array


@dataclass(frozen=True, eq=False)
class Calibration:
    """A KITTI frame's calibration.

    Attributes:
        P2: float64[3, 4] projection of camera 2 (the left colour camera the labels refer to),
            rectified camera frame (metres) → homogeneous pixels.
        R0_rect: float64[3, 3] rotation, camera 0 frame → rectified camera frame.
        Tr_velo_to_cam: float64[3, 4] rigid transform, LiDAR frame → camera 0 frame (metres).
        image_size: (width, height) of camera 2's image in pixels; the calibration file does not
            carry it (KITTI's images are 1224–1242 × 370–376), so it is given by the reader.
        P0, P1, P3: float64[3, 4] projections of the other cameras, or None when unknown
            (:func:`write_calib` then writes P2 in their place).
        Tr_imu_to_velo: float64[3, 4] rigid transform IMU → LiDAR, or None when unknown
            (written as the identity).

    Arrays are stored as read-only float64 copies.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    P3: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name, shape in _CALIB_SHAPES.items():
            value = getattr(self, name)
            if value is None:
                if name in ("P2", "R0_rect", "Tr_velo_to_cam"):
                    raise ValueError(f"{name} is required")
                continue
            object.__setattr__(self, name, _matrix(value, shape, name))
        size = tuple(self.image_size)
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0 for v in size):
            raise ValueError(
                f"image_size must be (width, height) in positive pixels, got {self.image_size!r}"
            )
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        if abs(self.P2[2, 2]) < 1e-12:
            raise ValueError("P2's third row must map depth (P2[2, 2] != 0)")
        if abs(np.linalg.det(self.velo_to_rect_matrix)) < 1e-9:
            raise ValueError("R0_rect · Tr_velo_to_cam is singular; it must be a rigid transform")

    @classmethod
    def canonical(cls) -> Calibration:
        """A typical KITTI calibration: the values of training frame 000000 (drive 2011_09_28),
        copied from its ``calib/000000.txt``, with KITTI's usual 1242 × 375 image."""
        return cls(
            P0=[
                [7.070493e02, 0.0, 6.040814e02, 0.0],
                [0.0, 7.070493e02, 1.805066e02, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            P1=[
                [7.070493e02, 0.0, 6.040814e02, -3.797842e02],
                [0.0, 7.070493e02, 1.805066e02, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            P2=[
                [7.070493e02, 0.0, 6.040814e02, 4.575831e01],
                [0.0, 7.070493e02, 1.805066e02, -3.454157e-01],
                [0.0, 0.0, 1.0, 4.981016e-03],
            ],
            P3=[
                [7.070493e02, 0.0, 6.040814e02, -3.341081e02],
                [0.0, 7.070493e02, 1.805066e02, 2.330660e00],
                [0.0, 0.0, 1.0, 3.201153e-03],
            ],
            R0_rect=[
                [9.999128e-01, 1.009263e-02, -8.511932e-03],
                [-1.012729e-02, 9.999406e-01, -4.037671e-03],
                [8.470675e-03, 4.123522e-03, 9.999556e-01],
            ],
            Tr_velo_to_cam=[
                [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02],
                [-1.162982e-03, 2.749836e-03, -9.999955e-01, -6.127237e-02],
                [9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01],
            ],
            Tr_imu_to_velo=[
                [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
                [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
                [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01],
            ],
            image_size=DEFAULT_IMAGE_SIZE,
        )

    @cached_property
    def velo_to_rect_matrix(self) -> np.ndarray:
        """float64[4, 4] homogeneous transform LiDAR frame → rectified camera frame."""
        matrix = _homogeneous(self.R0_rect) @ _homogeneous(self.Tr_velo_to_cam)
        matrix.flags.writeable = False
        return matrix

    @cached_property
    def rect_to_velo_matrix(self) -> np.ndarray:
        """float64[4, 4] homogeneous transform rectified camera frame → LiDAR frame."""
        matrix = np.linalg.inv(self.velo_to_rect_matrix)
        matrix.flags.writeable = False
        return matrix

    def velo_to_rect(self, xyz: npt.ArrayLike) -> np.ndarray:
        """LiDAR-frame points → rectified camera frame. xyz: float[..., 3] m → float64[..., 3] m."""
        xyz = _points3(xyz)
        m = self.velo_to_rect_matrix
        return xyz @ m[:3, :3].T + m[:3, 3]

    def rect_to_velo(self, xyz: npt.ArrayLike) -> np.ndarray:
        """Rectified-camera points → LiDAR frame. xyz: float[..., 3] m → float64[..., 3] m."""
        xyz = _points3(xyz)
        m = self.rect_to_velo_matrix
        return xyz @ m[:3, :3].T + m[:3, 3]

    def project_rect(self, xyz_rect: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Project rectified-camera points into camera 2's image.

        xyz_rect: float[..., 3] metres. Returns ``(uv float64[..., 2] pixels, depth float64[...]
        metres)``; depth is along camera 2's optical axis, positive in front of it. Points with
        depth ≤ 0 have no image and get ``uv = NaN`` (so every "inside a 2D box" test is False).
        """
        xyz = _points3(xyz_rect, "xyz_rect")
        h = xyz @ self.P2[:, :3].T + self.P2[:, 3]
        depth = h[..., 2]
        front = depth > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = h[..., :2] / np.where(front, depth, 1.0)[..., None]
        uv[~front] = np.nan
        return uv, depth

    def project_velo(self, xyz: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Project LiDAR-frame points into camera 2's image: as :meth:`project_rect` on
        ``velo_to_rect(xyz)``. xyz: float[..., 3] m → (uv float64[..., 2] px, depth float64[...] m)."""
        return self.project_rect(self.velo_to_rect(xyz))

    def in_view(self, xyz: npt.ArrayLike) -> np.ndarray:
        """Whether LiDAR-frame points lie in camera 2's horizontal field of view: in front of it and
        projecting between its image's left and right edges (``image_size``), at any height. KITTI labels
        what camera 2 sees; an object whose points run above or below the image shows in it by others
        (the road just ahead of the car is below it). xyz: float[..., 3] m → bool[...]."""
        uv, depth = self.project_velo(xyz)
        with np.errstate(invalid="ignore"):  # NaN u behind the camera compares False
            return (uv[..., 0] >= 0) & (uv[..., 0] < self.image_size[0]) & (depth > 0)

    def heading_to_rotation_y(self, heading: npt.ArrayLike) -> np.ndarray:
        """LiDAR heading (rad, CCW from +x) → KITTI rotation_y (rad), both wrapped to (−π, π].

        The exact inverse of :meth:`rotation_y_to_heading`. float[...] → float64[...].
        """
        heading = np.asarray(heading, dtype=np.float64)
        direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        # [c, −s] with c = cos ry, s = sin ry, up to a positive factor (see rotation_y_to_heading).
        v = direction @ np.linalg.inv(self._heading_matrix).T
        return wrap_angle(np.arctan2(-v[..., 1], v[..., 0]))

    def rotation_y_to_heading(self, rotation_y: npt.ArrayLike) -> np.ndarray:
        """KITTI rotation_y (rad) → LiDAR heading (rad, CCW from +x), wrapped to (−π, π].

        The object's length axis points along ``(cos ry, 0, −sin ry)`` in the rectified camera
        frame; the heading is the direction of that axis in the LiDAR frame seen from above.
        float[...] → float64[...].
        """
        ry = np.asarray(rotation_y, dtype=np.float64)
        d = np.stack([np.cos(ry), -np.sin(ry)], axis=-1) @ self._heading_matrix.T
        return wrap_angle(np.arctan2(d[..., 1], d[..., 0]))

    @cached_property
    def _heading_matrix(self) -> np.ndarray:
        """float64[2, 2] A with (LiDAR x, y of a rect-frame direction (a, 0, b)) = A · (a, b)."""
        rotation = self.rect_to_velo_matrix[:3, :3]
        return rotation[:2][:, [0, 2]]


def read_calib(path: PathLike, *, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> Calibration:
    """Read a KITTI ``calib/NNNNNN.txt`` file (``KEY: v1 v2 ...`` lines).

    P2, R0_rect and Tr_velo_to_cam are required; P0, P1, P3 and Tr_imu_to_velo are kept when
    present; other keys are ignored. The tracking benchmark's spellings (R_rect, Tr_velo_cam,
    Tr_imu_velo) are accepted, written as its files write them: without the colon
    (``R_rect 9.99e-01 ...``). ``image_size`` (width, height) is not in the file and is taken
    from the argument.

    Raises:
        DatasetError: the file is missing, a line is malformed, or a required key is absent.
    """
    file_path = Path(path)
    text = _read_text(file_path, "calibration")
    values: dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:  # the tracking benchmark's R_rect, Tr_velo_cam, Tr_imu_velo lines have no colon
            key, *tail = line.split(maxsplit=1)
            rest, sep = (tail[0] if tail else ""), (" " if key in _CALIB_ALIASES else "")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        if not sep:
            raise DatasetError(f"{file_path}:{number}: expected 'KEY: values', got {line[:60]!r}")
        if key not in _CALIB_SHAPES:
            continue
        shape = _CALIB_SHAPES[key]
        try:
            numbers = np.array([float(token) for token in rest.split()], dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{file_path}:{number}: {key} has a value that is not a number") from None
        if numbers.size != shape[0] * shape[1] or not np.all(np.isfinite(numbers)):
            raise DatasetError(
                f"{file_path}:{number}: {key} needs {shape[0] * shape[1]} finite numbers, got {numbers.size}"
            )
        values[key] = numbers.reshape(shape)
    missing = [key for key in ("P2", "R0_rect", "Tr_velo_to_cam") if key not in values]
    if missing:
        raise DatasetError(f"{file_path}: calibration lacks {', '.join(missing)}")
    try:
        return Calibration(image_size=image_size, **values)
    except ValueError as error:
        raise DatasetError(f"{file_path}: {error}") from None


def write_calib(path: PathLike, calib: Calibration) -> None:
    """Write ``calib`` as a KITTI calibration file, in KITTI's own layout and precision.

    Keys P0, P1, P2, P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo, values as ``%.12e``, and the
    blank last line the official files end with. Unknown P0/P1/P3 are written as P2 and an unknown
    Tr_imu_to_velo as the identity, so every KITTI tool finds the keys it expects.
    """
    identity = np.hstack([np.eye(3), np.zeros((3, 1))])
    rows = [
        ("P0", calib.P0 if calib.P0 is not None else calib.P2),
        ("P1", calib.P1 if calib.P1 is not None else calib.P2),
        ("P2", calib.P2),
        ("P3", calib.P3 if calib.P3 is not None else calib.P2),
        ("R0_rect", calib.R0_rect),
        ("Tr_velo_to_cam", calib.Tr_velo_to_cam),
        ("Tr_imu_to_velo", calib.Tr_imu_to_velo if calib.Tr_imu_to_velo is not None else identity),
    ]
    lines = [f"{key}: " + " ".join(f"{v:.12e}" for v in matrix.ravel()) for key, matrix in rows]
    Path(path).write_text("\n".join(lines) + "\n\n")


# --------------------------------------------------------------------------------------------------
# Label lines


def _finite_float(value: object, name: str) -> float:
    number = float(value)  # type: ignore[arg-type]
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {number}")
    return number


@dataclass(frozen=True, eq=False)
class LabelObject:
    """One line of a KITTI label file.

    Attributes:
        type: KITTI type (``Car``, ``Pedestrian``, ..., ``DontCare``: one of :data:`KITTI_TYPES`), read in
            any case as the devkit compares them (``car`` is ``Car``) and kept in KITTI's spelling.
        truncated: fraction of the object outside the image, [0, 1] (−1 for DontCare).
        occluded: 0 fully visible, 1 partly, 2 largely occluded, 3 unknown (−1 for DontCare).
        alpha: observation angle, radians, [−π, π] (−10 for DontCare).
        bbox: float64[4] 2D box in camera 2's image, (x1, y1, x2, y2) pixels.
        h, w, l: box height, width, length, metres (−1 for DontCare).
        location: float64[3] bottom centre of the box, rectified camera frame, metres.
        rotation_y: rotation around the camera's y axis, radians, [−π, π] (−10 for DontCare).
        score: detection confidence (result files), or None for ground truth.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: np.ndarray
    h: float
    w: float
    l: float  # noqa: E741 -- KITTI's own name for the length
    location: np.ndarray
    rotation_y: float
    score: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.type, str) or not self.type or any(c.isspace() for c in self.type):
            raise ValueError(f"type must be one non-empty token without whitespace, got {self.type!r}")
        kitti_type = _TYPES_BY_LOWER.get(self.type.lower())
        if kitti_type is None:  # a `Bus` or `Automobile` was ignored: its objects silently unscored
            raise ValueError(
                f"type {quoted(self.type)} is not one of KITTI's ({', '.join(KITTI_TYPES)}, in any case)"
            )
        object.__setattr__(self, "type", kitti_type)
        for name in ("truncated", "alpha", "h", "w", "l", "rotation_y"):
            object.__setattr__(self, name, _finite_float(getattr(self, name), name))
        if self.score is not None:
            object.__setattr__(self, "score", _finite_float(self.score, "score"))
        occluded = self.occluded
        if isinstance(occluded, (float, np.floating)) and float(occluded).is_integer():
            occluded = int(occluded)
        if isinstance(occluded, bool) or not isinstance(occluded, (int, np.integer)):
            raise ValueError(f"occluded must be an integer (0..3, −1 for DontCare), got {self.occluded!r}")
        object.__setattr__(self, "occluded", int(occluded))
        for name, size in (("bbox", 4), ("location", 3)):
            array = np.array(getattr(self, name), dtype=np.float64)
            if array.shape != (size,):
                raise ValueError(f"{name} must have shape [{size}], got {list(array.shape)}")
            if not np.all(np.isfinite(array)):
                raise ValueError(f"{name} must be finite, got {array.tolist()}")
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def is_dontcare(self) -> bool:
        return self.type == DONTCARE

    @property
    def bbox_height(self) -> float:
        """Height of the 2D box in pixels (y2 − y1)."""
        return float(self.bbox[3] - self.bbox[1])


def parse_label_line(
    line: str, *, line_number: int | None = None, source: PathLike | None = None
) -> LabelObject:
    """Parse one KITTI label line: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z
    rotation_y [score]`` (15 or 16 whitespace-separated fields).

    ``line_number`` (1-based) and ``source`` (the file) only go into error messages.

    Raises:
        LabelFormatError: wrong number of fields, a field that is not a (finite) number, or an
            ``occluded`` that is not an integer; the message shows where and the offending field.
    """
    where = "label line" if line_number is None else f"line {line_number}"
    if source is not None:
        where = f"{source}: {where}"
    fields = line.split()
    if len(fields) not in (15, 16):
        raise LabelFormatError(
            f"{where}: expected 15 fields (type truncated occluded alpha x1 y1 x2 y2 h w l x y z "
            f"rotation_y) or 16 with a score, got {len(fields)}: {line.strip()[:80]!r}"
        )
    numbers: list[float] = []
    for name, token in zip(_LABEL_NUMBER_FIELDS, fields[1:], strict=False):
        try:
            number = float(token)
        except ValueError:
            raise LabelFormatError(f"{where}: {name} is not a number: {token!r}") from None
        if not math.isfinite(number):
            raise LabelFormatError(f"{where}: {name} must be finite, got {token!r}")
        numbers.append(number)
    if not numbers[1].is_integer():
        raise LabelFormatError(f"{where}: occluded must be an integer (0..3), got {fields[2]!r}")
    try:
        return LabelObject(
            type=fields[0],
            truncated=numbers[0],
            occluded=int(numbers[1]),
            alpha=numbers[2],
            bbox=np.array(numbers[3:7]),
            h=numbers[7],
            w=numbers[8],
            l=numbers[9],
            location=np.array(numbers[10:13]),
            rotation_y=numbers[13],
            score=numbers[14] if len(numbers) == 15 else None,
        )
    except ValueError as error:
        raise LabelFormatError(f"{where}: {error}") from None


def _is_official_dontcare(obj: LabelObject) -> bool:
    """Whether ``obj`` is a DontCare entry holding exactly the sentinels the official files write."""
    return (
        obj.is_dontcare
        and (obj.truncated, obj.occluded, obj.alpha, obj.rotation_y) == (-1.0, -1, -10.0, -10.0)
        and obj.h == obj.w == obj.l == -1.0
        and bool(np.all(obj.location == -1000.0))
    )


def format_label_line(obj: LabelObject) -> str:
    """One KITTI label line (no newline), in the precision of the official files.

    Every number is written with two decimals (``occluded`` as an integer), as in the official
    label files; a DontCare entry with KITTI's sentinel values is written exactly as the official
    files write it (``DontCare -1 -1 -10 x1 y1 x2 y2 -1 -1 -1 -1000 -1000 -1000 -10``). The score,
    when set, follows with nine significant digits, enough that sorting detections by it (as the
    evaluation does) is not changed by the file.
    """
    x1, y1, x2, y2 = (f"{v:.2f}" for v in obj.bbox)
    if _is_official_dontcare(obj):
        fields = [
            obj.type,
            "-1",
            "-1",
            "-10",
            x1,
            y1,
            x2,
            y2,
            "-1",
            "-1",
            "-1",
            "-1000",
            "-1000",
            "-1000",
            "-10",
        ]
    else:
        fields = [
            obj.type,
            f"{obj.truncated:.2f}",
            f"{obj.occluded:d}",
            f"{obj.alpha:.2f}",
            x1,
            y1,
            x2,
            y2,
            *(f"{v:.2f}" for v in (obj.h, obj.w, obj.l, *obj.location, obj.rotation_y)),
        ]
    if obj.score is not None:
        # 9 significant digits, float32's round trip (the devkit reads a float): 6 made ties of close
        # scores, and a tie's order is the file's, not the detector's ranking
        fields.append(f"{obj.score:.9g}")
    return " ".join(fields)


def read_label_file(path: PathLike) -> list[LabelObject]:
    """Read a KITTI label file: one :class:`LabelObject` per non-blank line, in file order.

    Raises:
        DatasetError: the file is missing or unreadable.
        LabelFormatError: a malformed line (the message gives the path and line number).
    """
    file_path = Path(path)
    text = _read_text(file_path, "label")
    return [
        parse_label_line(line, line_number=number, source=file_path)
        for number, line in enumerate(text.splitlines(), start=1)
        if line.strip()
    ]


def write_label_file(path: PathLike, objects: Sequence[LabelObject]) -> None:
    """Write a KITTI label file: one :func:`format_label_line` per object, each ending in a newline
    (an empty sequence gives an empty file, as for a KITTI frame without objects)."""
    Path(path).write_text("".join(format_label_line(obj) + "\n" for obj in objects))


# --------------------------------------------------------------------------------------------------
# Classes and difficulty


def kitti_class(kitti_type: str) -> str | None:
    """The project class of a KITTI type, or None for DontCare and ignored types (Tram, Misc, ...)."""
    return KITTI_CLASS_MAP.get(kitti_type)


class Difficulty(enum.IntEnum):
    """KITTI's difficulty levels. They nest: the evaluation's MODERATE set is every object with
    ``difficulty <= MODERATE`` (easy ones included), HARD likewise."""

    EASY = 0
    MODERATE = 1
    HARD = 2


# (level, min 2D box height px, max occluded, max truncated), easiest first: KITTI's definition.
_DIFFICULTY_LIMITS = (
    (Difficulty.EASY, 40.0, 0, 0.15),
    (Difficulty.MODERATE, 25.0, 1, 0.30),
    (Difficulty.HARD, 25.0, 2, 0.50),
)


def difficulty(obj: LabelObject) -> Difficulty | None:
    """The easiest KITTI difficulty level whose limits the object meets, or None.

    easy: 2D box height > 40 px, occluded ≤ 0, truncated ≤ 0.15; moderate: > 25 px, ≤ 1, ≤ 0.30;
    hard: > 25 px, ≤ 2, ≤ 0.50 (the devkit's ``height <= MIN_HEIGHT`` ignores a box of exactly 40 or 25 px
    at that level). DontCare entries (whose −1 sentinels would pass) get None, and so does an object
    without a 2D box (:data:`NO_BBOX`, height 0).
    """
    if obj.is_dontcare:
        return None
    height = obj.bbox_height
    for level, min_height, max_occluded, max_truncated in _DIFFICULTY_LIMITS:
        if height > min_height and obj.occluded <= max_occluded and obj.truncated <= max_truncated:
            return level
    return None


# --------------------------------------------------------------------------------------------------
# 3D boxes


@dataclass(frozen=True, eq=False)
class Box3D:
    """A 3D box in the LiDAR frame, upright (its height along z).

    Attributes:
        center: float64[3] centre of the box VOLUME (x, y, z), metres.
        size: float64[3] (l, w, h) metres: l along the heading, w across it, h vertical.
        heading: radians, counter-clockwise from +x, wrapped to (−π, π] on construction.
    """

    center: np.ndarray
    size: np.ndarray
    heading: float

    def __post_init__(self) -> None:
        for name in ("center", "size"):
            array = np.array(getattr(self, name), dtype=np.float64)
            if array.shape != (3,) or not np.all(np.isfinite(array)):
                raise ValueError(f"{name} must be 3 finite numbers, got {array.tolist()}")
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        if np.any(self.size < 0):
            raise ValueError(f"size (l, w, h) must be non-negative, got {self.size.tolist()}")
        object.__setattr__(self, "heading", float(wrap_angle(_finite_float(self.heading, "heading"))))

    @property
    def bottom_z(self) -> float:
        """z of the box's bottom face, metres."""
        return float(self.center[2] - 0.5 * self.size[2])

    @property
    def top_z(self) -> float:
        """z of the box's top face, metres."""
        return float(self.center[2] + 0.5 * self.size[2])

    def corners_bev(self) -> np.ndarray:
        """float64[4, 2] BEV corners b1..b4 (front-left, front-right, rear-right, rear-left), metres,
        as :func:`service.boxes.box_corners`."""
        return box_corners(self.center[:2], self.size[:2], self.heading)

    def corners_3d(self) -> np.ndarray:
        """float64[8, 3] corners, metres: the bottom face b1..b4 then the top face b1..b4."""
        bev = np.tile(self.corners_bev(), (2, 1))
        z = np.repeat([self.bottom_z, self.top_z], 4)
        return np.column_stack([bev, z])

    def to_array(self) -> np.ndarray:
        """float64[7] (x, y, z, l, w, h, heading), the row layout :func:`points_in_boxes` accepts."""
        return np.concatenate([self.center, self.size, [self.heading]])

    @classmethod
    def from_array(cls, row: npt.ArrayLike) -> Box3D:
        """Inverse of :meth:`to_array`: float[7] (x, y, z, l, w, h, heading)."""
        row = np.asarray(row, dtype=np.float64)
        if row.shape != (7,):
            raise ValueError(
                f"a box row must have 7 values (x, y, z, l, w, h, heading), got {list(row.shape)}"
            )
        return cls(center=row[:3], size=row[3:6], heading=float(row[6]))


def boxes_to_array(boxes: Sequence[Box3D]) -> np.ndarray:
    """float64[M, 7] rows (x, y, z, l, w, h, heading) of the boxes; M = 0 gives shape [0, 7]."""
    if len(boxes) == 0:
        return np.zeros((0, 7))
    return np.stack([box.to_array() for box in boxes])


def label_to_box(obj: LabelObject, calib: Calibration) -> Box3D:
    """The LiDAR-frame box of a KITTI label.

    centre = ``rect_to_velo(location − (0, h/2, 0))`` (the camera's y points down, so the volume's
    centre is h/2 above the bottom centre); size = (l, w, h); heading =
    :meth:`Calibration.rotation_y_to_heading` (≈ −rotation_y − π/2 for a typical calibration).

    Raises:
        ValueError: ``obj`` is a DontCare entry (it has no 3D box) or has a negative dimension.
    """
    if obj.is_dontcare:
        raise ValueError("a DontCare entry has no 3D box; use IgnoreRegions for it")
    center_rect = obj.location - np.array([0.0, 0.5 * obj.h, 0.0])
    return Box3D(
        center=calib.rect_to_velo(center_rect),
        size=np.array([obj.l, obj.w, obj.h]),
        heading=float(calib.rotation_y_to_heading(obj.rotation_y)),
    )


def _bbox_of_box(corners_rect: np.ndarray, calib: Calibration) -> tuple[float, float, float, float]:
    """Camera 2 image bounds of a box given by its 8 rect-frame corners, clipped to the image.

    The part of the box behind the near plane (depth < _NEAR_DEPTH) is cut away along its edges
    first, so a box straddling the camera plane gets the bounds of its visible part. Returns
    NO_BBOX when no part of the box is in front of the camera or its projection misses the image.
    """
    depth = corners_rect @ calib.P2[2, :3] + calib.P2[2, 3]
    front = depth >= _NEAR_DEPTH
    if not front.any():
        return NO_BBOX
    points = [corners_rect[front]]
    a, b = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
    crossing = front[a] != front[b]
    if crossing.any():
        a, b = a[crossing], b[crossing]
        t = (_NEAR_DEPTH - depth[a]) / (depth[b] - depth[a])
        points.append(corners_rect[a] + t[:, None] * (corners_rect[b] - corners_rect[a]))
    uv, _ = calib.project_rect(np.concatenate(points))
    width, height = calib.image_size
    x1, y1 = np.clip(uv.min(axis=0), 0.0, [width - 1.0, height - 1.0])
    x2, y2 = np.clip(uv.max(axis=0), 0.0, [width - 1.0, height - 1.0])
    if x2 <= x1 or y2 <= y1:
        return NO_BBOX
    return float(x1), float(y1), float(x2), float(y2)


def box_to_label(
    box: Box3D,
    type: str,
    calib: Calibration,
    *,
    truncated: float = 0.0,
    occluded: int = 0,
    score: float | None = None,
) -> LabelObject:
    """The KITTI label of a LiDAR-frame box (the inverse of :func:`label_to_box`).

    location = ``velo_to_rect(centre) + (0, h/2, 0)``; rotation_y =
    :meth:`Calibration.heading_to_rotation_y`; alpha = rotation_y − atan2(x, z) of the location,
    wrapped to (−π, π]; bbox = bounds of the 8 corners projected with P2, clipped to the image
    ([0, width − 1] × [0, height − 1], as KITTI's labels). A box partly behind the camera gets the
    bounds of the part in front of it; a box entirely behind the camera, or whose projection misses
    the image, gets :data:`NO_BBOX` (−1, −1, −1, −1), so :func:`difficulty` gives it None.

    ``type`` is a KITTI type (see :data:`CLASS_TO_KITTI` for the project's classes); ``truncated``
    and ``occluded`` are written as given (this function does not estimate them).
    """
    center_rect = calib.velo_to_rect(box.center)
    location = center_rect + np.array([0.0, 0.5 * box.size[2], 0.0])
    rotation_y = float(calib.heading_to_rotation_y(box.heading))
    alpha = float(wrap_angle(rotation_y - math.atan2(location[0], location[2])))
    bbox = _bbox_of_box(calib.velo_to_rect(box.corners_3d()), calib)
    return LabelObject(
        type=type,
        truncated=truncated,
        occluded=occluded,
        alpha=alpha,
        bbox=np.array(bbox),
        h=float(box.size[2]),
        w=float(box.size[1]),
        l=float(box.size[0]),
        location=location,
        rotation_y=rotation_y,
        score=score,
    )


# --------------------------------------------------------------------------------------------------
# Points in boxes


def _as_box_rows(boxes: Sequence[Box3D] | npt.ArrayLike) -> np.ndarray:
    if isinstance(boxes, np.ndarray):
        rows = boxes.astype(np.float64, copy=False)
    elif len(boxes) > 0 and isinstance(boxes[0], Box3D):  # type: ignore[index, arg-type]
        rows = boxes_to_array(boxes)  # type: ignore[arg-type]
    else:
        rows = np.asarray(boxes, dtype=np.float64)
    if rows.size == 0:
        return np.zeros((0, 7))
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise ValueError(f"boxes must be Box3D objects or float[M, 7] rows, got shape {list(rows.shape)}")
    return rows


def _membership(xyz: npt.ArrayLike, boxes: Sequence[Box3D] | npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(first containing box per point int64[N] or −1, points inside each box int64[M])."""
    points = np.asarray(xyz, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"xyz must have shape [N, 3] (extra columns are ignored), got {list(points.shape)}")
    rows = _as_box_rows(boxes)
    index = np.full(points.shape[0], -1, dtype=np.int64)
    counts = np.zeros(rows.shape[0], dtype=np.int64)
    if points.shape[0] == 0 or rows.shape[0] == 0:
        return index, counts
    # Points sorted by x: each box only looks at the slice inside its x bounds, so a scene of many
    # small boxes costs O(M log N + points near boxes) rather than O(M · N).
    order = np.argsort(points[:, 0], kind="stable")
    sorted_x = points[order, 0]
    for m, (cx, cy, cz, length, width, height, heading) in enumerate(rows):
        cos, sin = math.cos(heading), math.sin(heading)
        # widened by a few ulps: cx ± reach, rounded, fell short of a point on the ±x face that the exact
        # test below takes (0.1 − (−0.5) ≤ 0.6, but −0.5 + 0.6 is 0.09999999999999998)
        reach = 0.5 * (abs(cos) * length + abs(sin) * width)
        reach += 1e-12 * (abs(cx) + reach + 1.0)
        lo = int(np.searchsorted(sorted_x, cx - reach, side="left"))
        hi = int(np.searchsorted(sorted_x, cx + reach, side="right"))
        candidates = order[lo:hi]
        if candidates.size == 0:
            continue
        dx = points[candidates, 0] - cx
        dy = points[candidates, 1] - cy
        dz = points[candidates, 2] - cz
        along = cos * dx + sin * dy
        across = -sin * dx + cos * dy
        inside = (
            (np.abs(along) <= 0.5 * length) & (np.abs(across) <= 0.5 * width) & (np.abs(dz) <= 0.5 * height)
        )
        hits = candidates[inside]
        counts[m] = hits.size
        fresh = hits[index[hits] < 0]
        index[fresh] = m
    return index, counts


def points_in_boxes(xyz: npt.ArrayLike, boxes: Sequence[Box3D] | npt.ArrayLike) -> np.ndarray:
    """Index of the box containing each point, or −1.

    xyz: float[N, 3] metres (LiDAR frame; extra columns such as intensity are ignored); boxes:
    a sequence of :class:`Box3D` or float[M, 7] rows (x, y, z, l, w, h, heading). A point on a
    face counts as inside; a point inside several boxes gets the first. Returns int64[N]
    (N = 0 or M = 0: all −1 / empty).
    """
    return _membership(xyz, boxes)[0]


def count_points_in_boxes(xyz: npt.ArrayLike, boxes: Sequence[Box3D] | npt.ArrayLike) -> np.ndarray:
    """Number of points inside each box, int64[M] (same inputs as :func:`points_in_boxes`).

    Each box counts every point inside it, so a point in two overlapping boxes counts for both
    (unlike a bincount of :func:`points_in_boxes`, which gives it to the first).
    """
    return _membership(xyz, boxes)[1]


# --------------------------------------------------------------------------------------------------
# Ignore regions


@dataclass(frozen=True, eq=False)
class IgnoreRegions:
    """The regions of a frame without labels: its DontCare regions, 2D boxes in camera 2's image, and,
    for a frame labelled only in camera 2's view (real KITTI), all beyond that view's left and right
    edges; with the calibration to reach them.

    Attributes:
        bboxes: float64[D, 4] (x1, y1, x2, y2) pixels (D may be 0).
        calib: the frame's calibration.
        outside_view: whatever lies outside camera 2's horizontal field of view is unlabelled too
            (:meth:`Calibration.in_view`): KITTI labels what camera 2 sees, and the front image spans
            ±45° where the camera sees about ±41°.

    A LiDAR point is ignored when it projects inside one of the boxes (edges included) with
    positive depth, or with ``outside_view`` lies outside the view; a box when its centre is. The length
    is the number of DontCare boxes; :attr:`covers_nothing` says whether any point can be ignored.
    """

    bboxes: np.ndarray
    calib: Calibration
    outside_view: bool = False

    def __post_init__(self) -> None:
        boxes = (
            np.array(self.bboxes, dtype=np.float64).reshape(-1, 4)
            if np.size(self.bboxes)
            else np.zeros((0, 4))
        )
        if not np.all(np.isfinite(boxes)):
            raise ValueError("ignore regions must be finite")
        boxes.flags.writeable = False
        object.__setattr__(self, "bboxes", boxes)

    @classmethod
    def from_labels(
        cls, labels: Sequence[LabelObject], calib: Calibration, *, outside_view: bool = False
    ) -> IgnoreRegions:
        """The DontCare entries of ``labels`` (others are skipped), and the ``outside_view`` choice."""
        boxes = [obj.bbox for obj in labels if obj.is_dontcare]
        return cls(bboxes=np.array(boxes).reshape(-1, 4), calib=calib, outside_view=outside_view)

    def __len__(self) -> int:
        return int(self.bboxes.shape[0])

    @property
    def covers_nothing(self) -> bool:
        """No DontCare box and no view limit: no point is ever ignored."""
        return len(self) == 0 and not self.outside_view

    def contains_points(self, xyz: npt.ArrayLike) -> np.ndarray:
        """bool[N]: which LiDAR points (float[N, 3] metres) fall in an ignore region."""
        points = np.asarray(xyz, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] < 3:
            raise ValueError(f"xyz must have shape [N, 3], got {list(points.shape)}")
        out = np.zeros(points.shape[0], dtype=bool)
        if points.shape[0] == 0 or self.covers_nothing:
            return out
        if self.outside_view:
            out |= ~self.calib.in_view(points[:, :3])
        uv, _ = self.calib.project_velo(points[:, :3])
        # uv is NaN behind the camera, where every comparison below is False.
        u, v = uv[:, 0], uv[:, 1]
        for x1, y1, x2, y2 in self.bboxes:
            out |= (u >= x1) & (u <= x2) & (v >= y1) & (v <= y2)
        return out

    def contains_boxes(self, boxes: Sequence[Box3D] | npt.ArrayLike) -> np.ndarray:
        """bool[M]: which boxes (Box3D objects or float[M, 7] rows) have their centre in an ignore region."""
        rows = _as_box_rows(boxes)
        return self.contains_points(rows[:, :3])


# --------------------------------------------------------------------------------------------------
# Frames and the dataset


@dataclass(frozen=True, eq=False)
class KittiObject:
    """A labelled object of a frame (DontCare entries are not objects; see :class:`IgnoreRegions`).

    Attributes:
        label: the label line as read.
        cls: the project class (:data:`CLASS_NAMES`), or None for an ignored type (Tram, Misc, ...).
        box: the LiDAR-frame box (:func:`label_to_box`).
        difficulty: KITTI's difficulty (:func:`difficulty`), or None.
        num_points: LiDAR points inside the box (:func:`count_points_in_boxes`).
    """

    label: LabelObject
    cls: str | None
    box: Box3D
    difficulty: Difficulty | None
    num_points: int


@dataclass(frozen=True, eq=False)
class KittiFrame:
    """One frame of a KITTI split.

    Attributes:
        frame_id: the file stem, e.g. ``"000042"``.
        velodyne_path: the sweep file.
        sweep: the sweep; its ``ring`` is the frame's ``rings/`` file when there is one, else None.
        calib: the calibration.
        objects: the labelled objects in file order (empty without a label file).
        ignore: the DontCare regions.
        label_path: the label file, or None when the frame has none (testing split).
    """

    frame_id: str
    velodyne_path: Path
    sweep: Sweep
    calib: Calibration
    objects: tuple[KittiObject, ...]
    ignore: IgnoreRegions
    label_path: Path | None = None

    @property
    def rings(self) -> np.ndarray | None:
        """int16[N] laser id per point from ``rings/NNNNNN.npy``, or None when the frame has no such file."""
        return self.sweep.ring

    def boxes(self) -> np.ndarray:
        """float64[M, 7] rows (x, y, z, l, w, h, heading) of the objects' boxes."""
        return boxes_to_array([obj.box for obj in self.objects])


def _check_frame_id(frame_id: str | int) -> str:
    text = f"{frame_id:06d}" if isinstance(frame_id, (int, np.integer)) else str(frame_id)
    if not _FRAME_ID.match(text):
        raise DatasetError(f"frame id {frame_id!r} must be letters, digits, '_' or '-' (e.g. '000042')")
    return text


def _read_rings(path: Path, num_points: int) -> np.ndarray:
    try:
        return read_ring_file(path, num_points)
    except InvalidSweepError as error:
        raise DatasetError(str(error)) from None


def _simulation(split_dir: Path) -> dict[str, object] | None:
    """The ``meta.json`` of ``split_dir`` when ``lasernet simulate`` wrote it (``format`` lasernet-sim;
    another ``meta.json``, or one that cannot be read, is not the simulator's), else None.

    Raises:
        DatasetError: a run of it that did not finish (``meta.json`` says incomplete): its frames are
            part of a set, perhaps of two runs, and the last may be half written.
    """
    # the simulator's own (its "format"): a meta.json of something else in a real KITTI copy made it
    # "simulated", its camera-view ignore region dropped (or refused as an unfinished simulation)
    meta = simulation_meta(split_dir)
    if meta is not None and meta.get("complete", True) is not True:
        raise DatasetError(
            f"{split_dir}: a `lasernet simulate` that did not finish wrote it (meta.json says incomplete); "
            "simulate it again"
        )
    return meta


class KittiDataset:
    """A KITTI object-detection split on disk.

    ``root`` is either the split folder itself (holding ``velodyne/`` and ``calib/``, and
    ``label_2/`` for a labelled split) or the folder above it holding ``split`` (``training`` by
    default). Frame ids are the stems of ``velodyne/*.bin``, sorted. A frame without a label file
    has no objects (the testing split). ``image_size`` is the image size every calibration gets.
    ``camera_labels``: whether the labels cover only camera 2's view (:attr:`camera_labels`); None
    decides by the folder: True unless the simulator wrote it.

    Raises:
        DatasetError: no split folder, or it lacks ``velodyne/`` or ``calib/`` (the message names
            the path looked at), or ``lasernet simulate`` did not finish writing it.
    """

    def __init__(
        self,
        root: PathLike,
        *,
        split: str = "training",
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        max_points: int = LOCAL_MAX_POINTS,
        camera_labels: bool | None = None,
    ) -> None:
        root_path = Path(root)
        if not root_path.is_dir():
            what = (
                "is a file, not a KITTI root folder" if root_path.exists() else "KITTI root folder not found"
            )
            raise DatasetError(f"{root_path}: {what}")
        is_split = any((root_path / name).is_dir() for name in ("velodyne", "calib", "label_2"))
        split_dir = root_path if is_split else root_path / split
        if not split_dir.is_dir():
            raise DatasetError(
                f"{root_path}: neither a KITTI split folder (with velodyne/, calib/, label_2/) nor a "
                f"folder holding {split}/"
            )
        for name in ("velodyne", "calib"):
            if not (split_dir / name).is_dir():
                raise DatasetError(
                    f"{split_dir / name}: folder not found (a KITTI split needs velodyne/ and calib/)"
                )
        self.split_dir = split_dir
        self.image_size = image_size
        self.max_points = max_points
        meta = _simulation(split_dir)  # read once: whether the simulator wrote it, and over which view
        #: Labelled only in camera 2's view, as KITTI is: every folder ``lasernet simulate`` did not write
        #: (its ``meta.json``; the simulator labels every object in the range image). Its frames'
        #: :class:`IgnoreRegions` then cover all beyond the camera's left and right edges.
        self.camera_labels = meta is None if camera_labels is None else bool(camera_labels)
        #: The view ``lasernet simulate`` cast the frames over (``front``: its points and labels only in the
        #: front 90° and a margin; ``full``), None for a folder it did not write.
        self.simulated_fov: str | None = None if meta is None else str(meta.get("fov"))
        # hidden files are no frames: a copy from a Mac leaves AppleDouble "._000000.bin" beside each
        # sweep (pathlib's glob matches them), and the folder was refused for a frame id it does not hold
        self.frame_ids: tuple[str, ...] = tuple(
            sorted(p.stem for p in (split_dir / "velodyne").glob("*.bin") if not p.name.startswith("."))
        )

    @property
    def velodyne_dir(self) -> Path:
        return self.split_dir / "velodyne"

    @property
    def calib_dir(self) -> Path:
        return self.split_dir / "calib"

    @property
    def label_dir(self) -> Path:
        return self.split_dir / "label_2"

    def unlabelled(self, frame_ids: Sequence[str] | None = None) -> list[str]:
        """The ids of ``frame_ids`` (default: every frame) without a label file, which
        :meth:`load_frame` reads as frames without objects (a testing split's)."""
        ids = self.frame_ids if frame_ids is None else frame_ids
        return [i for i in ids if not (self.label_dir / f"{i}.txt").is_file()]

    @property
    def rings_dir(self) -> Path:
        return self.split_dir / "rings"

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> KittiFrame:
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
            raise TypeError(
                f"frames are indexed by int, got {type(index).__name__}; use load_frame(frame_id)"
            )
        return self.load_frame(self.frame_ids[index])

    def __iter__(self) -> Iterator[KittiFrame]:
        for frame_id in self.frame_ids:
            yield self.load_frame(frame_id)

    def load_frame(self, frame_id: str | int) -> KittiFrame:
        """Read one frame (``frame_id`` as in :attr:`frame_ids`; an int is zero-padded to 6 digits).

        Raises:
            DatasetError: its sweep or calibration file is missing or malformed, or its ring file
                does not match the sweep (messages name the file).
            LabelFormatError: a malformed label line.
        """
        frame_id = _check_frame_id(frame_id)
        velodyne_path = self.velodyne_dir / f"{frame_id}.bin"
        if not velodyne_path.is_file():
            raise DatasetError(f"{velodyne_path}: sweep file not found (frame {frame_id!r})")
        try:
            sweep = read_sweep(velodyne_path, max_points=self.max_points)
        except InvalidSweepError as exc:  # the frame's file named, as for its other files
            message = str(exc)
            raise DatasetError(
                message if str(velodyne_path) in message else f"{velodyne_path}: {message}"
            ) from None
        rings_path = self.rings_dir / f"{frame_id}.npy"
        if rings_path.is_file():
            sweep = Sweep(points=sweep.points, ring=_read_rings(rings_path, sweep.num_points))
        calib = read_calib(self.calib_dir / f"{frame_id}.txt", image_size=self.image_size)
        label_file = self.label_dir / f"{frame_id}.txt"
        label_path = label_file if label_file.is_file() else None
        labels = read_label_file(label_path) if label_path is not None else []
        solid = [obj for obj in labels if not obj.is_dontcare]
        try:
            boxes = [label_to_box(obj, calib) for obj in solid]
        except ValueError as error:
            raise DatasetError(f"{label_path}: {error}") from None
        counts = count_points_in_boxes(sweep.xyz, boxes)
        objects = tuple(
            KittiObject(
                label=obj,
                cls=kitti_class(obj.type),
                box=box,
                difficulty=difficulty(obj),
                num_points=int(count),
            )
            for obj, box, count in zip(solid, boxes, counts, strict=True)
        )
        return KittiFrame(
            frame_id=frame_id,
            velodyne_path=velodyne_path,
            sweep=sweep,
            calib=calib,
            objects=objects,
            ignore=IgnoreRegions.from_labels(labels, calib, outside_view=self.camera_labels),
            label_path=label_path,
        )


def write_frame(
    split_dir: PathLike,
    frame_id: str | int,
    sweep: Sweep,
    calib: Calibration,
    labels: Sequence[LabelObject] | None,
) -> None:
    """Write one frame in the KITTI layout under ``split_dir`` (folders are created as needed).

    Writes ``velodyne/ID.bin``, ``calib/ID.txt``, ``label_2/ID.txt`` (unless ``labels`` is None,
    as for a testing split) and ``rings/ID.npy`` (int16[N]) when ``sweep.ring`` is set, so that
    :class:`KittiDataset` reads back the same sweep, ring ids included.
    """
    frame_id = _check_frame_id(frame_id)
    root = Path(split_dir)
    folders = ["velodyne", "calib"] + (["label_2"] if labels is not None else [])
    folders += ["rings"] if sweep.ring is not None else []
    for name in folders:
        (root / name).mkdir(parents=True, exist_ok=True)
    write_kitti_bin(root / "velodyne" / f"{frame_id}.bin", sweep)
    write_calib(root / "calib" / f"{frame_id}.txt", calib)
    if labels is not None:
        write_label_file(root / "label_2" / f"{frame_id}.txt", labels)
    if sweep.ring is not None:
        with (root / "rings" / f"{frame_id}.npy").open("wb") as fp:
            np.save(fp, np.asarray(sweep.ring, dtype=np.int16), allow_pickle=False)
