"""The box convention: corners, relative decoding/encoding, the inverse, areas, dtypes, empties."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.boxes import (
    box_centers,
    box_corners,
    corners_to_boxes,
    corners_to_flat,
    decode_relative,
    encode_relative,
    flat_to_corners,
    mirror_corners,
    polygon_area,
    wrap_angle,
)
from service.reference.geometry import polygon_area_shapely


def _rotation(angle: float) -> np.ndarray:
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def _paper_corners(center: np.ndarray, length: float, width: float, heading: float) -> np.ndarray:
    """Equation (2) of the paper, written out literally."""
    r = _rotation(heading)
    b1 = center + 0.5 * r @ np.array([length, width])
    b2 = center + 0.5 * r @ np.array([length, -width])
    b3 = center + 0.5 * r @ np.array([-length, -width])
    b4 = center + 0.5 * r @ np.array([-length, width])
    return np.stack([b1, b2, b3, b4])


def _random_boxes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    center = rng.uniform(-80.0, 80.0, size=(n, 2))
    size = rng.uniform(0.1, 12.0, size=(n, 2))
    heading = rng.uniform(-math.pi, math.pi, size=n)
    return center, size, heading


def test_box_corners_match_equation_2(rng):
    center, size, heading = _random_boxes(rng, 500)
    got = box_corners(center, size, heading)
    expected = np.stack(
        [_paper_corners(c, s[0], s[1], h) for c, s, h in zip(center, size, heading, strict=True)]
    )
    assert got.shape == (500, 4, 2)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_box_corners_named_corners_for_an_unrotated_box():
    # Heading 0 points along +x, so "front" is +x and "left" is +y.
    corners = box_corners([10.0, 20.0], [4.0, 2.0], 0.0)
    front_left, front_right, rear_right, rear_left = corners
    np.testing.assert_allclose(front_left, [12.0, 21.0])
    np.testing.assert_allclose(front_right, [12.0, 19.0])
    np.testing.assert_allclose(rear_right, [8.0, 19.0])
    np.testing.assert_allclose(rear_left, [8.0, 21.0])


def test_equation_2_order_is_clockwise_seen_from_above(rng):
    center, size, heading = _random_boxes(rng, 100)
    corners = box_corners(center, size, heading)
    x, y = corners[..., 0], corners[..., 1]
    signed = 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)
    assert np.all(signed < 0)


def test_box_corners_broadcast_leading_dims(rng):
    center = rng.normal(size=(3, 1, 2))
    size = rng.uniform(1, 3, size=(1, 5, 2))
    heading = rng.uniform(-3, 3, size=(3, 5))
    got = box_corners(center, size, heading)
    assert got.shape == (3, 5, 4, 2)
    np.testing.assert_allclose(
        got[2, 4], _paper_corners(center[2, 0], *size[0, 4], heading[2, 4]), atol=1e-12
    )


def _decode_one(xy, azimuth, offset, omega, size) -> np.ndarray:
    """Equations (1)–(2) for one point, written out literally."""
    center = xy + _rotation(azimuth) @ offset
    heading = azimuth + math.atan2(omega[1], omega[0])
    return _paper_corners(center, size[0], size[1], heading)


def test_decode_relative_matches_equations_1_and_2(rng):
    n = 400
    xy = rng.uniform(-70, 70, size=(n, 2))
    azimuth = rng.uniform(-math.pi, math.pi, size=n)
    offset = rng.normal(scale=2.0, size=(n, 2))
    omega = rng.normal(scale=3.0, size=(n, 2))  # deliberately not unit length
    size = rng.uniform(0.3, 6.0, size=(n, 2))
    got = decode_relative(xy, azimuth, offset, omega, size)
    expected = np.stack([_decode_one(*args) for args in zip(xy, azimuth, offset, omega, size, strict=True)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)


def test_decode_relative_zero_orientation_means_point_azimuth():
    # every signed zero: atan2(±0, −0) is ±π, and ω = (−0, 0) turned the box around (b1 the rear corner)
    for omega in ([0.0, 0.0], [-0.0, 0.0], [-0.0, -0.0], [0.0, -0.0]):
        got = decode_relative([5.0, 5.0], math.pi / 2, [0.0, 0.0], omega, [4.0, 2.0])
        np.testing.assert_allclose(got, box_corners([5.0, 5.0], [4.0, 2.0], math.pi / 2), atol=1e-12)


def test_encode_decode_round_trip(rng):
    n = 300
    xy = rng.uniform(-70, 70, size=(n, 2))
    azimuth = np.arctan2(xy[:, 1], xy[:, 0])
    center = xy + rng.normal(scale=2.0, size=(n, 2))
    size = rng.uniform(0.3, 6.0, size=(n, 2))
    heading = rng.uniform(-3 * math.pi, 3 * math.pi, size=n)
    offset, orientation, size_out = encode_relative(xy, azimuth, center, size, heading)
    np.testing.assert_allclose(np.linalg.norm(orientation, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(size_out, size)
    np.testing.assert_allclose(
        decode_relative(xy, azimuth, offset, orientation, size_out),
        box_corners(center, size, heading),
        atol=1e-9,
    )
    # And the other way: encoding what a prediction decodes to recovers the prediction (ω normalised).
    omega = rng.normal(scale=3.0, size=(n, 2))
    pred_offset = rng.normal(size=(n, 2))
    pred_center = xy + np.einsum("nij,nj->ni", np.stack([_rotation(t) for t in azimuth]), pred_offset)
    pred_heading = azimuth + np.arctan2(omega[:, 1], omega[:, 0])
    back_offset, back_orientation, _ = encode_relative(xy, azimuth, pred_center, size, pred_heading)
    np.testing.assert_allclose(back_offset, pred_offset, atol=1e-9)
    np.testing.assert_allclose(
        back_orientation, omega / np.linalg.norm(omega, axis=-1, keepdims=True), atol=1e-12
    )


def test_encode_relative_broadcasts_every_output():
    offset, orientation, size = encode_relative(np.zeros((3, 2)), np.zeros(3), [1.0, 2.0], [4.0, 2.0], 0.0)
    assert offset.shape == orientation.shape == size.shape == (3, 2)
    np.testing.assert_allclose(offset, [[1.0, 2.0]] * 3)


def test_corners_to_boxes_inverts_box_corners(rng):
    center, size, heading = _random_boxes(rng, 1000)
    heading[:4] = [math.pi, -math.pi, 0.0, math.pi / 2]
    got_center, got_size, got_heading = corners_to_boxes(box_corners(center, size, heading))
    np.testing.assert_allclose(got_center, center, atol=1e-12)
    np.testing.assert_allclose(got_size, size, atol=1e-12)
    assert np.all((got_heading > -math.pi) & (got_heading <= math.pi))
    # Equal headings modulo 2π (−π and π are the same direction).
    np.testing.assert_allclose(np.cos(got_heading - heading), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sin(got_heading - heading), 0.0, atol=1e-12)


def test_corners_to_boxes_heading_pi_not_minus_pi():
    # Facing −x: front-left is −y. Built by hand so the front/rear axis is exactly (−4, 0).
    corners = np.array([[-2.0, -1.0], [-2.0, 1.0], [2.0, 1.0], [2.0, -1.0]])
    _, size, heading = corners_to_boxes(corners)
    assert heading == math.pi
    np.testing.assert_array_equal(size, [4.0, 2.0])
    # A −0.0 y component is where atan2 returns −π.
    _, _, heading = corners_to_boxes(np.array([[-1.0, -0.0], [-1.0, -0.0], [1.0, 0.0], [1.0, 0.0]]))
    assert heading == math.pi


def test_corners_to_boxes_on_noisy_quadrilateral_is_close(rng):
    center, size, heading = _random_boxes(rng, 500)
    size = np.maximum(size, 1.0)
    noise = 1e-3
    corners = box_corners(center, size, heading) + rng.normal(scale=noise, size=(500, 4, 2))
    got_center, got_size, got_heading = corners_to_boxes(corners)
    np.testing.assert_allclose(got_center, center, atol=10 * noise)
    np.testing.assert_allclose(got_size, size, atol=10 * noise)
    assert np.max(np.abs(wrap_angle(got_heading - heading))) < 10 * noise


def test_box_centers(rng):
    center, size, heading = _random_boxes(rng, 200)
    np.testing.assert_allclose(box_centers(box_corners(center, size, heading)), center, atol=1e-12)


def test_mirror_corners_are_the_corners_of_the_mirrored_box(rng):
    center, size, heading = _random_boxes(rng, 200)
    mirrored_center = center * np.array([1.0, -1.0])
    expected = np.array(
        [_paper_corners(c, s[0], s[1], -h) for c, s, h in zip(mirrored_center, size, heading, strict=True)]
    )
    np.testing.assert_allclose(mirror_corners(box_corners(center, size, heading)), expected, atol=1e-12)
    corners = box_corners(center, size, heading)
    np.testing.assert_array_equal(mirror_corners(mirror_corners(corners)), corners)


def test_wrap_angle():
    values = np.array(
        [0.0, math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0, -7.0, 1e3, 2 * math.pi]
    )
    got = wrap_angle(values)
    assert np.all((got > -math.pi) & (got <= math.pi))
    np.testing.assert_allclose(np.cos(got), np.cos(values), atol=1e-12)
    np.testing.assert_allclose(np.sin(got), np.sin(values), atol=1e-12)
    assert got[1] == math.pi and got[2] == math.pi
    np.testing.assert_allclose(got[3:5], [-math.pi / 2, math.pi / 2], atol=1e-15)
    assert got[0] == 0.0
    # In-range values are untouched.
    inside = np.linspace(-math.pi + 1e-9, math.pi, 101)
    np.testing.assert_array_equal(wrap_angle(inside), inside)


def test_polygon_area_matches_shapely_and_ignores_orientation(rng):
    center, size, heading = _random_boxes(rng, 300)
    boxes = box_corners(center, size, heading)
    np.testing.assert_allclose(polygon_area(boxes), size[:, 0] * size[:, 1], rtol=1e-10)
    np.testing.assert_allclose(polygon_area(boxes[:, ::-1]), size[:, 0] * size[:, 1], rtol=1e-10)
    # Convex quadrilaterals from sorted angles (random quads could self-intersect).
    angles = np.sort(rng.uniform(0, 2 * math.pi, size=(300, 4)), axis=1)
    radius = rng.uniform(0.5, 3.0, size=(300, 4))
    quads = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=-1) + rng.normal(
        size=(300, 1, 2)
    )
    np.testing.assert_allclose(polygon_area(quads), polygon_area_shapely(quads), rtol=1e-10)


def test_flat_form_is_b1x_b1y_to_b4y(rng):
    center, size, heading = _random_boxes(rng, 7)
    corners = box_corners(center, size, heading).reshape(7, 1, 4, 2)
    flat = corners_to_flat(corners)
    assert flat.shape == (7, 1, 8)
    for k in range(4):
        np.testing.assert_array_equal(flat[..., 2 * k], corners[..., k, 0])
        np.testing.assert_array_equal(flat[..., 2 * k + 1], corners[..., k, 1])
    np.testing.assert_array_equal(flat_to_corners(flat), corners)


def test_empty_inputs():
    empty2 = np.zeros((0, 2))
    assert box_corners(empty2, empty2, np.zeros(0)).shape == (0, 4, 2)
    assert decode_relative(empty2, np.zeros(0), empty2, empty2, empty2).shape == (0, 4, 2)
    assert all(
        out.shape == (0, 2) for out in encode_relative(empty2, np.zeros(0), empty2, empty2, np.zeros(0))
    )
    center, size, heading = corners_to_boxes(np.zeros((0, 4, 2)))
    assert center.shape == (0, 2) and size.shape == (0, 2) and heading.shape == (0,)
    assert box_centers(np.zeros((0, 4, 2))).shape == (0, 2)
    assert polygon_area(np.zeros((0, 4, 2))).shape == (0,)
    assert corners_to_flat(np.zeros((0, 4, 2))).shape == (0, 8)
    assert flat_to_corners(np.zeros((0, 8))).shape == (0, 4, 2)
    assert mirror_corners(np.zeros((0, 4, 2))).shape == (0, 4, 2)
    assert wrap_angle(np.zeros(0)).shape == (0,)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_is_preserved(rng, dtype):
    center, size, heading = (x.astype(dtype) for x in _random_boxes(rng, 10))
    corners = box_corners(center, size, heading)
    assert corners.dtype == dtype
    assert box_corners(center, size, 0.5).dtype == dtype  # a Python float does not upcast
    assert decode_relative(center, heading, center, center, size).dtype == dtype
    assert all(out.dtype == dtype for out in encode_relative(center, heading, center, size, heading))
    assert all(out.dtype == dtype for out in corners_to_boxes(corners))
    assert box_centers(corners).dtype == dtype
    assert mirror_corners(corners).dtype == dtype
    assert polygon_area(corners).dtype == dtype
    assert wrap_angle(heading * 3).dtype == dtype


def test_float32_corners_agree_with_float64(rng):
    center, size, heading = _random_boxes(rng, 100)
    got = box_corners(center.astype(np.float32), size.astype(np.float32), heading.astype(np.float32))
    np.testing.assert_allclose(got, box_corners(center, size, heading), atol=1e-4)


def test_integer_input_gives_float64():
    assert box_corners([0, 0], [4, 2], 0).dtype == np.float64


@pytest.mark.parametrize(
    "call",
    [
        lambda: box_corners(np.zeros((3, 3)), np.ones((3, 2)), np.zeros(3)),
        lambda: box_corners(np.zeros((3, 2)), np.ones((3,)), np.zeros(3)),
        lambda: decode_relative(
            np.zeros((3, 2)), np.zeros(3), np.zeros((3, 1)), np.ones((3, 2)), np.ones((3, 2))
        ),
        lambda: encode_relative(
            np.zeros((3, 2)), np.zeros(3), np.zeros((3, 2)), np.ones((3, 4)), np.zeros(3)
        ),
        lambda: corners_to_boxes(np.zeros((3, 8))),
        lambda: box_centers(np.zeros((3, 3, 2))),
        lambda: polygon_area(np.zeros((3, 4))),
        lambda: corners_to_flat(np.zeros((3, 8))),
        lambda: flat_to_corners(np.zeros((3, 4, 2))),
    ],
)
def test_bad_shapes_raise_value_error(call):
    with pytest.raises(ValueError, match="shape"):
        call()


def test_wrap_angle_never_gives_minus_pi_for_an_angle_just_past_pi() -> None:
    # π − a is a tiny negative number whose np.mod rounds up to 2π: −π without the correction
    above = np.nextafter(math.pi, 4.0)
    assert wrap_angle(above) == math.pi
    near = np.array(
        [above, np.nextafter(-math.pi, -4.0), 3 * math.pi, -3 * math.pi, np.nextafter(3 * math.pi, 10)]
    )
    wrapped = wrap_angle(near)
    assert np.all((wrapped > -math.pi) & (wrapped <= math.pi)), wrapped
