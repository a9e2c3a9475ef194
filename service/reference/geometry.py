"""Reference box geometry with shapely, in plain loops: the yardstick for ``service.boxes``.

A box is the polygon through its four corners (any order that traces the boundary). Its IoU with
another is area(A ∩ B) / area(A ∪ B), computed by GEOS; a box without area has IoU 0 with anything.

The intersection uses GEOS's fixed-precision overlay on a 1e-9 m grid. The default floating-point
overlay is not robust for nearly coincident edges: on boxes that share an edge it returns, in
roughly one pair in 3,000, the whole box or nothing (IoU 1 for touching boxes, 0 for a box inside
another whose edges lie on the outer one's). Snapping to 1e-9 m moves an area by about
perimeter × 1e-9 m, far below the 1e-6 the tests ask for, at ~10x the cost.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def _polygons(corners: npt.ArrayLike, name: str) -> list:
    from shapely.geometry import Polygon

    quads = np.asarray(corners, dtype=np.float64)
    if quads.ndim != 3 or quads.shape[1:] != (4, 2):
        raise ValueError(f"{name} must have shape [N, 4, 2], got {list(quads.shape)}")
    return [Polygon(quad) for quad in quads]


_GRID_M = 1e-9


def _iou(pa, pb) -> float:
    import shapely

    # A zero-area polygon is a GEOS-invalid sliver; its IoU is 0 by definition, not whatever GEOS says.
    if pa.area == 0.0 or pb.area == 0.0:
        return 0.0
    inter = shapely.intersection(pa, pb, grid_size=_GRID_M).area
    return inter / (pa.area + pb.area - inter)


def iou_shapely(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray:
    """Pairwise IoU. a: float[N, 4, 2], b: float[M, 4, 2] corners (metres) → float64[N, M]."""
    polys_a = _polygons(a, "a")
    polys_b = _polygons(b, "b")
    out = np.zeros((len(polys_a), len(polys_b)))
    for i, pa in enumerate(polys_a):
        for j, pb in enumerate(polys_b):
            out[i, j] = _iou(pa, pb)
    return out


def iou_shapely_paired(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray:
    """Element-wise IoU. a, b: float[N, 4, 2] corners (metres) → float64[N], IoU(a[i], b[i])."""
    polys_a = _polygons(a, "a")
    polys_b = _polygons(b, "b")
    if len(polys_a) != len(polys_b):
        raise ValueError(f"a and b must have the same length, got {len(polys_a)} and {len(polys_b)}")
    return np.array([_iou(pa, pb) for pa, pb in zip(polys_a, polys_b, strict=True)], dtype=np.float64)


def polygon_area_shapely(corners: npt.ArrayLike) -> np.ndarray:
    """Area of each polygon. corners: float[N, V, 2] metres → float64[N] square metres."""
    from shapely.geometry import Polygon

    polys = np.asarray(corners, dtype=np.float64)
    if polys.ndim != 3 or polys.shape[2] != 2:
        raise ValueError(f"corners must have shape [N, V, 2], got {list(polys.shape)}")
    return np.array([Polygon(p).area for p in polys], dtype=np.float64)
