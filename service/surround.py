"""Surround detection: a model trained on the front 90° sees all around, one quarter at a time.

The shipped models take the front range image (azimuth [−45°, +45°), KITTI's labelled view), so a
360° sweep gets boxes in that quarter only. The sensor spins, so every quarter of a sweep looks to it
like a front quarter once the sweep is turned to face it: quarter k (centred on azimuth k·90°,
counter-clockwise, k = 0 front, 1 left, 2 back, 3 right) is the front quarter of the sweep turned by
−k·90°. Surround detection runs the network on the four turned sweeps in one batch, keeps each turn's
boxes whose centre lies in its front quarter (each object once: the quarter its centre is in, as the
front model was trained to own objects) and turns them back by +k·90°. An object across the edge between
two quarters can be found from both sides, each box centred on its own side of the edge: of two boxes of
one class from different quarters that overlap by more than the post-processing's NMS tolerates, the less
likely one is dropped (:func:`seam_tolerance`).

Why not one 360° image through the same network: it is fully convolutional along the width, so it runs,
but its azimuth input channel then holds values it never saw in training, and outside the front quarter
it finds next to nothing (vehicle AP@40 0–4.1 against 23.8–49.9 turned, BENCHMARKS.md "Surround detection").

Turns by multiples of 90° are exact in floating point (x, y swap and change sign), so a box turned back is
where its turned copy was. The front quarter is the sweep as it came, with the laser ids the plain detector
finds, so its boxes are the plain detector's, but for seam duplicates dropped in favour of a more likely box
from a neighbouring quarter, wherever the execution provider computes each image of a batch as it computes
it alone (onnxruntime's CPU provider does, which the tests check; a GPU provider may pick other kernels for a
batch of four).

                 +x (forward)
                   ▲   quarter 0: front
        quarter 1  │
          left     │      quarter 3: right
        +y ◄───────┼────────
                   │
                     quarter 2: back
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from service.boxes import rotated_iou_bev
from service.detection import Detection
from service.nms import NmsMode, tolerated_iou
from service.postprocess import PostprocessConfig
from service.range_image import RowMode
from service.rings import recover_rings, returns_of
from service.sensor import SensorModel
from service.sweep import Sweep

__all__ = [
    "QUARTERS",
    "SeamTolerance",
    "in_front_quarter",
    "merge_quarters",
    "seam_tolerance",
    "turn_detection",
    "turn_points",
    "turn_xy",
]

#: The IoU above which the less likely of two boxes (the second argument) of one class, found from two
#: quarters, is the same object seen twice.
SeamTolerance = Callable[[Detection, Detection], float]

#: The quarters in the order their turned sweeps are batched: front, left, back, right.
QUARTERS = (0, 1, 2, 3)


def turn_xy(x: Any, y: Any, quarter_turns: int) -> tuple[Any, Any]:
    """(x, y) turned counter-clockwise about z by ``quarter_turns`` × 90° (any integer; negative turns
    clockwise), exactly: the coordinates swap and change sign. x, y: floats or arrays of any one shape
    (metres); the result is of the same kind."""
    k = quarter_turns % 4
    if k == 0:
        return x, y
    if k == 1:
        return -y, x
    if k == 2:
        return -x, -y
    return y, -x


def turn_corners(xy: np.ndarray, quarter_turns: int) -> np.ndarray:
    """BEV points (corners of boxes, say) turned counter-clockwise about z by ``quarter_turns`` × 90°,
    exactly (:func:`turn_xy`). xy: float[..., 2] (x, y last; metres, any leading shape, empty included).
    Returns a new float64[..., 2] array."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack(turn_xy(xy[..., 0], xy[..., 1], quarter_turns), axis=-1)


def turn_points(points: np.ndarray, quarter_turns: int) -> np.ndarray:
    """The points turned counter-clockwise about z by ``quarter_turns`` × 90° (any integer; negative
    turns clockwise): x and y swap and change sign, exactly; the other columns (z, intensity, ...) are
    kept.

    points: float32[N, C] (C ≥ 2, x and y first; metres). Returns a new float32[N, C] array (N = 0
    gives an empty one).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 2:
        raise ValueError(f"points must be [N, C >= 2], got shape {points.shape}")
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, 0], out[:, 1] = turn_xy(points[:, 0], points[:, 1], quarter_turns)
    return out


def turned_sweeps(
    sweep: Sweep,
    sensor: SensorModel,
    row_mode: RowMode,
    *,
    ring_method: str = "auto",
    quarters: Sequence[int] = QUARTERS,
) -> tuple[list[Sweep], str]:
    """The sweep turned by −k quarters for each k of ``quarters`` (quarter k then faces forward), and how
    the laser ids were found (``field``, ``order``, ``geometry``; ``none`` for uniform rows, which need
    none).

    The ids are found once, on the sweep as it came, and travel with each turned copy as its ring field:
    recovering them from the point order depends on where a ring starts, which a turn moves. Build the
    copies' range images with ``ring_method="field"`` (or, for uniform rows without a ring field, any).

    Raises what :func:`service.rings.recover_rings` raises for ``ring_method``.
    """
    if row_mode is RowMode.UNIFORM:  # rows by elevation: no laser ids needed
        ring, method = sweep.ring, "none"
    else:
        # The returns alone, as the range image takes them: no-return placeholders at the origin
        # break the ring order the ids are recovered from. They keep id 0, and the image drops them.
        returns = returns_of(sweep.points)
        points = sweep.points if returns is None else sweep.points[returns]
        given = sweep.ring if sweep.ring is None or returns is None else sweep.ring[returns]
        laser, method = recover_rings(points[:, :3], method=ring_method, ring=given, sensor=sensor)
        if returns is None:
            ring = laser.astype(np.int16)
        else:
            ring = np.zeros(sweep.num_points, dtype=np.int16)
            ring[returns] = laser
    return [Sweep(points=turn_points(sweep.points, -k), ring=ring) for k in quarters], method


def _wrap(angle: float) -> float:
    """An angle in (−π, π]."""
    wrapped = math.remainder(angle, 2 * math.pi)  # [−π, π]
    return math.pi if wrapped <= -math.pi else wrapped


def turn_detection(detection: Detection, quarter_turns: int) -> Detection:
    """``detection`` turned counter-clockwise about the sensor's z axis by ``quarter_turns`` × 90°: its
    centre and corners (metres) turned, its heading (radians) advanced and wrapped to (−π, π]; size, z,
    σ, scores and counts unchanged."""
    k = quarter_turns % 4
    if k == 0:
        return detection
    return replace(
        detection,
        center=turn_xy(*detection.center, k),
        corners=tuple(turn_xy(x, y, k) for x, y in detection.corners),
        heading=_wrap(detection.heading + k * math.pi / 2),
    )


def in_front_quarter(x: float, y: float) -> bool:
    """Whether a BEV point (metres, sensor frame) lies in the front quarter, azimuth [−45°, +45°) (the
    front range image's interval). The four quarters' tests, each in its turned frame, split the plane
    exactly; the sensor's own position (0, 0) has no azimuth and is in none (:func:`quarter_of` gives it
    to the front)."""
    return x > 0 and -x <= y < x


def quarter_of(xy: np.ndarray) -> np.ndarray:
    """The quarter (:data:`QUARTERS`: 0 front, 1 left, 2 back, 3 right) of each BEV point: the k whose
    turned frame (the point turned by −k·90°) has it in the front quarter (:func:`in_front_quarter`), the
    sensor's own position the front's.

    xy: float[..., 2] metres, sensor frame. Returns int64[...] (an empty input gives an empty array).
    """
    xy = np.asarray(xy, dtype=np.float64)
    x, y = xy[..., 0], xy[..., 1]
    quarter = np.zeros(x.shape, dtype=np.int64)  # the front, and the origin
    for k in QUARTERS[1:]:
        u, v = turn_xy(x, y, -k)  # the front test in quarter k's turned frame
        quarter[(u > 0) & (-u <= v) & (v < u)] = k
    return quarter


def seam_tolerance(config: PostprocessConfig) -> SeamTolerance:
    """The post-processing's own NMS rule for two boxes from different quarters: the adaptive NMS's
    tolerated IoU t(σ₁, σ₂) with the class's mean width (paper §3.6; the hard and the soft variant alike: a
    box seen twice is one object, not a box whose σ is wrong), or the fixed threshold for ``fixed`` and
    Soft-NMS (``soft``, which has no threshold of its own)."""
    if config.nms in (NmsMode.FIXED, NmsMode.SOFT):
        threshold = config.fixed_iou_threshold
        return lambda kept, other: threshold
    widths = dict(zip(config.class_names, config.mean_widths, strict=True))
    return lambda kept, other: float(tolerated_iou(kept.sigma, other.sigma, widths[kept.label]))


def merge_quarters(
    per_quarter: Sequence[Sequence[Detection]], tolerance: SeamTolerance | None = None
) -> tuple[Detection, ...]:
    """The surround detections of one sweep from its turned sweeps' detections.

    per_quarter: for k = 0..3 (:data:`QUARTERS`), the detections of the sweep turned by −k·90°, in that
    turned frame. Each keeps those whose centre is in its front quarter (:func:`in_front_quarter`), turned
    back by +k·90°. tolerance: when given, a box whose BEV IoU with a more likely kept box of its class
    from another quarter exceeds ``tolerance(kept, box)`` is dropped (the same object found from both sides
    of a quarter's edge; :func:`seam_tolerance`); None keeps every box. Returns them sorted by score,
    highest first (a stable sort: equal scores keep quarter order). No bound of its own: each quarter's
    list is bounded by the post-processing's ``max_detections``, as the plain detector's is, so the front
    quarter's boxes are the plain detector's but for seam duplicates (one shared bound would drop the
    front's weaker boxes for the other quarters' stronger ones).
    """
    if len(per_quarter) != len(QUARTERS):
        raise ValueError(f"need one detection list per quarter ({len(QUARTERS)}), got {len(per_quarter)}")
    kept: list[tuple[Detection, int]] = []
    for k, detections in zip(QUARTERS, per_quarter, strict=True):
        if not detections:
            continue
        # in quarter k's own frame, the front is its quarter
        front = quarter_of(np.array([d.center for d in detections], dtype=np.float64)) == 0
        if k != 0:
            front &= np.array([d.center != (0.0, 0.0) for d in detections])  # the sensor: the front's
        kept += [(turn_detection(d, k), k) for d, mine in zip(detections, front, strict=True) if mine]
    kept.sort(key=lambda item: -item[0].score)
    boxes = [d for d, _ in kept]
    if tolerance is None or len(boxes) < 2:
        return tuple(boxes)
    dropped = _seam_duplicates(boxes, np.array([k for _, k in kept]), tolerance)
    return tuple(d for d, gone in zip(boxes, dropped, strict=True) if not gone)


def _seam_duplicates(boxes: Sequence[Detection], quarter: np.ndarray, tolerance: SeamTolerance) -> np.ndarray:
    """bool[N]: the boxes (sorted by score) that a more likely kept box of their class from another quarter
    overlaps beyond ``tolerance``. Two boxes each inside its own quarter's (closed, convex) wedge cannot
    overlap, so only the pairs with a box that crosses its quarter's edge (a corner in another quarter) are
    compared: a few of the hundreds of boxes."""
    corners = np.array([d.corners for d in boxes], dtype=np.float64)  # [N, 4, 2]
    crossing = np.flatnonzero((quarter_of(corners) != quarter[:, None]).any(axis=1))
    dropped = np.zeros(len(boxes), dtype=bool)
    if crossing.size == 0:
        return dropped
    iou = rotated_iou_bev(corners[crossing], corners)  # [C, N]; the bounds test skips far pairs
    label = np.array([d.label for d in boxes])
    rows, others = np.nonzero(
        (iou > 0) & (quarter[crossing, None] != quarter[None, :]) & (label[crossing, None] == label[None, :])
    )
    # each overlapping pair once, as (more likely, less likely) indices in score order
    pairs = {
        (min(int(a), int(b)), max(int(a), int(b))): float(value)
        for a, b, value in zip(crossing[rows], others, iou[rows, others], strict=True)
    }
    for (i, j), overlap in sorted(pairs.items(), key=lambda item: (item[0][1], item[0][0])):
        if not dropped[j] and not dropped[i] and overlap > tolerance(boxes[i], boxes[j]):
            dropped[j] = True
    return dropped
