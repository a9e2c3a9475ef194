"""The range image (paper §3.1): a sweep as a 5 × H × W image, plus the pixel → point index.

Contract (DESIGN.md): rows = laser id in elevation order (row 0 the highest laser, so the image reads
like a camera picture; H = 64 for an HDL-64E), columns = azimuth bins, closest point wins, channels in
the order of :data:`CHANNELS`:

- ``range``: Euclidean distance √(x² + y² + z²) from the sensor origin (metres; float32 arithmetic);
- ``height``: z (metres);
- ``azimuth``: atan2(y, x) (radians; numpy's float32 atan2 of the float32 coordinates);
- ``intensity``: in [0, 1];
- ``mask``: 1 where a point landed, 0 elsewhere (all channels are 0 in empty cells).

Columns: ``front`` covers azimuth [−45°, +45°) with column 0 at +45° (the left edge, as a camera
sees it) and W = ``columns_360 / 4`` (512); ``full`` covers [−180°, +180°) with column 0 at +180° and
W = ``columns_360`` (2048). Column c holds azimuths [a_hi − (c+1)Δ, a_hi − cΔ) with Δ = span / W; in
the full image, azimuths at ±180° (float32 π exceeds π) wrap into the first or last column, whose
directions they are. Points outside the field of view are dropped, and so are points at the origin
(x = y = z = 0), which drivers of organised clouds write where a beam got no return: at range 0 such a
placeholder would win its cell (azimuth atan2(0, 0) = 0, straight ahead) over the real return there,
and break the ring order a KITTI-style sweep's laser ids are recovered from. In a cell with several points the
smallest range (float32) wins, equal ranges going to the lowest point index, so the image is
deterministic.

Rows: ``RowMode.LASER`` maps each point's laser id (from :mod:`service.rings`) to its row;
``RowMode.UNIFORM`` (the paper's ablation) ignores laser ids and bins each point by its elevation seen
from the origin into uniformly spaced rows (see :func:`service.sensor.uniform_variant`).
"""

from __future__ import annotations

import enum
import io
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from service.errors import LaserNetError, install_hint
from service.rings import RING_METHODS, assign_rings, azimuth, returns_of
from service.sensor import MAX_COLUMNS, MAX_ROWS, SensorModel, uniform_variant
from service.sweep import Sweep

#: Channel order of :attr:`RangeImage.image` (contract).
CHANNELS = ("range", "height", "azimuth", "intensity", "mask")
FOVS = ("front", "full")
_EMPTY_KEY = np.iinfo(np.int64).max


class RowMode(str, enum.Enum):  # noqa: UP042 -- str() and JSON forms are part of the sensor/metadata files
    """How points are mapped to image rows."""

    #: one row per laser id, ordered by the laser's elevation (the paper's choice)
    LASER = "laser"
    #: uniformly spaced elevation bins, by each point's elevation seen from the origin (the ablation)
    UNIFORM = "uniform"


@dataclass(frozen=True)
class RangeImageConfig:
    """What image to build.

    Attributes:
        fov: ``front`` (azimuth [−45°, +45°)) or ``full`` (360°).
        columns: image width; None derives it from the sensor: ``columns_360 / 4`` for ``front``,
            ``columns_360`` for ``full``.
        row_mode: :class:`RowMode` (or its value, ``"laser"`` / ``"uniform"``).
        rows: image height for ``UNIFORM`` (None: the sensor's laser count); must be None for ``LASER``,
            whose height is always the laser count.
    """

    fov: str = "front"
    columns: int | None = None
    row_mode: RowMode = RowMode.LASER
    rows: int | None = None

    def __post_init__(self) -> None:
        if self.fov not in FOVS:
            raise ValueError(f"fov must be one of {', '.join(FOVS)}, got {self.fov!r}")
        try:
            mode = RowMode(self.row_mode)
        except ValueError:
            raise ValueError(
                f"row_mode must be one of {', '.join(m.value for m in RowMode)}, got {self.row_mode!r}"
            ) from None
        object.__setattr__(self, "row_mode", mode)
        for name in ("columns", "rows"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {value!r}")
        for name, limit in (("columns", MAX_COLUMNS), ("rows", MAX_ROWS)):
            if (getattr(self, name) or 0) > limit:
                raise ValueError(f"{name} must be at most {limit}, got {getattr(self, name)}")
        if self.rows is not None and mode is RowMode.LASER:
            raise ValueError("rows applies to row_mode 'uniform' only; laser rows are one per laser")
        if mode is RowMode.UNIFORM and self.rows == 1:
            raise ValueError("a uniform image needs at least 2 rows")

    @property
    def azimuth_range(self) -> tuple[float, float]:
        """(lowest, highest) azimuth covered, radians; the interval is [lowest, highest)."""
        half = math.pi / 4 if self.fov == "front" else math.pi
        return -half, half

    def width(self, sensor: SensorModel) -> int:
        if self.columns is not None:
            return self.columns
        return sensor.columns_360 // 4 if self.fov == "front" else sensor.columns_360

    def height(self, sensor: SensorModel) -> int:
        if self.row_mode is RowMode.UNIFORM and self.rows is not None:
            return self.rows
        return sensor.num_lasers

    def shape(self, sensor: SensorModel) -> tuple[int, int, int]:
        """(channels, H, W) of the image built with ``sensor``."""
        return len(CHANNELS), self.height(sensor), self.width(sensor)

    def to_dict(self) -> dict[str, Any]:
        return {"fov": self.fov, "columns": self.columns, "row_mode": self.row_mode.value, "rows": self.rows}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RangeImageConfig:
        return cls(
            fov=data.get("fov", "front"),
            columns=data.get("columns"),
            row_mode=data.get("row_mode", "laser"),
            rows=data.get("rows"),
        )


@dataclass(frozen=True, eq=False)
class RangeImage:
    """A built range image.

    Attributes:
        image: float32[5, H, W], channels :data:`CHANNELS` (metres, metres, radians, [0, 1], {0, 1}).
        point_index: int64[H, W] index into the sweep's points of the point in each cell, −1 where empty.
        ring_method: how laser ids were obtained (``field`` / ``order`` / ``geometry``; ``none`` for
            uniform rows, which do not use them).
        config: the configuration it was built with.
    """

    image: np.ndarray
    point_index: np.ndarray
    ring_method: str
    config: RangeImageConfig

    @property
    def mask(self) -> np.ndarray:
        """float32[H, W] 1 where a point landed."""
        return self.image[4]

    @property
    def fill_fraction(self) -> float:
        """Share of the cells that hold a point."""
        return float(np.count_nonzero(self.point_index >= 0)) / max(1, self.point_index.size)


def column_of_azimuth(az: np.ndarray, config: RangeImageConfig, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns of azimuths ``az: float32[N]`` (radians).

    Float32 arithmetic throughout, with the bounds rounded to float32 (lo, hi and Δ = span / W): a point
    is inside iff lo ≤ a < hi; ``bin = floor((a − lo) / Δ)``, clipped to W − 1 in the front image (for
    a just below hi) and taken modulo W in the full one (float32 π exceeds π, so both ends of atan2's
    range wrap into the column of their direction); ``column = W − 1 − bin``.

    Returns (int32[M] column of each point inside the field of view, int64[M] index of those points,
    increasing).
    """
    az = np.asarray(az, dtype=np.float32)
    lo, hi = config.azimuth_range
    lo32, hi32, delta32 = np.float32(lo), np.float32(hi), np.float32((hi - lo) / width)
    if config.fov == "full":
        inside = np.arange(az.shape[0])
        a = az - lo32
    else:
        within = np.greater_equal(az, lo32)
        inside = np.flatnonzero(np.logical_and(within, az < hi32, out=within))
        a = az[inside]
        a -= lo32
    a /= delta32
    bins = np.floor(a, out=a).astype(np.int32)
    if config.fov == "full":
        bins %= width
    else:
        np.minimum(bins, width - 1, out=bins)
    np.subtract(width - 1, bins, out=bins)
    return bins, inside


def uniform_row_of_elevation(elevation: np.ndarray, sensor: SensorModel, rows: int) -> np.ndarray:
    """int64[N] uniform row (0 = top) of elevations seen from the origin (``float[N]`` radians, computed
    in float64): the nearest of ``uniform_variant(sensor, rows)``'s elevations; beyond them, the first or
    last row."""
    uniform_variant(sensor, rows)  # validates: at least 2 rows and an elevation span
    low, high = sensor.vertical_fov
    step = (high - low) / (rows - 1)  # uniform_variant's spacing
    row = np.floor((high - elevation.astype(np.float64)) / step + 0.5)
    return np.clip(row, 0, rows - 1).astype(np.int64)


def empty_range_image(sensor: SensorModel, config: RangeImageConfig, ring_method: str) -> RangeImage:
    _, height, width = config.shape(sensor)
    return RangeImage(
        image=np.zeros((len(CHANNELS), height, width), dtype=np.float32),
        point_index=np.full((height, width), -1, dtype=np.int64),
        ring_method=ring_method,
        config=config,
    )


def build_range_image(
    sweep: Sweep,
    sensor: SensorModel,
    config: RangeImageConfig | None = None,
    *,
    ring_method: str = "auto",
) -> RangeImage:
    """Build the range image of a sweep.

    Args:
        sweep: points float32[N, 4] (x, y, z metres, intensity [0, 1]) and optional ring int16[N].
        sensor: the sensor model (laser elevations and offsets, columns per turn, ring start).
        config: field of view, width and row mode; default front 90°, laser rows.
        ring_method: ``auto`` | ``field`` | ``order`` | ``geometry`` (see
            :func:`service.rings.recover_rings`); unused for uniform rows.

    Returns:
        A :class:`RangeImage` of shape [5, H, W]. N = 0 gives an all-zero image with point_index −1.

    Raises:
        InvalidSweepError / SensorModelError: as :func:`service.rings.recover_rings`.
    """
    config = RangeImageConfig() if config is None else config
    if ring_method not in RING_METHODS:
        raise ValueError(f"ring_method must be one of {', '.join(RING_METHODS)}, got {ring_method!r}")
    points = np.asarray(sweep.points, dtype=np.float32)  # a validated Sweep already is: no copy
    returns = returns_of(points)
    if returns is not None:
        # The image of the real returns alone, its point index mapped back to the sweep's numbering.
        ring = None if sweep.ring is None else sweep.ring[returns]
        inner = build_range_image(Sweep(points[returns], ring), sensor, config, ring_method=ring_method)
        index = inner.point_index
        mapped = np.where(index >= 0, returns[np.maximum(index, 0)], -1) if returns.size else index
        return replace(inner, point_index=mapped)
    num_points = int(points.shape[0])
    _, height, width = config.shape(sensor)
    az = azimuth(points)

    if config.row_mode is RowMode.LASER:
        rings = assign_rings(points[:, :3], sensor, method=ring_method, ring=sweep.ring, az=az)
        method = rings.method
    else:
        rings, method = None, "none"
    if num_points == 0:
        return empty_range_image(sensor, config, method)

    column, inside = column_of_azimuth(az, config, width)
    # every point is inside a 360° image: plain column copies instead of gathers
    everything = inside.shape[0] == num_points
    subset = slice(None) if everything else inside
    # Float32 arithmetic, in place, and few whole-sweep temporaries: the channel is float32 anyway, and
    # at 120k points the page faults of fresh temporaries cost more than the maths.
    xi, yi, zi = points[subset, 0], points[subset, 1], points[subset, 2]
    squared = xi * xi
    squared += yi * yi
    if rings is not None:
        row = rings.rows(sensor.row_of_laser, None if everything else inside)
    else:
        row = uniform_row_of_elevation(np.arctan2(zi, np.sqrt(squared)), sensor, height)
    squared += zi * zi
    distance = np.sqrt(squared, out=squared)

    # One int64 key per point, ordered like (range, point index): a non-negative float32's bit pattern
    # orders like its value, and the index in the low bits breaks ties; a per-cell minimum of the keys
    # then picks the winner without sorting.
    index_bits = max(1, (num_points - 1).bit_length())
    key = distance.view(np.int32).astype(np.int64)
    key <<= index_bits
    key |= inside
    cell = row  # row is this function's own array: reuse it
    cell *= width
    cell += column
    best = np.full(height * width, _EMPTY_KEY, dtype=np.int64)
    np.minimum.at(best, cell, key)

    # Channels are written whole-image (gathers straight into the output rows) and empty cells zeroed
    # after, rather than through compressed lists of the filled cells.
    empty = best == _EMPTY_KEY
    point_index = best & ((1 << index_bits) - 1)
    point_index[empty] = -1
    best >>= index_bits
    image = np.empty((len(CHANNELS), height * width), dtype=np.float32)
    np.copyto(image[0].view(np.int32), best, casting="unsafe")  # the range's float32 bits
    np.take(points[:, 2], point_index, out=image[1], mode="wrap")
    np.take(az, point_index, out=image[2], mode="wrap")
    np.take(points[:, 3], point_index, out=image[3], mode="wrap")
    image[4] = 1.0
    image[:, empty] = 0.0
    return RangeImage(
        image=image.reshape(len(CHANNELS), height, width),
        point_index=point_index.reshape(height, width),
        ring_method=method,
        config=config,
    )


_CHANNEL_LABELS = ("range [m]", "height z [m]", "azimuth [rad]", "intensity", "mask")


def range_image_channels_png(range_image: RangeImage) -> bytes:
    """A PNG of the five channels stacked top to bottom, each under a label with its value range.

    Each channel is scaled over its filled cells from grey 40 (min) to white (max), so filled cells stand
    apart from the black empty ones (the mask is black/white). Rows are drawn 2 pixels tall so a 64-row
    image is readable.

    Raises:
        LaserNetError: Pillow is not installed (it comes with the ``serve`` extra).
    """
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise LaserNetError(f"PNG output needs Pillow: {install_hint('serve')}") from None
    image = range_image.image
    filled = image[4] > 0
    _, height, width = image.shape
    label_height, scale = 12, 2
    panel_height = label_height + height * scale
    canvas = Image.new("L", (width, panel_height * image.shape[0]), color=0)
    draw = ImageDraw.Draw(canvas)
    for c, label in enumerate(_CHANNEL_LABELS):
        channel = image[c]
        pixels = np.zeros((height, width), dtype=np.uint8)
        if filled.any():
            lo, hi = float(channel[filled].min()), float(channel[filled].max())
            span = hi - lo if hi > lo else 1.0
            scaled = 40.0 + 215.0 * (channel - lo) / span if c != 4 else 255.0 * channel
            pixels[filled] = np.clip(scaled[filled], 0, 255).astype(np.uint8)
            text = f"{label}: {lo:.3g} .. {hi:.3g}" if c != 4 else f"{label}: {filled.mean():.1%} filled"
        else:
            text = f"{label}: empty"
        top = c * panel_height
        canvas.paste(Image.fromarray(np.repeat(pixels, scale, axis=0)), (0, top + label_height))
        draw.text((2, top), text, fill=255)
    out = io.BytesIO()
    canvas.save(out, format="PNG")
    return out.getvalue()
