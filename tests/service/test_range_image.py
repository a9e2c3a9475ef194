"""The range image against the per-point reference, its boundary rules, and its edge cases."""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path

import numpy as np
import pytest

from service.range_image import (
    CHANNELS,
    RangeImageConfig,
    RowMode,
    build_range_image,
    range_image_channels_png,
)
from service.reference.range_image import (
    range_image_reference,
    rings_from_geometry_reference,
    simulate_ordered_sweep,
)
from service.rings import recover_rings
from service.sensor import SensorModel, default_sensor_model, uniform_variant
from service.sweep import Sweep


def small_sensor(rng: np.random.Generator, lasers: int = 16, columns_360: int = 256) -> SensorModel:
    """Laser ids in random order (so rows ≠ ids), a small width so cells often hold several points."""
    elevation = np.radians(rng.permutation(np.linspace(2.0, -24.0, lasers)) + rng.uniform(-0.1, 0.1, lasers))
    return SensorModel("small", elevation, rng.uniform(0.0, 0.2, lasers), 1.7, columns_360=columns_360)


def random_sweep(rng: np.random.Generator, sensor: SensorModel, n: int) -> Sweep:
    az = rng.uniform(-math.pi, math.pi, n)
    elevation = rng.uniform(-0.5, 0.1, n)
    distance = rng.uniform(0.5, 80.0, n)
    xyz = np.column_stack(
        (
            distance * np.cos(elevation) * np.cos(az),
            distance * np.cos(elevation) * np.sin(az),
            distance * np.sin(elevation),
        )
    )
    points = np.column_stack((xyz, rng.uniform(0, 1, n))).astype(np.float32)
    return Sweep(points, rng.integers(0, sensor.num_lasers, n).astype(np.int16))


def assert_matches_reference(sweep: Sweep, sensor: SensorModel, config: RangeImageConfig) -> None:
    built = build_range_image(sweep, sensor, config, ring_method="field")
    image, index = range_image_reference(sweep, sweep.ring, sensor, config)
    assert built.image.dtype == np.float32 and built.point_index.dtype == np.int64
    assert built.image.shape == config.shape(sensor)
    np.testing.assert_array_equal(built.point_index, index)
    np.testing.assert_array_equal(built.image, image)


CONFIGS = [
    RangeImageConfig(),
    RangeImageConfig(fov="full"),
    RangeImageConfig(fov="front", columns=37),
    RangeImageConfig(row_mode=RowMode.UNIFORM),
    RangeImageConfig(fov="full", row_mode="uniform", rows=10),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.fov}-{c.columns}-{c.row_mode.value}-{c.rows}")
def test_random_sweeps_match_the_reference(rng: np.random.Generator, config: RangeImageConfig) -> None:
    sensor = small_sensor(rng)
    for n in (1, 50, 3000):
        assert_matches_reference(random_sweep(rng, sensor, n), sensor, config)


@pytest.mark.parametrize("n", [2, 3, 5, 17, 1025])
def test_the_last_point_of_a_sweep_of_two_to_the_k_plus_one_points_keeps_its_cell(
    rng: np.random.Generator, n: int
) -> None:
    """The winner of a cell is packed with the point's index in the low bits of one key: at n = 2^k + 1 the
    last index needs one bit more than n - 1 = 2^k others would suggest; a bit short, it ran into the
    range and came back as point 0."""
    sensor = small_sensor(rng)
    sweep = random_sweep(rng, sensor, n)
    config = RangeImageConfig(fov="full")
    assert_matches_reference(sweep, sensor, config)
    built = build_range_image(sweep, sensor, config, ring_method="field")
    assert (built.point_index == n - 1).any()


@pytest.mark.parametrize("fov", ["front", "full"])
def test_random_sweeps_without_ring_match_the_reference(rng: np.random.Generator, fov: str) -> None:
    # no ring field and no order: auto falls back to geometry, whose ids the reference takes as given
    sensor = small_sensor(rng)
    sweep = Sweep(random_sweep(rng, sensor, 3000).points)
    config = RangeImageConfig(fov=fov)
    built = build_range_image(sweep, sensor, config)
    assert built.ring_method == "geometry"
    laser = rings_from_geometry_reference(sweep.xyz, sensor)
    image, index = range_image_reference(sweep, laser, sensor, config)
    np.testing.assert_array_equal(built.point_index, index)
    np.testing.assert_array_equal(built.image, image)


def test_points_on_column_boundaries_match_the_reference(rng: np.random.Generator) -> None:
    sensor = small_sensor(rng)
    rows = []
    for config in (RangeImageConfig(), RangeImageConfig(fov="full")):
        lo, hi = config.azimuth_range
        width = config.width(sensor)
        for j in range(width + 1):
            boundary = lo + j * (hi - lo) / width
            x, y = np.float32(10 * math.cos(boundary)), np.float32(10 * math.sin(boundary))
            for steps in range(-2, 3):  # the float32 neighbours either side of the boundary
                yy = y
                for _ in range(abs(steps)):
                    yy = np.nextafter(yy, np.float32(math.copysign(np.inf, steps)))
                rows.append((x, yy, 0.0, 0.5))
    rows += [(-1.0, 0.0, 0.0, 0.1), (-1.0, -0.0, 0.0, 0.1), (1.0, -0.0, 0.0, 0.1), (1.0, 0.0, 0.0, 0.1)]
    points = np.array(rows, dtype=np.float32)
    sweep = Sweep(points, rng.integers(0, sensor.num_lasers, len(points)).astype(np.int16))
    for config in (RangeImageConfig(), RangeImageConfig(fov="full")):
        assert_matches_reference(sweep, sensor, config)


def test_equal_ranges_go_to_the_lowest_point_index(rng: np.random.Generator) -> None:
    sensor = small_sensor(rng)
    base = random_sweep(rng, sensor, 200)
    # every point three times, and mirrored in z (same range and azimuth, same laser by the ring field)
    mirrored = base.points * np.array([1, 1, -1, 1], dtype=np.float32)
    points = np.concatenate((base.points, mirrored, base.points, base.points))
    ring = np.tile(base.ring, 4)
    perm = rng.permutation(len(points))
    sweep = Sweep(points[perm], ring[perm])
    for config in (RangeImageConfig(), RangeImageConfig(fov="full")):
        assert_matches_reference(sweep, sensor, config)
        # "field": the mirrored copies' ring field is their laser's on purpose, not their geometry's
        built = build_range_image(sweep, sensor, config, ring_method="field")
        # every winner is the lowest index among the copies of the closest point in its cell
        distance = np.linalg.norm(sweep.points[:, :3].astype(np.float64), axis=1).astype(np.float32)
        for i in built.point_index[built.point_index >= 0]:
            twins = np.flatnonzero(
                (distance == distance[i])
                & (sweep.ring == sweep.ring[i])
                & (sweep.points[:, 1] == sweep.points[i, 1])
            )
            assert i == twins.min()


def test_closest_point_wins_and_channels_are_its_values() -> None:
    sensor = SensorModel("two", np.radians([0.0, -10.0]), np.zeros(2), 1.7, columns_360=2048)
    # three points straight ahead on laser 0 at 5, 3 and 4 m, one behind (outside the front 90°)
    points = np.array([[5, 0, 0, 0.1], [3, 0, 0.0, 0.7], [4, 0, 0, 0.2], [-2, 0, 0, 0.3]], dtype=np.float32)
    sweep = Sweep(points, np.zeros(4, np.int16))
    built = build_range_image(sweep, sensor)
    assert built.image.shape == (5, 2, 512)
    # azimuth 0 is the boundary between the two middle columns; [0, Δ) is the left one
    assert built.point_index[0].tolist().count(1) == 1
    assert built.point_index[0, 255] == 1
    assert np.count_nonzero(built.point_index >= 0) == 1
    np.testing.assert_array_equal(built.image[:, 0, 255], [3.0, 0.0, 0.0, np.float32(0.7), 1.0])
    assert not built.image[:, 1].any() and not built.image[:, 0, :255].any()


def test_orientation_left_is_positive_azimuth_and_top_is_the_highest_laser() -> None:
    # laser ids deliberately not in elevation order
    sensor = SensorModel("two", np.radians([-10.0, 0.0]), np.zeros(2), 1.7, columns_360=2048)
    a = math.radians(44.9)
    points = np.array([[math.cos(a), math.sin(a), 0, 1], [math.cos(a), -math.sin(a), 0, 1]], dtype=np.float32)
    built = build_range_image(Sweep(points, np.array([1, 0], np.int16)), sensor)
    assert built.point_index[0, 0] == 0  # +44.9°, laser 1 (0°): top left
    assert built.point_index[1, 511] == 1  # −44.9°, laser 0 (−10°): bottom right


@pytest.mark.parametrize("config", CONFIGS[:4], ids=lambda c: f"{c.fov}-{c.columns}-{c.row_mode.value}")
def test_empty_sweep(config: RangeImageConfig) -> None:
    sensor = default_sensor_model()
    for ring in (None, np.zeros(0, np.int16)):
        built = build_range_image(Sweep(np.zeros((0, 4), np.float32), ring), sensor, config)
        assert built.image.shape == config.shape(sensor)
        assert not built.image.any() and np.all(built.point_index == -1)
        assert built.fill_fraction == 0.0


def test_points_outside_the_front_are_dropped(rng: np.random.Generator) -> None:
    sensor = small_sensor(rng)
    sweep = random_sweep(rng, sensor, 500)
    behind = sweep.points.copy()
    behind[:, 0] = -np.abs(behind[:, 0]) - 0.01  # every point in the rear half
    sweep = Sweep(behind, sweep.ring)
    front = build_range_image(sweep, sensor)
    assert not front.image.any() and np.all(front.point_index == -1)
    full = build_range_image(sweep, sensor, RangeImageConfig(fov="full"))
    assert full.fill_fraction > 0


def with_placeholders(
    rng: np.random.Generator, sweep: Sweep, count: int, sensor: SensorModel
) -> tuple[Sweep, np.ndarray]:
    """The sweep with `count` no-return placeholders (0, 0, 0, intensity) inserted at random places, as
    an organised cloud stores them; and the new index of each original point."""
    n = sweep.num_points
    where = np.sort(rng.integers(0, n + 1, count))
    points = np.insert(sweep.points, where, np.zeros(4, np.float32), axis=0)
    points[np.insert(np.zeros(n, bool), where, True), 3] = rng.uniform(0, 1, count)
    new_index = np.arange(n) + np.searchsorted(where, np.arange(n), side="right")
    ring = None
    if sweep.ring is not None:
        ring = np.insert(sweep.ring, where, rng.integers(0, sensor.num_lasers, count).astype(np.int16))
    return Sweep(points, ring), new_index


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.fov}-{c.columns}-{c.row_mode.value}-{c.rows}")
def test_points_at_the_origin_are_no_returns(rng: np.random.Generator, config: RangeImageConfig) -> None:
    """Placeholders at (0, 0, 0) take no cell (at range 0 they would win the cells straight ahead) and
    shift no index: the image is the one without them, its point index in the sweep's own numbering."""
    sensor = small_sensor(rng)
    sweep = random_sweep(rng, sensor, 2000)
    padded, new_index = with_placeholders(rng, sweep, 300, sensor)
    assert_matches_reference(padded, sensor, config)
    plain = build_range_image(sweep, sensor, config, ring_method="field")
    got = build_range_image(padded, sensor, config, ring_method="field")
    np.testing.assert_array_equal(got.image, plain.image)
    filled = plain.point_index >= 0
    np.testing.assert_array_equal(got.point_index[filled], new_index[plain.point_index[filled]])
    np.testing.assert_array_equal(got.point_index[~filled], -1)
    # a point on one axis only (x = 0, or y = z = 0) is a real point
    on_axes = np.array([[0, 5, 0, 0.5], [0, 0, -3, 0.5], [7, 0, 0, 0.5]], np.float32)
    few = build_range_image(
        Sweep(on_axes, np.arange(3, dtype=np.int16)), sensor, RangeImageConfig(fov="full")
    )
    assert np.count_nonzero(few.point_index >= 0) == 3
    # nothing but placeholders: the empty image
    blank = build_range_image(Sweep(np.zeros((5, 4), np.float32), None), sensor, config)
    assert not blank.image.any() and np.all(blank.point_index == -1)


def test_placeholders_do_not_break_the_ring_order() -> None:
    """Ring after ring with no-returns interleaved (an organised cloud's missing beams): the laser ids
    still come from the order, and the image is the one without the placeholders."""
    sensor = default_sensor_model()
    rng = np.random.default_rng(5)
    points, _ = simulate_ordered_sweep(sensor, rng, points_per_ring=400)
    padded, new_index = with_placeholders(rng, Sweep(points), 500, sensor)
    plain = build_range_image(Sweep(points), sensor, ring_method="order")
    got = build_range_image(padded, sensor, ring_method="order")
    assert got.ring_method == "order" and build_range_image(padded, sensor).ring_method == "order"
    np.testing.assert_array_equal(got.image, plain.image)
    filled = plain.point_index >= 0
    np.testing.assert_array_equal(got.point_index[filled], new_index[plain.point_index[filled]])


def test_shapes_and_ring_methods() -> None:
    sensor = default_sensor_model()
    rng = np.random.default_rng(3)
    points, laser = simulate_ordered_sweep(sensor, rng, points_per_ring=400)
    ordered = Sweep(points)
    assert build_range_image(ordered, sensor).image.shape == (5, 64, 512)
    assert build_range_image(ordered, sensor, RangeImageConfig(fov="full")).image.shape == (5, 64, 2048)
    assert build_range_image(ordered, sensor, RangeImageConfig(columns=100)).image.shape == (5, 64, 100)
    uniform = RangeImageConfig(row_mode="uniform", rows=32)
    assert build_range_image(ordered, sensor, uniform).image.shape == (5, 32, 512)
    assert build_range_image(ordered, sensor).ring_method == "order"
    assert build_range_image(Sweep(points, laser), sensor).ring_method == "field"
    perm = rng.permutation(len(points))
    assert build_range_image(Sweep(points[perm]), sensor).ring_method == "geometry"
    assert build_range_image(ordered, sensor, uniform).ring_method == "none"
    # the order and the given ids give the same image
    a = build_range_image(ordered, sensor)
    b = build_range_image(Sweep(points, laser), sensor)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.point_index, b.point_index)


def test_config_validation() -> None:
    for kwargs in (
        {"fov": "rear"},
        {"row_mode": "random"},
        {"columns": 0},
        {"columns": 10.5},
        {"rows": 10},
        {"row_mode": "uniform", "rows": 1},
    ):
        with pytest.raises(ValueError):
            RangeImageConfig(**kwargs)
    # a size a model file or a flag could name, which would allocate gigabytes an image
    with pytest.raises(ValueError, match="columns must be at most 16384, got 1000000"):
        RangeImageConfig(columns=1_000_000)
    with pytest.raises(ValueError, match="rows must be at most 256"):
        RangeImageConfig(row_mode="uniform", rows=5000)
    # uniform rows are a pseudo-sensor's lasers: rows the sensor bound refuses were accepted here, and
    # an exported model with them could never be loaded
    with pytest.raises(ValueError, match="rows must be at most 256, got 257"):
        RangeImageConfig(row_mode="uniform", rows=257)
    wide = RangeImageConfig(row_mode="uniform", rows=256)
    assert uniform_variant(default_sensor_model(), 256).num_lasers == wide.height(default_sensor_model())
    assert RangeImageConfig(columns=16384).columns == 16384
    # nor through a sensor file, whose columns_360 sets the width when columns is None
    from service.sensor import SensorModelError

    small = default_sensor_model()
    with pytest.raises(SensorModelError, match="columns_360 must be at most 16384"):
        dataclasses.replace(small, columns_360=1 << 20)
    # and no more lasers than a ring field can name (ids 0..255): laser 299 could never come from one
    for lasers in (300, 2000):
        with pytest.raises(SensorModelError, match="at most 256 lasers"):
            dataclasses.replace(
                small, elevation=np.linspace(-0.4, 0.1, lasers), vertical_offset=np.zeros(lasers)
            )
    assert (
        dataclasses.replace(
            small, elevation=np.linspace(-0.4, 0.1, 256), vertical_offset=np.zeros(256), calibration=None
        ).num_lasers
        == 256
    )
    config = RangeImageConfig(fov="full", row_mode="uniform", rows=8)
    assert RangeImageConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError):
        build_range_image(Sweep(np.zeros((0, 4), np.float32)), default_sensor_model(), ring_method="magic")


def test_png_has_the_five_labelled_channels(rng: np.random.Generator) -> None:
    from PIL import Image

    sensor = small_sensor(rng)
    for n in (0, 2000):
        built = build_range_image(random_sweep(rng, sensor, n), sensor)
        picture = Image.open(io.BytesIO(range_image_channels_png(built)))
        assert picture.format == "PNG"
        panel = 12 + 2 * 16
        assert picture.size == (64, len(CHANNELS) * panel)
        pixels = np.asarray(picture)
        mask_panel = pixels[4 * panel + 12 : 5 * panel]
        # the mask panel is white exactly where cells are filled (rows drawn twice)
        np.testing.assert_array_equal(mask_panel > 0, np.repeat(built.point_index >= 0, 2, axis=0))
        assert pixels[:12].max() > 0  # a label


def _read(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


@pytest.mark.kitti
def test_kitti_front_image(kitti_bins: list[Path]) -> None:
    sensor = default_sensor_model()
    points = _read(kitti_bins[0])
    sweep = Sweep(points)
    built = build_range_image(sweep, sensor)
    assert built.ring_method == "order"
    assert built.image.shape == (5, 64, 512)
    assert 0.8 < built.fill_fraction < 0.98
    ring, _ = recover_rings(points[:, :3], sensor=sensor)
    # a subsample against the per-point reference, with the order's ids
    sub = np.arange(0, len(points), 7)
    small = Sweep(points[sub], ring[sub])
    image, index = range_image_reference(small, small.ring, sensor, RangeImageConfig())
    got = build_range_image(small, sensor)
    np.testing.assert_array_equal(got.image, image)
    np.testing.assert_array_equal(got.point_index, index)
    # shuffled points (geometry) give the same image, with the indices permuted
    perm = np.random.default_rng(0).permutation(len(points))
    shuffled = build_range_image(Sweep(points[perm]), sensor)
    assert shuffled.ring_method == "geometry"
    np.testing.assert_array_equal(shuffled.image, built.image)
    filled = built.point_index >= 0
    np.testing.assert_array_equal(perm[shuffled.point_index[filled]], built.point_index[filled])
