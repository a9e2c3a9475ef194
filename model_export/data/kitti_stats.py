"""Sampling distributions for simulated objects, from KITTI's label statistics.

Two sources with one interface (:class:`ObjectStats.sample_frame`):

- the statistics CSV (``frame,cls,truncated,occluded,alpha,h,w,l,x,y,z,yaw``, LiDAR frame, one row per
  labelled object of the KITTI training set), read from a path given explicitly or by
  ``$LASERNET_KITTI_STATS``: a frame is drawn at random and its objects are replayed with jitter, which
  keeps the real class mix per frame and the joint size / distance / heading distribution;
- when no CSV is available, the built-in summary below (:data:`BUILTIN_CLASS_STATS`), so tests and
  ``lasernet simulate`` work anywhere.

The built-in numbers were computed once from ``kitti_train_labels_lidar.csv`` (40,549 objects, 7,474 frames)
with numpy: ``mean_per_frame`` = objects of the class / frames; ``size_mean`` / ``size_std`` = mean and
standard deviation of (l, w, h) in metres; ``range_quantiles`` / ``azimuth_quantiles`` = the 0, 10, ..., 100 %
quantiles of the box centre's horizontal distance √(x² + y²) (metres) and azimuth atan2(y, x) (radians);
``aligned_fraction`` = share of boxes with |sin(yaw)| < 0.3 (heading along the road axis).
"""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("lasernet.data")

#: Environment variable naming the statistics CSV (CI sets it).
STATS_ENV = "LASERNET_KITTI_STATS"
#: KITTI's object classes (DontCare excluded), in a fixed order.
KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")


@dataclass(frozen=True)
class ClassSummary:
    """Summary statistics of one class (see the module docstring for how they were computed)."""

    mean_per_frame: float
    size_mean: tuple[float, float, float]
    size_std: tuple[float, float, float]
    range_quantiles: tuple[float, ...]
    azimuth_quantiles: tuple[float, ...]
    aligned_fraction: float


BUILTIN_CLASS_STATS: Mapping[str, ClassSummary] = {
    "Car": ClassSummary(
        3.843, (3.88, 1.63, 1.53), (0.43, 0.10, 0.14),
        (2.5, 10.0, 14.5, 18.8, 22.9, 27.0, 31.8, 37.0, 43.6, 52.9, 86.7),
        (-1.53, -0.37, -0.18, -0.08, 0.01, 0.10, 0.18, 0.27, 0.38, 0.53, 1.26), 0.72,
    ),
    "Van": ClassSummary(
        0.390, (5.08, 1.90, 2.21), (0.83, 0.17, 0.32),
        (2.6, 11.7, 17.6, 23.0, 28.5, 34.5, 40.9, 47.8, 55.0, 63.2, 103.9),
        (-1.68, -0.47, -0.26, -0.10, -0.03, 0.06, 0.13, 0.20, 0.31, 0.50, 1.58), 0.73,
    ),
    "Truck": ClassSummary(
        0.146, (10.11, 2.59, 3.25), (2.86, 0.22, 0.45),
        (3.3, 19.5, 29.3, 36.9, 41.9, 47.9, 55.4, 64.9, 73.4, 76.2, 96.1),
        (-1.28, -0.28, -0.11, -0.06, -0.03, 0.00, 0.01, 0.09, 0.24, 0.46, 2.33), 0.85,
    ),
    "Pedestrian": ClassSummary(
        0.600, (0.84, 0.66, 1.76), (0.23, 0.14, 0.11),
        (2.9, 8.0, 9.4, 10.9, 13.2, 15.9, 18.7, 21.9, 26.1, 33.7, 74.3),
        (-0.77, -0.50, -0.33, -0.22, -0.13, -0.03, 0.08, 0.20, 0.32, 0.46, 0.70), 0.41,
    ),
    "Person_sitting": ClassSummary(
        0.030, (0.80, 0.59, 1.27), (0.22, 0.08, 0.11),
        (3.7, 5.5, 6.9, 8.2, 9.5, 10.7, 11.9, 13.5, 16.0, 19.9, 27.0),
        (-0.76, -0.58, -0.46, -0.36, -0.30, -0.25, 0.17, 0.25, 0.35, 0.53, 0.70), 0.41,
    ),
    "Cyclist": ClassSummary(
        0.218, (1.76, 0.60, 1.74), (0.18, 0.12, 0.09),
        (2.8, 9.8, 13.4, 16.8, 20.5, 23.1, 27.3, 32.0, 37.4, 45.8, 79.4),
        (-0.87, -0.51, -0.39, -0.29, -0.19, -0.10, 0.04, 0.12, 0.23, 0.39, 0.73), 0.68,
    ),
    "Tram": ClassSummary(
        0.068, (16.09, 2.54, 3.53), (7.85, 0.22, 0.18),
        (4.9, 16.9, 25.1, 30.5, 35.8, 42.7, 52.7, 66.7, 78.9, 86.3, 149.8),
        (-1.56, -0.33, -0.20, -0.16, -0.11, -0.02, 0.11, 0.17, 0.24, 0.37, 1.02), 0.68,
    ),
    "Misc": ClassSummary(
        0.130, (3.58, 1.51, 1.91), (2.86, 0.67, 0.81),
        (3.4, 9.7, 13.5, 17.8, 22.2, 29.1, 35.5, 41.7, 50.1, 59.9, 84.9),
        (-1.14, -0.43, -0.24, 0.00, 0.12, 0.17, 0.23, 0.32, 0.43, 0.57, 1.57), 0.80,
    ),
}  # fmt: skip

# Smallest sizes a sampled box keeps (metres, l/w/h): jitter and the normal fallback must not produce
# degenerate or negative boxes.
_MIN_SIZE = np.array([0.3, 0.3, 0.5])


@dataclass(frozen=True)
class SampledObject:
    """One object to place: KITTI type, size (l, w, h) metres, BEV centre (x, y) metres, heading radians."""

    kind: str
    size: tuple[float, float, float]
    xy: tuple[float, float]
    heading: float


@dataclass(frozen=True, eq=False)
class ObjectStats:
    """Where sampled objects come from.

    Attributes:
        source: the CSV path, or ``"builtin"``.
        frame_rows: for a CSV, one int64 array of row indices per frame; empty for the built-in summary.
        kinds: str per CSV row (empty for built-in).
        values: float64[R, 6] per CSV row: l, w, h, x, y, yaw (empty for built-in).
    """

    source: str
    frame_rows: tuple[np.ndarray, ...]
    kinds: tuple[str, ...]
    values: np.ndarray

    @property
    def is_builtin(self) -> bool:
        return not self.frame_rows

    def sample_frame(self, rng: np.random.Generator) -> list[SampledObject]:
        """The objects of one KITTI-like front view (LiDAR frame), jittered; may be empty."""
        if self.is_builtin:
            return _sample_builtin(rng)
        rows = self.frame_rows[int(rng.integers(len(self.frame_rows)))]
        out = []
        for r in rows:
            length, width, height, x, y, yaw = self.values[r]
            size = np.maximum(
                np.array([length, width, height]) * (1.0 + 0.04 * rng.standard_normal(3)), _MIN_SIZE
            )
            # positional jitter so that replayed frames do not repeat exactly
            xy = (x + 0.8 * rng.standard_normal(), y + 0.3 * rng.standard_normal())
            out.append(
                SampledObject(
                    self.kinds[r],
                    tuple(float(s) for s in size),
                    xy,
                    float(yaw + 0.05 * rng.standard_normal()),
                )
            )
        return out


def _sample_builtin(rng: np.random.Generator) -> list[SampledObject]:
    out = []
    levels = np.linspace(0.0, 1.0, 11)
    for kind in KITTI_CLASSES:
        summary = BUILTIN_CLASS_STATS[kind]
        for _ in range(int(rng.poisson(summary.mean_per_frame))):
            size = np.array(summary.size_mean) + np.array(summary.size_std) * rng.standard_normal(3)
            size = np.maximum(size, _MIN_SIZE)
            rho = float(np.interp(rng.random(), levels, summary.range_quantiles))
            az = float(np.interp(rng.random(), levels, summary.azimuth_quantiles))
            if rng.random() < summary.aligned_fraction:
                heading = float(rng.choice([0.0, np.pi]) + 0.1 * rng.standard_normal())
            else:
                heading = float(rng.uniform(-np.pi, np.pi))
            out.append(
                SampledObject(
                    kind, tuple(float(s) for s in size), (rho * np.cos(az), rho * np.sin(az)), heading
                )
            )
    return out


def read_stats_csv(path: str | os.PathLike[str]) -> ObjectStats:
    """Read the statistics CSV; rows of unknown classes (e.g. DontCare) are skipped.

    Raises:
        FileNotFoundError: no such file. ValueError: a missing column or a non-numeric value.
    """
    by_frame: dict[str, list[int]] = {}
    kinds: list[str] = []
    values: list[list[float]] = []
    with open(path, newline="", encoding="utf-8-sig") as fp:  # -sig: a BOM is not part of "frame"
        reader = csv.DictReader(fp)
        try:
            fieldnames = reader.fieldnames
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a statistics CSV (not UTF-8 text)") from None
        missing = {"frame", "cls", "h", "w", "l", "x", "y", "yaw"} - set(fieldnames or ())
        if missing:
            raise ValueError(f"{path}: statistics CSV lacks column(s) {', '.join(sorted(missing))}")
        try:
            for row in reader:
                if row["cls"] not in KITTI_CLASSES:
                    continue
                by_frame.setdefault(row["frame"], []).append(len(kinds))
                kinds.append(row["cls"])
                short = [k for k in ("l", "w", "h", "x", "y", "yaw") if row.get(k) is None]
                # a row cut off (an interrupted copy): DictReader fills in None, float(None) a TypeError
                if short:
                    raise ValueError(f"the row has no {', '.join(short)} (fewer fields than the header)")
                row_values = [float(row[k]) for k in ("l", "w", "h", "x", "y", "yaw")]
                if not all(map(math.isfinite, row_values)):  # float() takes "nan" and "inf"
                    raise ValueError(f"l, w, h, x, y and yaw must be finite numbers, got {row_values}")
                if min(row_values[:3]) <= 0:  # simulated as a degenerate object, clamped to the minimum size
                    raise ValueError(f"l, w and h must be > 0 metres, got {row_values[:3]}")
                values.append(row_values)
        except ValueError as exc:
            raise ValueError(f"{path}: line {reader.line_num}: {exc}") from None
    if not kinds:
        raise ValueError(f"{path}: statistics CSV has no object rows")
    return ObjectStats(
        source=str(Path(path).resolve()),  # meta.json records it: resimulate reads it from anywhere
        frame_rows=tuple(np.array(v, dtype=np.int64) for _, v in sorted(by_frame.items())),
        kinds=tuple(kinds),
        values=np.array(values, dtype=np.float64),
    )


def builtin_stats() -> ObjectStats:
    """The built-in summary (no file needed)."""
    return ObjectStats(source="builtin", frame_rows=(), kinds=(), values=np.zeros((0, 6)))


def load_object_stats(path: str | os.PathLike[str] | None = None) -> ObjectStats:
    """The CSV at ``path``, else at ``$LASERNET_KITTI_STATS``, else the built-in summary.

    An explicit ``path`` that does not exist raises FileNotFoundError; an environment variable naming a
    missing file falls back to the built-in summary with a warning (logger ``lasernet.data``): a relative
    path read from another folder, or a typo, silently trained a model on other scenes than asked for.
    """
    if path is not None:
        return read_stats_csv(path)
    env = os.environ.get(STATS_ENV)
    if env and Path(env).is_file():
        return read_stats_csv(env)
    if env:
        log.warning(
            "%s=%s names no file (looked for from %s); the simulator uses its built-in statistics",
            STATS_ENV, env, os.getcwd(),
        )  # fmt: skip
    return builtin_stats()
