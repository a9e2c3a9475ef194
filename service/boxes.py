"""The box convention of the whole project, and rotated bird's-eye-view (BEV) IoU.

Frame: the LiDAR frame, x forward, y left, z up, metres. Angles are radians, counter-clockwise
from +x seen from above; headings this module returns are wrapped to (−π, π].

A box is its centre ``c = (x, y)``, its size ``(l, w)`` -- ``l`` along the heading, ``w`` across
it -- and its heading ``φ``. Its four corners are those of the paper's equation (2) (Meyer et al.,
CVPR 2019, section 3.3), always in this order (top view, drawn for φ = 0)::

                              +x (forward; the heading φ points here)
                               ^
                      b1       |       b2
                        +------|------+          b1 = c + ½ R_φ [ l,  w]   front-left
                        |      |      |          b2 = c + ½ R_φ [ l, −w]   front-right
                        |      |      |          b3 = c + ½ R_φ [−l, −w]   rear-right
        +y  <-----------|------c      |  l       b4 = c + ½ R_φ [−l,  w]   rear-left
                        |             |
                        |             |          R_φ = [[cos φ, −sin φ],
                        +-------------+                 [sin φ,  cos φ]]
                      b4       w       b3

b1 → b2 → b3 → b4 runs CLOCKWISE seen from above (its shoelace area is negative). Every area and
IoU routine here ignores the orientation: it accepts the corners of a convex quadrilateral in
either direction, starting at any corner.

Arrays: corners are ``[..., 4, 2]`` (corner, then x/y). The flat 8-vector of the ONNX ``corners``
output, ``[b1x, b1y, b2x, b2y, b3x, b3y, b4x, b4y]``, is the C-order reshape of that:
``corners.reshape(*lead, 8)`` and ``flat.reshape(*lead, 4, 2)``, which :func:`corners_to_flat`
and :func:`flat_to_corners` do with shape checks.

Dtypes: the geometry functions compute in float32 when every float input is float32 (Python
scalars do not count) and return float32; anything else (float64, integers) gives float64. The
IoU functions always compute and return float64.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = [
    "box_centers",
    "box_corners",
    "corners_to_boxes",
    "corners_to_flat",
    "decode_relative",
    "encode_relative",
    "flat_to_corners",
    "mirror_corners",
    "polygon_area",
    "rotated_iou_bev",
    "rotated_iou_bev_paired",
    "wrap_angle",
]

FloatArray = npt.NDArray[np.floating]

# Candidate pairs handed to the clipping kernel at once: its temporaries are [pairs, ≤ 16] float64
# arrays, so 4096 pairs keep each near 0.5 MB (cache-resident; measured fastest of 1k–64k).
_DEFAULT_CHUNK = 4096
# Elements of the [rows, M] bounding-box overlap mask built at once: with its candidate indices
# that is at most ~5 MB, whatever N and M.
_MASK_BLOCK = 1 << 18


def _as_float(*values: npt.ArrayLike) -> list[FloatArray]:
    """The inputs as arrays of one float dtype: float32 if all array inputs are float32, else float64."""
    arrays = [v if isinstance(v, (int, float)) else np.asarray(v) for v in values]
    dtype = np.float32 if np.result_type(*arrays) == np.float32 else np.float64
    return [np.asarray(a, dtype=dtype) for a in arrays]


def _require_last(array: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if array.ndim < len(shape) or array.shape[array.ndim - len(shape) :] != shape:
        dims = ", ".join(str(s) for s in shape)
        raise ValueError(f"{name} must have shape [..., {dims}], got {list(array.shape)}")


def wrap_angle(angle: npt.ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π].

    angle: float[...] radians. Returns the same shape (float32 stays float32). Values already in
    (−π, π] come back bit-for-bit unchanged.
    """
    (angle,) = _as_float(angle)
    inside = (angle > -math.pi) & (angle <= math.pi)
    wrapped = math.pi - np.mod(math.pi - angle, 2.0 * math.pi)
    # np.mod can round up to exactly 2π for a tiny negative argument, which would give −π.
    wrapped = np.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)
    return np.where(inside, angle, wrapped).astype(angle.dtype, copy=False)


def box_corners(center: npt.ArrayLike, size: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """Corners of boxes, equation (2) of the paper, in the order b1..b4 (see the module docstring).

    center: float[..., 2] metres (x, y); size: float[..., 2] metres (l, w); heading: float[...]
    radians. The leading dimensions broadcast. Returns float[..., 4, 2] metres.
    """
    center, size, heading = _as_float(center, size, heading)
    _require_last(center, (2,), "center")
    _require_last(size, (2,), "size")
    dtype = center.dtype
    cos = np.cos(heading)[..., None]
    sin = np.sin(heading)[..., None]
    # Box-frame corner coordinates [..., 4]: (±l/2, ±w/2) in the order of equation (2).
    along = (0.5 * size[..., 0, None]) * np.array([1.0, 1.0, -1.0, -1.0], dtype=dtype)
    across = (0.5 * size[..., 1, None]) * np.array([1.0, -1.0, -1.0, 1.0], dtype=dtype)
    x = center[..., 0, None] + cos * along - sin * across
    y = center[..., 1, None] + sin * along + cos * across
    return np.stack([x, y], axis=-1)


def decode_relative(
    xy: npt.ArrayLike,
    azimuth: npt.ArrayLike,
    offset: npt.ArrayLike,
    orientation: npt.ArrayLike,
    size: npt.ArrayLike,
) -> FloatArray:
    """Corners of the boxes a network predicts relative to its LiDAR points, equations (1)–(2).

    b_c = [x, y] + R_θ [d_x, d_y] and φ = θ + atan2(ω_y, ω_x), then :func:`box_corners`.

    xy: float[..., 2] metres, the point's (x, y); azimuth: float[...] radians, the point's θ;
    offset: float[..., 2] metres, (d_x, d_y) in the point's azimuth frame; orientation:
    float[..., 2], (ω_x, ω_y) -- any length, only its direction is used (ω = 0 gives φ = θ);
    size: float[..., 2] metres (l, w). Leading dimensions broadcast. Returns float[..., 4, 2].
    """
    xy, azimuth, offset, orientation, size = _as_float(xy, azimuth, offset, orientation, size)
    for array, name in ((xy, "xy"), (offset, "offset"), (orientation, "orientation"), (size, "size")):
        _require_last(array, (2,), name)
    cos, sin = np.cos(azimuth), np.sin(azimuth)
    center_x = xy[..., 0] + cos * offset[..., 0] - sin * offset[..., 1]
    center_y = xy[..., 1] + sin * offset[..., 0] + cos * offset[..., 1]
    # + 0.0 turns an ω_x of −0.0 into +0.0: atan2(±0, −0) is ±π, which turned ω = (−0, 0) around
    heading = azimuth + np.arctan2(orientation[..., 1], orientation[..., 0] + 0.0)
    return box_corners(np.stack([center_x, center_y], axis=-1), size, heading)


def encode_relative(
    xy: npt.ArrayLike,
    azimuth: npt.ArrayLike,
    center: npt.ArrayLike,
    size: npt.ArrayLike,
    heading: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Inverse of :func:`decode_relative`: the regression targets of a box seen from a point.

    xy: float[..., 2] metres; azimuth: float[...] radians; center: float[..., 2] metres;
    size: float[..., 2] metres (l, w); heading: float[...] radians. Leading dimensions broadcast.
    Returns ``(offset, orientation, size)``, each float[..., 2] with the broadcast leading shape:
    offset = R_θᵀ (center − xy) metres, orientation = (cos(φ − θ), sin(φ − θ)) (unit length),
    size unchanged (a copy), so ``decode_relative(xy, azimuth, *encode_relative(...))`` gives
    ``box_corners(center, size, heading)``.
    """
    xy, azimuth, center, size, heading = _as_float(xy, azimuth, center, size, heading)
    for array, name in ((xy, "xy"), (center, "center"), (size, "size")):
        _require_last(array, (2,), name)
    lead = np.broadcast_shapes(
        xy.shape[:-1], azimuth.shape, center.shape[:-1], size.shape[:-1], heading.shape
    )
    cos, sin = np.cos(azimuth), np.sin(azimuth)
    delta = center - xy
    offset = np.stack(
        [cos * delta[..., 0] + sin * delta[..., 1], -sin * delta[..., 0] + cos * delta[..., 1]], axis=-1
    )
    relative = heading - azimuth
    orientation = np.stack([np.cos(relative), np.sin(relative)], axis=-1)
    shape = (*lead, 2)
    return (
        np.broadcast_to(offset, shape).copy(),
        np.broadcast_to(orientation, shape).copy(),
        np.broadcast_to(size, shape).copy(),
    )


def corners_to_boxes(corners: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centre, size and heading of boxes given by their corners b1..b4 (inverse of :func:`box_corners`).

    corners: float[..., 4, 2] metres in the order of equation (2). Returns ``(center [..., 2],
    size [..., 2] (l, w), heading [...] in (−π, π])``:

    - centre = mean of the four corners;
    - l = mean of |b1 − b4| and |b2 − b3| (the two sides), w = mean of |b1 − b2| and |b4 − b3|
      (front and rear edges);
    - heading = direction of (front midpoint − rear midpoint) = ½((b1 − b4) + (b2 − b3)), the
      mean side vector.

    On a rectangle this is the exact inverse of :func:`box_corners`. On a noisy quadrilateral (a
    weighted mean of boxes' corners, as mean-shift fusion makes) the centre is the least-squares
    centre, l and w are the mean opposite-edge lengths and the heading is the mean side direction;
    each differs from the truth by O(noise) and none needs an iterative fit. A quadrilateral whose
    front and rear midpoints coincide gets heading 0.
    """
    (corners,) = _as_float(corners)
    _require_last(corners, (4, 2), "corners")
    b1, b2, b3, b4 = (corners[..., i, :] for i in range(4))
    center = corners.mean(axis=-2)
    length = 0.5 * (np.linalg.norm(b1 - b4, axis=-1) + np.linalg.norm(b2 - b3, axis=-1))
    width = 0.5 * (np.linalg.norm(b1 - b2, axis=-1) + np.linalg.norm(b4 - b3, axis=-1))
    axis = (b1 - b4) + (b2 - b3)
    heading = np.arctan2(axis[..., 1], axis[..., 0])
    # atan2 returns −π for a (−x, −0.0) direction; the convention's interval is (−π, π].
    heading = np.where(heading <= -math.pi, np.asarray(math.pi, dtype=heading.dtype), heading)
    return center, np.stack([length, width], axis=-1), heading


def box_centers(corners: npt.ArrayLike) -> FloatArray:
    """Centres (mean of the corners) of boxes. corners: float[..., 4, 2] metres → float[..., 2] metres."""
    (corners,) = _as_float(corners)
    _require_last(corners, (4, 2), "corners")
    return corners.mean(axis=-2)


def mirror_corners(corners: npt.ArrayLike) -> FloatArray:
    """Corners of the boxes mirrored in the x–z plane (y → −y), still in the order b1..b4.

    corners: float[..., 4, 2] metres → float[..., 4, 2] metres. The mirror of the box (c, l, w, φ) is
    ((cx, −cy), l, w, −φ); mirroring swaps left and right, so its front-left corner b1 is the mirror
    of b2, and b2, b3, b4 those of b1, b4, b3. Mirroring twice gives the corners back.
    """
    (corners,) = _as_float(corners)
    _require_last(corners, (4, 2), "corners")
    mirrored = corners[..., [1, 0, 3, 2], :].copy()
    mirrored[..., 1] = -mirrored[..., 1]
    return mirrored


def corners_to_flat(corners: npt.ArrayLike) -> FloatArray:
    """float[..., 4, 2] corners → float[..., 8] as ``[b1x, b1y, b2x, b2y, b3x, b3y, b4x, b4y]``."""
    corners = np.asarray(corners)
    _require_last(corners, (4, 2), "corners")
    return corners.reshape(*corners.shape[:-2], 8)


def flat_to_corners(flat: npt.ArrayLike) -> np.ndarray:
    """float[..., 8] ``[b1x, b1y, ..., b4x, b4y]`` → float[..., 4, 2] corners (inverse of corners_to_flat)."""
    flat = np.asarray(flat)
    _require_last(flat, (8,), "flat corners")
    return flat.reshape(*flat.shape[:-1], 4, 2)


def _signed_area(polygons: np.ndarray) -> np.ndarray:
    """Shoelace area of float[..., V, 2] closed polygons, positive when counter-clockwise."""
    # Measuring from the first vertex removes the cancellation of large coordinates (boxes 70 m out).
    rel = polygons - polygons[..., :1, :]
    x, y = rel[..., 0], rel[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def polygon_area(corners: npt.ArrayLike) -> FloatArray:
    """Absolute area of simple polygons (boxes: V = 4), in either vertex order.

    corners: float[..., V, 2] metres, V ≥ 1 (V < 3 gives 0). Returns float[...] square metres.
    """
    (corners,) = _as_float(corners)
    if corners.ndim < 2 or corners.shape[-1] != 2:
        raise ValueError(f"corners must have shape [..., V, 2], got {list(corners.shape)}")
    return np.abs(_signed_area(corners))


def _prepare_quads(corners: npt.ArrayLike, name: str) -> tuple[np.ndarray, np.ndarray]:
    """float64[..., 4, 2] counter-clockwise copies of the quadrilaterals, and their areas."""
    quads = np.asarray(corners, dtype=np.float64)
    _require_last(quads, (4, 2), name)
    if not np.all(np.isfinite(quads)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    signed = _signed_area(quads)
    # The clipping kernel needs counter-clockwise polygons; equation (2) order is clockwise.
    quads = np.where((signed < 0)[..., None, None], quads[..., ::-1, :], quads)
    return quads, np.abs(signed)


def _intersection_area(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Area of the intersection of pairs of convex counter-clockwise quadrilaterals.

    subject, clipper: float64[P, 4, 2]. Returns float64[P]. Sutherland–Hodgman, vectorised over
    the pairs: the subject is clipped by the four half-planes of the clipper, one edge at a time.
    Each pair's polygon lives in a row of ``x``/``y`` as a closed ring: slots 0..count−1 are its
    vertices and slot ``count`` repeats slot 0, so edge i always runs from slot i to slot i + 1.
    """
    pairs = subject.shape[0]
    rows = np.arange(pairs)
    # Work relative to the clipper so coordinates are a few metres, not tens.
    origin_x, origin_y = clipper[:, :1, 0], clipper[:, :1, 1]
    x = np.concatenate([subject[..., 0], subject[:, :1, 0]], axis=1) - origin_x
    y = np.concatenate([subject[..., 1], subject[:, :1, 1]], axis=1) - origin_y
    clip_x, clip_y = clipper[..., 0] - origin_x, clipper[..., 1] - origin_y
    count = np.full((pairs, 1), 4)
    for k in range(4):
        start_x, start_y = clip_x[:, k, None], clip_y[:, k, None]
        edge_x = clip_x[:, (k + 1) % 4, None] - start_x
        edge_y = clip_y[:, (k + 1) % 4, None] - start_y
        width = x.shape[1] - 1
        valid = np.arange(width) < count
        # Cross product of the edge with (vertex − edge start): ≥ 0 on the inner side of a CCW edge.
        side = edge_x * (y - start_y) - edge_y * (x - start_x)
        side_from, side_to = side[:, :-1], side[:, 1:]
        x_from, y_from = x[:, :-1], y[:, :-1]
        inside = side_from >= 0.0
        keep = valid & inside
        crossing = valid & (inside != (side_to >= 0.0))
        # On a crossing edge exactly one end has side ≥ 0 and the other < 0, so the denominator is
        # nonzero and t lies in [0, 1]: no blow-up however nearly parallel the edges are.
        t = side_from / np.where(crossing, side_from - side_to, 1.0)
        # Slot i emits (vertex i if inside, then the crossing point on edge i → i+1): the SH order.
        out_x = np.empty((pairs, 2 * width))
        out_y = np.empty((pairs, 2 * width))
        emitted = np.empty((pairs, 2 * width), dtype=bool)
        out_x[:, 0::2], out_x[:, 1::2] = x_from, x_from + t * (x[:, 1:] - x_from)
        out_y[:, 0::2], out_y[:, 1::2] = y_from, y_from + t * (y[:, 1:] - y_from)
        emitted[:, 0::2], emitted[:, 1::2] = keep, crossing
        count = emitted.sum(axis=1, keepdims=True)
        new_width = int(count.max())
        if new_width == 0:
            return np.zeros(pairs)
        # Compact the emitted vertices to the front of rows only as wide as the widest polygon
        # (+1 for the closing slot), through flat indices: cheaper than 2-D fancy indexing.
        stride = new_width + 1
        target = (np.cumsum(emitted, axis=1) - 1 + rows[:, None] * stride)[emitted]
        x = np.zeros(pairs * stride)
        y = np.zeros(pairs * stride)
        x[target], y[target] = out_x[emitted], out_y[emitted]
        first, closing = rows * stride, rows * stride + count[:, 0]
        x[closing], y[closing] = x[first], y[first]
        x, y = x.reshape(pairs, stride), y.reshape(pairs, stride)
    # Past the closing slot a row holds zeros, whose shoelace terms vanish: no mask needed.
    area = 0.5 * np.sum(x[:, :-1] * y[:, 1:] - x[:, 1:] * y[:, :-1], axis=1)
    # Clipping keeps the subject's CCW order, so only rounding can make this negative.
    return np.maximum(area, 0.0)


def _pair_iou(
    a: np.ndarray,
    b: np.ndarray,
    area_a: np.ndarray,
    area_b: np.ndarray,
    index_a: np.ndarray,
    index_b: np.ndarray,
    chunk_size: int,
) -> np.ndarray:
    """IoU of the pairs (a[index_a[p]], b[index_b[p]]), whose bounds overlap and areas are positive.

    a: float64[N, 4, 2], b: float64[M, 4, 2] (CCW), area_a: [N], area_b: [M], index_a, index_b:
    int[P]. Returns float64[P]. Boxes are gathered one chunk at a time, so memory stays at
    O(chunk_size) beyond the indices however many pairs there are.
    """
    out = np.empty(index_a.shape[0])
    for begin in range(0, index_a.shape[0], chunk_size):
        ia, ib = index_a[begin : begin + chunk_size], index_b[begin : begin + chunk_size]
        inter = _intersection_area(a[ia], b[ib])
        out[begin : begin + chunk_size] = inter / (area_a[ia] + area_b[ib] - inter)
    # Rounding can push a near-identical pair a hair above 1.
    return np.clip(out, 0.0, 1.0)


def _check_chunk(chunk_size: int) -> None:
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")


def rotated_iou_bev(a: npt.ArrayLike, b: npt.ArrayLike, *, chunk_size: int = _DEFAULT_CHUNK) -> np.ndarray:
    """Pairwise BEV intersection-over-union of two sets of convex quadrilaterals (boxes).

    a: float[N, 4, 2] metres, b: float[M, 4, 2] metres: corners of convex quadrilaterals in either
    orientation (equation (2) order is fine), finite. Returns float64[N, M] in [0, 1]; a pair with a
    zero-area box, or whose boxes only touch, gets 0. Non-convex or self-intersecting input gives a
    finite but meaningless value.

    Only pairs whose axis-aligned bounds overlap reach the exact (clipping) computation, so a
    typical scene, where most pairs are far apart, costs little more than the bounds test. Memory is
    bounded by processing ``chunk_size`` candidate pairs at a time (keyword-only; it changes speed
    and memory, never the result). Raises ValueError on a bad shape or non-finite coordinates.
    """
    _check_chunk(chunk_size)
    a, area_a = _prepare_quads(a, "a")
    b, area_b = _prepare_quads(b, "b")
    if a.ndim != 3 or b.ndim != 3:
        raise ValueError(f"a and b must have shape [N, 4, 2] and [M, 4, 2], got {a.shape} and {b.shape}")
    n, m = a.shape[0], b.shape[0]
    out = np.zeros((n, m))
    if n == 0 or m == 0:
        return out
    lo_a, hi_a = a.min(axis=1), a.max(axis=1)
    lo_b, hi_b = b.min(axis=1), b.max(axis=1)
    usable_a, usable_b = area_a > 0.0, area_b > 0.0
    rows_per_block = max(1, _MASK_BLOCK // m)
    for first in range(0, n, rows_per_block):
        last = min(n, first + rows_per_block)
        # Strict inequalities: boxes whose bounds only touch cannot overlap with positive area.
        candidate = (
            (lo_a[first:last, None, 0] < hi_b[None, :, 0])
            & (lo_b[None, :, 0] < hi_a[first:last, None, 0])
            & (lo_a[first:last, None, 1] < hi_b[None, :, 1])
            & (lo_b[None, :, 1] < hi_a[first:last, None, 1])
            & usable_a[first:last, None]
            & usable_b[None, :]
        )
        i, j = np.nonzero(candidate)
        if i.size == 0:
            continue
        i += first
        out[i, j] = _pair_iou(a, b, area_a, area_b, i, j, chunk_size)
    return out


def rotated_iou_bev_paired(
    a: npt.ArrayLike, b: npt.ArrayLike, *, chunk_size: int = _DEFAULT_CHUNK
) -> np.ndarray:
    """Element-wise BEV IoU of paired convex quadrilaterals: IoU(a[i], b[i]).

    a, b: float[..., 4, 2] metres with the same leading shape (either orientation, finite).
    Returns float64[...] in [0, 1], the same conventions as :func:`rotated_iou_bev`, whose
    bounds prefilter and clipping kernel this shares. Raises ValueError on bad shapes or values.
    """
    _check_chunk(chunk_size)
    a, area_a = _prepare_quads(a, "a")
    b, area_b = _prepare_quads(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape [..., 4, 2], got {a.shape} and {b.shape}")
    lead = a.shape[:-2]
    a, b = a.reshape(-1, 4, 2), b.reshape(-1, 4, 2)
    area_a, area_b = area_a.reshape(-1), area_b.reshape(-1)
    out = np.zeros(a.shape[0])
    lo_a, hi_a = a.min(axis=1), a.max(axis=1)
    lo_b, hi_b = b.min(axis=1), b.max(axis=1)
    candidate = np.all((lo_a < hi_b) & (lo_b < hi_a), axis=1) & (area_a > 0.0) & (area_b > 0.0)
    (i,) = np.nonzero(candidate)
    if i.size:
        out[i] = _pair_iou(a, b, area_a, area_b, i, i, chunk_size)
    return out.reshape(lead)
