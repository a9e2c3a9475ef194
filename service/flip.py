"""Flip averaging: the network on a range image and on its mirror image, its outputs averaged.

A trained LaserNet is not mirror-symmetric: its stride-2 width convolutions make it not mirror-equivariant by
construction, and training on random flips makes it symmetric only in expectation. The shipped weights find
pedestrians less well in a scene mirrored left to right than in the scene (BENCHMARKS.md "Mirror symmetry").
Flip averaging runs the network on each range image and on its mirror image in one batch (so the network
costs twice as much), maps the mirror image's outputs back onto the image's pixels and frame, and averages:

- the class probabilities of every class;
- for a class with one mixture component (K_c = 1), its corners, log σ and mixture weight too;
- a class with K_c > 1 keeps its own corners, log σ and weights: the mirror does not map component k to
  component k (in the shipped weights it swaps the vehicles' components 0 and 1), and in a probe on the
  shipped weights averaging the vehicles' boxes, paired either way, cost vehicle AP (issue 4's note of
  2026-12-24).

The class probabilities, and every output of a K_c = 1 class, are then exactly mirror-symmetric: the sweep and
its mirror image give mirrored detections of those classes (up to float rounding).

Mirroring the sweep in y (y → −y) mirrors its range image exactly: columns reversed and the azimuth channel
negated (``tests/model_export/test_dataset.py``). The network decodes its boxes with each pixel's own point,
so the mirror image's corners are those of the mirrored points' boxes: mirrored back with
:func:`service.boxes.mirror_corners` and their columns reversed, they are boxes of the image's own pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.boxes import corners_to_flat, flat_to_corners, mirror_corners
from service.range_image import CHANNELS

__all__ = ["flip_average", "mirror_corner_planes", "mirror_images", "mirror_outputs"]

_AZIMUTH = CHANNELS.index("azimuth")


def mirror_images(images: np.ndarray) -> np.ndarray:
    """float32[..., 5, H, W] range images → those of the sweeps mirrored in y: columns reversed, azimuth
    negated (the other channels, and so the mask, are only reversed). Its own inverse."""
    mirrored = np.ascontiguousarray(images[..., ::-1])
    mirrored[..., _AZIMUTH, :, :] *= -1
    return mirrored


def mirror_corner_planes(corners: np.ndarray) -> np.ndarray:
    """float[..., 8, H, W] BEV corner planes (``service.boxes`` order, metres) → those of the mirrored
    image: columns reversed, every pixel's box mirrored (:func:`service.boxes.mirror_corners`). Its own
    inverse."""
    per_pixel = flat_to_corners(np.moveaxis(corners[..., ::-1], -3, -1))  # [..., H, W, 4, 2]
    mirrored = np.moveaxis(corners_to_flat(mirror_corners(per_pixel)), -1, -3)
    return np.ascontiguousarray(mirrored, dtype=corners.dtype)


def mirror_outputs(outputs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The network's four outputs for mirror images → the same outputs on the images' own pixels and frame.

    outputs: (class_probs float32[B, C+1, H, W], corners float32[B, C, K, 8, H, W] metres, log_sigma
    float32[B, C, K, H, W] log metres, mixture_weights float32[B, C, K, H, W]), DESIGN.md's ONNX order.
    Columns are reversed in all four; the corners are mirrored too. Its own inverse.
    """
    probs, corners, log_sigma, weights = outputs
    return [
        np.ascontiguousarray(probs[..., ::-1]),
        mirror_corner_planes(corners),
        np.ascontiguousarray(log_sigma[..., ::-1]),
        np.ascontiguousarray(weights[..., ::-1]),
    ]


def flip_average(
    outputs: Sequence[np.ndarray], mirrored: Sequence[np.ndarray], components_per_class: Sequence[int]
) -> list[np.ndarray]:
    """The flip-averaged outputs (module docstring) of a batch of images.

    outputs: the network's four outputs for B images (:func:`mirror_outputs` gives the shapes); mirrored:
    its four outputs for their :func:`mirror_images`, in the same image order; components_per_class: K_c per
    class (a class with K_c = 1 has its boxes averaged). Returns four new arrays of ``outputs``' shapes and
    dtypes; B = 0 gives empty arrays.
    """
    back = mirror_outputs(mirrored)
    for own, other in zip(outputs, back, strict=True):
        if own.shape != other.shape:
            raise ValueError(f"outputs of shape {own.shape} and mirrored outputs of shape {other.shape}")
    probs, corners, log_sigma, weights = (np.array(o, copy=True) for o in outputs)
    if len(components_per_class) != corners.shape[1]:
        raise ValueError(
            f"components_per_class has {len(components_per_class)} classes, the corners {corners.shape[1]}"
        )
    probs = (0.5 * (probs + back[0])).astype(outputs[0].dtype)
    for c, k in enumerate(components_per_class):
        if k == 1:
            for average, other in ((corners, back[1]), (log_sigma, back[2]), (weights, back[3])):
                average[:, c] = 0.5 * (average[:, c] + other[:, c])
    return [probs, corners, log_sigma, weights]
