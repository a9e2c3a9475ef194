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

The class probabilities, and every output of a K_c = 1 class, are then mirror-symmetric: a sweep and its
mirror image give each other's outputs, mirrored, up to float rounding. Their detections of those classes
mirror each other too, but for what post-processing itself does not mirror: a point on a mean-shift bin
edge, and the cap on detections per image, which the vehicles share.

Mirroring the sweep in y (y → −y) mirrors its range image: columns reversed and the azimuth channel
negated (``tests/model_export/test_dataset.py``), exactly but for points within float32 rounding of a column
boundary, whose bin is not mirror-symmetric (5–50 of a real KITTI frame's pixels differ). The network decodes
its boxes with each pixel's own point, so the mirror image's corners are those of the mirrored points' boxes:
mirrored back with :func:`service.boxes.mirror_corners` and their columns reversed, they are boxes of the
image's own pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.range_image import CHANNELS

__all__ = ["flip_average", "mirror_corner_planes", "mirror_images"]

_AZIMUTH = CHANNELS.index("azimuth")
#: the flat corner planes [b1x, b1y, b2x, b2y, b3x, b3y, b4x, b4y] the mirror's come from, in its order
_MIRRORED_PLANES = [2, 3, 0, 1, 6, 7, 4, 5]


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
    # One gather instead of per-pixel corner arrays: the mirror's b1, b2, b3, b4 are b2, b1, b4, b3 with y
    # negated (service.boxes.mirror_corners), and y is every odd plane.
    mirrored = corners[..., _MIRRORED_PLANES, :, ::-1]
    mirrored[..., 1::2, :, :] *= -1
    return mirrored


def flip_average(
    outputs: Sequence[np.ndarray], mirrored: Sequence[np.ndarray], components_per_class: Sequence[int]
) -> list[np.ndarray]:
    """The flip-averaged outputs (module docstring) of a batch of images, written into ``outputs``.

    outputs: the network's four outputs for B images (class_probs float32[B, C+1, H, W], corners
    float32[B, C, K, 8, H, W] metres, log_sigma float32[B, C, K, H, W] log metres, mixture_weights
    float32[B, C, K, H, W]; DESIGN.md's ONNX order), which receive the averages in place and are
    returned (the Detector's own buffers, fresh from each run: a copy of the corners alone would cost
    more than the averaging); mirrored: its four outputs for their :func:`mirror_images`, in the same
    image order, only read; components_per_class: K_c per class (a class with K_c = 1 has its boxes
    averaged). B = 0 is an empty batch.
    """
    for own, other in zip(outputs, mirrored, strict=True):
        if own.shape != other.shape:
            raise ValueError(f"outputs of shape {own.shape} and mirrored outputs of shape {other.shape}")
    probs, corners, log_sigma, weights = outputs
    if len(components_per_class) != corners.shape[1]:
        raise ValueError(
            f"components_per_class has {len(components_per_class)} classes, the corners {corners.shape[1]}"
        )
    # Only what is averaged is mirrored back: the vehicles' corners are most of the outputs' bytes.
    probs += mirrored[0][..., ::-1]
    probs *= 0.5
    for c, k in enumerate(components_per_class):
        if k == 1:
            corners[:, c] += mirror_corner_planes(mirrored[1][:, c])
            corners[:, c] *= 0.5
            for average, other in ((log_sigma, mirrored[2]), (weights, mirrored[3])):
                average[:, c] += other[:, c, ..., ::-1]
                average[:, c] *= 0.5
    return [probs, corners, log_sigma, weights]
