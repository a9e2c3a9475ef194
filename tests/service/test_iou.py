"""Rotated BEV IoU against shapely (and closed forms) on deliberately awkward pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest

import service.boxes as boxes_module
from service.boxes import box_corners, rotated_iou_bev, rotated_iou_bev_paired
from service.reference.geometry import iou_shapely, iou_shapely_paired

ATOL = 1e-6
PER_CASE = 1_000


def _rot(heading: np.ndarray) -> np.ndarray:
    """[n] → [n, 2, 2] rotation matrices."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _in_box_frame(heading: np.ndarray, local: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", _rot(heading), local)


def _random_a(rng, n, size_lo=0.2, size_hi=6.0):
    center = rng.uniform(-70.0, 70.0, size=(n, 2))
    size = rng.uniform(size_lo, size_hi, size=(n, 2))
    heading = rng.uniform(-math.pi, math.pi, size=n)
    return center, size, heading


def _identical(rng, n):
    c, s, h = _random_a(rng, n)
    a = box_corners(c, s, h)
    return a, a.copy()


def _identical_other_start_and_direction(rng, n):
    c, s, h = _random_a(rng, n)
    a = box_corners(c, s, h)
    b = np.roll(a, rng.integers(1, 4), axis=1)[:, ::-1]
    return a, b


def _touching_edge(rng, n):
    c, s, h = _random_a(rng, n)
    # Same heading, shifted by a full length (or width): b's rear edge is a's front edge.
    along = rng.integers(0, 2, size=n).astype(bool)
    local = np.where(
        along[:, None], np.stack([s[:, 0], np.zeros(n)], -1), np.stack([np.zeros(n), s[:, 1]], -1)
    )
    local *= rng.choice([-1.0, 1.0], size=(n, 1))
    return box_corners(c, s, h), box_corners(c + _in_box_frame(h, local), s, h)


def _touching_corner(rng, n):
    c, s, h = _random_a(rng, n)
    local = s * rng.choice([-1.0, 1.0], size=(n, 2))
    return box_corners(c, s, h), box_corners(c + _in_box_frame(h, local), s, h)


def _touching_axis_aligned_exact(rng, n):
    # Integer coordinates: the shared edge or corner is exact in floating point.
    lo = rng.integers(-50, 50, size=(n, 2)).astype(float)
    size = rng.integers(1, 6, size=(n, 2)).astype(float)
    shift = size * rng.choice([-1.0, 0.0, 1.0], size=(n, 2))
    shift[np.all(shift == 0, axis=1), 0] = size[np.all(shift == 0, axis=1), 0]
    other_size = rng.integers(1, 6, size=(n, 2)).astype(float)
    # Keep b on the far side of the shared line when shifting in the negative direction.
    b_lo = lo + np.where(shift < 0, -other_size, shift)
    b_lo = np.where(shift == 0, lo, b_lo)
    a = box_corners(lo + size / 2, size, np.zeros(n))
    b = box_corners(b_lo + other_size / 2, other_size, np.zeros(n))
    return a, b


def _contained(rng, n):
    c, s, h = _random_a(rng, n, size_lo=1.0)
    inner = s.min(axis=1, keepdims=True) * rng.uniform(0.05, 0.3, size=(n, 2))
    # |offset| + inner half-diagonal ≤ (0.15 + 0.15)·√2·min(l, w) < min(l, w) / 2: strictly inside.
    offset = s.min(axis=1, keepdims=True) * rng.uniform(-0.15, 0.15, size=(n, 2))
    b_heading = rng.uniform(-math.pi, math.pi, size=n)
    return box_corners(c, s, h), box_corners(c + offset, inner, b_heading)


def _contained_same_heading_shared_edge(rng, n):
    c, s, h = _random_a(rng, n, size_lo=1.0)
    frac = rng.uniform(0.1, 0.9, size=(n, 1))
    inner = s * np.concatenate([frac, np.ones((n, 1))], axis=1)
    # Same width and heading, pushed to a's front: three of b's edges lie on a's edges.
    local = np.stack([0.5 * (s[:, 0] - inner[:, 0]), np.zeros(n)], -1)
    return box_corners(c, s, h), box_corners(c + _in_box_frame(h, local), inner, h)


def _far_apart(rng, n):
    c, s, h = _random_a(rng, n)
    direction = rng.uniform(-math.pi, math.pi, size=n)
    distance = rng.uniform(10.0, 80.0, size=n)
    c2 = c + distance[:, None] * np.stack([np.cos(direction), np.sin(direction)], -1)
    return box_corners(c, s, h), box_corners(c2, *_random_a(rng, n)[1:])


def _random_overlapping(rng, n):
    c, s, h = _random_a(rng, n)
    c2 = c + rng.normal(scale=1.5, size=(n, 2))
    return box_corners(c, s, h), box_corners(c2, *_random_a(rng, n)[1:])


def _very_thin(rng, n):
    c, s, h = _random_a(rng, n)
    s[:, 1] = 10.0 ** rng.uniform(-4, -2, size=n)
    c2 = c + rng.normal(scale=0.5, size=(n, 2))
    s2 = np.stack([rng.uniform(0.5, 6.0, n), 10.0 ** rng.uniform(-4, 0, size=n)], -1)
    return box_corners(c, s, h), box_corners(c2, s2, rng.uniform(-math.pi, math.pi, n))


def _right_angle_copies(rng, n):
    # Headings at exact multiples of 90°, centres and sizes on a half-metre grid: collinear and
    # parallel edges everywhere.
    c = rng.integers(-4, 5, size=(n, 2)) * 0.5
    s = rng.integers(1, 9, size=(n, 2)) * 0.5
    h = rng.integers(-1, 3, size=n) * (math.pi / 2)
    c2 = c + rng.integers(-3, 4, size=(n, 2)) * 0.5
    s2 = np.where(rng.uniform(size=(n, 1)) < 0.5, s, rng.integers(1, 9, size=(n, 2)) * 0.5)
    h2 = h + rng.integers(0, 4, size=n) * (math.pi / 2)
    return box_corners(c, s, h), box_corners(c2, s2, h2)


def _rotated_90_about_centre(rng, n):
    c, s, h = _random_a(rng, n)
    return box_corners(c, s, h), box_corners(c, s, h + math.pi / 2)


def _sliding_along_heading(rng, n):
    c, s, h = _random_a(rng, n)
    local = np.stack([s[:, 0] * rng.uniform(-1.0, 1.0, n), np.zeros(n)], -1)
    return box_corners(c, s, h), box_corners(c + _in_box_frame(h, local), s, h)


def _zero_area(rng, n):
    c, s, h = _random_a(rng, n)
    degenerate = s.copy()
    degenerate[np.arange(n), rng.integers(0, 2, size=n)] = 0.0
    a, b = box_corners(c, s, h), box_corners(c + rng.normal(scale=0.3, size=(n, 2)), degenerate, h)
    # A quarter of the pairs are degenerate on both sides (union 0: must still give 0, not NaN).
    both = rng.uniform(size=n) < 0.25
    a[both] = box_corners(c[both], degenerate[both], h[both] + 0.3)
    swap = rng.uniform(size=n) < 0.5
    return np.where(swap[:, None, None], b, a), np.where(swap[:, None, None], a, b)


CASES = {
    "identical": _identical,
    "identical_other_start_and_direction": _identical_other_start_and_direction,
    "touching_edge": _touching_edge,
    "touching_corner": _touching_corner,
    "touching_axis_aligned_exact": _touching_axis_aligned_exact,
    "contained": _contained,
    "contained_shared_edges": _contained_same_heading_shared_edge,
    "far_apart": _far_apart,
    "random_overlapping": _random_overlapping,
    "very_thin": _very_thin,
    "right_angle_copies": _right_angle_copies,
    "rotated_90_about_centre": _rotated_90_about_centre,
    "sliding_along_heading": _sliding_along_heading,
    "zero_area": _zero_area,
}


@pytest.fixture(scope="module")
def case_pairs() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(7)
    return {name: make(rng, PER_CASE) for name, make in CASES.items()}


def test_paired_matches_shapely_on_every_case(case_pairs):
    total = 0
    for name, (a, b) in case_pairs.items():
        got = rotated_iou_bev_paired(a, b)
        expected = iou_shapely_paired(a, b)
        assert np.all(np.isfinite(got)), name
        error = np.max(np.abs(got - expected))
        assert error <= ATOL, f"{name}: max |IoU − shapely| = {error:.3g}"
        total += len(a)
    assert total >= 10_000


@pytest.mark.slow
def test_paired_matches_shapely_stress():
    rng = np.random.default_rng(11)
    for name, make in CASES.items():
        a, b = make(rng, 10 * PER_CASE)
        error = np.max(np.abs(rotated_iou_bev_paired(a, b) - iou_shapely_paired(a, b)))
        assert error <= ATOL, f"{name}: max |IoU − shapely| = {error:.3g}"


def test_closed_form_cases(case_pairs):
    a, b = case_pairs["identical"]
    iou = rotated_iou_bev_paired(a, b)
    np.testing.assert_allclose(iou, 1.0, atol=1e-12)
    assert np.all(iou <= 1.0)  # rounding must not leak above 1
    a, b = case_pairs["identical_other_start_and_direction"]
    np.testing.assert_allclose(rotated_iou_bev_paired(a, b), 1.0, atol=1e-12)
    a, b = case_pairs["touching_axis_aligned_exact"]
    np.testing.assert_array_equal(rotated_iou_bev_paired(a, b), 0.0)
    a, b = case_pairs["touching_edge"]
    np.testing.assert_allclose(rotated_iou_bev_paired(a, b), 0.0, atol=1e-9)
    a, b = case_pairs["far_apart"]
    np.testing.assert_array_equal(rotated_iou_bev_paired(a, b), 0.0)
    a, b = case_pairs["zero_area"]
    np.testing.assert_array_equal(rotated_iou_bev_paired(a, b), 0.0)


def _area(quads: np.ndarray) -> np.ndarray:
    x, y = quads[..., 0], quads[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, -1))


def test_contained_box_iou_is_area_ratio(case_pairs):
    for name in ("contained", "contained_shared_edges"):
        a, b = case_pairs[name]
        np.testing.assert_allclose(rotated_iou_bev_paired(a, b), _area(b) / _area(a), rtol=1e-9, err_msg=name)


def test_axis_aligned_matches_interval_formula(rng):
    lo = rng.uniform(-5, 5, size=(2000, 2))
    hi = lo + rng.uniform(0.1, 4, size=(2000, 2))
    lo2 = lo + rng.uniform(-3, 3, size=(2000, 2))
    hi2 = lo2 + rng.uniform(0.1, 4, size=(2000, 2))
    inter = np.prod(np.clip(np.minimum(hi, hi2) - np.maximum(lo, lo2), 0, None), axis=1)
    union = np.prod(hi - lo, axis=1) + np.prod(hi2 - lo2, axis=1) - inter
    a = box_corners((lo + hi) / 2, hi - lo, np.zeros(2000))
    b = box_corners((lo2 + hi2) / 2, hi2 - lo2, np.zeros(2000))
    np.testing.assert_allclose(rotated_iou_bev_paired(a, b), inter / union, atol=1e-12)


def _scene(rng: np.random.Generator, n: int, span: float) -> np.ndarray:
    center = rng.uniform(-span, span, size=(n, 2))
    size = np.stack([rng.uniform(0.3, 5.0, n), rng.uniform(0.05, 2.5, n)], -1)
    heading = rng.uniform(-math.pi, math.pi, n)
    heading[: n // 5] = rng.integers(-2, 2, size=n // 5) * (math.pi / 2)
    boxes = box_corners(center, size, heading)
    boxes[n // 5 : n // 5 + 3] = boxes[:3]  # exact duplicates inside the set
    return boxes


def test_pairwise_matches_shapely(rng):
    a, b = _scene(rng, 90, 6.0), _scene(rng, 70, 6.0)
    got = rotated_iou_bev(a, b)
    assert got.shape == (90, 70) and got.dtype == np.float64
    assert np.count_nonzero(got) > 500  # the test must exercise real overlaps
    np.testing.assert_allclose(got, iou_shapely(a, b), rtol=0, atol=ATOL)


def test_pairwise_agrees_with_paired(rng):
    a, b = _scene(rng, 40, 5.0), _scene(rng, 30, 5.0)
    full = rotated_iou_bev(a, b)
    i, j = np.meshgrid(np.arange(40), np.arange(30), indexing="ij")
    np.testing.assert_array_equal(rotated_iou_bev_paired(a[i], b[j]), full)


def test_symmetric_bounded_and_one_with_itself(rng):
    a, b = _scene(rng, 120, 8.0), _scene(rng, 100, 8.0)
    ab, ba = rotated_iou_bev(a, b), rotated_iou_bev(b, a)
    np.testing.assert_allclose(ab, ba.T, rtol=0, atol=1e-12)
    assert np.all((ab >= 0.0) & (ab <= 1.0))
    self_iou = rotated_iou_bev(a, a)
    np.testing.assert_allclose(np.diag(self_iou), 1.0, atol=1e-12)
    np.testing.assert_allclose(self_iou, self_iou.T, rtol=0, atol=1e-12)


def test_invariant_to_corner_orientation_and_start(rng):
    a, b = _scene(rng, 60, 5.0), _scene(rng, 50, 5.0)
    reference = rotated_iou_bev(a, b)
    np.testing.assert_allclose(rotated_iou_bev(a[:, ::-1], b), reference, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rotated_iou_bev(a, b[:, ::-1]), reference, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        rotated_iou_bev(np.roll(a, 1, axis=1), np.roll(b, 3, axis=1)), reference, atol=1e-12
    )


def test_far_from_the_origin_is_as_accurate_as_near_it(rng):
    # Map-frame (UTM-like) coordinates must not lose the precision of a sensor-frame box.
    a, b = _scene(rng, 40, 4.0), _scene(rng, 30, 4.0)
    shift = np.array([4.5e5, 5.3e6])
    np.testing.assert_allclose(
        rotated_iou_bev(a + shift, b + shift), rotated_iou_bev(a, b), rtol=0, atol=1e-8
    )


def test_chunking_does_not_change_the_result(rng, monkeypatch):
    a, b = _scene(rng, 50, 4.0), _scene(rng, 40, 4.0)
    reference = rotated_iou_bev(a, b)
    np.testing.assert_array_equal(rotated_iou_bev(a, b, chunk_size=7), reference)
    np.testing.assert_array_equal(rotated_iou_bev(a, b, chunk_size=1), reference)
    # Force the bounds mask to be built a few rows at a time.
    monkeypatch.setattr(boxes_module, "_MASK_BLOCK", 100)
    np.testing.assert_array_equal(rotated_iou_bev(a, b), reference)
    paired_a, paired_b = a[:40], b
    np.testing.assert_array_equal(
        rotated_iou_bev_paired(paired_a, paired_b, chunk_size=3), rotated_iou_bev_paired(paired_a, paired_b)
    )


def test_float32_input_gives_float64_output(rng):
    a, b = _scene(rng, 30, 4.0).astype(np.float32), _scene(rng, 20, 4.0).astype(np.float32)
    got = rotated_iou_bev(a, b)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, rotated_iou_bev(a.astype(np.float64), b.astype(np.float64)))
    assert rotated_iou_bev_paired(a[:20], b).dtype == np.float64


def test_empty_inputs(rng):
    boxes = _scene(rng, 5, 3.0)
    empty = np.zeros((0, 4, 2))
    assert rotated_iou_bev(empty, boxes).shape == (0, 5)
    assert rotated_iou_bev(boxes, empty).shape == (5, 0)
    assert rotated_iou_bev(empty, empty).shape == (0, 0)
    assert rotated_iou_bev(empty, empty).dtype == np.float64
    assert rotated_iou_bev_paired(empty, empty).shape == (0,)
    assert iou_shapely(empty, boxes).shape == (0, 5)


def test_paired_keeps_leading_shape(rng):
    a, b = _scene(rng, 12, 3.0), _scene(rng, 12, 3.0)
    got = rotated_iou_bev_paired(a.reshape(3, 4, 4, 2), b.reshape(3, 4, 4, 2))
    assert got.shape == (3, 4)
    np.testing.assert_array_equal(got.reshape(12), rotated_iou_bev_paired(a, b))


def test_zero_area_boxes_pairwise_give_zero_not_nan(rng):
    size = rng.uniform(0.5, 3.0, size=(30, 2))
    size[np.arange(30), rng.integers(0, 2, size=30)] = 0.0
    lines = box_corners(rng.uniform(-1, 1, (30, 2)), size, rng.uniform(-math.pi, math.pi, 30))
    points = np.repeat(rng.uniform(-1, 1, (5, 1, 2)), 4, axis=1)
    degenerate = np.concatenate([lines, points])
    np.testing.assert_array_equal(rotated_iou_bev(degenerate, degenerate), 0.0)
    real = _scene(rng, 20, 1.0)
    np.testing.assert_array_equal(rotated_iou_bev(degenerate, real), 0.0)


def test_no_overlapping_pair_anywhere(rng):
    a = box_corners(rng.uniform(0, 10, (20, 2)), np.ones((20, 2)), np.zeros(20))
    b = box_corners(rng.uniform(100, 110, (15, 2)), np.ones((15, 2)), np.zeros(15))
    np.testing.assert_array_equal(rotated_iou_bev(a, b), np.zeros((20, 15)))


@pytest.mark.parametrize(
    ("a", "b", "message"),
    [
        (np.zeros((3, 4, 3)), np.zeros((2, 4, 2)), "shape"),
        (np.zeros((3, 8)), np.zeros((2, 4, 2)), "shape"),
        (np.zeros((2, 3, 4, 2)), np.zeros((2, 4, 2)), "shape"),
        (np.full((1, 4, 2), np.nan), np.zeros((2, 4, 2)), "NaN"),
        (np.zeros((2, 4, 2)), np.full((1, 4, 2), np.inf), "NaN"),
    ],
)
def test_bad_input_raises_value_error(a, b, message):
    with pytest.raises(ValueError, match=message):
        rotated_iou_bev(a, b)


def test_paired_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="same shape"):
        rotated_iou_bev_paired(np.zeros((3, 4, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="chunk_size"):
        rotated_iou_bev_paired(np.zeros((3, 4, 2)), np.zeros((3, 4, 2)), chunk_size=0)
    with pytest.raises(ValueError, match="chunk_size"):
        rotated_iou_bev(np.zeros((3, 4, 2)), np.zeros((3, 4, 2)), chunk_size=0)
