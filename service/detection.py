"""Detections as the service returns them (**contract**, DESIGN.md) and their JSON form.

A :class:`Detection` is one object: a BEV box from the network and post-processing, plus the z and
h measured from its member points (:class:`service.model_metadata.HeightRule`). Units: metres,
radians (LiDAR frame: x forward, y left, z up; heading counter-clockwise from +x, in (−π, π]).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.boxes import corners_to_boxes
from service.model_metadata import HeightRule
from service.postprocess import RawDetections

__all__ = ["Detection", "DetectionResult", "Timings", "detections_from_raw", "member_heights"]


@dataclass(frozen=True)
class Detection:
    """One detected object.

    label: class name. score: the likelihood α/(2σ) (1/m; higher is better, the ranking key), times
    ``probability`` when the model's post-processing sets ``probability_score``.
    probability: mean class probability of the member pixels. center: (x, y) metres. z: the box's
    vertical centre, metres. size: (l, w, h) metres. heading: radians. corners: the four BEV corners
    ``((x, y) × 4)`` in :mod:`service.boxes` order. sigma: the paper's σ of a corner (metres),
    after NMS: the scale of the Laplace distribution the network predicts per corner coordinate, whose
    standard deviation is √2·σ. variance: sigma² (the Laplace's variance is 2σ²). component: the
    mixture component k it came from. num_points: the range-image pixels (one LiDAR point each) of its
    cluster.
    """

    label: str
    score: float
    probability: float
    center: tuple[float, float]
    z: float
    size: tuple[float, float, float]
    heading: float
    corners: tuple[tuple[float, float], ...]
    sigma: float
    variance: float
    component: int
    num_points: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (plain floats, ints, strings and lists)."""
        return {
            "label": self.label,
            "score": self.score,
            "probability": self.probability,
            "center": list(self.center),
            "z": self.z,
            "size": list(self.size),
            "heading": self.heading,
            "corners": [list(c) for c in self.corners],
            "sigma": self.sigma,
            "variance": self.variance,
            "component": self.component,
            "num_points": self.num_points,
        }


@dataclass(frozen=True)
class Timings:
    """Where the time of one detect call went, milliseconds (wall clock).

    decode: parsing the sweep (0 when the caller passed a parsed sweep); range_image; network (the ONNX
    run; for a batch, the whole batch's run); postprocess (threshold to NMS and the detections); total:
    everything, decode included.
    """

    decode: float
    range_image: float
    network: float
    postprocess: float
    total: float

    def to_dict(self) -> dict[str, float]:
        return {
            "decode_ms": self.decode,
            "range_image_ms": self.range_image,
            "network_ms": self.network,
            "postprocess_ms": self.postprocess,
            "total_ms": self.total,
        }


@dataclass(frozen=True)
class DetectionResult:
    """The detections of one sweep, sorted by score (descending), with how they were made."""

    detections: tuple[Detection, ...]
    timings: Timings
    ring_method: str
    num_points: int
    #: per class name, the score floor the detections were kept at (1/m; the model's, raised by the
    #: caller's ``min_scores``); a class absent had none
    score_floors: Mapping[str, float] = field(default_factory=dict)
    #: post-processing stopped at the model's ``max_detections``: the list is full, and a box beyond it
    #: might have passed too (score floors, ``min_scores``, leave fewer boxes to compete for it); with
    #: surround, some quarter's list was (each quarter keeps up to ``max_detections``, and only its own)
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "detections": [d.to_dict() for d in self.detections],
            "truncated": self.truncated,
            "timings": self.timings.to_dict(),
            "ring_method": self.ring_method,
            "num_points": self.num_points,
        }


def member_heights(
    z: np.ndarray, indptr: np.ndarray, label: np.ndarray, rule: HeightRule
) -> tuple[np.ndarray, np.ndarray]:
    """Vertical centre and height of each detection from its member points' z (see :class:`HeightRule`).

    z: float[P] metres, the member points' heights, detection after detection; indptr: int64[M+1]
    (detection i owns ``z[indptr[i]:indptr[i+1]]``, at least one point each); label: int64[M] class
    indices into ``rule.min_height``. Returns (centre float64[M], height float64[M]) in metres;
    M = 0 gives two empty arrays.
    """
    m = int(label.shape[0])
    if m == 0:
        return np.empty(0), np.empty(0)
    indptr = np.asarray(indptr, dtype=np.int64)
    start, count = indptr[:-1], np.diff(indptr)
    # One sort for all detections (by detection, then z) instead of a np.percentile call each: the
    # per-call overhead was 10 ms for 100 detections. The percentile is numpy's default ("linear"):
    # the value at rank q·(n−1) of the sorted members, interpolated between its two neighbours.
    owner = np.repeat(np.arange(m), count)
    zs = np.asarray(z, dtype=np.float64)[np.lexsort((z, owner))]
    rank = rule.bottom_percentile / 100.0 * (count - 1)
    below = np.floor(rank).astype(np.int64)
    above = np.minimum(below + 1, count - 1)
    low, high = zs[start + below], zs[start + above]
    percentile = low + (high - low) * (rank - below)
    top = zs[start + count - 1]
    bottom = np.minimum(percentile, top - np.asarray(rule.min_height, dtype=np.float64)[label])
    return 0.5 * (top + bottom), top - bottom


def detections_from_raw(
    raw: RawDetections,
    point_index: np.ndarray,
    points: np.ndarray,
    class_names: tuple[str, ...],
    rule: HeightRule,
) -> tuple[Detection, ...]:
    """Turn post-processing output into :class:`Detection` objects.

    raw: one image's :class:`RawDetections`; point_index: int64[H, W] the range image's pixel → point
    index (every member pixel holds a point); points: float32[N, 4] the sweep's points; class_names:
    the C classes of ``raw.label``. Returns the detections in ``raw``'s order (score, descending); an
    empty ``raw`` gives ``()``.
    """
    if len(raw) == 0:
        return ()
    member_points = point_index.reshape(-1)[raw.member_pixels]
    z_centre, height = member_heights(points[member_points, 2], raw.member_indptr, raw.label, rule)
    center, size, heading = corners_to_boxes(raw.corners)
    out = []
    for i in range(len(raw)):
        sigma = float(raw.sigma[i])
        out.append(
            Detection(
                label=class_names[int(raw.label[i])],
                score=float(raw.score[i]),
                probability=float(raw.probability[i]),
                center=(float(center[i, 0]), float(center[i, 1])),
                z=float(z_centre[i]),
                size=(float(size[i, 0]), float(size[i, 1]), float(height[i])),
                heading=float(heading[i]),
                corners=tuple((float(x), float(y)) for x, y in raw.corners[i]),
                sigma=sigma,
                variance=sigma * sigma,
                component=int(raw.component[i]),
                num_points=int(raw.num_points[i]),
            )
        )
    return tuple(out)
