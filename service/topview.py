"""A top view (bird's-eye) PNG of a sweep and its detections, for people to look at.

x (forward) points up the picture, y (left) to the left, as a driver sees a map. Points are coloured
by height (blue low → red high over [−2.5, 1.5] m). Each detection is drawn as its box (class colour)
with a line from its centre to the middle of its front edge (the heading), an outer and an inner
outline at ±σ (the box grown and shrunk by σ, the Laplace scale of a corner, on every side; the corner's
standard deviation is √2·σ), and its label
and score. A grid line every metre (every 10 m stronger, labelled) gives the scale.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import numpy as np

from service.boxes import box_corners
from service.detection import Detection
from service.errors import LaserNetError, install_hint

__all__ = ["render_topview", "view_region"]

_CLASS_COLOURS = {"vehicle": (255, 200, 0), "pedestrian": (255, 60, 200), "bike": (0, 230, 255)}
_OTHER_COLOUR = (255, 255, 255)
# Height colour map anchors (z metres → RGB): ground blue, car roofs green-yellow, above red.
_Z_ANCHORS = np.array([-2.5, -1.5, -0.5, 0.5, 1.5])
_Z_COLOURS = np.array(
    [[40, 60, 255], [0, 200, 255], [60, 255, 60], [255, 220, 0], [255, 40, 40]], dtype=float
)


def _height_colours(z: np.ndarray) -> np.ndarray:
    """uint8[N, 3] colours of heights z: float[N] metres (clamped to the anchors' range)."""
    return np.stack([np.interp(z, _Z_ANCHORS, _Z_COLOURS[:, i]) for i in range(3)], axis=-1).astype(np.uint8)


#: How far the picture reaches (metres): the evaluation region's 70 m and a margin, for the boxes a
#: detector finds a little beyond it (KITTI's returns reach about 120 m: farther ones are counted, not drawn).
VIEW_REACH = 80.0


def view_region(view: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """The (x_range, y_range) of :func:`render_topview` that shows what a detector sees (metres): for
    ``front`` 0–80 m ahead and ±50 m (the front 90° up to 70 m, the evaluation region, reaches |y| =
    49.5 m), ±80 m all around for ``full``."""
    if view == "front":
        return (0.0, VIEW_REACH), (-50.0, 50.0)
    return (-VIEW_REACH, VIEW_REACH), (-VIEW_REACH, VIEW_REACH)


def render_topview(
    points: np.ndarray,
    detections: Sequence[Detection],
    *,
    x_range: tuple[float, float] = (0.0, VIEW_REACH),
    y_range: tuple[float, float] = (-50.0, 50.0),
    pixels_per_metre: float = 10.0,
) -> bytes:
    """PNG bytes of the top view (module docstring).

    points: float[N, ≥3] x, y, z metres (N = 0 draws the grid and boxes alone); detections: drawn in
    reverse order so the best-scored box ends on top; those whose centre lies outside the region are
    counted in the picture's top-left corner ("2 of 50 boxes outside the picture"), so none goes missing
    unsaid. x_range, y_range: the shown region, metres (by default :func:`view_region`'s front one).
    pixels_per_metre: the scale.

    Raises:
        LaserNetError: Pillow is missing. ValueError: an empty range or a non-positive scale.
    """
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise LaserNetError(f"PNG output needs Pillow: {install_hint('serve')}") from None
    (x0, x1), (y0, y1) = x_range, y_range
    if not (x1 > x0 and y1 > y0 and pixels_per_metre > 0):
        raise ValueError(
            f"need x0 < x1, y0 < y1 and a positive scale, got {x_range}, {y_range}, {pixels_per_metre}"
        )
    width = math.ceil((y1 - y0) * pixels_per_metre)
    height = math.ceil((x1 - x0) * pixels_per_metre)

    def to_pixel(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (y1 - y) * pixels_per_metre, (x1 - x) * pixels_per_metre

    canvas = np.zeros((height, width, 3), dtype=np.uint8)
    canvas[:] = (12, 12, 16)
    for metre in range(math.ceil(x0), math.floor(x1) + 1):
        row = round((x1 - metre) * pixels_per_metre)
        if 0 <= row < height:
            canvas[row, :] = (70, 70, 80) if metre % 10 == 0 else (32, 32, 38)
    for metre in range(math.ceil(y0), math.floor(y1) + 1):
        col = round((y1 - metre) * pixels_per_metre)
        if 0 <= col < width:
            canvas[:, col] = np.maximum(canvas[:, col], (70, 70, 80) if metre % 10 == 0 else (32, 32, 38))
    points = np.asarray(points)
    if points.shape[0]:
        u, v = to_pixel(points[:, 0].astype(np.float64), points[:, 1].astype(np.float64))
        col, row = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        z = points[inside, 2].astype(np.float64)
        # Highest point last, so it wins its pixel (numpy fancy assignment keeps the last write).
        order = np.argsort(z, kind="stable")
        canvas[row[inside][order], col[inside][order]] = _height_colours(z[order])

    image = Image.fromarray(canvas, mode="RGB")
    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    band = ImageDraw.Draw(overlay)
    draw = ImageDraw.Draw(image)
    for metre in range(math.ceil(x0 / 10) * 10, math.floor(x1) + 1, 10):
        draw.text((2, (x1 - metre) * pixels_per_metre + 1), f"x {metre} m", fill=(150, 150, 160))
    for metre in range(math.ceil(y0 / 10) * 10, math.floor(y1) + 1, 10):
        draw.text(((y1 - metre) * pixels_per_metre + 2, height - 12), f"y {metre}", fill=(150, 150, 160))

    def polygon(corners: np.ndarray) -> list[tuple[float, float]]:
        u, v = to_pixel(corners[:, 0], corners[:, 1])
        return list(zip(u.tolist(), v.tolist(), strict=True))

    for det in reversed(detections):
        colour = _CLASS_COLOURS.get(det.label, _OTHER_COLOUR)
        centre = np.array(det.center)
        length, w = det.size[0], det.size[1]
        outer = box_corners(centre, (length + 2 * det.sigma, w + 2 * det.sigma), det.heading)
        inner = box_corners(
            centre, (max(length - 2 * det.sigma, 0.0), max(w - 2 * det.sigma, 0.0)), det.heading
        )
        band.polygon(polygon(outer), fill=(*colour, 40), outline=(*colour, 110))
        band.polygon(polygon(inner), outline=(*colour, 110))
    image = Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB")
    draw = ImageDraw.Draw(image)
    for det in reversed(detections):
        colour = _CLASS_COLOURS.get(det.label, _OTHER_COLOUR)
        corners = np.array(det.corners, dtype=np.float64)
        draw.polygon(polygon(corners), outline=colour)
        front = 0.5 * (corners[0] + corners[1])
        (cu, fu), (cv, fv) = to_pixel(
            np.array([det.center[0], front[0]]), np.array([det.center[1], front[1]])
        )
        draw.line([(cu, cv), (fu, fv)], fill=colour, width=2)
        draw.text((cu + 4, cv - 12), f"{det.label} {det.score:.2f}", fill=colour)
    outside = sum(not (x0 <= d.center[0] <= x1 and y0 <= d.center[1] <= y1) for d in detections)
    if outside:
        draw.text((4, 4), f"{outside} of {len(detections)} boxes outside the picture", fill=(255, 255, 255))
    out = io.BytesIO()
    image.save(out, format="PNG")
    return out.getvalue()
