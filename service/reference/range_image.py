"""Slow, obviously-correct references for the range image and geometric ring recovery, and a simulator
of ordered sweeps with known laser ids (for tests and benchmarks).

The references loop over points (or evaluate every laser) and share nothing with the fast code except
numpy's ``arctan2``: its SIMD float32/float64 results differ from ``math.atan2`` in the last bit, and a
reference that rounded differently would disagree on points sitting on a cell boundary.
"""

from __future__ import annotations

import math

import numpy as np

from service.range_image import CHANNELS, RangeImageConfig, RowMode
from service.sensor import SensorModel
from service.sweep import Sweep


def range_image_reference(
    sweep: Sweep, laser: np.ndarray | None, sensor: SensorModel, config: RangeImageConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The range image, one point at a time (each cell's closest point kept in a dict).

    Args:
        sweep: points float32[N, 4].
        laser: int[N] laser id of each point (LASER rows), ignored (may be None) for UNIFORM rows.
        sensor: the sensor model.
        config: the image configuration.

    Returns:
        (float32[5, H, W] image, int64[H, W] point index or −1).
    """
    _, height, width = config.shape(sensor)
    half = math.pi / 4 if config.fov == "front" else math.pi
    # the documented rule is float32 arithmetic with float32 bounds
    lo, hi, delta = np.float32(-half), np.float32(half), np.float32(2 * half / width)
    low, high = sensor.vertical_fov
    best: dict[tuple[int, int], tuple[np.float32, int]] = {}
    for i in range(sweep.num_points):
        x, y, z = sweep.points[i, :3]  # float32 scalars: float32 arithmetic below
        if x == 0 and y == 0 and z == 0:
            continue  # a no-return placeholder, not a point
        a = np.arctan2(y, x)
        if config.fov == "front":
            if not lo <= a < hi:
                continue
            b = min(int(np.floor((a - lo) / delta)), width - 1)
        else:
            b = int(np.floor((a - lo) / delta)) % width
        column = width - 1 - b
        if config.row_mode is RowMode.LASER:
            assert laser is not None
            # row = rank of this laser's elevation from the top
            row = sum(1 for e in sensor.elevation if e > sensor.elevation[int(laser[i])])
        else:
            step = (high - low) / (height - 1)
            elevation = float(np.arctan2(z, np.sqrt(x * x + y * y)))
            row = min(max(math.floor((high - elevation) / step + 0.5), 0), height - 1)
        distance = np.sqrt(x * x + y * y + z * z)
        cell = (row, column)
        if cell not in best or (distance, i) < best[cell]:
            best[cell] = (distance, i)
    image = np.zeros((len(CHANNELS), height, width), dtype=np.float32)
    index = np.full((height, width), -1, dtype=np.int64)
    for (row, column), (distance, i) in best.items():
        p = sweep.points[i]
        image[:, row, column] = (distance, p[2], np.arctan2(p[1], p[0]), p[3], 1.0)
        index[row, column] = i
    return image, index


def rings_from_geometry_reference(xyz: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """int16[N]: ``argmin_k |atan2(z − o_k, ρ) − θ_k|`` over every laser, ties to the lower elevation."""
    ascending = np.argsort(sensor.elevation, kind="stable")
    theta = sensor.elevation[ascending]
    offset = sensor.vertical_offset[ascending]
    rho = np.hypot(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64))
    z = xyz[:, 2].astype(np.float64)
    out = np.empty(xyz.shape[0], dtype=np.int16)
    for start in range(0, xyz.shape[0], 4096):
        part = slice(start, start + 4096)
        residual = np.abs(np.arctan2(z[part, None] - offset[None, :], rho[part, None]) - theta[None, :])
        out[part] = ascending[np.argmin(residual, axis=1)]
    return out


def simulate_ordered_sweep(
    sensor: SensorModel,
    rng: np.random.Generator,
    *,
    points_per_ring: int = 2000,
    dropout: float = 0.1,
    gap_fraction: float = 0.1,
    start_gap: float = 0.0,
    min_range: float = 3.0,
    max_range: float = 70.0,
    ground: bool = True,
    z_noise: float = 0.0,
    range_noise: float = 0.0,
    azimuth_noise: float = 0.0,
    outlier_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic sweep stored ring after ring, like a KITTI ``.bin``, with its true laser ids.

    Ring k (file order = laser id k) sweeps azimuth counter-clockwise from the sensor's ring start over
    ``points_per_ring`` evenly spaced firings, minus random ``dropout`` and one random contiguous gap of
    ``gap_fraction`` of the turn (rings 1..L-2 only, so ring starts/ends stay where they are);
    ``start_gap`` (radians) is left empty after the start of ring 0 and before the end of the last ring.
    Each return lies on its laser's beam: origin (0, 0, o_k), elevation θ_k; a downward beam that meets
    the ground (z = −mounting height) within ``max_range`` returns from there 70 % of the time and from
    an object at a uniform range before it otherwise; other beams return from a uniform range.
    ``range_noise`` (metres, along the beam: the point stays on the laser's line), ``z_noise`` (metres)
    and ``azimuth_noise`` (radians) are Gaussian std. devs. perturbing the points; ``outlier_fraction``
    of them get a random height instead (as if from another laser or a spurious return).

    Returns:
        (float32[N, 4] points x, y, z, intensity; int16[N] laser ids).
    """
    chunks, ids = [], []
    num = sensor.num_lasers
    spacing = 2 * math.pi / points_per_ring
    for k in range(num):
        # half a spacing off the ring start, so rounding never puts a firing before it
        phase = spacing * (np.arange(points_per_ring) + 0.5)
        keep = rng.random(points_per_ring) >= dropout
        if gap_fraction > 0 and 0 < k < num - 1:
            gap_start = rng.uniform(0.1, 2 * math.pi - 0.1 - 2 * math.pi * gap_fraction)
            keep &= ~((phase >= gap_start) & (phase < gap_start + 2 * math.pi * gap_fraction))
        if k == 0:
            keep &= phase >= start_gap
        if k == num - 1:
            keep &= phase < 2 * math.pi - start_gap
        phase = phase[keep]
        # firings keep their order; noise moves them a little (possibly backwards), never past the start
        phase = phase + rng.normal(0.0, azimuth_noise, phase.shape) if azimuth_noise else phase
        phase = np.clip(phase, 1e-6, 2 * math.pi - 1e-6)
        az = sensor.ring_start_azimuth + phase
        theta, offset = float(sensor.elevation[k]), float(sensor.vertical_offset[k])
        distance = rng.uniform(min_range, max_range, phase.shape)
        if ground and theta < 0:
            to_ground = (-sensor.mounting_height - offset) / math.sin(theta)
            if min_range < to_ground < max_range:
                before = rng.uniform(min_range, to_ground, phase.shape)
                distance = np.where(rng.random(phase.shape) < 0.7, to_ground, before)
        if range_noise:
            distance = distance + rng.normal(0.0, range_noise, phase.shape)
        rho = distance * math.cos(theta)
        z = offset + distance * math.sin(theta) + (rng.normal(0.0, z_noise, phase.shape) if z_noise else 0.0)
        if outlier_fraction:
            bad = rng.random(phase.shape) < outlier_fraction
            z = np.where(bad, z + rng.uniform(0.3, 1.0, phase.shape) * rng.choice([-1, 1], phase.shape), z)
        cloud = np.column_stack(
            (rho * np.cos(az), rho * np.sin(az), z, rng.uniform(0.0, 1.0, phase.shape))
        ).astype(np.float32)
        chunks.append(cloud)
        ids.append(np.full(cloud.shape[0], k, dtype=np.int16))
    return np.concatenate(chunks), np.concatenate(ids)
