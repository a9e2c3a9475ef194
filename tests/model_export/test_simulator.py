"""The LiDAR simulator: ray casting against slow references, scenes, sensor output, the KITTI layout,
determinism, sim-val, the CLI command, and realism against the real KITTI sweeps."""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from model_export.data import kitti_stats, raycast, scene, simulator
from model_export.data.kitti import KittiDataset, count_points_in_boxes
from model_export.data.raycast import Box, Cylinder, Ellipsoid
from service.boxes import box_corners, rotated_iou_bev
from service.rings import recover_rings
from service.sensor import default_sensor_model

SENSOR = default_sensor_model()
STATS = kitti_stats.builtin_stats()


def _frame(index: int, fov: str = "full", config: simulator.SimConfig | None = None) -> simulator.SimFrame:
    return simulator.simulate_frame(simulator.frame_seed(11, index), fov=fov, stats=STATS, config=config)


# ---------------------------------------------------------------------------- slow references (ray marching)


def _inside_box(p: np.ndarray, box: Box) -> np.ndarray:
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    d = p - np.array(box.center)
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return (np.abs(lx) <= box.half[0]) & (np.abs(ly) <= box.half[1]) & (np.abs(d[..., 2]) <= box.half[2])


def _inside_cylinder(p: np.ndarray, cyl: Cylinder) -> np.ndarray:
    r2 = (p[..., 0] - cyl.x) ** 2 + (p[..., 1] - cyl.y) ** 2
    return (r2 <= cyl.radius**2) & (p[..., 2] >= cyl.z0) & (p[..., 2] <= cyl.z1)


def _inside_ellipsoid(p: np.ndarray, ell: Ellipsoid) -> np.ndarray:
    c, s = math.cos(ell.yaw), math.sin(ell.yaw)
    d = p - np.array(ell.center)
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return (lx / ell.radii[0]) ** 2 + (ly / ell.radii[1]) ** 2 + (d[..., 2] / ell.radii[2]) ** 2 <= 1.0


def _march(oz: np.ndarray, d: np.ndarray, inside, t_max: float, step: float) -> np.ndarray:
    """First sample t (step apart) whose point is inside, per ray; inf when none. oz: [n], d: [n, 3]."""
    t = np.arange(step, t_max, step)
    points = d[:, None, :] * t[None, :, None]
    points[..., 2] += oz[:, None]
    hit = inside(points)
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), t[first], np.inf)


def _random_rays(
    rng: np.random.Generator, n: int, toward: float = 0.0, spread: float = math.pi
) -> tuple[np.ndarray, np.ndarray]:
    az = toward + rng.uniform(-spread, spread, n)
    el = rng.uniform(-0.4, 0.2, n)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return rng.uniform(-0.2, 0.3, n), d


def _check_against_march(rng, part, center, inside, intersect) -> None:
    oz, d = _random_rays(rng, 1500, math.atan2(center[1], center[0]), 0.5)
    t, cos = intersect(oz[:, None], d[:, :1], d[:, 1:2], d[:, 2:3], part)
    t, cos = t[:, 0], cos[:, 0]
    step = 0.01
    ref = _march(oz, d, inside, math.hypot(center[0], center[1]) + 4.0, step)
    assert np.isfinite(ref).sum() > 30, "the random primitive should be hit by some rays"
    both = np.isfinite(ref) & np.isfinite(t)
    # marching finds the first inside sample: at most one step beyond the surface
    assert np.all((ref[both] >= t[both] - 1e-4) & (ref[both] <= t[both] + step + 1e-4))
    # rays that only graze the surface may be missed by one method: allow a few
    assert np.count_nonzero(np.isfinite(ref) != np.isfinite(t)) <= 0.01 * ref.size + 2
    assert np.all((cos[np.isfinite(t)] >= 0) & (cos[np.isfinite(t)] <= 1.0 + 1e-6))


def test_box_matches_ray_marching(rng):
    for _ in range(3):
        center = (rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-1.5, 0.5))
        box = Box(center, tuple(rng.uniform(0.3, 2.5, 3)), float(rng.uniform(-math.pi, math.pi)), 0.5)
        if math.hypot(*center[:2]) < 3.5:
            continue
        _check_against_march(rng, box, center, lambda p, b=box: _inside_box(p, b), raycast.intersect_box)


def test_cylinder_matches_ray_marching(rng):
    for _ in range(3):
        cyl = Cylinder(
            float(rng.uniform(2, 8)), float(rng.uniform(-6, 6)), float(rng.uniform(0.2, 1.0)), -1.7, 0.8, 0.3
        )
        _check_against_march(
            rng, cyl, (cyl.x, cyl.y), lambda p, c=cyl: _inside_cylinder(p, c), raycast.intersect_cylinder
        )


def test_ellipsoid_matches_ray_marching(rng):
    for _ in range(3):
        ell = Ellipsoid(
            (float(rng.uniform(-8, 8)), float(rng.uniform(3, 8)), float(rng.uniform(-1.5, 0.5))),
            tuple(rng.uniform(0.3, 2.0, 3)),
            float(rng.uniform(-math.pi, math.pi)),
            0.4,
        )
        _check_against_march(
            rng, ell, ell.center, lambda p, e=ell: _inside_ellipsoid(p, e), raycast.intersect_ellipsoid
        )


def test_ground_matches_ray_marching(rng):
    ground = scene.make_ground(rng, 1.7, scene.Reflectivity())
    oz, d = _random_rays(rng, 800)
    d[:, 2] = -np.abs(d[:, 2]) - 0.06  # downward rays, so most hit within the marching range
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, _, refl = raycast.intersect_ground(oz[:, None], d[:, :1], d[:, 1:2], d[:, 2:3], ground)
    ref = _march(oz, d, lambda p: p[..., 2] <= ground.height(p[..., 0], p[..., 1]), 30.0, 0.01)
    both = np.isfinite(ref) & np.isfinite(t[:, 0])
    assert both.sum() > 400
    # the first inside sample is at most one step beyond the surface
    assert np.all((ref[both] >= t[both, 0] - 0.005) & (ref[both] <= t[both, 0] + 0.015))
    assert np.isin(
        refl[np.isfinite(t[:, 0]), 0],
        np.float32([ground.road_reflectivity, ground.marking_reflectivity, ground.curb_reflectivity,
                    ground.sidewalk_reflectivity, ground.verge_reflectivity]),
    ).all()  # fmt: skip


def test_ground_ray_parallel_to_the_curbs(rng):
    """A ray along the street never crosses a curb: it hits the road where marching finds it, quietly
    (it once overflowed the roughness's sines, a RuntimeWarning in every long training log)."""
    ground = scene.make_ground(rng, 1.7, scene.Reflectivity())
    # wavenumbers above 1 rad/m (the generator draws up to 2π / 4 m ≈ 1.57), where the overflow showed
    ground = dataclasses.replace(ground, rough_kx=(1.5, -2.0, 0.3, 1.2), rough_ky=(-1.4, 1.1, 2.2, -0.2))
    c, s = math.cos(ground.street_yaw), math.sin(ground.street_yaw)
    # not normalised, so that du = −s·dx + c·dy is exactly 0 (t is then in units of |d|, for the
    # marching as for the intersection)
    d = np.array([[c, s, -0.08], [-c, -s, -0.05]])
    oz = np.zeros(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t, _, refl = raycast.intersect_ground(oz[:, None], d[:, :1], d[:, 1:2], d[:, 2:3], ground)
    ref = _march(oz, d, lambda p: p[..., 2] <= ground.height(p[..., 0], p[..., 1]), 60.0, 0.01)
    assert np.all(np.isfinite(ref))
    assert np.all((ref >= t[:, 0] - 0.005) & (ref <= t[:, 0] + 0.015))
    assert np.all(refl[:, 0] != np.float32(ground.curb_reflectivity))


def test_primitives_accept_no_rays():
    empty = np.zeros((0, 0), dtype=np.float32)
    oz = np.zeros((0, 1), dtype=np.float32)
    for part in (
        Box((5, 0, 0), (1, 1, 1), 0.0, 0.5),
        Cylinder(5, 0, 0.5, -1, 1, 0.5),
        Ellipsoid((5, 0, 0), (1, 1, 1), 0.0, 0.5),
    ):
        t, cos = raycast.intersect_part(oz, empty, empty, empty, part)
        assert t.shape == (0, 0) and cos.shape == (0, 0)
    grid = raycast.make_ray_grid(np.zeros(0), np.zeros(0), 2048)
    hits = raycast.cast(grid, None, [])
    assert hits.t.shape == (0, 2048) and hits.unoccluded.shape == (0,)


def test_culling_gives_the_same_hits_as_testing_every_ray(rng):
    """cast() tests each solid only on its azimuth / laser block; brute force tests every ray."""
    sc = scene.generate_scene(rng, stats=STATS, mounting_height=SENSOR.mounting_height)
    for fov_range in (None, (-0.9, 0.9)):
        grid = raycast.make_ray_grid(
            SENSOR.elevation, SENSOR.vertical_offset, 1024, azimuth_range=fov_range, phase=rng.random(64)
        )
        solids = sc.solids()
        hits = raycast.cast(grid, sc.ground, solids)
        best, _, _ = raycast.intersect_ground(grid.origin_z[:, None], grid.dx, grid.dy, grid.dz, sc.ground)
        best = best.astype(np.float32)
        owner = np.where(np.isfinite(best), raycast.GROUND, raycast.NO_HIT)
        for solid in solids:
            for part in solid.parts:
                t, _ = raycast.intersect_part(grid.origin_z[:, None], grid.dx, grid.dy, grid.dz, part)
                nearer = t < best
                best = np.where(nearer, t, best).astype(np.float32)
                owner = np.where(nearer, solid.owner, owner)
        np.testing.assert_array_equal(hits.t, best)
        np.testing.assert_array_equal(hits.owner, owner)


# ---------------------------------------------------------------------------------------------------- scenes


def _footprints(sc: scene.Scene) -> np.ndarray:
    rows = [box_corners(o.box.center[:2], o.box.size[:2], o.box.heading) for o in sc.objects]
    rows += [box_corners(s.center, s.size, s.yaw) for s in sc.scenery]
    return np.array(rows)


def test_scene_footprints_do_not_overlap(rng):
    for _ in range(4):
        sc = scene.generate_scene(rng, stats=STATS, mounting_height=1.73)
        corners = _footprints(sc)
        iou = rotated_iou_bev(corners, corners)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0
        ego = box_corners(np.array([[-0.3, 0.0]]), np.array([[4.8, 1.8]]), np.array([0.0]))
        assert rotated_iou_bev(ego, corners[: len(sc.objects)]).max() == 0.0


def test_scene_has_objects_all_around_and_composite_shapes(rng):
    sc = scene.generate_scene(rng, stats=STATS, mounting_height=1.73)
    az = np.array([math.atan2(o.box.center[1], o.box.center[0]) for o in sc.objects])
    assert (np.abs(az) > math.radians(90)).any() and (np.abs(az) < math.radians(45)).any()
    for obj in sc.objects:
        if obj.kind in ("Car", "Van", "Truck", "Pedestrian", "Cyclist"):
            assert len(obj.solid.parts) >= 3
        # the box stands on the ground under its centre
        ground_z = float(sc.ground.height(np.float64(obj.box.center[0]), np.float64(obj.box.center[1])))
        assert abs(obj.box.bottom_z - ground_z) < 1e-6


def test_scenery_kinds_name_each_solid_by_its_shape(rng):
    """Each scenery solid's kind agrees with its parts: a pole is a cylinder (and maybe a sign plate), a
    tree a trunk and a crown, a bush one ellipsoid, a wall a 0.2 m thin box, a building a thicker box."""
    seen = set()
    for _ in range(3):
        sc = scene.generate_scene(rng, stats=STATS, mounting_height=1.73)
        assert len(sc.scenery_kinds) == len(sc.scenery)
        for kind, solid in zip(sc.scenery_kinds, sc.scenery, strict=True):
            shapes = [type(part) for part in solid.parts]
            expected = {
                "pole": shapes in ([Cylinder], [Cylinder, Box]),
                "tree": shapes == [Cylinder, Ellipsoid],
                "bush": shapes == [Ellipsoid],
                "wall": shapes == [Box] and min(solid.size) <= 0.2 + 1e-9,
                "building": shapes == [Box] and min(solid.size) >= 8.0,
            }[kind]
            assert expected, (kind, shapes, solid.size)
            seen.add(kind)
    assert seen == set(scene.SCENERY_KINDS)


def test_scene_rejects_kinds_that_do_not_fit_its_scenery(rng):
    sc = scene.generate_scene(rng, stats=STATS, mounting_height=1.73)
    with pytest.raises(ValueError, match="scenery solids but"):
        dataclasses.replace(sc, scenery_kinds=sc.scenery_kinds[:-1])
    with pytest.raises(ValueError, match="unknown scenery kinds"):
        dataclasses.replace(sc, scenery_kinds=("lamp", *sc.scenery_kinds[1:]))


def test_scene_is_deterministic_by_generator_state():
    a = scene.generate_scene(np.random.default_rng(5), stats=STATS, mounting_height=1.73)
    b = scene.generate_scene(np.random.default_rng(5), stats=STATS, mounting_height=1.73)
    assert a.ground == b.ground
    assert [s.parts for s in a.solids()] == [s.parts for s in b.solids()]


class _ScriptedStats:
    """Statistics whose every frame holds a car, a van, a pedestrian and a cyclist at random places
    far from each other (so each finds a free slot); counts its draws."""

    def __init__(self) -> None:
        self.draws = 0

    def sample_frame(self, rng: np.random.Generator) -> list[kitti_stats.SampledObject]:
        self.draws += 1
        out = []
        for kind, size in _SCRIPTED_KINDS:
            xy = (float(rng.uniform(5, 60)), float(rng.uniform(-25, 25)))
            out.append(kitti_stats.SampledObject(kind, size, xy, 0.0))
        return out


_SCRIPTED_KINDS = (
    ("Car", (4.2, 1.7, 1.5)),
    ("Van", (5.0, 2.0, 2.1)),
    ("Pedestrian", (0.8, 0.6, 1.7)),
    ("Cyclist", (1.8, 0.6, 1.7)),
)


def test_vulnerable_draws_add_pedestrians_and_cyclists_only(rng):
    config = scene.SceneConfig(surround=False, parked_rows=False, scenery=False)
    for k in (0, 1, 3):
        stats = _ScriptedStats()
        sc = scene.generate_scene(
            rng, stats=stats, mounting_height=1.73, config=dataclasses.replace(config, vulnerable_draws=k)
        )
        assert stats.draws == 1 + k
        kinds = [o.kind for o in sc.objects]
        # the base draw's four objects, then k draws' pedestrian and cyclist
        assert kinds.count("Car") == 1 and kinds.count("Van") == 1
        assert kinds.count("Pedestrian") == 1 + k and kinds.count("Cyclist") == 1 + k
        iou = rotated_iou_bev(_footprints(sc), _footprints(sc))
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0
    # every direction draws its own extra frames
    stats = _ScriptedStats()
    scene.generate_scene(rng, stats=stats, mounting_height=1.73, config=scene.SceneConfig(vulnerable_draws=2))
    assert stats.draws == 4 * (1 + 2)


def test_vulnerable_draws_multiply_the_labelled_rare_classes_of_simulated_frames():
    def labelled(k: int) -> list[str]:
        config = simulator.SimConfig(scene=scene.SceneConfig(vulnerable_draws=k))
        return [t for i in range(6) for t in _frame(i, fov="front", config=config).types]

    plain, more = labelled(0), labelled(3)
    assert plain == [t for i in range(6) for t in _frame(i, fov="front").types]  # 0 is the default
    rare = ("Pedestrian", "Cyclist")
    assert sum(t in rare for t in more) >= 2 * max(1, sum(t in rare for t in plain))


def test_scene_config_rejects_negative_counts():
    with pytest.raises(ValueError, match="vulnerable_draws must be ≥ 0"):
        scene.SceneConfig(vulnerable_draws=-1)
    with pytest.raises(ValueError, match="object_scale must be ≥ 0"):
        scene.SceneConfig(object_scale=-0.5)


# ---------------------------------------------------------------------------------------------------- sensor


def test_order_method_recovers_the_exact_laser_ids():
    for fov in ("full", "front"):
        for index in range(3):
            frame = _frame(index, fov)
            assert frame.laser.dtype == np.int16 and frame.points.dtype == np.float32
            recovered, method = recover_rings(frame.points[:, :3], method="order", sensor=SENSOR)
            assert method == "order"
            np.testing.assert_array_equal(recovered, frame.laser)


def test_points_lie_on_their_lasers_lines():
    frame = _frame(0)
    rho = np.hypot(frame.points[:, 0], frame.points[:, 1])
    k = frame.laser
    predicted = SENSOR.vertical_offset[k] + np.tan(SENSOR.elevation[k]) * rho
    assert np.abs(frame.points[:, 2] - predicted).max() < 1e-3


def test_front_fov_gives_only_front_points():
    frame = _frame(1, "front")
    az = np.degrees(np.arctan2(frame.points[:, 1], frame.points[:, 0]))
    margin = simulator.SimConfig().front_margin_deg
    assert frame.points.shape[0] > 10_000
    assert np.abs(az).max() <= 45.0 + margin + 0.2
    full = _frame(1, "full")
    assert (np.abs(np.degrees(np.arctan2(full.points[:, 1], full.points[:, 0]))) > 90).mean() > 0.2


def _points_in_box(points: np.ndarray, box) -> int:
    """Slow reference: points inside an upright box, one box at a time in its own frame."""
    offset = points[:, :3].astype(np.float64) - box.center
    cos, sin = math.cos(box.heading), math.sin(box.heading)
    along = cos * offset[:, 0] + sin * offset[:, 1]
    across = -sin * offset[:, 0] + cos * offset[:, 1]
    half = 0.5 * box.size
    return int(
        np.count_nonzero(
            (np.abs(along) <= half[0]) & (np.abs(across) <= half[1]) & (np.abs(offset[:, 2]) <= half[2])
        )
    )


def test_front_frames_label_every_object_the_front_image_shows_whatever_its_centre():
    # An object whose centre lies beyond ±45° but whose points fill the image's edge columns must be
    # labelled, or training would call its pixels background; one the image does not show must not be.
    beyond = 0
    for index in range(8):
        frame = _frame(index, "front")
        az = np.arctan2(frame.points[:, 1], frame.points[:, 0]).astype(np.float32)
        in_view = frame.points[(az >= np.float32(-math.pi / 4)) & (az < np.float32(math.pi / 4))]
        expected = [
            obj.box for obj in frame.scene.objects
            if _points_in_box(in_view, obj.box) >= simulator.SimConfig().labelled_min_points
        ]  # fmt: skip
        assert [(tuple(b.center), b.heading) for b in frame.boxes] == [
            (tuple(b.center), b.heading) for b in expected
        ]
        beyond += sum(abs(math.atan2(b.center[1], b.center[0])) > math.pi / 4 for b in frame.boxes)
    assert beyond > 0, "no labelled object with its centre beyond ±45° in 8 frames: the test proves nothing"


#: every ray that hits returns, exactly: a frame's points depend on its rays alone, not on the order
#: of the sensor's random draws (which a 360° and a quarter's grid make differently)
_NOISELESS = simulator.SimConfig(
    range_noise=0.0, dropout=0.0, power_threshold=1e-30, intensity_noise=0.0, intensity_floor_noise=0.0
)


def _facing(points: np.ndarray, quarter: int, half_deg: float) -> np.ndarray:
    """bool[N]: the points within ``half_deg`` of quarter ``quarter``'s middle azimuth."""
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return np.abs((azimuth - 90.0 * quarter + 180.0) % 360.0 - 180.0) <= half_deg


def _by_laser_and_azimuth(laser: np.ndarray, points: np.ndarray) -> np.ndarray:
    azimuth = np.round(np.degrees(np.arctan2(points[:, 1], points[:, 0])), 3)
    order = np.lexsort((azimuth, laser))
    return np.column_stack([laser, points])[order]


@pytest.mark.parametrize("quarter", [0, 1, 2, 3])
def test_a_quarter_frame_is_the_360_sweep_of_that_quarter_turned_to_face_forward(quarter):
    """``quarter`` casts the rays a 360° sweep fires into that quarter, and turns their points so the
    quarter lies in front: what surround detection makes of a real sweep."""
    from service.surround import turn_points

    seed = simulator.frame_seed(11, 4)
    full = simulator.simulate_frame(seed, fov="full", stats=STATS, config=_NOISELESS)
    frame = simulator.simulate_frame(seed, quarter=quarter, stats=STATS, config=_NOISELESS)
    margin = simulator.SimConfig().front_margin_deg
    assert _facing(frame.points, 0, 45.0 + margin + 0.2).all()
    back = turn_points(frame.points, quarter)
    # 1° inside the wedge's edge: which of the rays at the very edge a grid fires depends on its rounding
    inner = 44.0 + margin
    expected = _by_laser_and_azimuth(full.laser[_facing(full.points, quarter, inner)],
                                     full.points[_facing(full.points, quarter, inner)])  # fmt: skip
    found = _by_laser_and_azimuth(
        frame.laser[_facing(back, quarter, inner)], back[_facing(back, quarter, inner)]
    )
    assert expected.shape[0] > 10_000
    if quarter == 2:  # the back's wedge spans ±180°: rays on both sides of the seam must be cast
        azimuth = np.degrees(np.arctan2(expected[:, 2], expected[:, 1]))
        assert (azimuth > 175).sum() > 100 and (azimuth < -175).sum() > 100
    np.testing.assert_array_equal(found, expected)
    recovered, _ = recover_rings(frame.points[:, :3], method="order", sensor=SENSOR)
    np.testing.assert_array_equal(recovered, frame.laser)


def test_a_quarter_frame_labels_the_objects_its_front_image_shows_turned_with_it():
    from service.surround import turn_points, turn_xy

    seen = 0
    for index, quarter in ((0, 1), (1, 2), (2, 3), (3, 1)):
        frame = simulator.simulate_frame(simulator.frame_seed(11, index), quarter=quarter, stats=STATS)
        az = np.arctan2(frame.points[:, 1], frame.points[:, 0]).astype(np.float32)
        in_view = turn_points(
            frame.points[(az >= np.float32(-math.pi / 4)) & (az < np.float32(math.pi / 4))], quarter
        )
        expected = [
            obj.box for obj in frame.scene.objects
            if _points_in_box(in_view, obj.box) >= simulator.SimConfig().labelled_min_points
        ]  # fmt: skip
        assert len(frame.boxes) == len(expected)
        every = turn_points(frame.points, quarter)
        assert frame.num_points.tolist() == [_points_in_box(every, box) for box in expected]
        for box, world in zip(frame.boxes, expected, strict=True):
            # turned back, each label is its scene object's box
            x, y = turn_xy(box.center[0], box.center[1], quarter)
            np.testing.assert_allclose([x, y, box.center[2]], world.center, atol=1e-9)
            np.testing.assert_array_equal(box.size, world.size)
            turned = math.remainder(box.heading + quarter * math.pi / 2 - world.heading, 2 * math.pi)
            assert abs(turned) < 1e-9
        seen += len(frame.boxes)
    assert seen > 0, "no labelled object in 4 turned frames: the test proves nothing"


def test_quarter_is_one_of_four_and_front_view_only():
    for quarter in (-1, 4, True):
        with pytest.raises(ValueError, match="quarter must be one of 0, 1, 2, 3"):
            simulator.simulate_frame(0, quarter=quarter, stats=STATS)
    with pytest.raises(ValueError, match="0 for fov 'full'"):
        simulator.simulate_frame(0, fov="full", quarter=2, stats=STATS)


def test_returns_beyond_max_range_and_ego_vehicle_are_absent():
    frame = _frame(2)
    distance = np.linalg.norm(
        frame.points[:, :3]
        - np.column_stack(
            [0 * frame.points[:, 0], 0 * frame.points[:, 0], SENSOR.vertical_offset[frame.laser]]
        ),
        axis=1,
    )
    assert distance.max() <= simulator.SimConfig().max_range
    on_ego = (
        (np.abs(frame.points[:, 0] + 0.3) < 2.3)
        & (np.abs(frame.points[:, 1]) < 0.85)
        & (frame.points[:, 2] > -1.4)
    )
    assert not on_ego.any()
    assert ((frame.points[:, 3] >= 0) & (frame.points[:, 3] <= 1)).all()


def test_empty_scene_gives_ground_only():
    config = simulator.SimConfig(scene=scene.SceneConfig(object_scale=0.0, scenery=False))
    frame = _frame(3, "full", config)
    assert frame.boxes == () and frame.points.shape[0] > 20_000
    ground = frame.scene.ground
    z = ground.height(frame.points[:, 0].astype(np.float64), frame.points[:, 1].astype(np.float64))
    # only ground and curb faces: every point within a curb height (plus noise) of the ground
    assert np.abs(frame.points[:, 2] - z).max() < ground.curb_height + 0.1


def test_labelled_objects_have_points_and_visibility():
    frame = _frame(4)
    assert len(frame.boxes) > 3
    assert (count_points_in_boxes(frame.points[:, :3], list(frame.boxes)) >= 1).all()
    assert set(frame.occluded.tolist()) <= {0, 1, 2}
    assert ((frame.truncated >= 0) & (frame.truncated <= 1)).all()
    assert ((frame.visibility >= 0) & (frame.visibility <= 1)).all()


# ------------------------------------------------------------------------------------------ the KITTI layout


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(tmp_path):
    a = simulator.write_frames(tmp_path / "a", 2, seed=3, fov="front", progress=False)
    b = simulator.write_frames(tmp_path / "b", 2, seed=3, fov="front", progress=False)
    c = simulator.write_frames(tmp_path / "c", 2, seed=4, fov="front", progress=False)
    assert _tree_bytes(a) == _tree_bytes(b)
    assert _tree_bytes(a)["velodyne/000000.bin"] != _tree_bytes(c)["velodyne/000000.bin"]


def test_a_seed_sequence_passed_twice_gives_the_same_frame():
    """spawn() advances a SeedSequence: simulating from the same object twice must not give a second
    scene, and it is the frame a fresh sequence of the same key gives (so written data sets stay)."""
    seed = simulator.frame_seed(5, 3, simulator.SIM_VAL_SPLIT)
    first = simulator.simulate_frame(seed)
    again = simulator.simulate_frame(seed)
    fresh = simulator.simulate_frame(simulator.frame_seed(5, 3, simulator.SIM_VAL_SPLIT))
    for other in (again, fresh):
        np.testing.assert_array_equal(other.sweep.points, first.sweep.points)
    assert seed.n_children_spawned == 0  # the caller's sequence is left as it was


def test_worker_count_does_not_change_output(tmp_path):
    one = simulator.write_frames(tmp_path / "one", 3, seed=8, fov="front", workers=1, progress=False)
    two = simulator.write_frames(tmp_path / "two", 3, seed=8, fov="front", workers=2, progress=False)
    assert _tree_bytes(one) == _tree_bytes(two)


def test_progress_goes_to_stderr_as_log_lines_ending_at_the_total(tmp_path, capsys):
    simulator.write_frames(tmp_path / "sim", 2, seed=3, fov="front", progress=True)
    lines = capsys.readouterr().err.splitlines()
    # stderr is not a terminal under pytest: plain lines, one per frame for so few
    assert [line.split(",")[0] for line in lines] == ["simulate: 1/2 frames", "simulate: 2/2 frames"]
    simulator.write_frames(tmp_path / "quiet", 1, seed=3, fov="front", progress=False)
    assert capsys.readouterr().err == ""


def test_labels_round_trip_through_the_dataset_reader(tmp_path):
    out = simulator.write_frames(tmp_path / "sim", 2, seed=21, fov="full", progress=False)
    dataset = KittiDataset(out)
    assert len(dataset) == 2
    for index, frame in enumerate(dataset):
        sim = simulator.simulate_frame(simulator.frame_seed(21, index), fov="full")
        np.testing.assert_array_equal(frame.sweep.points, sim.points)
        np.testing.assert_array_equal(frame.rings, sim.laser)
        assert [o.label.type for o in frame.objects] == list(sim.types)
        boxes = [o.box for o in frame.objects]
        assert len(boxes) > 0
        assert (count_points_in_boxes(frame.sweep.points[:, :3], boxes) >= 1).all()
        for read, truth in zip(boxes, sim.boxes, strict=True):
            np.testing.assert_allclose(read.center, truth.center, atol=0.02)
            np.testing.assert_allclose(read.size, truth.size, atol=0.01)
            ground_z = sim.scene.ground.height(np.float64(truth.center[0]), np.float64(truth.center[1]))
            assert abs(read.bottom_z - ground_z) < 0.03
    meta = (out / "meta.json").read_text()
    assert '"seed": 21' in meta and '"fov": "full"' in meta


def test_resimulate_gives_back_each_frame_and_its_scene(tmp_path):
    out = simulator.write_frames(tmp_path / "sim", 2, seed=13, fov="front", progress=False)
    for index, frame in enumerate(KittiDataset(out)):
        again = simulator.resimulate(out, frame.frame_id)
        np.testing.assert_array_equal(again.points, frame.sweep.points)
        assert list(again.types) == [o.label.type for o in frame.objects]
        direct = simulator.simulate_frame(simulator.frame_seed(13, index), fov="front")
        assert [s.parts for s in again.scene.solids()] == [s.parts for s in direct.scene.solids()]
        assert again.scene.scenery_kinds == direct.scene.scenery_kinds


def test_an_interrupted_simulation_is_refused_not_read_as_real_kitti(tmp_path, monkeypatch):
    from model_export.data.kitti import DatasetError

    out = simulator.write_frames(tmp_path / "sim", 3, seed=13, fov="front", progress=False)
    assert KittiDataset(out).camera_labels is False  # the simulator's: labelled in the whole image
    real = simulator._run_one

    def interrupted(job, index):
        if index == 1:
            raise KeyboardInterrupt  # Ctrl-C while frame 1 is written
        real(job, index)

    monkeypatch.setattr(simulator, "_run_one", interrupted)
    with pytest.raises(KeyboardInterrupt):
        simulator.write_frames(out, 3, seed=14, fov="front", progress=False)
    # frame 0 is seed 14's, frames 1 and 2 seed 13's: a set of two runs, once taken for a real KITTI one
    with pytest.raises(DatasetError, match=r"did not finish .*simulate it again"):
        KittiDataset(out)
    monkeypatch.setattr(simulator, "_run_one", real)
    simulator.write_frames(out, 3, seed=14, fov="front", progress=False)
    assert len(KittiDataset(out)) == 3
    # a meta.json of something else (a real KITTI copy's notes) is not the simulator's: the folder stays
    # real KITTI, labelled in camera 2's view (it lost its ignore region, or was refused as unfinished)
    for other in ('{"dataset": "KITTI object training"}', '{"complete": false}', '["000000"]', "not json"):
        (out / "meta.json").write_text(other)
        assert KittiDataset(out).camera_labels is True, other


def test_the_statistics_file_is_recorded_so_resimulate_finds_it_from_anywhere(tmp_path, monkeypatch):
    import csv as csv_module
    import json

    stats = tmp_path / "stats.csv"
    with stats.open("w", newline="") as fp:
        writer = csv_module.writer(fp)
        writer.writerow(["frame", "cls", "h", "w", "l", "x", "y", "yaw"])
        writer.writerow(["000000", "Car", 1.5, 1.6, 3.9, 20.0, 3.0, 0.1])
    monkeypatch.chdir(tmp_path)
    out = simulator.write_frames("sim", 1, seed=5, stats_path="stats.csv", progress=False)
    recorded = json.loads((out / "meta.json").read_text())["stats"]
    assert recorded == str(stats.resolve())
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    simulator.resimulate(tmp_path / "sim", "000000")  # relative, it was "not at hand" from here


def test_ctrl_c_to_a_pool_of_workers_is_one_line(tmp_path):
    # A terminal's Ctrl-C reaches the whole process group: each spawn worker printed a KeyboardInterrupt
    # traceback before the command's own line.
    import os
    import signal
    import subprocess
    import sys
    import time

    process = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "simulate", "--out", str(tmp_path / "sim"), "--frames", "400",
         "--seed", "3", "--workers", "2"],
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list((tmp_path / "sim" / "velodyne").glob("*.bin")):
        assert process.poll() is None and time.monotonic() < deadline, "no frame written"
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err, err

    from model_export.data.kitti import DatasetError

    out = simulator.write_frames(tmp_path / "sim", 1, seed=13, fov="front", progress=False)
    with pytest.raises(DatasetError, match=r"no readable meta\.json"):
        simulator.resimulate(tmp_path, "000000")
    meta_path = out / "meta.json"
    meta = meta_path.read_text()
    meta_path.write_text(meta.replace('"range_noise": 0.015', '"range_noise": 0.03'))
    with pytest.raises(DatasetError, match="non-default SimConfig"):
        simulator.resimulate(out, "000000")
    meta_path.write_text(meta.replace(f'"version": {simulator.SIMULATOR_VERSION}', '"version": 99'))
    with pytest.raises(DatasetError, match="version 99"):
        simulator.resimulate(out, "000000")
    meta_path.write_text(meta)
    # a sweep file that is not the frame's: an error, never another frame's scene
    bin_path = out / "velodyne" / "000000.bin"
    points = np.fromfile(bin_path, dtype=np.float32)
    points[:3] += 1.0  # the first point moved 1 m: still a valid sweep, but not this frame's
    points.tofile(bin_path)
    with pytest.raises(DatasetError, match="differs from its regeneration"):
        simulator.resimulate(out, "000000")
    bin_path.write_bytes(bin_path.read_bytes()[:-3])  # cut mid-row: no sweep at all
    with pytest.raises(DatasetError, match="not the frame's sweep"):
        simulator.resimulate(out, "000000")


def test_resimulate_reads_folders_written_before_a_setting_was_added(tmp_path):
    """A meta.json that lacks a setting added since (at a default that moves no random draw) is the
    default config; a setting the simulator does not know, or one away from its default, is not."""
    import json

    from model_export.data.kitti import DatasetError

    out = simulator.write_frames(tmp_path / "sim", 1, seed=13, fov="front", progress=False)
    meta_path = out / "meta.json"
    meta = json.loads(meta_path.read_text())
    expected = simulator.resimulate(out, "000000")
    older = json.loads(json.dumps(meta))
    del older["config"]["scene"]["vulnerable_draws"]
    meta_path.write_text(json.dumps(older))
    again = simulator.resimulate(out, "000000")
    np.testing.assert_array_equal(again.sweep.points, expected.sweep.points)
    for change in ({"vulnerable_draws": 2}, {"lamp_posts": 3}):
        changed = json.loads(json.dumps(meta))
        changed["config"]["scene"].update(change)
        meta_path.write_text(json.dumps(changed))
        with pytest.raises(DatasetError, match="non-default SimConfig"):
            simulator.resimulate(out, "000000")


def test_frame_seeds_of_training_and_sim_val_are_disjoint():
    train = simulator.frame_seed(simulator.SIM_VAL_SEED, 0, simulator.TRAIN_SPLIT)
    val = simulator.frame_seed(simulator.SIM_VAL_SEED, 0, simulator.SIM_VAL_SPLIT)
    assert not np.array_equal(train.generate_state(4), val.generate_state(4))
    with pytest.raises(ValueError):
        simulator.frame_seed(-1, 0)


def test_ensure_sim_val_generates_once_and_repairs(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path))
    path = simulator.ensure_sim_val(frames=2, progress=False)
    assert path == tmp_path / f"{simulator.SIM_VAL_NAME}-n2"
    meta = (path / "meta.json").read_text()
    assert '"split": 1' in meta and '"stats": "builtin"' in meta
    bin_path = path / "velodyne" / "000001.bin"
    stamp = bin_path.stat().st_mtime_ns
    assert simulator.ensure_sim_val(frames=2, progress=False) == path
    assert bin_path.stat().st_mtime_ns == stamp
    expected = bin_path.read_bytes()
    bin_path.unlink()
    simulator.ensure_sim_val(frames=2, progress=False)
    assert bin_path.read_bytes() == expected


def test_every_seed_key_is_its_own():
    from model_export.dataset import AUGMENT_KEY, EPOCH_KEY, TURN_KEY

    keys = [
        simulator.TRAIN_SPLIT, simulator.SIM_VAL_SPLIT, simulator.SIM_DEV_SPLIT, simulator.SIM_CALIB_SPLIT,
        AUGMENT_KEY, EPOCH_KEY, TURN_KEY,
    ]  # fmt: skip
    assert len(set(keys)) == len(keys)
    assert [s.split for s in simulator.EVAL_SPLITS] == [simulator.SIM_VAL_SPLIT, simulator.SIM_DEV_SPLIT]


def test_sim_dev_is_made_as_sim_val_and_shares_no_frame_with_it(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path))
    assert simulator.eval_split("sim-dev") is simulator.SIM_DEV and simulator.eval_split("nope") is None
    dev = simulator.ensure_sim_val(frames=2, progress=False, split=simulator.SIM_DEV)
    val = simulator.ensure_sim_val(frames=2, progress=False)
    assert dev == tmp_path / f"sim-dev-v{simulator.SIMULATOR_VERSION}-n2" and val != dev
    assert '"split": 4' in (dev / "meta.json").read_text()
    for i in range(2):
        seed = simulator.frame_seed(simulator.SIM_VAL_SEED, i, simulator.SIM_DEV_SPLIT)
        expected = simulator.simulate_frame(seed, stats=simulator.builtin_stats())
        written = np.fromfile(dev / "velodyne" / f"{i:06d}.bin", dtype="<f4").reshape(-1, 4)
        np.testing.assert_array_equal(written, expected.points[:, :4])
        for j in range(2):
            other = (val / "velodyne" / f"{j:06d}.bin").read_bytes()
            assert (dev / "velodyne" / f"{i:06d}.bin").read_bytes() != other
    # a sim-val folder is not taken for sim-dev: the split in meta.json is checked
    assert not simulator._sim_val_complete(val, 2, "front", simulator.SIM_DEV)
    # `lasernet evaluate --data sim-dev` and the benchmarks' --data find it by name
    from model_export.kitti_results import evaluation_data

    assert evaluation_data("sim-dev", 2) == dev and evaluation_data("sim-val", 2) == val
    assert evaluation_data(str(tmp_path), 2) == tmp_path


def test_data_package_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; import model_export.data.simulator, model_export.data.scene"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


def test_simulate_command(tmp_path, capsys):
    from service.cli import main

    assert main(["simulate", "--out", str(tmp_path / "o"), "--frames", "1", "--seed", "2", "--quiet"]) == 0
    assert (tmp_path / "o" / "velodyne" / "000000.bin").is_file()
    assert "wrote 1 frame" in capsys.readouterr().out
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("frame,cls\n")
    for bad, fact in (
        (["--frames", "-1"], "frames"),
        (["--frames", "1", "--workers", "0"], "workers"),
        (["--frames", "1", "--sensor", str(tmp_path / "nope.json")], "nope.json"),
        (["--frames", "1", "--stats", str(bad_csv)], "bad.csv"),
    ):
        assert main(["simulate", "--out", str(tmp_path / "x"), "--seed", "1", *bad]) == 2
        err = capsys.readouterr().err
        assert fact in err and "error" in err and len(err.strip().splitlines()) == 1, err


def test_simulating_a_set_again_replaces_it_and_never_writes_over_other_sweeps(tmp_path, capsys):
    """Fewer frames the second time: the first run's later frames go (a reader would take them for part of
    the set); a folder of sweeps the simulator did not write (a KITTI copy) is refused, untouched."""
    from service.cli import main

    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--frames", "3", "--seed", "5", "--quiet"]) == 0
    assert main(["simulate", "--out", str(out), "--frames", "1", "--seed", "5", "--quiet"]) == 0
    for name in ("velodyne", "label_2", "calib", "rings"):
        assert [p.stem for p in sorted((out / name).iterdir())] == ["000000"], name
    assert list(KittiDataset(out).frame_ids) == ["000000"]
    kitti = tmp_path / "kitti"
    (kitti / "velodyne").mkdir(parents=True)
    (kitti / "velodyne" / "000007.bin").write_bytes(b"\0" * 16)
    capsys.readouterr()
    assert main(["simulate", "--out", str(kitti), "--frames", "1", "--seed", "5", "--quiet"]) == 2
    assert "the simulator did not write" in capsys.readouterr().err
    assert [p.name for p in kitti.rglob("*") if p.is_file()] == ["000007.bin"]
    # nor one with rings/ and a meta.json of its own (a copy replay reads with its laser ids): it was
    # replaced, the copy's sweeps gone
    (kitti / "rings").mkdir()
    (kitti / "meta.json").write_text('{"note": "my copy"}')
    assert main(["simulate", "--out", str(kitti), "--frames", "1", "--seed", "5", "--quiet"]) == 2
    assert "the simulator did not write" in capsys.readouterr().err
    assert sorted(p.name for p in kitti.rglob("*") if p.is_file()) == ["000007.bin", "meta.json"]
    a_file = tmp_path / "notes.txt"
    a_file.write_text("kept")
    assert main(["simulate", "--out", str(a_file), "--frames", "1", "--seed", "5", "--quiet"]) == 2
    assert f"{a_file} is a file: the simulated frames go into a folder" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ statistics


def test_builtin_stats_are_used_without_a_csv(monkeypatch, rng):
    monkeypatch.delenv(kitti_stats.STATS_ENV, raising=False)
    stats = kitti_stats.load_object_stats()
    assert stats.is_builtin
    kinds = [o.kind for _ in range(200) for o in stats.sample_frame(rng)]
    assert kinds.count("Car") > kinds.count("Pedestrian") > kinds.count("Tram")


def test_a_stats_variable_naming_no_file_falls_back_with_a_warning(monkeypatch, tmp_path, caplog):
    """A typo or a relative path read from another folder: the built-in statistics, said so (a training run
    was silently fed other scenes than asked for)."""
    missing = tmp_path / "typo.csv"
    monkeypatch.setenv(kitti_stats.STATS_ENV, str(missing))
    with caplog.at_level("WARNING", logger="lasernet.data"):
        stats = kitti_stats.load_object_stats()
    assert stats.is_builtin
    (record,) = caplog.records
    assert kitti_stats.STATS_ENV in record.getMessage() and str(missing) in record.getMessage()
    with pytest.raises(FileNotFoundError):  # an explicit path is an error, as before
        kitti_stats.load_object_stats(missing)


def test_stats_csv_is_replayed_with_jitter(tmp_path, rng):
    path = tmp_path / "stats.csv"
    with path.open("w", newline="") as fp:
        writer = csv.writer(fp)
        writer.writerow(
            ["frame", "cls", "truncated", "occluded", "alpha", "h", "w", "l", "x", "y", "z", "yaw"]
        )
        writer.writerow(["000000", "Car", 0, 0, 0, 1.5, 1.6, 3.9, 20.0, 3.0, -0.9, 0.1])
        writer.writerow(["000000", "DontCare", 0, 0, 0, 1, 1, 1, 1, 1, 1, 0])
        writer.writerow(["000001", "Pedestrian", 0, 0, 0, 1.8, 0.6, 0.8, 10.0, -2.0, -0.8, 1.0])
    stats = kitti_stats.load_object_stats(path)
    seen = {o.kind: o for _ in range(20) for o in stats.sample_frame(rng)}
    assert set(seen) == {"Car", "Pedestrian"}
    assert abs(seen["Car"].xy[0] - 20.0) < 5 and abs(seen["Car"].size[0] - 3.9) < 0.8
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,cls\n000000,Car\n")
    with pytest.raises(ValueError, match="lacks column"):
        kitti_stats.load_object_stats(bad)
    # float() reads "nan": refused with the file and line, not a Box3D error when the frame is drawn
    header = "frame,cls,h,w,l,x,y,yaw\n"
    bad.write_text(header + "000000,Car,1.5,1.6,3.9,12.0,-1.0,0.1\n000001,Car,1.5,1.6,3.9,12.0,-1.0,nan\n")
    with pytest.raises(ValueError, match=r"bad\.csv: line 3: .*must be finite"):
        kitti_stats.load_object_stats(bad)
    # a row cut off (a TypeError traceback from simulate) and a size that is none (a 0.30 m car, unsaid)
    good = "000000,Car,1.5,1.6,3.9,12.0,-1.0,0.1\n"
    for row, message in (("000001,Car,0.00,0,1.5\n", r"the row has no x, y, yaw"), (
        "000001,Car,1.5,1.6,-3.9,10,0,0\n", r"l, w and h must be > 0 metres, got \[-3.9, 1.6, 1.5\]"
    )):  # fmt: skip
        bad.write_text(header + good + row)
        with pytest.raises(ValueError, match=rf"bad\.csv: line 3: {message}"):
            kitti_stats.load_object_stats(bad)
    # a byte-order mark is not part of the first column's name
    bad.write_bytes(b"\xef\xbb\xbf" + (header + "000000,Car,1.5,1.6,3.9,12.0,-1.0,0.1\n").encode())
    kitti_stats.load_object_stats(bad)  # it lacked column "frame"


# ------------------------------------------------------------------------------------- realism vs real KITTI


@pytest.mark.kitti
def test_simulated_sweeps_match_real_kitti_statistics(kitti_dir):
    real = KittiDataset(kitti_dir)
    real_stats = [simulator.sweep_stats(f.sweep, SENSOR, ring_method="order") for f in real]
    real_objects = []
    for f in real:
        distance, count = simulator.points_per_object(f.sweep.points, [o.box for o in f.objects])
        real_objects += list(zip([o.label.type for o in f.objects], distance, count, strict=True))
    frames = [simulator.simulate_frame(simulator.frame_seed(99, i), fov="full") for i in range(3)]
    sim_stats = [simulator.sweep_stats(f.sweep, SENSOR, ring_method="field") for f in frames]

    low = min(s.num_points for s in real_stats)
    high = max(s.num_points for s in real_stats)
    assert all(0.9 * low <= s.num_points <= 1.1 * high for s in sim_stats)
    for name in ("fill_full", "fill_front"):
        real_mean = np.mean([getattr(s, name) for s in real_stats])
        sim_mean = np.mean([getattr(s, name) for s in sim_stats])
        assert abs(sim_mean - real_mean) <= 0.1 * real_mean, name
    real_ground = [s.ground_fraction for s in real_stats]
    assert all(min(real_ground) - 0.1 <= s.ground_fraction <= max(real_ground) + 0.1 for s in sim_stats)
    real_hist = np.mean([s.intensity_hist for s in real_stats], axis=0)
    sim_hist = np.mean([s.intensity_hist for s in sim_stats], axis=0)
    assert np.abs(real_hist - sim_hist).sum() < 0.3
    sim_objects = []
    for f in frames:
        distance, count = simulator.points_per_object(f.points, f.boxes)
        sim_objects += list(zip(f.types, distance, count, strict=True))
    compared = 0
    for kind, distance, count in real_objects:
        near = [c for k, d, c in sim_objects if k == kind and abs(d - distance) < 0.3 * distance]
        if near and count > 0:
            ratio = np.median(near) / count
            assert 0.1 <= ratio <= 10.0, (kind, distance, count, near)
            compared += 1
    assert compared >= 2
