"""Surround detection (service/surround.py, ``DetectorSettings.surround``): the turns and the quarter split
against slow rotation-matrix and atan2 references on random inputs (and empty ones), and the detector's
surround answer against the plain detector run on the sweep turned by hand."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from service.boxes import corners_to_boxes
from service.detection import Detection
from service.detector import Detector, DetectorSettings, ModelError
from service.rings import recover_rings
from service.surround import (
    QUARTERS,
    in_front_quarter,
    merge_quarters,
    turn_corners,
    turn_detection,
    turn_points,
)
from service.sweep import Sweep


def rotation(quarter_turns: int) -> np.ndarray:
    """The 2×2 counter-clockwise rotation by quarter_turns × 90°, from cos and sin (rounded: the exact
    entries are 0 and ±1)."""
    a = quarter_turns * math.pi / 2
    return np.round(np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]))


def azimuth_quarter(x: float, y: float) -> int:
    """The quarter of a BEV point by its azimuth: [−45°, 45°) front 0, then counter-clockwise."""
    degrees = math.degrees(math.atan2(y, x))
    return int(((degrees + 45.0) % 360.0) // 90.0)


def random_detection(rng: np.random.Generator, label: str = "vehicle") -> Detection:
    centre = rng.uniform(-60, 60, 2)
    length, width = rng.uniform(0.5, 6.0), rng.uniform(0.4, 2.5)
    heading = rng.uniform(-math.pi, math.pi)
    c, s = math.cos(heading), math.sin(heading)
    local = [
        (length / 2, width / 2),
        (length / 2, -width / 2),
        (-length / 2, -width / 2),
        (-length / 2, width / 2),
    ]
    corners = tuple((centre[0] + c * u - s * v, centre[1] + s * u + c * v) for u, v in local)
    sigma = rng.uniform(0.05, 1.0)
    return Detection(
        label=label,
        score=float(rng.uniform(0, 5)),
        probability=float(rng.uniform(0, 1)),
        center=(float(centre[0]), float(centre[1])),
        z=float(rng.uniform(-2, 1)),
        size=(float(length), float(width), float(rng.uniform(0.5, 3))),
        heading=float(heading),
        corners=corners,
        sigma=float(sigma),
        variance=float(sigma**2),
        component=int(rng.integers(0, 3)),
        num_points=int(rng.integers(1, 500)),
    )


# ------------------------------------------------------------------------------------------- the ops
@pytest.mark.parametrize("quarter_turns", [-5, -1, 0, 1, 2, 3, 4, 7])
def test_turned_points_are_the_rotation_matrix_times_the_points_exactly(rng, quarter_turns: int) -> None:
    points = rng.normal(0, 30, (500, 5)).astype(np.float32)
    turned = turn_points(points, quarter_turns)
    expected = points[:, :2].astype(np.float64) @ rotation(quarter_turns).T
    assert turned.dtype == np.float32 and turned.shape == points.shape
    np.testing.assert_array_equal(turned[:, :2], expected.astype(np.float32))  # swaps and signs: exact
    np.testing.assert_array_equal(turned[:, 2:], points[:, 2:])
    assert turned is not points and not np.shares_memory(turned, points)


def test_turned_corners_are_the_rotation_matrix_times_the_corners_exactly(rng) -> None:
    xy = rng.normal(0, 20, (7, 4, 2))
    for k in range(-2, 6):
        turned = turn_corners(xy, k)
        assert turned.dtype == np.float64
        np.testing.assert_array_equal(turned, xy @ rotation(k).T)
    assert turn_corners(np.zeros((0, 4, 2)), 1).shape == (0, 4, 2)


def test_turning_no_points_gives_no_points_and_a_bad_shape_is_refused() -> None:
    assert turn_points(np.zeros((0, 4), np.float32), 1).shape == (0, 4)
    for bad in (np.zeros(4, np.float32), np.zeros((3, 1), np.float32)):
        with pytest.raises(ValueError, match="points must be"):
            turn_points(bad, 1)


@pytest.mark.parametrize("quarter_turns", [-1, 0, 1, 2, 3, 6])
def test_a_turned_detection_is_its_box_rotated_with_the_heading_advanced(rng, quarter_turns: int) -> None:
    for _ in range(50):
        d = random_detection(rng)
        t = turn_detection(d, quarter_turns)
        r = rotation(quarter_turns)
        np.testing.assert_allclose(t.center, r @ np.array(d.center), atol=1e-12)
        np.testing.assert_allclose(np.array(t.corners), np.array(d.corners) @ r.T, atol=1e-12)
        assert -math.pi < t.heading <= math.pi
        turn = (t.heading - d.heading - quarter_turns * math.pi / 2) % (2 * math.pi)
        assert min(turn, 2 * math.pi - turn) < 1e-9
        # the rectangle read from the turned corners has the turned heading (one box convention)
        _, _, read = corners_to_boxes(np.array(t.corners)[None])
        diff = (float(read[0]) - t.heading) % (2 * math.pi)
        assert min(diff, 2 * math.pi - diff) < 1e-6
        unchanged = (
            "label",
            "score",
            "probability",
            "z",
            "size",
            "sigma",
            "variance",
            "component",
            "num_points",
        )
        assert all(getattr(t, name) == getattr(d, name) for name in unchanged)


def test_the_four_quarter_tests_split_the_plane_as_the_azimuth_does(rng) -> None:
    points = [tuple(p) for p in rng.uniform(-50, 50, (2000, 2))]
    points += (
        [(v, v) for v in (1.0, -1.0)] + [(v, -v) for v in (1.0, -1.0)] + [(0.0, 3.0), (3.0, 0.0), (-3.0, 0.0)]
    )
    for x, y in points:
        owners = [k for k in QUARTERS if in_front_quarter(*turn_points(np.array([[x, y]]), -k)[0])]
        assert len(owners) == 1, (x, y, owners)  # every point in exactly one quarter
        assert owners[0] == azimuth_quarter(x, y), (x, y)
    assert not in_front_quarter(0.0, 0.0)


def test_quarter_of_is_the_azimuths_quarter(rng) -> None:
    from service.surround import quarter_of

    points = rng.uniform(-50, 50, (3000, 2))
    edges = np.array(
        [[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0], [0.0, 3.0], [3.0, 0.0], [-3.0, 0.0]]
    )
    points = np.concatenate([points, edges, [[0.0, 0.0]]])
    expected = [azimuth_quarter(x, y) for x, y in points[:-1]] + [0]  # the sensor: the front's
    np.testing.assert_array_equal(quarter_of(points), expected)
    np.testing.assert_array_equal(quarter_of(points.reshape(-1, 1, 2))[:, 0], expected)  # any leading shape
    assert quarter_of(np.zeros((0, 2))).shape == (0,)


def reference_merge(per_quarter):
    """Slow: each quarter's boxes back through the rotation matrix, kept where atan2 puts their centre in
    that quarter (the sensor's origin: the front), sorted by score."""
    kept = []
    for k, detections in enumerate(per_quarter):
        for d in detections:
            x, y = rotation(k) @ np.array(d.center)
            at_sensor = d.center == (0.0, 0.0)  # no azimuth: the front's box
            quarter = (0 if k == 0 else None) if at_sensor else azimuth_quarter(*d.center)  # turned frame
            if quarter == 0:
                kept.append((d.score, k, (float(x), float(y)), d.label))
    kept.sort(key=lambda item: -item[0])
    return kept


def test_merged_quarters_match_the_reference(rng) -> None:
    per_quarter = [[random_detection(rng, label) for label in ("vehicle", "bike") * 8] for _ in QUARTERS]
    # a box centred on the sensor (in every quarter's frame the same point: the front's alone) and one on
    # a quarter's edge
    at_sensor = dataclasses.replace(random_detection(rng), center=(0.0, 0.0))
    on_edge = dataclasses.replace(random_detection(rng), center=(7.0, 7.0))
    for k in QUARTERS:
        per_quarter[k] += [at_sensor, on_edge]
    merged = merge_quarters(per_quarter)
    expected = reference_merge(per_quarter)
    assert [d.score for d in merged] == [score for score, *_ in expected]
    assert [d.label for d in merged] == [label for *_, label in expected]
    centres = np.array([d.center for d in merged]).reshape(-1, 2)
    np.testing.assert_allclose(centres, np.array([c for _, _, c, _ in expected]).reshape(-1, 2), atol=1e-12)
    assert sum(d.center == (0.0, 0.0) for d in merged) == 1
    assert len(merged) == sum(1 for q in per_quarter for d in q if azimuth_quarter(*d.center) == 0) - 3


def reference_seams(merged, quarter_of, tolerance):
    """Slow: in score order, drop a box whose IoU (one pair at a time) with a kept, more likely box of its
    class from another quarter exceeds the tolerance."""
    from service.boxes import rotated_iou_bev_paired

    kept = []
    for box in merged:
        duplicate = any(
            other.label == box.label
            and quarter_of[id(other)] != quarter_of[id(box)]
            and float(rotated_iou_bev_paired(np.array(other.corners), np.array(box.corners)))
            > tolerance(other, box)
            for other in kept
        )
        if not duplicate:
            kept.append(box)
    return kept


def test_a_box_seen_from_two_quarters_is_kept_once_the_more_likely(rng) -> None:
    """Across a quarter's edge the same car is found from both sides; the less likely box goes when the
    two overlap more than the tolerance allows, against a pair-by-pair reference, and nothing goes
    without a tolerance or between quarters' boxes of different classes."""
    from service.boxes import box_corners

    def box(x, y, heading, score, label="vehicle", size=(4.5, 1.9)):
        corners = box_corners(np.array([[x, y]]), np.array([size]), np.array([heading]))[0]
        d = random_detection(rng, label)
        return dataclasses.replace(
            d, center=(x, y), heading=heading, corners=tuple(map(tuple, corners)), score=score
        )

    front = box(10.0, 9.6, 0.8, 2.0)  # azimuth 43.8°: quarter 0
    seen_again = box(9.7, 10.1, 0.78, 1.5)  # 46.2°: quarter 1, the same car
    other_class = box(9.7, 10.1, 0.78, 1.4, label="bike", size=(1.8, 0.6))
    per_quarter = [[front], [turn_detection(seen_again, -1), turn_detection(other_class, -1)], [], []]
    assert [d.score for d in merge_quarters(per_quarter, lambda kept, other: 0.1)] == [2.0, 1.4]
    assert [d.score for d in merge_quarters(per_quarter)] == [2.0, 1.5, 1.4]
    assert [d.score for d in merge_quarters(per_quarter, lambda kept, other: 0.99)] == [2.0, 1.5, 1.4]
    # the less likely one goes, whichever quarter it is in
    swapped = [[dataclasses.replace(front, score=1.0)], per_quarter[1], [], []]
    assert [d.score for d in merge_quarters(swapped, lambda kept, other: 0.1)] == [1.5, 1.4]

    # many boxes near every edge, against the reference
    quarter_boxes = []
    for k in QUARTERS:
        boxes = []
        for _ in range(25):
            angle = k * math.pi / 2 + math.pi / 4 * rng.choice([-1, 1]) + rng.normal(0, 0.02)
            distance = rng.uniform(5, 40)
            boxes.append(
                box(
                    distance * math.cos(angle),
                    distance * math.sin(angle),
                    rng.uniform(-3, 3),
                    float(rng.uniform(0, 3)),
                    label=str(rng.choice(["vehicle", "bike"])),
                )
            )
        quarter_boxes.append([turn_detection(b, -k) for b in boxes])
    tolerance = lambda kept, other: 0.05 + 0.1 * kept.sigma  # noqa: E731
    merged = merge_quarters(quarter_boxes)
    quarter_of = {}
    for d in merged:
        quarter_of[id(d)] = next(
            k for k in QUARTERS if in_front_quarter(*turn_points(np.array([d.center]), -k)[0])
        )
    expected = reference_seams(merged, quarter_of, tolerance)
    deduplicated = merge_quarters(quarter_boxes, tolerance)
    assert [(d.score, d.center) for d in deduplicated] == [(d.score, d.center) for d in expected]
    assert len(deduplicated) < len(merged), "some boxes should overlap across edges, or this test is void"


def test_the_seam_tolerance_is_the_nms_rule_of_the_post_processing(tiny_model_path: Path, rng) -> None:
    from service.nms import NmsMode
    from service.surround import seam_tolerance

    config = Detector(tiny_model_path, settings=DetectorSettings(warmup=False)).postprocess_config
    a = dataclasses.replace(random_detection(rng, "vehicle"), sigma=0.3)
    b = dataclasses.replace(random_detection(rng, "vehicle"), sigma=0.5)
    w = dict(zip(config.class_names, config.mean_widths, strict=True))["vehicle"]
    for mode in (NmsMode.ADAPTIVE_HARD, NmsMode.ADAPTIVE_SOFT):
        adaptive = seam_tolerance(dataclasses.replace(config, nms=mode))
        assert adaptive(a, b) == pytest.approx(0.8 / (2 * w - 0.8))
    huge = dataclasses.replace(b, sigma=2 * w)
    assert seam_tolerance(config)(a, huge) == 1.0  # σ that large: never the same object
    for mode in (NmsMode.FIXED, NmsMode.SOFT):
        fixed = seam_tolerance(dataclasses.replace(config, nms=mode, fixed_iou_threshold=0.25))
        assert fixed(a, b) == 0.25


def test_merging_nothing_gives_nothing_and_the_quarters_are_counted() -> None:
    assert merge_quarters([[], [], [], []]) == ()
    with pytest.raises(ValueError, match="one detection list per quarter"):
        merge_quarters([[], []])


# ------------------------------------------------------------------------------------------- the detector
@pytest.fixture(scope="module")
def all_around():
    """A simulated 360° sweep (objects all around), without a ring column."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame

    return Sweep(simulate_frame(11, fov="full", stats=builtin_stats()).sweep.points)


def surround_by_hand(plain: Detector, sweep: Sweep) -> list[Detection]:
    """Slow surround: the plain detector on the sweep turned by the rotation matrix to face each quarter
    (laser ids found once, on the returns of the sweep as it came), the boxes whose centre atan2 puts in
    the turned frame's front turned back by the matrix, sorted by score, seam duplicates dropped pair by
    pair by the post-processing's rule."""
    from service.rings import returns_of
    from service.surround import seam_tolerance

    n = sweep.num_points
    returns = returns_of(sweep.points)
    index = np.arange(n) if returns is None else returns
    given = None if sweep.ring is None else sweep.ring[index]
    laser, _ = recover_rings(sweep.points[index, :3], ring=given, sensor=plain.metadata.sensor)
    ring = np.zeros(n, dtype=np.int16)
    ring[index] = laser
    kept, quarter_of_box = [], {}
    for k in QUARTERS:
        points = sweep.points.copy()
        points[:, :2] = (sweep.points[:, :2].astype(np.float64) @ rotation(-k).T).astype(np.float32)
        for d in plain.detect(Sweep(points=points, ring=ring), ring_method="field").detections:
            mine = k == 0 if d.center == (0.0, 0.0) else azimuth_quarter(*d.center) == 0
            if mine:
                r = rotation(k)
                back = dataclasses.replace(
                    d,
                    center=tuple(float(v) for v in r @ np.array(d.center)),
                    corners=tuple(tuple(float(v) for v in c) for c in np.array(d.corners) @ r.T),
                )
                kept.append(back)
                quarter_of_box[id(back)] = k
    kept.sort(key=lambda d: -d.score)
    return reference_seams(kept, quarter_of_box, seam_tolerance(plain.postprocess_config))


def assert_same_boxes(got, expected) -> None:
    assert [(d.label, d.score, d.sigma, d.num_points) for d in got] == [
        (d.label, d.score, d.sigma, d.num_points) for d in expected
    ]
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_allclose(np.array(a.corners), np.array(b.corners), atol=1e-9)
        np.testing.assert_allclose(a.center, b.center, atol=1e-9)


def test_surround_is_the_plain_detector_on_each_quarter_turned_by_hand(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    """The surround answer of a sweep equals, box for box, the slow reference (:func:`surround_by_hand`),
    and its front quarter's boxes are the plain detector's own."""
    plain = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    result = surround.detect(all_around)
    assert not result.truncated  # a few boxes a quarter: no bound in play
    assert result.ring_method == plain.detect(all_around).ring_method
    assert result.num_points == all_around.num_points
    assert_same_boxes(result.detections, surround_by_hand(plain, all_around))
    quarters = {azimuth_quarter(*d.center) for d in result.detections}
    assert len(quarters) > 1, "the tiny model should find boxes beyond the front, or this test is void"
    front = [d for d in plain.detect(all_around).detections if in_front_quarter(*d.center)]
    assert front and [d for d in result.detections if in_front_quarter(*d.center)] == front


def test_surround_with_no_return_placeholders_finds_the_laser_ids_on_the_returns(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    """An organised cloud's no-return points at the origin do not change how the laser ids are found
    (they break a ring's order): the same ring method as the plain detector, the reference's boxes."""
    points = all_around.points.copy()
    points[::50, :3] = 0.0
    holes = Sweep(points=points)
    plain = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    result = surround.detect(holes, ring_method="order")  # refused if the placeholders broke the order
    assert result.ring_method == plain.detect(holes).ring_method == "order"
    assert_same_boxes(result.detections, surround_by_hand(plain, holes))


def test_a_sweep_with_its_own_ring_field_keeps_it_through_the_turns(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    """A sweep that carries its laser ids (and no-return placeholders) is detected with them: ring method
    "field", the reference's boxes."""
    plain = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    laser, _ = recover_rings(all_around.points[:, :3], sensor=plain.metadata.sensor)
    points = all_around.points.copy()
    points[::40, :3] = 0.0
    ringed = Sweep(points=points, ring=laser.astype(np.int16))
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    result = surround.detect(ringed)
    assert result.ring_method == plain.detect(ringed).ring_method == "field"
    assert_same_boxes(result.detections, surround_by_hand(plain, ringed))


def test_surround_with_flip_averaging_flip_averages_each_quarter(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    flipped = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, flip_average=True))
    both = Detector(
        tiny_model_path, settings=DetectorSettings(warmup=False, flip_average=True, surround=True)
    )
    expected = surround_by_hand(flipped, all_around)
    assert expected
    assert_same_boxes(both.detect(all_around).detections, expected)


def test_the_detector_drops_a_box_found_again_across_a_quarters_edge(
    tiny_model_path: Path, all_around: Sweep, rng
) -> None:
    """detect() merges the quarters with its post-processing's seam rule: the same car, found confidently
    from the front image and from the left one, comes out once, the more likely box."""
    from service.boxes import box_corners

    def car(x, y, score):
        corners = box_corners(np.array([[x, y]]), np.array([[4.5, 1.9]]), np.array([0.8]))[0]
        return dataclasses.replace(
            random_detection(rng, "vehicle"),
            center=(x, y), heading=0.8, corners=tuple(map(tuple, corners)), score=score, sigma=0.1,
        )  # fmt: skip

    front, again = car(10.0, 9.6, 2.0), car(9.7, 10.1, 1.5)  # azimuth 43.8° and 46.2°
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    answers = {0: [front], 1: [turn_detection(again, -1)]}  # in each turned image's frame
    surround._detections = lambda outputs, b, image, sweep, config: (tuple(answers.get(b, [])), False)
    assert surround.detect(all_around).detections == (front,)
    answers = {0: [dataclasses.replace(front, score=1.0)], 1: [turn_detection(again, -1)]}
    kept = surround.detect(all_around).detections
    assert [d.score for d in kept] == [1.5] and kept[0].center == pytest.approx(again.center)


def test_max_detections_bounds_each_quarter_and_the_front_stays_the_plain_detectors(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    """With a bound in play each quarter keeps its own max_detections best (the answer says truncated), so
    the front quarter's boxes are still the plain detector's and the others do not crowd them out."""
    bound = DetectorSettings(warmup=False, postprocess_overrides=("max_detections=2",))
    plain = Detector(tiny_model_path, settings=bound)
    surround = Detector(tiny_model_path, settings=dataclasses.replace(bound, surround=True))
    result = surround.detect(all_around)
    assert result.truncated
    per_quarter = [[d for d in result.detections if azimuth_quarter(*d.center) == k] for k in QUARTERS]
    assert all(len(boxes) <= 2 for boxes in per_quarter) and len(result.detections) > 2
    front = [d for d in plain.detect(all_around).detections if in_front_quarter(*d.center)]
    assert per_quarter[0] == front


def test_plain_detection_sees_the_front_and_surround_sees_all_around(
    tiny_model_path: Path, all_around: Sweep
) -> None:
    plain = Detector(tiny_model_path, settings=DetectorSettings(warmup=False)).detect(all_around)
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True)).detect(
        all_around
    )
    assert {azimuth_quarter(*d.center) for d in plain.detections} <= {0, 1, 3}  # the front image's boxes
    assert all(d.center[0] > -5.0 for d in plain.detections)
    assert any(d.center[0] < -5.0 for d in surround.detections)  # behind the sensor
    assert surround.timings.network > 0 and surround.timings.range_image > 0


def test_surround_on_an_empty_sweep_and_on_a_batch(tiny_model_path: Path, all_around: Sweep) -> None:
    surround = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    empty = surround.detect(Sweep(points=np.zeros((0, 4), np.float32)))
    assert empty.detections == () and not empty.truncated
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame

    other = Sweep(simulate_frame(12, fov="full", stats=builtin_stats()).sweep.points)
    sweeps = [all_around, Sweep(points=np.zeros((0, 4), np.float32)), other]
    alone = [surround.detect(s).detections for s in sweeps]
    assert alone[0] != alone[2]
    assert [r.detections for r in surround.detect_batch(sweeps)] == alone  # each sweep its own four images


def test_a_model_of_the_full_360_degrees_refuses_surround(tiny_model_path: Path, tmp_path: Path) -> None:
    import onnx

    graph = onnx.load(str(tiny_model_path))
    for prop in graph.metadata_props:
        if prop.key == "lasernet.image":
            prop.value = json.dumps({**json.loads(prop.value), "fov": "full", "width": 2048})
    full = tmp_path / "full.onnx"
    full.write_bytes(graph.SerializeToString())
    Detector(full, settings=DetectorSettings(warmup=False))  # loads as it is
    with pytest.raises(ModelError, match="sees all around already"):
        Detector(full, settings=DetectorSettings(warmup=False, surround=True))
