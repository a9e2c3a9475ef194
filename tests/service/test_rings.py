"""Ring (laser id) recovery from the point order and from the sensor geometry, and sensor calibration.

Synthetic sweeps come from ``simulate_ordered_sweep``, so every point's true laser id is known; real KITTI
frames check that the order gives 64 rings and that geometry agrees with it on shuffled points.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.errors import InvalidSweepError, SensorModelError
from service.reference.range_image import rings_from_geometry_reference, simulate_ordered_sweep
from service.rings import (
    azimuth,
    calibrate_sensor,
    looks_ordered,
    recover_rings,
    ring_starts_from_order,
    rings_from_geometry,
    searchsorted_small,
)
from service.sensor import SensorModel, default_sensor_model

TWO_PI = 2 * math.pi


def hdl64_like(
    rng: np.random.Generator, lasers: int = 64, ring_start: float = 0.0, permute: bool = False
) -> SensorModel:
    """Two blocks of lasers like an HDL-64E: the upper ~0.2 m, the lower ~0.12 m above the origin."""
    half = lasers // 2
    elevation = np.concatenate((np.linspace(2.0, -8.3, half), np.linspace(-8.8, -24.9, lasers - half)))
    elevation = np.radians(elevation + rng.uniform(-0.02, 0.02, lasers))
    offset = np.concatenate((np.linspace(0.21, 0.198, half), np.linspace(0.126, 0.116, lasers - half)))
    offset = offset + rng.uniform(-0.002, 0.002, lasers)
    if permute:  # laser ids in hardware order rather than by elevation
        order = rng.permutation(lasers)
        elevation, offset = elevation[order], offset[order]
    return SensorModel("synthetic", elevation, offset, mounting_height=1.73, ring_start_azimuth=ring_start)


def set_azimuth(points: np.ndarray, i: int, az: float) -> None:
    rho = math.hypot(float(points[i, 0]), float(points[i, 1]))
    points[i, 0], points[i, 1] = rho * math.cos(az), rho * math.sin(az)


def sweep_with_jitter(
    sensor: SensorModel, rng: np.random.Generator, **kwargs
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic ordered sweep with azimuth noise, gaps, and jitter across the ring start where it is
    still unambiguous: the file's first point just before the start, its last point just after it, and
    a point early in a ring thrown back across the start."""
    options = dict(points_per_ring=800, dropout=0.2, gap_fraction=0.3, start_gap=0.3, azimuth_noise=0.0)
    options.update(kwargs)
    spacing = TWO_PI / options["points_per_ring"]
    options["azimuth_noise"] = options["azimuth_noise"] or 0.3 * spacing
    points, laser = simulate_ordered_sweep(sensor, rng, **options)
    c = sensor.ring_start_azimuth
    set_azimuth(points, 0, c - 1e-4)
    set_azimuth(points, len(points) - 1, c + 1e-4)
    for k in (3, sensor.num_lasers // 2):
        first = int(np.flatnonzero(laser == k)[0])
        set_azimuth(points, first + 2, c - 1e-4)
    return points, laser


# ------------------------------------------------------------------------------------------------ order


@pytest.mark.parametrize(
    ("phi", "starts"),
    [
        # two clean rings
        ([0.1, 1.0, 3.0, 5.0, 6.2, 0.05, 2.0, 4.0, 6.1], [0, 5]),
        # a ring that ends early and a forward gap larger than π
        ([0.1, 1.0, 0.05, 0.2, 5.0, 6.0, 0.1], [0, 2, 6]),
        # noise-sized backward steps are not rings
        ([0.1, 1.0, 0.99, 3.0, 2.98, 6.0, 0.2, 0.19, 3.0], [0, 6]),
        # a point thrown back across the ring start does not make a ring of its own
        ([0.1, 3.0, 6.2, 0.01, 6.28, 0.02, 1.0, 6.0, 0.05, 2.0], [0, 3, 8]),
        # the first point just before the ring start stays in ring 0, the last just after it in the last ring
        ([6.28, 0.01, 3.0, 6.0, 0.02, 3.0, 6.27, 0.001], [0, 4]),
        # the sweep's first points jitter back across the ring start: still one ring until the turn ends
        ([0.01, 6.27, 0.02, 1.0, 3.0, 6.0, 0.01, 1.0, 3.0, 6.0], [0, 6]),
    ],
)
def test_ring_starts_on_hand_made_sequences(phi: list[float], starts: list[int]) -> None:
    for ring_start in (0.0, 1.3, -2.0):
        az = np.remainder(np.array(phi) + ring_start + math.pi, TWO_PI) - math.pi
        assert ring_starts_from_order(az, ring_start).tolist() == starts


def test_negative_zero_azimuth_ends_a_ring() -> None:
    # KITTI writes a ring's last points at y = -0.0: azimuth -0.0 is the end of the turn, not a new ring
    az = np.array([0.0, 1.0, 3.0, -1.0, -0.0, 0.0, 1.0, -0.0], dtype=np.float32)
    assert ring_starts_from_order(az, 0.0).tolist() == [0, 5]


@pytest.mark.parametrize(("seed", "ring_start"), [(1, 0.0), (2, 1.0), (3, -2.5), (4, math.pi)])
def test_order_recovers_synthetic_laser_ids_exactly(seed: int, ring_start: float) -> None:
    rng = np.random.default_rng(seed)
    sensor = hdl64_like(rng, ring_start=ring_start, permute=seed % 2 == 0)
    points, truth = sweep_with_jitter(sensor, rng)
    # the sweep exercises the failure modes of the naive "azimuth decreases" rule
    naive = 1 + int(np.count_nonzero(np.diff(azimuth(points)) < 0))
    assert naive != sensor.num_lasers
    ring, method = recover_rings(points[:, :3], method="order", sensor=sensor)
    assert method == "order"
    assert ring.dtype == np.int16
    np.testing.assert_array_equal(ring, truth)
    ring, method = recover_rings(points[:, :3], sensor=sensor)
    assert method == "order"
    np.testing.assert_array_equal(ring, truth)


def test_geometry_recovers_synthetic_laser_ids_of_shuffled_points(rng: np.random.Generator) -> None:
    sensor = hdl64_like(rng, permute=True)
    points, truth = sweep_with_jitter(sensor, rng, z_noise=0.0002)
    perm = rng.permutation(len(points))
    ring, method = recover_rings(points[perm, :3], sensor=sensor)
    assert method == "geometry"
    np.testing.assert_array_equal(ring, truth[perm])
    ring, method = recover_rings(points[:, :3], method="geometry", sensor=sensor)
    assert method == "geometry"
    np.testing.assert_array_equal(ring, truth)


def test_order_refuses_what_is_not_ring_after_ring(rng: np.random.Generator) -> None:
    sensor = hdl64_like(rng, lasers=16)
    points, truth = simulate_ordered_sweep(sensor, rng, points_per_ring=500)
    cases = {
        "shuffled": rng.permutation(len(points)),
        "a laser missing": np.flatnonzero(truth != 5),
        # rings turning clockwise
        "reversed": np.arange(len(points))[::-1],
    }
    for name, index in cases.items():
        with pytest.raises(InvalidSweepError, match="ring after ring"):
            recover_rings(points[index, :3], method="order", sensor=sensor)
        ring, method = recover_rings(points[index, :3], sensor=sensor)
        assert method == "geometry", name
        np.testing.assert_array_equal(ring, truth[index])


def test_auto_rejects_a_file_with_its_lasers_in_another_order(rng: np.random.Generator) -> None:
    # rings stored bottom laser first: the count and the azimuths look right, the geometry does not
    sensor = hdl64_like(rng, lasers=16)
    points, truth = simulate_ordered_sweep(sensor, rng, points_per_ring=500)
    index = np.concatenate([np.flatnonzero(truth == k) for k in range(15, -1, -1)])
    assert looks_ordered(points[index, :3], azimuth(points[index]), sensor, check_geometry=False).ok
    assert not looks_ordered(points[index, :3], azimuth(points[index]), sensor).ok
    ring, method = recover_rings(points[index, :3], sensor=sensor)
    assert method == "geometry"
    np.testing.assert_array_equal(ring, truth[index])


def test_field_is_used_as_given_and_checked(rng: np.random.Generator) -> None:
    sensor = hdl64_like(rng, lasers=16)
    points, truth = simulate_ordered_sweep(sensor, rng, points_per_ring=200)
    perm = rng.permutation(len(points))
    given = truth[perm].astype(np.uint8)
    ring, method = recover_rings(points[perm, :3], ring=given, sensor=sensor)
    assert method == "field"
    assert ring.dtype == np.int16
    np.testing.assert_array_equal(ring, truth[perm])
    # an explicit method overrides the field
    assert recover_rings(points[:, :3], method="order", ring=given, sensor=sensor)[1] == "order"
    # ids beyond the sensor's lasers: refused as the field, left for the order by auto
    with pytest.raises(SensorModelError, match="16 lasers"):
        recover_rings(points[:, :3], method="field", ring=np.full(len(points), 16), sensor=sensor)
    assert recover_rings(points[:, :3], ring=np.full(len(points), 16), sensor=sensor)[1] == "order"
    with pytest.raises(InvalidSweepError, match="ring field"):
        recover_rings(points[:, :3], method="field", sensor=sensor)


def test_auto_leaves_a_field_numbered_otherwise_to_the_order(rng: np.random.Generator) -> None:
    # A ROS driver numbers rings from the lowest beam up; the sensor model's laser 0 is the highest. The
    # ids are all in range, so only their geometry tells: used as given, the image would be upside down.
    sensor = hdl64_like(rng, lasers=16)
    points, truth = simulate_ordered_sweep(sensor, rng, points_per_ring=200)
    reversed_ids = (sensor.num_lasers - 1 - truth).astype(np.int16)
    ring, method = recover_rings(points[:, :3], ring=reversed_ids, sensor=sensor)
    assert method == "order"
    np.testing.assert_array_equal(ring, truth)
    perm = rng.permutation(len(points))  # unordered: the geometry, still the true lasers
    ring, method = recover_rings(points[perm, :3], ring=reversed_ids[perm], sensor=sensor)
    assert method == "geometry"
    assert np.mean(ring == truth[perm]) > 0.99
    # asked for by name, the field is the caller's word
    ring, method = recover_rings(points[:, :3], method="field", ring=reversed_ids, sensor=sensor)
    assert method == "field"
    np.testing.assert_array_equal(ring, reversed_ids)


def test_auto_leaves_a_field_counted_from_one_to_the_order(rng: np.random.Generator) -> None:
    """Ids 1..L are not the sensor's lasers 0..L-1: auto goes on to the order (it raised, telling the
    user to pass a sensor model, which lasernet detect has no flag for); asked for by name, it is refused."""
    sensor = hdl64_like(rng, lasers=16)
    points, truth = simulate_ordered_sweep(sensor, rng, points_per_ring=200)
    one_based = (truth + 1).astype(np.int16)
    ring, method = recover_rings(points[:, :3], ring=one_based, sensor=sensor)
    assert method == "order"
    np.testing.assert_array_equal(ring, truth)
    ring, method = recover_rings(points[: 3 * 200, :3], ring=one_based[: 3 * 200], sensor=sensor)
    assert method in ("order", "geometry")  # fewer points than the field check's sample: still not the field
    with pytest.raises(SensorModelError, match=r"ring field has laser ids 1\.\.16"):
        recover_rings(points[:, :3], method="field", ring=one_based, sensor=sensor)


def test_ring_start_of_negative_zero_keeps_kitti_s_minus_zero_azimuths_in_their_ring(
    rng: np.random.Generator,
) -> None:
    # KITTI ends rings with points straight ahead at y = -0.0; a start of -0.0 (== 0.0, so valid) must
    # put them at the end of their ring as a start of 0.0 does.
    base = hdl64_like(rng, lasers=8)
    points, laser = simulate_ordered_sweep(base, rng, points_per_ring=300)
    parts, truth = [], []
    for k in range(base.num_lasers):
        ring = points[laser == k, :3]
        tail = ring[-2:].copy()
        tail[:, 0], tail[:, 1] = np.hypot(tail[:, 0], tail[:, 1]), -0.0
        parts.append(np.vstack((ring, tail)))
        truth.append(np.full(ring.shape[0] + 2, k))
    xyz, truth_ids = np.vstack(parts), np.concatenate(truth)
    for start in (0.0, -0.0):
        sensor = replace(base, ring_start_azimuth=start)
        assert math.copysign(1.0, sensor.ring_start_azimuth) == 1.0
        ring, _ = recover_rings(xyz, method="order", sensor=sensor)
        np.testing.assert_array_equal(ring, truth_ids)
    fitted = calibrate_sensor([xyz], name="x", mounting_height=1.7, ring_start_azimuth=-0.0)
    assert math.copysign(1.0, fitted.ring_start_azimuth) == 1.0
    assert fitted.num_lasers == base.num_lasers


@pytest.mark.parametrize("method", ["auto", "field", "order", "geometry"])
def test_empty_input(method: str) -> None:
    sensor = default_sensor_model()
    ring_field = np.zeros(0, np.int16) if method == "field" else None
    ring, used = recover_rings(np.zeros((0, 3), np.float32), method=method, ring=ring_field, sensor=sensor)
    assert ring.shape == (0,) and ring.dtype == np.int16
    assert used == {"auto": "order"}.get(method, method)


def test_bad_arguments() -> None:
    sensor = default_sensor_model()
    with pytest.raises(ValueError, match="ring method"):
        recover_rings(np.zeros((3, 3), np.float32), method="magic", sensor=sensor)
    with pytest.raises(InvalidSweepError):
        recover_rings(np.zeros((3, 2), np.float32), sensor=sensor)


# ------------------------------------------------------------------------------------------------ geometry


def _random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    rho = np.concatenate((rng.uniform(0.0, 3.0, n // 4), rng.uniform(3.0, 80.0, n - n // 4)))
    az = rng.uniform(-math.pi, math.pi, n)
    z = rng.uniform(-0.6, 0.15, n) * rho + rng.normal(0, 0.3, n)
    xyz = np.column_stack((rho * np.cos(az), rho * np.sin(az), z)).astype(np.float32)
    xyz[:3] = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -2.0]]  # on the axis
    return xyz


@pytest.mark.parametrize("offset_spread", [0.0, 0.1, 1.0])
def test_geometry_equals_the_all_lasers_argmin(rng: np.random.Generator, offset_spread: float) -> None:
    # equal offsets (no slack), HDL-64E-like ones jittered by ±0.1 m, and by ±1 m (wide windows)
    sensor = hdl64_like(rng, permute=True)
    offset = sensor.vertical_offset + rng.uniform(-offset_spread, offset_spread, 64)
    if offset_spread == 0.0:
        offset = np.full(64, 0.15)
    sensor = SensorModel("s", sensor.elevation, offset, 1.7)
    xyz = _random_points(rng, 20000)
    np.testing.assert_array_equal(
        rings_from_geometry(xyz, sensor), rings_from_geometry_reference(xyz, sensor)
    )


@pytest.mark.parametrize("num", [1, 2, 3, 64])
@pytest.mark.parametrize("tiny_gap", [False, True])
def test_searchsorted_small_equals_numpy(rng: np.random.Generator, num: int, tiny_gap: bool) -> None:
    values = np.sort(rng.uniform(-0.5, 0.1, num))
    if tiny_gap and num > 1:  # a grid at half this gap would be huge: the numpy fallback
        values[1] = values[0] + 1e-12
    queries = np.concatenate(
        (
            rng.uniform(-0.7, 0.3, 5000),
            values,
            np.nextafter(values, -np.inf),
            np.nextafter(values, np.inf),
            [-np.inf, np.inf, -1e300, 1e300],
        )
    )
    for side in ("left", "right"):
        np.testing.assert_array_equal(
            searchsorted_small(values, queries, side), np.searchsorted(values, queries, side)
        )


def test_geometry_with_few_lasers(rng: np.random.Generator) -> None:
    xyz = _random_points(rng, 2000)
    for lasers in (1, 2, 3):
        sensor = SensorModel("s", np.radians(np.linspace(1, -10, lasers)), rng.uniform(0, 0.2, lasers), 1.7)
        np.testing.assert_array_equal(
            rings_from_geometry(xyz, sensor), rings_from_geometry_reference(xyz, sensor)
        )


# ------------------------------------------------------------------------------------------------ calibration


def test_calibration_recovers_a_synthetic_sensor(rng: np.random.Generator) -> None:
    truth = hdl64_like(rng, ring_start=0.7)
    sweeps, lasers = [], []
    for _ in range(3):
        points, laser = simulate_ordered_sweep(
            truth,
            rng,
            points_per_ring=1500,
            start_gap=0.4,
            min_range=1.5,
            range_noise=0.02,
            z_noise=0.001,
            outlier_fraction=0.02,
        )
        sweeps.append(points[:, :3])
        lasers.append(laser)
    model = calibrate_sensor(sweeps, name="fitted")
    assert model.num_lasers == 64
    np.testing.assert_allclose(model.elevation, truth.elevation, atol=math.radians(0.005))
    np.testing.assert_allclose(model.vertical_offset, truth.vertical_offset, atol=0.001)
    assert model.mounting_height == pytest.approx(truth.mounting_height, abs=0.01)
    # any start between the last firing before 0.7 and the first after it fits; the simplest is 0.7
    assert model.ring_start_azimuth == 0.7
    record = model.calibration
    assert record is not None
    np.testing.assert_allclose(record.residual_rms, 0.001, rtol=0.2)  # the z noise, outliers excluded
    assert np.all(record.inlier_fraction > 0.95)
    for points, laser in zip(sweeps, lasers, strict=True):
        ring, method = recover_rings(points, sensor=model)
        assert method == "order"
        np.testing.assert_array_equal(ring, laser)


@pytest.mark.parametrize("window", [(1.9, 4.4), (0.8, 3.0), (3.5, 6.2)])
def test_calibration_of_rings_less_than_half_a_turn_puts_the_start_in_the_gap(
    rng: np.random.Generator, window: tuple[float, float]
) -> None:
    """Sweeps cropped to less than half a turn (a rear or side view): the start went to a ring's first
    point, the data's edge (90.01° for KITTI's rear half, 9 points of a held-out sweep on the wrong laser),
    not into the empty gap, where every start splits the rings alike."""
    truth = hdl64_like(rng, ring_start=0.7)
    sweeps, lasers = [], []
    for _ in range(3):
        points, laser = simulate_ordered_sweep(truth, rng, points_per_ring=1500, min_range=1.5)
        relative = np.remainder(np.arctan2(points[:, 1], points[:, 0]) - 0.7, TWO_PI)
        keep = (relative > window[0]) & (relative < window[1])
        sweeps.append(np.ascontiguousarray(points[keep, :3]))
        lasers.append(laser[keep])
    model = calibrate_sensor(sweeps[:2], name="cropped")
    start = np.remainder(model.ring_start_azimuth - 0.7, TWO_PI)
    gap = TWO_PI - (window[1] - window[0])
    past_the_end = np.remainder(start - window[1], TWO_PI)  # counter-clockwise from the rings' end
    assert 0.2 * gap < past_the_end < 0.8 * gap, math.degrees(model.ring_start_azimuth)
    ring, _ = recover_rings(sweeps[2], sensor=model, method="order")
    np.testing.assert_array_equal(ring, lasers[2])


def test_calibration_takes_given_values_and_records_them(rng: np.random.Generator) -> None:
    truth = hdl64_like(rng, lasers=16)
    points, _ = simulate_ordered_sweep(truth, rng, points_per_ring=500)
    model = calibrate_sensor(
        [points[:, :3]], name="given", mounting_height=2.5, ring_start_azimuth=0.0, command="cmd"
    )
    assert (model.mounting_height, model.ring_start_azimuth, model.name) == (2.5, 0.0, "given")
    assert model.calibration is not None and model.calibration.command == "cmd"
    assert "given" in model.calibration.method


def test_calibration_where_the_preferred_split_falls_between_points_of_one_azimuth(
    rng: np.random.Generator,
) -> None:
    """A ring boundary whose best split lies between two points of the same azimuth (a dual-return
    sensor writes two returns per firing) splits at no ring start: calibration keeps its provisional start
    (it was "max() arg is an empty sequence", a traceback from calibrate-sensor)."""

    def ring(elevation: float, azimuth: np.ndarray, rho: np.ndarray) -> np.ndarray:
        return np.column_stack([rho * np.cos(azimuth), rho * np.sin(azimuth), 0.1 + np.tan(elevation) * rho])

    m = 200
    first = np.linspace(0.01, 6.2, m)
    first[190] = first[189]
    near = rng.uniform(3, 40, m)
    xyz = np.concatenate(
        [
            # the first revolution: laser 0, then laser 1 (few points: a ring of more points than its
            # fit trims is refused for being off its line) ...
            ring(0.05, first[:190], near[:190]),
            ring(-0.05, first[190:], near[190:]),  # ... from a point at its predecessor's azimuth
            ring(-0.05, np.linspace(0.01, 6.2, m), rng.uniform(3, 40, m)),
        ]
    ).astype(np.float32)
    model = calibrate_sensor([xyz], name="dual-return", mounting_height=1.7)
    assert model.num_lasers == 2 and math.isfinite(model.ring_start_azimuth)
    method = model.calibration.method
    assert "kept: no ring start splits" in method and "refined" not in method  # said as it was


def test_calibration_errors(rng: np.random.Generator) -> None:
    with pytest.raises(InvalidSweepError):
        calibrate_sensor([], name="x")
    truth = hdl64_like(rng, lasers=16)
    a, _ = simulate_ordered_sweep(truth, rng, points_per_ring=300)
    b, laser = simulate_ordered_sweep(truth, rng, points_per_ring=300)
    with pytest.raises(InvalidSweepError, match="ring counts"):
        calibrate_sensor([a[:, :3], b[laser != 4, :3]], name="x")
    with pytest.raises(InvalidSweepError):
        calibrate_sensor([np.zeros((1, 3), np.float32)], name="x")
    # stored in firing order (every laser at one azimuth, then the next azimuth): the order crosses the
    # ring start once, which made a one-laser model before
    az = np.repeat(np.linspace(0.0, TWO_PI, 400, endpoint=False), truth.num_lasers)
    lasers = np.tile(np.arange(truth.num_lasers), 400)
    rho = rng.uniform(5.0, 40.0, az.size)
    z = truth.vertical_offset[lasers] + np.tan(truth.elevation[lasers]) * rho
    firing = np.column_stack((rho * np.cos(az), rho * np.sin(az), z)).astype(np.float32)
    with pytest.raises(InvalidSweepError, match="not stored ring after ring"):
        calibrate_sensor([firing], name="x", mounting_height=1.7)
    # more than a turn in firing order crosses the ring start again: a ring a turn, each of every laser
    # (1.1 turns made a 2-laser model, exit 0, 0.5 m off its lines)
    for extra in (40, 400):
        more = np.concatenate([firing, firing[: extra * truth.num_lasers]])
        with pytest.raises(InvalidSweepError, match=r"rings the point order gives do not lie on lines"):
            calibrate_sensor([more], name="x", mounting_height=1.7)
    # two revolutions in one file (sweeps written one after the other, or one twice): each laser twice,
    # which fitted a 32-laser model of twin pairs (or failed on duplicate elevations)
    for second in (b, a):
        with pytest.raises(InvalidSweepError, match="more than one revolution"):
            calibrate_sensor([np.concatenate([a[:, :3], second[:, :3]])], name="x", mounting_height=1.7)


def test_calibration_leaves_out_no_return_placeholders(rng: np.random.Generator) -> None:
    # Drivers write (0, 0, 0) where a beam got no return; at azimuth atan2(0, 0) = 0 one mid-ring would
    # split its ring in two (a laser too many), as the range image, which drops them, would not.
    truth = hdl64_like(rng, lasers=16)
    points, laser = simulate_ordered_sweep(truth, rng, points_per_ring=400)
    holes = points[:, :3].copy()
    holes[np.flatnonzero(laser == 5)[200]] = 0.0
    holes[np.flatnonzero(laser == 9)[100:110]] = 0.0
    model = calibrate_sensor([holes], name="x", mounting_height=1.7)
    assert model.num_lasers == 16
    np.testing.assert_allclose(model.elevation, truth.elevation, atol=math.radians(0.01))
    with pytest.raises(InvalidSweepError, match="not at the origin"):
        calibrate_sensor([np.zeros((50, 3), np.float32)], name="x")


def test_calibration_refuses_a_ring_field_numbered_otherwise(rng: np.random.Generator) -> None:
    truth = hdl64_like(rng, lasers=16)
    points, laser = simulate_ordered_sweep(truth, rng, points_per_ring=400)
    # the field that numbers as the fit does (laser k = the k-th ring of the file) is fine
    calibrate_sensor([points[:, :3]], name="x", mounting_height=1.7, rings=[laser])
    with pytest.raises(InvalidSweepError, match="ring field agrees with the ring order"):
        calibrate_sensor([points[:, :3]], name="x", mounting_height=1.7, rings=[15 - laser])


# ------------------------------------------------------------------------------------------------ KITTI


def _read(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


@pytest.mark.kitti
def test_kitti_frames_give_64_rings_with_ordered_elevations(kitti_bins: list[Path]) -> None:
    for path in kitti_bins:
        points = _read(path)
        starts = ring_starts_from_order(azimuth(points), 0.0)
        assert starts.size == 64, path.name
        counts = np.diff(np.append(starts, len(points)))
        assert counts.min() > 500, path.name  # every laser has a real ring
        rho = np.hypot(points[:, 0], points[:, 1])
        elevation = np.arctan2(points[:, 2], rho)
        median = np.array([np.median(e) for e in np.split(elevation, starts[1:])])
        # ring 0 is the top laser, then strictly downwards
        assert np.all(np.diff(median) < 0), path.name
        assert math.degrees(median[0]) > 1.0 and math.degrees(median[-1]) < -23.0


@pytest.mark.kitti
def test_kitti_shuffled_geometry_agrees_with_the_order(kitti_bins: list[Path]) -> None:
    frames = [_read(p) for p in kitti_bins]
    shipped = default_sensor_model()
    rng = np.random.default_rng(7)
    for test, points in enumerate(frames):
        by_order, method = recover_rings(points[:, :3], sensor=shipped)
        assert method == "order"
        perm = rng.permutation(len(points))
        # leave one out: calibrated on the other frames only
        model = calibrate_sensor([f[:, :3] for i, f in enumerate(frames) if i != test], name="loo")
        for sensor in (model, shipped):
            ring, method = recover_rings(points[perm, :3], sensor=sensor)
            assert method == "geometry"
            assert np.mean(ring == by_order[perm]) >= 0.99


def test_geometry_gives_a_point_equally_near_two_lasers_to_the_lower_one() -> None:
    """The documented tie rule (the reference's argmin: the lower elevation, listed later here), on the fast
    path as on the slow one."""
    sensor = SensorModel("sym", np.array([0.1, -0.1]), np.array([0.0, 0.0]), 1.7)
    point = np.array([[10.0, 0.0, 0.0]])  # elevation 0: 0.1 rad from both
    assert rings_from_geometry(point, sensor).tolist() == [1]
    assert rings_from_geometry_reference(point, sensor).tolist() == [1]
