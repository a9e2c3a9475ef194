"""Ray casting primitives for the LiDAR simulator (numpy, vectorised over rays).

Frame: the sensor (LiDAR) frame, x forward, y left, z up, metres. Every ray of laser ``k`` starts at
``(0, 0, o_k)`` (the laser's vertical offset) and points along ``d = (cos θ_k cos φ, cos θ_k sin φ, sin θ_k)``
(unit length, so the hit parameter ``t`` is the range from the laser's origin in metres).

The rays of one sweep form a :class:`RayGrid` (lasers × firing columns). A scene is a ground
(:class:`Ground`: a sloped, rough road with curbs as steps up to the sidewalks) and a list of :class:`Solid`
(an object made of boxes, vertical cylinders and ellipsoids). :func:`cast` culls every solid by the azimuth
span and the laser (elevation) span of its bounding box, tests its parts only against that block of rays,
and keeps the nearest hit per ray, so the cost grows with the rays a solid covers, not rays × solids.

Miss convention: ``t = inf``. Incidence is returned as ``cos_incidence = |d · n|`` in [0, 1] (n the unit
surface normal at the hit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_TWO_PI = 2.0 * math.pi
#: owner id of a ray that hit nothing / the ground / an unlabelled solid
NO_HIT = -1
GROUND = -2


@dataclass(frozen=True)
class Box:
    """An oriented box: centre (x, y, z) m, half extents (along heading, across, up) m, heading (yaw) rad."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    reflectivity: float


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder with its axis at (x, y), radius m, from z0 to z1 (m); its top is capped."""

    x: float
    y: float
    radius: float
    z0: float
    z1: float
    reflectivity: float


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid: centre (x, y, z) m, semi-axes (along heading, across, up) m, heading rad."""

    center: tuple[float, float, float]
    radii: tuple[float, float, float]
    yaw: float
    reflectivity: float


Part = Box | Cylinder | Ellipsoid


@dataclass(frozen=True)
class Solid:
    """A culling unit: parts inside a bounding box (BEV centre, size l × w, yaw; z from z0 to z1).

    ``owner`` is written to every ray the solid wins: a labelled object's index (≥ 0), or a negative code
    the caller chooses for scenery (other than :data:`NO_HIT` and :data:`GROUND`).
    """

    parts: tuple[Part, ...]
    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float
    z0: float
    z1: float
    owner: int


@dataclass(frozen=True)
class Ground:
    """The ground height field, in the sensor frame.

    Road surface: ``z = base + slope_x·x + slope_y·y + Σ_i A_i sin(k_i · (x, y) + p_i)``. The street runs
    along ``street_yaw`` through ``(0, street_offset)``; its lateral coordinate is
    ``u = −sin ψ·x + cos ψ·(y − street_offset)``. ``|u| < road_half_width`` is road; beyond it the curb
    steps up by ``curb_height`` to the sidewalk (width ``sidewalk_width``), then verge (same height).
    Lane markings (``marking_reflectivity``) are stripes of half width 0.06 m at ``|u| = marking_offsets``;
    ``dash_period`` > 0 dashes them (half of each period painted).
    """

    base: float
    slope_x: float
    slope_y: float
    rough_amplitude: tuple[float, ...]
    rough_kx: tuple[float, ...]
    rough_ky: tuple[float, ...]
    rough_phase: tuple[float, ...]
    street_yaw: float
    street_offset: float
    road_half_width: float
    sidewalk_width: float
    curb_height: float
    marking_offsets: tuple[float, ...]
    dash_period: float
    road_reflectivity: float
    marking_reflectivity: float
    curb_reflectivity: float
    sidewalk_reflectivity: float
    verge_reflectivity: float

    def lateral(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """u: float[...] metres, the signed distance from the street's centre line."""
        return -math.sin(self.street_yaw) * x + math.cos(self.street_yaw) * (y - self.street_offset)

    def along(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """s: float[...] metres along the street."""
        return math.cos(self.street_yaw) * x + math.sin(self.street_yaw) * (y - self.street_offset)

    def roughness(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.zeros(np.broadcast(x, y).shape, dtype=np.result_type(x, y, np.float32))
        for a, kx, ky, p in zip(
            self.rough_amplitude, self.rough_kx, self.rough_ky, self.rough_phase, strict=True
        ):
            out += a * np.sin(kx * x + ky * y + p)
        return out

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """z: float[...] metres of the ground (road or sidewalk) under (x, y)."""
        z = self.base + self.slope_x * x + self.slope_y * y + self.roughness(x, y)
        return z + np.where(np.abs(self.lateral(x, y)) >= self.road_half_width, self.curb_height, 0.0)


@dataclass(frozen=True, eq=False)
class RayGrid:
    """The rays of one sweep: lasers × firing columns.

    Attributes:
        azimuth: float32[L, G] radians in [−π, π) (firing azimuth of each ray).
        dx, dy, dz: float32[L, G] unit directions.
        origin_z: float32[L] metres, each laser's vertical offset.
        tan_elevation: float64[L].
        az0: azimuth of column 0's lower edge (radians); step: radians per column; full: 360° grid.
    """

    azimuth: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    dz: np.ndarray
    origin_z: np.ndarray
    tan_elevation: np.ndarray
    az0: float
    step: float
    full: bool

    @property
    def shape(self) -> tuple[int, int]:
        return self.dx.shape  # type: ignore[return-value]


def make_ray_grid(
    elevation: np.ndarray,
    vertical_offset: np.ndarray,
    columns_360: int,
    *,
    azimuth_range: tuple[float, float] | None = None,
    phase: np.ndarray | None = None,
) -> RayGrid:
    """The firing grid of a spinning LiDAR.

    Args:
        elevation: float[L] radians; vertical_offset: float[L] metres (one per laser id).
        columns_360: firings per turn (G = columns_360 for a full turn).
        azimuth_range: (lo, hi) radians for a partial grid (e.g. the front wedge plus a margin), or None
            for the full turn starting at −π. Columns stay aligned to the full turn's firing positions.
        phase: float[L] in [0, 1): each laser's firing offset in columns (real lasers are not aligned).

    Returns:
        A :class:`RayGrid`; ray (k, g) fires at ``az0 + (g + 0.5 + phase[k])·step``.
    """
    elevation = np.asarray(elevation, dtype=np.float64)
    num_lasers = elevation.shape[0]
    step = _TWO_PI / int(columns_360)
    phase = np.zeros(num_lasers) if phase is None else np.asarray(phase, dtype=np.float64)
    if azimuth_range is None:
        az0, count, full = -math.pi, int(columns_360), True
    else:
        lo, hi = azimuth_range
        first = math.floor((lo + math.pi) / step)
        last = math.ceil((hi + math.pi) / step)
        az0, count, full = -math.pi + first * step, max(0, last - first), False
    az = az0 + (np.arange(count)[None, :] + 0.5 + phase[:, None]) * step
    az = (az + math.pi) % _TWO_PI - math.pi
    cos_e = np.cos(elevation)[:, None]
    return RayGrid(
        azimuth=az.astype(np.float32),
        dx=(cos_e * np.cos(az)).astype(np.float32),
        dy=(cos_e * np.sin(az)).astype(np.float32),
        dz=np.broadcast_to(np.sin(elevation)[:, None], az.shape).astype(np.float32),
        origin_z=np.asarray(vertical_offset, dtype=np.float32),
        tan_elevation=np.tan(elevation),
        az0=az0,
        step=step,
        full=full,
    )


# ------------------------------------------------------------------------------------------ primitives


def _rotate(yaw: float, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) expressed in a frame turned by ``yaw`` (i.e. rotated by −yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x + s * y, c * y - s * x


def intersect_box(
    oz: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, box: Box
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays from (0, 0, oz) against an oriented box.

    oz: float[l, 1] (or broadcastable) metres; dx, dy, dz: float[l, g] unit directions.
    Returns (t float[l, g] metres, inf on a miss or when the origin is inside; cos_incidence float[l, g]).
    """
    cx, cy, cz = box.center
    hx, hy, hz = box.half
    ox, oy = _rotate(box.yaw, -cx, -cy)
    lx, ly = _rotate(box.yaw, dx, dy)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_near = None
        t_far = None
        axis_cos = None
        for o, d, h in ((ox, lx, hx), (oy, ly, hy), (oz - cz, dz, hz)):
            inv = 1.0 / d
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            if t_near is None:
                t_near, t_far, axis_cos = lo, hi, np.abs(d)
            else:
                better = lo > t_near
                axis_cos = np.where(better, np.abs(d), axis_cos)
                t_near = np.maximum(t_near, lo)
                t_far = np.minimum(t_far, hi)
        hit = (t_near <= t_far) & (t_near > 0.0)
    t = np.where(hit, t_near, np.inf)
    return t, np.broadcast_to(axis_cos, t.shape)


def intersect_cylinder(
    oz: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, cyl: Cylinder
) -> tuple[np.ndarray, np.ndarray]:
    """Rays against a vertical, top-capped cylinder. Shapes and returns as :func:`intersect_box`."""
    ox, oy = -cyl.x, -cyl.y
    a = dx * dx + dy * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = -(ox * dx + oy * dy) / a
        px = ox + tc * dx
        py = oy + tc * dy
        h2 = cyl.radius * cyl.radius - (px * px + py * py)
        t_side = tc - np.sqrt(np.maximum(h2, 0.0) / a)
        z_side = oz + t_side * dz
        side = (h2 > 0.0) & (t_side > 0.0) & (z_side >= cyl.z0) & (z_side <= cyl.z1)
        hx = ox + t_side * dx
        hy = oy + t_side * dy
        cos_side = np.abs(hx * dx + hy * dy) / cyl.radius
        t_cap = (cyl.z1 - oz) / dz
        qx = ox + t_cap * dx
        qy = oy + t_cap * dy
        cap = (dz < 0.0) & (t_cap > 0.0) & (qx * qx + qy * qy <= cyl.radius * cyl.radius)
    t = np.where(side, t_side, np.inf)
    use_cap = cap & (t_cap < t)
    t = np.where(use_cap, t_cap, t)
    cos = np.where(use_cap, np.abs(dz), np.minimum(cos_side, 1.0))
    return t, cos


def intersect_ellipsoid(
    oz: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, ell: Ellipsoid
) -> tuple[np.ndarray, np.ndarray]:
    """Rays against an oriented ellipsoid. Shapes and returns as :func:`intersect_box`."""
    cx, cy, cz = ell.center
    rx, ry, rz = ell.radii
    ox, oy = _rotate(ell.yaw, -cx, -cy)
    lx, ly = _rotate(ell.yaw, dx, dy)
    # scaled to the unit sphere; the closest-approach form avoids b² − 4ac cancellation in float32
    sox, soy, soz = ox / rx, oy / ry, (oz - cz) / rz
    sdx, sdy, sdz = lx / rx, ly / ry, dz / rz
    a = sdx * sdx + sdy * sdy + sdz * sdz
    tc = -(sox * sdx + soy * sdy + soz * sdz) / a
    px, py, pz = sox + tc * sdx, soy + tc * sdy, soz + tc * sdz
    h2 = 1.0 - (px * px + py * py + pz * pz)
    t = tc - np.sqrt(np.maximum(h2, 0.0) / a)
    hit = (h2 > 0.0) & (t > 0.0)
    # normal ∝ p / r² in the local frame (p the hit in local, unscaled coordinates)
    nx = (ox + t * lx) / (rx * rx)
    ny = (oy + t * ly) / (ry * ry)
    nz = (oz - cz + t * dz) / (rz * rz)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(nx * lx + ny * ly + nz * dz) / np.sqrt(nx * nx + ny * ny + nz * nz)
    return np.where(hit, t, np.inf), np.minimum(np.nan_to_num(cos), 1.0)


def intersect_part(
    oz: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, part: Part
) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch on the part's type (see :func:`intersect_box`)."""
    if isinstance(part, Box):
        return intersect_box(oz, dx, dy, dz, part)
    if isinstance(part, Cylinder):
        return intersect_cylinder(oz, dx, dy, dz, part)
    return intersect_ellipsoid(oz, dx, dy, dz, part)


def intersect_ground(
    oz: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    dz: np.ndarray,
    ground: Ground,
    *,
    ground_iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays against the ground: road plane, curb faces, sidewalk plane, with roughness and markings.

    Shapes as :func:`intersect_box`; returns (t, cos_incidence, reflectivity float32[l, g]). The rays must
    start above the road (the sensor stands on it); rays that never come down miss (t = inf).
    """
    slope = dz - ground.slope_x * dx - ground.slope_y * dy
    lift = ground.base - oz
    with np.errstate(divide="ignore", invalid="ignore"):
        # fixed-point steps for the roughness: each shrinks the error by |∇r · d| / |slope| (below 0.3
        # down to ~3° grazing for the scene generator's roughness), so a few reach millimetres
        t_road = lift / slope
        t_walk = (lift + ground.curb_height) / slope
        for _ in range(ground_iterations):
            t_road = (lift + ground.roughness(t_road * dx, t_road * dy)) / slope
            t_walk = (lift + ground.curb_height + ground.roughness(t_walk * dx, t_walk * dy)) / slope
        s, c = math.sin(ground.street_yaw), math.cos(ground.street_yaw)
        u0 = -c * ground.street_offset
        du = -s * dx + c * dy
        edge = np.where(du >= 0.0, ground.road_half_width, -ground.road_half_width)
        t_curb = (edge - u0) / du
    down = slope < 0.0
    t_road = np.where(down & (t_road > 0.0), t_road, np.inf)
    t_walk = np.where(down & (t_walk > 0.0), t_walk, np.inf)
    t_curb = np.where(t_curb > 0.0, t_curb, np.inf)
    on_road = t_road <= t_curb
    z_at_curb = oz + t_curb * dz
    # A ray parallel to the curbs never crosses one (t_curb = inf; it stays on the road, so its curb
    # point is never read): give it a finite stand-in, which keeps the roughness's sines from
    # overflowing on nan_to_num's float max.
    crosses = np.isfinite(t_curb)
    with np.errstate(invalid="ignore"):
        curb_x = np.where(crosses, t_curb * dx, 0.0)
        curb_y = np.where(crosses, t_curb * dy, 0.0)
        road_at_curb = ground.base + ground.slope_x * curb_x + ground.slope_y * curb_y
        road_at_curb = road_at_curb + ground.roughness(np.nan_to_num(curb_x), np.nan_to_num(curb_y))
    curb_face = ~on_road & (z_at_curb <= road_at_curb + ground.curb_height)
    # the sidewalk hit lies past the curb (roughness can put the plane solution a hair before it)
    t = np.where(on_road, t_road, np.where(curb_face, t_curb, np.maximum(t_walk, t_curb)))
    norm = math.sqrt(1.0 + ground.slope_x**2 + ground.slope_y**2)
    cos_flat = np.abs(slope) / norm
    cos = np.where(curb_face, np.abs(du), cos_flat)

    x = t * dx
    y = t * dy
    with np.errstate(invalid="ignore"):
        u = np.abs(ground.lateral(x, y))
    refl = np.where(
        on_road,
        ground.road_reflectivity,
        np.where(
            curb_face,
            ground.curb_reflectivity,
            np.where(
                u < ground.road_half_width + ground.sidewalk_width,
                ground.sidewalk_reflectivity,
                ground.verge_reflectivity,
            ),
        ),
    ).astype(np.float32)
    if ground.marking_offsets:
        painted = np.zeros(t.shape, dtype=bool)
        for offset in ground.marking_offsets:
            with np.errstate(invalid="ignore"):
                painted |= np.abs(u - offset) < 0.06
        if ground.dash_period > 0.0:
            with np.errstate(invalid="ignore"):
                painted &= (ground.along(x, y) % ground.dash_period) < 0.5 * ground.dash_period
        refl = np.where(painted & on_road, np.float32(ground.marking_reflectivity), refl)
    return t, cos, refl


# -------------------------------------------------------------------------------------------- casting


@dataclass(frozen=True, eq=False)
class Hits:
    """The nearest hit of every ray of a grid.

    Attributes:
        t: float32[L, G] range from the laser origin (metres; inf = no hit).
        cos_incidence: float32[L, G]; reflectivity: float32[L, G] of the surface hit.
        owner: int32[L, G]: the winning solid's owner id, :data:`GROUND`, or :data:`NO_HIT`.
        unoccluded: int64[S]: per solid (in input order), the rays it would get with nothing else in the
            scene (its visibility denominator).
    """

    t: np.ndarray
    cos_incidence: np.ndarray
    reflectivity: np.ndarray
    owner: np.ndarray
    unoccluded: np.ndarray


def azimuth_span(
    center: tuple[float, float], size: tuple[float, float], yaw: float
) -> tuple[float, float] | None:
    """(lo, hi) azimuth radians (lo ≤ hi, unwrapped around the centre's azimuth) a BEV box covers seen
    from the origin, or None when the box surrounds (or nearly touches) the origin (every azimuth)."""
    cx, cy = center
    half_l, half_w = 0.5 * size[0], 0.5 * size[1]
    if math.hypot(cx, cy) <= math.hypot(half_l, half_w) + 0.05:
        lx, ly = _rotate(yaw, -cx, -cy)
        if abs(lx) <= half_l + 0.05 and abs(ly) <= half_w + 0.05:
            return None
    c, s = math.cos(yaw), math.sin(yaw)
    mid = math.atan2(cy, cx)
    lo = hi = 0.0
    for sl, sw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        px = cx + c * sl * half_l - s * sw * half_w
        py = cy + s * sl * half_l + c * sw * half_w
        rel = (math.atan2(py, px) - mid + math.pi) % _TWO_PI - math.pi
        lo, hi = min(lo, rel), max(hi, rel)
    if hi - lo >= math.pi:
        return None
    return mid + lo, mid + hi


def column_slices(grid: RayGrid, span: tuple[float, float] | None) -> list[slice]:
    """The grid columns whose firing azimuth may lie in ``span`` (None: all), as 0–2 slices."""
    width = grid.shape[1]
    if span is None:
        return [slice(0, width)] if width else []
    lo = math.floor((span[0] - grid.az0) / grid.step) - 2
    hi = math.ceil((span[1] - grid.az0) / grid.step) + 2
    if not grid.full:
        # a partial grid never wraps: the span may sit a turn away from the grid's azimuths
        out = []
        for shift in (-1, 0, 1):
            offset = shift * round(_TWO_PI / grid.step)
            a, b = max(lo + offset, 0), min(hi + offset, width)
            if a < b:
                out.append(slice(a, b))
        return out
    if hi - lo >= width:
        return [slice(0, width)]
    lo_mod = lo % width
    if lo_mod + (hi - lo) <= width:
        return [slice(lo_mod, lo_mod + hi - lo)]
    return [slice(lo_mod, width), slice(0, lo_mod + hi - lo - width)]


def laser_slice(grid: RayGrid, solid: Solid) -> slice | None:
    """The laser ids (as a contiguous span) whose rays may reach the solid's height band, or None."""
    cx, cy = solid.center
    reach = math.hypot(0.5 * solid.size[0], 0.5 * solid.size[1])
    dist = math.hypot(cx, cy)
    rho_lo, rho_hi = max(dist - reach, 0.0), dist + reach
    z_lo = grid.origin_z + grid.tan_elevation * rho_lo
    z_hi = grid.origin_z + grid.tan_elevation * rho_hi
    ok = np.flatnonzero((np.maximum(z_lo, z_hi) >= solid.z0) & (np.minimum(z_lo, z_hi) <= solid.z1))
    if ok.size == 0:
        return None
    return slice(int(ok[0]), int(ok[-1]) + 1)


def cast(grid: RayGrid, ground: Ground | None, solids: Sequence[Solid], *, max_range: float = np.inf) -> Hits:
    """Nearest hit of every ray of ``grid`` against the ground and the solids.

    Hits beyond ``max_range`` (metres) count as misses. An empty grid or an empty scene works (all misses).
    """
    shape = grid.shape
    best_t = np.full(shape, np.inf, dtype=np.float32)
    best_cos = np.zeros(shape, dtype=np.float32)
    best_refl = np.zeros(shape, dtype=np.float32)
    owner = np.full(shape, NO_HIT, dtype=np.int32)
    oz_all = grid.origin_z[:, None]
    if ground is not None and best_t.size:
        t, cos, refl = intersect_ground(oz_all, grid.dx, grid.dy, grid.dz, ground)
        hit = t < max_range
        best_t = np.where(hit, t, np.inf).astype(np.float32)
        best_cos = cos.astype(np.float32)
        best_refl = refl
        owner[hit] = GROUND
    unoccluded = np.zeros(len(solids), dtype=np.int64)
    for index, solid in enumerate(solids):
        lasers = laser_slice(grid, solid)
        if lasers is None:
            continue
        oz = oz_all[lasers]
        for cols in column_slices(grid, azimuth_span(solid.center, solid.size, solid.yaw)):
            dx, dy, dz = grid.dx[lasers, cols], grid.dy[lasers, cols], grid.dz[lasers, cols]
            local_t = np.full(dx.shape, np.inf, dtype=np.float32)
            local_cos = np.zeros(dx.shape, dtype=np.float32)
            local_refl = np.zeros(dx.shape, dtype=np.float32)
            for part in solid.parts:
                t, cos = intersect_part(oz, dx, dy, dz, part)
                nearer = t < local_t
                np.copyto(local_t, t, where=nearer, casting="unsafe")
                np.copyto(local_cos, cos, where=nearer, casting="unsafe")
                local_refl[nearer] = part.reflectivity
            local_t[local_t >= max_range] = np.inf
            unoccluded[index] += int(np.count_nonzero(np.isfinite(local_t)))
            view_t = best_t[lasers, cols]
            nearer = local_t < view_t
            np.copyto(view_t, local_t, where=nearer)
            np.copyto(best_cos[lasers, cols], local_cos, where=nearer)
            np.copyto(best_refl[lasers, cols], local_refl, where=nearer)
            np.copyto(owner[lasers, cols], np.int32(solid.owner), where=nearer)
    return Hits(t=best_t, cos_incidence=best_cos, reflectivity=best_refl, owner=owner, unoccluded=unoccluded)
