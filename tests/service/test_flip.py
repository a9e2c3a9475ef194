"""Flip averaging (`service.flip`): each op against a pixel-by-pixel reference on random inputs (and an
empty batch), and the Detector with `flip_average` against two plain network runs, mirror-symmetric by
construction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.flip import flip_average, mirror_corner_planes, mirror_images
from service.range_image import CHANNELS

K = (3, 1, 1)  # components per class, as the shipped model and the tiny test models


def _outputs(rng: np.random.Generator, b: int, h: int = 3, w: int = 7) -> list[np.ndarray]:
    c, k = len(K), max(K)
    return [
        rng.uniform(0, 1, (b, c + 1, h, w)).astype(np.float32),
        rng.normal(0, 20, (b, c, k, 8, h, w)).astype(np.float32),
        rng.normal(0, 1, (b, c, k, h, w)).astype(np.float32),
        rng.uniform(0, 1, (b, c, k, h, w)).astype(np.float32),
    ]


def _mirror_outputs(outputs: list[np.ndarray]) -> list[np.ndarray]:
    """The network's four outputs for mirror images mapped onto the images' own pixels and frame: columns
    reversed in all four, the corners mirrored too."""
    probs, corners, log_sigma, weights = outputs
    return [probs[..., ::-1], mirror_corner_planes(corners), log_sigma[..., ::-1], weights[..., ::-1]]


def _mirrored_box(flat: list[float]) -> list[float]:
    """One box's 8 corner values mirrored by hand: y negated, front-left b1 ↔ front-right b2, b3 ↔ b4."""
    b1, b2, b3, b4 = ((flat[2 * i], -flat[2 * i + 1]) for i in range(4))
    return [*b2, *b1, *b4, *b3]


def test_mirror_images_reverses_columns_and_negates_azimuth(rng):
    images = rng.normal(size=(2, 5, 3, 6)).astype(np.float32)
    copy = images.copy()
    mirrored = mirror_images(images)
    np.testing.assert_array_equal(images, copy)  # the input is not written to
    w = images.shape[-1]
    for b in range(2):
        for ch, name in enumerate(CHANNELS):
            for row in range(3):
                for col in range(w):
                    sign = -1.0 if name == "azimuth" else 1.0
                    assert mirrored[b, ch, row, col] == sign * images[b, ch, row, w - 1 - col]
    np.testing.assert_array_equal(mirror_images(mirrored), images)
    assert mirrored.dtype == np.float32 and mirrored.flags.c_contiguous
    assert mirror_images(np.zeros((0, 5, 3, 6), np.float32)).shape == (0, 5, 3, 6)


def test_mirror_corner_planes_mirrors_every_pixels_box(rng):
    planes = rng.normal(0, 10, (2, 8, 3, 5)).astype(np.float32)
    mirrored = mirror_corner_planes(planes)
    for b in range(2):
        for row in range(3):
            for col in range(5):
                expected = _mirrored_box(list(planes[b, :, row, 4 - col]))
                np.testing.assert_array_equal(mirrored[b, :, row, col], np.float32(expected))
    np.testing.assert_array_equal(mirror_corner_planes(mirrored), planes)
    assert mirrored.dtype == np.float32
    assert mirror_corner_planes(np.zeros((0, 8, 3, 5), np.float32)).shape == (0, 8, 3, 5)


def test_flip_average_matches_a_pixel_by_pixel_reference(rng):
    given, mirrored = _outputs(rng, 2), _outputs(rng, 2)
    own, copies = [o.copy() for o in given], [o.copy() for o in mirrored]
    probs, corners, log_sigma, weights = flip_average(given, mirrored, K)
    assert all(a is b for a, b in zip((probs, corners, log_sigma, weights), given, strict=True))  # in place
    for before, after in zip(copies, mirrored, strict=True):
        np.testing.assert_array_equal(before, after)  # the mirror image's outputs are only read
    _, c, k, _, h, w = own[1].shape
    for b in range(2):
        for row in range(h):
            for col in range(w):
                other = w - 1 - col  # the pixel of the mirror image that sees this pixel's point
                for p in range(c + 1):
                    expected = 0.5 * (own[0][b, p, row, col] + mirrored[0][b, p, row, other])
                    assert probs[b, p, row, col] == pytest.approx(expected, rel=1e-6)
                for cls in range(c):
                    for comp in range(k):
                        box = own[1][b, cls, comp, :, row, col]
                        sigma = own[2][b, cls, comp, row, col]
                        weight = own[3][b, cls, comp, row, col]
                        if (
                            K[cls] == 1
                        ):  # averaged with the mirror image's box of the same point, mirrored back
                            box = 0.5 * (
                                box
                                + np.float32(_mirrored_box(list(mirrored[1][b, cls, comp, :, row, other])))
                            )
                            sigma = 0.5 * (sigma + mirrored[2][b, cls, comp, row, other])
                            weight = 0.5 * (weight + mirrored[3][b, cls, comp, row, other])
                        np.testing.assert_allclose(
                            corners[b, cls, comp, :, row, col], box, rtol=1e-6, atol=1e-5
                        )
                        assert log_sigma[b, cls, comp, row, col] == pytest.approx(sigma, rel=1e-6, abs=1e-7)
                        assert weights[b, cls, comp, row, col] == pytest.approx(weight, rel=1e-6, abs=1e-7)
    assert [o.dtype for o in (probs, corners, log_sigma, weights)] == [np.float32] * 4


def test_flip_average_is_mirror_symmetric(rng):
    """Averaging (A, mirror of B) and averaging (B, mirror of A) give mirror images of each other: the
    probabilities and the single-component classes' outputs, not the vehicles' components."""
    a, b = _outputs(rng, 1), _outputs(rng, 1)
    ab = flip_average([o.copy() for o in a], b, K)
    ba_back = _mirror_outputs(flip_average([o.copy() for o in b], a, K))
    np.testing.assert_allclose(ab[0], ba_back[0], rtol=1e-6)
    for i in (1, 2, 3):
        np.testing.assert_allclose(ab[i][:, 1:], ba_back[i][:, 1:], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(ab[i][:, 0], a[i][:, 0])  # vehicles (K = 3): their own


def test_flip_average_empty_batch_and_bad_shapes(rng):
    empty = _outputs(rng, 0)
    out = flip_average(empty, empty, K)
    assert [o.shape for o in out] == [o.shape for o in empty]
    with pytest.raises(ValueError, match="mirrored outputs of shape"):
        flip_average(_outputs(rng, 1), _outputs(rng, 2), K)
    with pytest.raises(ValueError, match="components_per_class has 2 classes, the corners 3"):
        flip_average(_outputs(rng, 1), _outputs(rng, 1), (3, 1))


def _mirrored_sweep(sweep):
    points = sweep.points.copy()
    points[:, 1] = -points[:, 1]
    return dataclasses.replace(sweep, points=points)


def test_detector_flip_average_is_two_network_runs_averaged(flip_tiny_model_path, builtin_sweep):
    """`DetectorSettings(flip_average=True)`: the outputs are `flip_average` of the plain detector's outputs
    for the image and for its mirror image; on a sweep and its mirror sweep they are mirror images of each
    other (a simulated sweep carries its ring field, so its mirror's image is the flipped image); detect and
    detect_batch run on them."""
    from service.detector import Detector, DetectorSettings

    model_path = flip_tiny_model_path
    plain = Detector(model_path, settings=DetectorSettings(intra_op_threads=1))
    flipped = Detector(model_path, settings=DetectorSettings(intra_op_threads=1, flip_average=True))
    assert not DetectorSettings().flip_average
    sweep = builtin_sweep
    image, averaged = flipped.network_outputs(sweep)
    _, own = plain.network_outputs(sweep)
    _, other = plain.network_outputs(_mirrored_sweep(sweep))
    for got, expected in zip(averaged, flip_average([o.copy() for o in own], other, K), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert not np.allclose(averaged[0], own[0], atol=1e-3), "the tiny model is not symmetric already"

    _, of_mirror = flipped.network_outputs(_mirrored_sweep(sweep))
    back = _mirror_outputs(of_mirror)
    np.testing.assert_allclose(back[0], averaged[0], rtol=1e-5, atol=1e-6)
    for i in (1, 2, 3):
        np.testing.assert_allclose(back[i][:, 1:], averaged[i][:, 1:], rtol=1e-4, atol=1e-4)

    single = flipped.detect(sweep)
    assert single.detections == flipped.detections_from_outputs(averaged, image, sweep)
    together = flipped.detect_batch([sweep, _mirrored_sweep(sweep)])[0].detections
    assert len(single.detections) > 0 and len(together) == len(single.detections)
    for a, b in zip(together, single.detections, strict=True):  # a batch of 4 images, not 2: rounding
        assert (a.label, a.component, a.num_points) == (b.label, b.component, b.num_points)
        assert a.score == pytest.approx(b.score, rel=1e-4)
        np.testing.assert_allclose(a.corners, b.corners, atol=1e-4)
