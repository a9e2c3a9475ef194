"""Laser id ("ring") per point: from the sweep's ring field, its point order, or the sensor geometry.

Methods (:func:`recover_rings`):

- ``field``: the sweep carries laser ids; they are checked against the sensor model and used as they are.
- ``order``: the file stores the points laser after laser, each ring one turn of increasing azimuth
  (KITTI ``.bin``: ring 0 is the topmost laser, ring 63 the lowest; every ring starts straight ahead,
  azimuth 0, and turns counter-clockwise). Laser id = the ring's position in the file. See
  :func:`ring_starts_from_order` for how ring starts are found robustly.
- ``geometry``: for unordered points, each point goes to the laser whose line (origin at the laser's
  vertical offset, slope tan(elevation)) explains it best: ``argmin_k |atan2(z − o_k, ρ) − θ_k|``.
- ``auto``: ``field`` if a ring field is present, its ids are the sensor's lasers (0 … L−1; a driver
  counting from 1 is not) and a sample of its points lies on their lasers' lines (the order test's
  geometry check: a field numbered otherwise than the sensor model, such as a ROS driver's ring 0 =
  lowest beam, fails it), else ``order`` if the point order passes the ordered-sweep
  test (:func:`looks_ordered`), else ``geometry``. The method used is reported (``ring_method``).

Also here: :func:`calibrate_sensor`, which fits a :class:`~service.sensor.SensorModel` to ordered sweeps
(it needs the order segmentation, and the order method needs its ring start azimuth).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.errors import InvalidSweepError, SensorModelError
from service.sensor import CalibrationRecord, FrameRecord, SensorModel

RING_METHODS = ("auto", "field", "order", "geometry")
#: Azimuth steps backwards by less than this (radians) are measurement noise, not a new ring; it is also
#: the smallest drop of the cut-relative azimuth that starts one. KITTI's worst backward step is 4e-4 rad.
DEFAULT_NOISE_TOLERANCE = 0.05
#: The ordered-sweep test allows at most this share of (noise-sized) backward azimuth steps; KITTI has
#: about 0.02 %, a sweep whose rings run clockwise or are shuffled within rings has about 50-100 %.
MAX_BACKWARD_FRACTION = 0.02
#: ... and needs the rings to fit the sensor's lines: the median angular residual of a sample of points
#: to their ring's laser must stay under this fraction of the median spacing between lasers.
MAX_RESIDUAL_SPACING_FRACTION = 0.25
_CHECK_SAMPLE = 1024
#: Calibration refuses rings whose points do not lie on one line z = o + tan(θ)·ρ: the median over the
#: lasers of their fits' RMS residual must stay under this (metres). KITTI's lasers fit to 0.3 mm, a
#: sensor's range noise (about 2 cm) gives under 1 cm in z; a sweep in firing order, each "ring" a turn of
#: every laser, gives 0.5-0.8 m.
MAX_CALIBRATION_RMS_M = 0.1
#: ``auto`` checks a ring field against the sensor's lines from this many points on (fewer say little).
_MIN_FIELD_CHECK = 64
_CHUNK = 1 << 14
_TWO_PI = 2.0 * math.pi


#: the refusal of ring method 'field' for a sweep without a ring field (also the servers' check before a slot)
FIELD_WITHOUT_RING = (
    "ring method 'field' needs a ring field in the sweep; this one has none "
    "(use 'order' for a KITTI .bin, or 'geometry' / 'auto')"
)


def azimuth(xyz: np.ndarray) -> np.ndarray:
    """Azimuth ``atan2(y, x)`` in radians, [-π, π], of ``xyz: float[N, ≥2]``, in xyz's precision
    (float32[N] for sweeps: the range image stores float32 anyway, and it halves the memory traffic)."""
    return np.arctan2(xyz[:, 1], xyz[:, 0])


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    if not isinstance(xyz, np.ndarray) or xyz.ndim != 2 or xyz.shape[1] < 3 or xyz.dtype.kind != "f":
        shape = getattr(xyz, "shape", None)
        raise InvalidSweepError(f"expected float xyz of shape [N, 3], got {type(xyz).__name__} {shape}")
    return xyz


def returns_of(points: np.ndarray) -> np.ndarray | None:
    """The points that are returns, not no-return placeholders at the origin (``service.range_image``'s
    module docstring says why they go).

    Args:
        points: float[N, ≥3] (x, y, z metres first).

    Returns:
        None when every point is a return (the common case, checked on one column); else int64[M]
        ascending indices of the points not at (0, 0, 0), M < N (M = 0 when none is).
    """
    on_x = np.flatnonzero(points[:, 0] == 0)
    if on_x.size == 0:
        return None
    origin = on_x[(points[on_x, 1] == 0) & (points[on_x, 2] == 0)]
    if origin.size == 0:
        return None
    keep = np.ones(points.shape[0], dtype=bool)
    keep[origin] = False
    return np.flatnonzero(keep)


def _check_tolerance(noise_tolerance: float) -> float:
    tol = float(noise_tolerance)
    if not 0.0 < tol < math.pi:
        raise ValueError(f"noise_tolerance must be in (0, π) radians, got {noise_tolerance!r}")
    return tol


def _cut_relative(az: np.ndarray, ring_start_azimuth: float) -> np.ndarray:
    """Azimuth measured counter-clockwise from the ring start, in [0, 2π] (az's dtype).

    A negative zero counts as "just before the start": KITTI writes a ring's last points at azimuth −0.0
    (y = −0.0), and they belong to the ring that ends there, not the next one.
    """
    phi = np.subtract(az, ring_start_azimuth + 0.0)  # a start of -0.0 would give +0.0 at -0.0
    np.add(phi, _TWO_PI, out=phi, where=np.signbit(phi))
    return phi


def _scan_order(
    az: np.ndarray, ring_start_azimuth: float, tol: float, max_events: int | None = None
) -> tuple[np.ndarray | None, int]:
    """(ring starts, number of noise-sized backward steps) of an ordered sweep's azimuths; starts is None
    when there are more than ``max_events`` ring-start crossings (a shuffled sweep has about N/2)."""
    n = int(az.shape[0])
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    # In chunks small enough for the allocator to recycle (whole-sweep temporaries are fresh pages, and
    # their page faults cost more than the arithmetic).
    forward_parts, backward_parts, noise, crossings = [], [], 0, 0
    previous = None
    for first in range(0, n, _CHUNK):
        phi = _cut_relative(az[first : first + _CHUNK], ring_start_azimuth)
        if previous is None:
            step, offset = np.diff(phi), first + 1
        else:
            step, offset = np.diff(phi, prepend=previous), first
        forward_parts.append(np.flatnonzero(step <= -tol) + offset)
        backward_parts.append(np.flatnonzero(step > _TWO_PI - tol) + offset)
        noise += int(np.count_nonzero(step < 0)) - forward_parts[-1].size
        previous = phi[-1]
        crossings += forward_parts[-1].size + backward_parts[-1].size
        if max_events is not None and crossings > max_events:
            return None, noise
    forward = np.concatenate(forward_parts)
    backward = np.concatenate(backward_parts)
    start_level = -1 if _cut_relative(az[:1], ring_start_azimuth)[0] > _TWO_PI - tol else 0
    if backward.size == 0 and start_level == 0:
        starts = np.concatenate(([0], forward)).astype(np.int64)
    else:
        events = np.concatenate((forward, backward))
        signs = np.concatenate((np.ones(forward.size, np.int64), -np.ones(backward.size, np.int64)))
        order = np.argsort(events, kind="stable")
        events, signs = events[order], signs[order]
        level = start_level + np.cumsum(signs)
        best_before = np.concatenate(([0], np.maximum.accumulate(np.maximum(level, 0))[:-1]))
        starts = np.concatenate(([0], events[level > best_before])).astype(np.int64)
    if starts.size >= 2:
        tail = _cut_relative(az[starts[-1] :], ring_start_azimuth)
        if np.all((tail < tol) | (tail > _TWO_PI - tol)):
            starts = starts[:-1]
    return starts, noise


def ring_starts_from_order(
    az: np.ndarray, ring_start_azimuth: float, *, noise_tolerance: float = DEFAULT_NOISE_TOLERANCE
) -> np.ndarray:
    """Index of the first point of each ring of an ordered sweep.

    Args:
        az: float[N] azimuth of each point in file order (radians, as :func:`azimuth`).
        ring_start_azimuth: where the file starts every ring (radians; the sensor model's).
        noise_tolerance: backward steps smaller than this are noise (radians).

    Returns:
        int64[R] increasing, ``starts[0] == 0``; R = number of rings found (0 for N = 0).

    With φ the azimuth measured from the ring start (in [0, 2π]), a ring is one sweep of φ from 0 to 2π,
    so a new ring begins where φ drops by more than ``noise_tolerance``. Compared with the naive "azimuth
    decreases" rule this is robust to:

    - gaps: a ring may miss any part of the turn (sky, the ego car); forward jumps never start a ring,
      and a ring that ends early still drops to the next ring's start;
    - noise: backward steps under the tolerance are ignored; a point jittering back across the ring start
      (φ rising by nearly 2π) cancels the crossing it undid, and the ring count only goes up when the
      running crossing count reaches a new maximum (hysteresis), so no one-point rings appear;
    - the start/end region: a first point just before the ring start, or last points just past it,
      stay in the first / last ring instead of making a ring of their own.
    """
    starts, _ = _scan_order(az, ring_start_azimuth, _check_tolerance(noise_tolerance))
    assert starts is not None
    return starts


def _labels_from_starts(starts: np.ndarray, n: int) -> np.ndarray:
    if n == 0:
        return np.zeros(0, dtype=np.int16)
    counts = np.diff(np.append(starts, n))
    return np.repeat(np.arange(starts.size, dtype=np.int16), counts)


def searchsorted_small(sorted_values: np.ndarray, queries: np.ndarray, side: str = "left") -> np.ndarray:
    """``np.searchsorted(sorted_values, queries, side)`` for a short, strictly increasing array.

    Random queries make a binary search mispredict at every level (5 ms for 120k queries into 64
    elevations); this is a lookup table over a uniform grid at half the smallest gap, then one
    comparison each way. Exact: between a query and its grid point lies at most one value, so the
    table's count is off by at most one, in a direction the comparisons detect. Falls back to
    np.searchsorted when the grid would be large (very unequal gaps) or for fewer than two values.
    """
    num = int(sorted_values.shape[0])
    if num < 2:
        return np.searchsorted(sorted_values, queries, side=side)
    step = 0.5 * float(np.min(np.diff(sorted_values)))
    span = float(sorted_values[-1]) - float(sorted_values[0])
    if not step > 0 or span / step > 1 << 16:
        return np.searchsorted(sorted_values, queries, side=side)
    origin = float(sorted_values[0]) - step
    cells = math.ceil((float(sorted_values[-1]) - origin) / step) + 2
    table = np.searchsorted(sorted_values, origin + step * np.arange(cells), side=side)
    with np.errstate(over="ignore"):  # far-off queries overflow to ±inf and are clipped like the rest
        cell = np.floor((queries - origin) / step)
    np.clip(cell, 0, cells - 1, out=cell)
    count = table[cell.astype(np.intp)]
    before = np.less if side == "left" else np.less_equal  # "value counts for this query"
    # the grid point was past the query: maybe one value too many
    count -= (count > 0) & ~before(sorted_values[np.maximum(count - 1, 0)], queries)
    # the grid point was short of the query: maybe one value too few
    count += (count < num) & before(sorted_values[np.minimum(count, num - 1)], queries)
    return count


def rings_from_geometry(xyz: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Laser id of each point by the sensor geometry: ``argmin_k |atan2(z − o_k, ρ) − θ_k|``.

    Args:
        xyz: float[N, 3] points in the LiDAR frame (metres).
        sensor: elevations θ_k and vertical offsets o_k.

    Returns:
        int16[N] laser ids; equal residuals go to the lower-elevation laser. N = 0 gives an empty array.

    Exact (the same argmin as evaluating all L lasers) without an N×L matrix: the angle of a point seen
    from any laser origin, α_k = atan2(z − o_k, ρ), lies within D/ρ of α seen from the mid offset
    (D = half the offset spread; d atan2(u, ρ)/du ≤ 1/ρ). So with m0 the residual of the best of the two
    lasers nearest α (found by searchsorted over the sorted elevations), every laser that can beat m0 has
    |θ_k − α| ≤ D/ρ + m0: a short contiguous window of the sorted elevations, evaluated in full.
    """
    _check_xyz(xyz)
    n = int(xyz.shape[0])
    if n == 0:
        return np.zeros(0, dtype=np.int16)
    ascending = sensor.rows[::-1]
    theta = sensor.elevation[ascending]
    offset = sensor.vertical_offset[ascending]
    num = theta.shape[0]
    rho = np.hypot(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64))
    z = xyz[:, 2].astype(np.float64)
    mid = 0.5 * (float(offset.max()) + float(offset.min()))
    spread = 0.5 * (float(offset.max()) - float(offset.min()))
    alpha = np.arctan2(z - mid, rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        slack = np.where(rho > 0, spread / rho, np.inf) if spread > 0 else np.zeros(n)

    def residual(points: np.ndarray | slice, k: np.ndarray) -> np.ndarray:
        zz, rr = z[points], rho[points]
        if k.ndim == 2:
            zz, rr = zz[:, None], rr[:, None]
        return np.abs(np.arctan2(zz - offset[k], rr) - theta[k])

    right = searchsorted_small(theta, alpha)
    below = np.clip(right - 1, 0, num - 1)
    above = np.clip(right, 0, num - 1)
    r_below, r_above = residual(slice(None), below), residual(slice(None), above)
    # The margin covers atan2's few-ulp rounding; a wider window only costs time, never correctness.
    reach = slack + np.minimum(r_below, r_above) + 1e-9
    lo = searchsorted_small(theta, alpha - reach, side="left")
    hi = np.maximum(searchsorted_small(theta, alpha + reach, side="right"), lo + 1)
    lo = np.minimum(lo, num - 1)
    hi = np.minimum(hi, num)
    width = hi - lo
    # Most windows hold only the two lasers already evaluated (KITTI: 92 %): pick among them.
    done = (lo >= below) & (hi - 1 <= above)
    pick_below = (lo == below) & ((r_below <= r_above) | (hi - 1 == below))
    label = np.where(pick_below, below, above)
    for cap in (2, 4, 8, 16, num):
        group = np.flatnonzero(~done & (width <= cap)) if cap < num else np.flatnonzero(~done)
        if group.size == 0:
            continue
        w = min(cap, num)
        candidates = np.minimum(lo[group, None] + np.arange(w), hi[group, None] - 1)
        pick = np.argmin(residual(group, candidates), axis=1)
        label[group] = candidates[np.arange(group.size), pick]
        done[group] = True
    return ascending[label].astype(np.int16)


def _check_field(ring: np.ndarray, n: int, sensor: SensorModel) -> np.ndarray:
    ring = np.asarray(ring)
    if ring.shape != (n,) or ring.dtype.kind not in "iu":
        raise InvalidSweepError(f"ring must be integers of shape [{n}], got {ring.dtype} {ring.shape}")
    if n and (int(ring.min()) < 0 or int(ring.max()) >= sensor.num_lasers):
        raise SensorModelError(
            f"the sweep's ring field has laser ids {int(ring.min())}..{int(ring.max())}, but the sensor "
            f"model {sensor.name!r} has {sensor.num_lasers} lasers (0..{sensor.num_lasers - 1}): the "
            "field numbers another sensor's lasers, or numbers them otherwise; the ring methods auto, "
            "order and geometry find the ids without it"
        )
    return ring.astype(np.int16, copy=False)


def _median_spacing(sensor: SensorModel) -> float:
    ordered = np.sort(sensor.elevation)
    return float(np.median(np.diff(ordered))) if ordered.size > 1 else math.inf


@dataclass(frozen=True, eq=False)
class OrderCheck:
    """The ordered-sweep test's verdict: ``ok``, and ``reason`` (why not) when it fails."""

    ok: bool
    reason: str
    starts: np.ndarray


def looks_ordered(
    xyz: np.ndarray,
    az: np.ndarray,
    sensor: SensorModel,
    *,
    noise_tolerance: float = DEFAULT_NOISE_TOLERANCE,
    check_geometry: bool = True,
) -> OrderCheck:
    """Whether ``xyz: float[N, 3]`` is stored ring after ring, and its ring starts (``az``: its azimuth).

    Cheap tests that a shuffled or differently ordered sweep fails: the order segmentation must find
    exactly one ring per laser; at most ``MAX_BACKWARD_FRACTION`` of the azimuth steps may go backwards
    (clockwise rings, or rings shuffled within); and, with ``check_geometry``, a sample of points must
    lie on their ring's laser line (median angular residual under ``MAX_RESIDUAL_SPACING_FRACTION`` of
    the laser spacing), which catches a wrong ring start, a reversed laser order or the wrong sensor model.
    """
    n = int(az.shape[0])
    # an ordered sweep crosses the ring start once per ring, plus a few jitter pairs
    cap = 8 * sensor.num_lasers + 64
    starts, backward = _scan_order(az, sensor.ring_start_azimuth, _check_tolerance(noise_tolerance), cap)
    if starts is None:
        return OrderCheck(
            False, f"the azimuth drops back to the ring start more than {cap} times", np.zeros(0, np.int64)
        )
    if starts.size != sensor.num_lasers:
        return OrderCheck(
            False,
            f"the point order gives {starts.size} rings, the sensor model {sensor.name!r} has "
            f"{sensor.num_lasers} lasers",
            starts,
        )
    if n > 1 and backward > MAX_BACKWARD_FRACTION * (n - 1):
        return OrderCheck(False, f"{backward / (n - 1):.1%} of the azimuth steps go backwards", starts)
    if check_geometry and sensor.num_lasers > 1 and n:
        sample = _check_sample(n)
        misfit = _misfit(xyz, sample, np.searchsorted(starts, sample, side="right") - 1, sensor)
        if misfit:
            return OrderCheck(False, f"the rings do not fit the sensor model's lasers ({misfit})", starts)
    return OrderCheck(True, "", starts)


def _check_sample(n: int) -> np.ndarray:
    """The points (int64 indices of N > 0) the geometry checks look at: about ``_CHECK_SAMPLE``."""
    return np.arange(0, n, max(1, n // _CHECK_SAMPLE))


def _misfit(xyz: np.ndarray, sample: np.ndarray, laser: np.ndarray, sensor: SensorModel) -> str:
    """Why the points ``sample`` do not lie on the lines of their lasers ``laser`` (both int[M]): their
    median angular residual is over ``MAX_RESIDUAL_SPACING_FRACTION`` of the laser spacing; "" when
    they do (a wrong ring start, a reversed laser numbering or the wrong sensor model fails it)."""
    rho = np.hypot(xyz[sample, 0].astype(np.float64), xyz[sample, 1].astype(np.float64))
    z = xyz[sample, 2].astype(np.float64)
    err = float(
        np.median(np.abs(np.arctan2(z - sensor.vertical_offset[laser], rho) - sensor.elevation[laser]))
    )
    limit = MAX_RESIDUAL_SPACING_FRACTION * _median_spacing(sensor)
    if err > limit:
        return f"median residual {math.degrees(err):.3f}° > {math.degrees(limit):.3f}°"
    return ""


@dataclass(frozen=True, eq=False)
class RingAssignment:
    """Laser ids of a sweep, kept as ring starts when they come from the order (cheap to slice).

    Attributes:
        method: the method used: ``field``, ``order`` or ``geometry``.
        starts: int64[L] first point index of each laser's ring (``order``), else None.
        ring: int16[N] laser id per point (``field`` / ``geometry``), else None.
        num_points: N.
    """

    method: str
    starts: np.ndarray | None
    ring: np.ndarray | None
    num_points: int

    def _per_ring_counts(self, index: np.ndarray | None) -> np.ndarray:
        assert self.starts is not None
        if index is None:
            return np.diff(np.append(self.starts, self.num_points))
        # ``index`` is increasing, so each ring's points among it are one run
        return np.diff(np.append(np.searchsorted(index, self.starts), index.shape[0]))

    def labels(self, index: np.ndarray | None = None) -> np.ndarray:
        """int16 laser ids of the points ``index`` (int64[M], increasing) or of all points."""
        if self.ring is not None:
            return self.ring if index is None else self.ring[index]
        assert self.starts is not None
        return np.repeat(np.arange(self.starts.shape[0], dtype=np.int16), self._per_ring_counts(index))

    def rows(self, row_of_laser: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """int64 ``row_of_laser[laser id]`` of the points ``index`` (increasing) or of all points."""
        if self.ring is not None:
            return row_of_laser[self.labels(index)]
        return np.repeat(row_of_laser, self._per_ring_counts(index))


def assign_rings(
    xyz: np.ndarray,
    sensor: SensorModel,
    *,
    method: str = "auto",
    ring: np.ndarray | None = None,
    az: np.ndarray | None = None,
    noise_tolerance: float = DEFAULT_NOISE_TOLERANCE,
) -> RingAssignment:
    """:func:`recover_rings` without expanding order-derived ids to every point (the range image's path).

    ``az`` (:func:`azimuth` of ``xyz``) may be passed when the caller has it already.
    """
    _check_xyz(xyz)
    if method not in RING_METHODS:
        raise ValueError(f"ring method must be one of {', '.join(RING_METHODS)}, got {method!r}")
    n = int(xyz.shape[0])
    if method == "field":
        if ring is None:
            raise InvalidSweepError(FIELD_WITHOUT_RING)
        return RingAssignment("field", None, _check_field(ring, n, sensor), n)
    if method == "auto" and ring is not None:
        try:
            field: np.ndarray | None = _check_field(ring, n, sensor)
        except SensorModelError:
            # ids beyond the sensor's lasers: another numbering (a driver counting from 1) or another
            # sensor; the field is not this model's laser ids, so it is left for the order or geometry
            field = None
        if field is not None and (n < _MIN_FIELD_CHECK or sensor.num_lasers < 2):
            return RingAssignment("field", None, field, n)
        # auto: ids in range can still be another numbering (a ROS driver's ring 0 is the lowest beam,
        # the sensor model's laser 0 the one it lists first), and that image would be upside down. A
        # field whose points do not lie on their lasers' lines is left for the order or geometry.
        if field is not None:
            sample = _check_sample(n)
            if not _misfit(xyz, sample, field[sample].astype(np.int64), sensor):
                return RingAssignment("field", None, field, n)
    if n == 0:
        return RingAssignment("geometry" if method == "geometry" else "order", None, np.zeros(0, np.int16), 0)
    if method == "geometry":
        return RingAssignment("geometry", None, rings_from_geometry(xyz, sensor), n)
    az = azimuth(xyz) if az is None else az
    check = looks_ordered(xyz, az, sensor, noise_tolerance=noise_tolerance, check_geometry=method == "auto")
    if check.ok:
        return RingAssignment("order", check.starts, None, n)
    if method == "order":
        raise InvalidSweepError(
            f"ring method 'order' needs points stored ring after ring: {check.reason}; "
            "use 'geometry' (or 'auto') for unordered points"
        )
    return RingAssignment("geometry", None, rings_from_geometry(xyz, sensor), n)


def recover_rings(
    xyz: np.ndarray,
    *,
    method: str = "auto",
    ring: np.ndarray | None = None,
    sensor: SensorModel,
    noise_tolerance: float = DEFAULT_NOISE_TOLERANCE,
) -> tuple[np.ndarray, str]:
    """The laser id of every point.

    Args:
        xyz: float[N, 3] points (metres), in the sweep's order.
        method: ``auto`` | ``field`` | ``order`` | ``geometry`` (see the module docstring).
        ring: the sweep's ring field (int[N]) or None.
        sensor: the sensor model (laser count, elevations, offsets, ring start azimuth).
        noise_tolerance: backward azimuth steps under this (radians) are noise for ``order``.

    Returns:
        (int16[N] laser ids in [0, L), the method used: ``field``, ``order`` or ``geometry``). For N = 0
        the ids are empty and the method is ``field`` (ring given), ``geometry`` (asked for) or ``order``.

    Raises:
        InvalidSweepError: ``field`` without a ring field; ``order`` on points that are not ring after ring.
        SensorModelError: ``field`` with ring field ids outside the sensor's lasers (``auto`` leaves such a
            field for the order or the geometry).
    """
    result = assign_rings(xyz, sensor, method=method, ring=ring, noise_tolerance=noise_tolerance)
    return result.labels(), result.method


# --------------------------------------------------------------------------------------------- calibration


def _robust_line(
    rho: np.ndarray, z: np.ndarray, *, k: float = 3.5, floor: float = 1e-3, iterations: int = 30
) -> tuple[float, float, float, np.ndarray]:
    """Fit ``z = offset + slope · ρ`` robustly: least squares, then repeatedly refit on the points within
    ``k`` robust sigmas (1.4826 · MAD, at least ``floor`` metres) until the inlier set stops changing.

    Returns (offset, slope, RMS residual of the inliers in metres, bool inlier mask).
    """
    inlier = np.ones(rho.shape[0], dtype=bool)
    offset = slope = 0.0
    for _ in range(iterations):
        design = np.column_stack((np.ones(int(inlier.sum())), rho[inlier]))
        (offset, slope), *_ = np.linalg.lstsq(design, z[inlier], rcond=None)
        residual = z - (offset + slope * rho)
        sigma = 1.4826 * float(np.median(np.abs(residual[inlier])))
        updated = np.abs(residual) <= max(k * sigma, floor)
        if updated.sum() < 2 or np.array_equal(updated, inlier):
            break
        inlier = updated
    residual = z[inlier] - (offset + slope * rho[inlier])
    return float(offset), float(slope), float(np.sqrt(np.mean(residual**2))), inlier


def _wrap(angle: float) -> float:
    """``angle`` in (-π, π], never -0.0 (see ``SensorModel.ring_start_azimuth``)."""
    wrapped = math.remainder(angle, _TWO_PI) + 0.0
    return math.pi if wrapped == -math.pi else wrapped


def _provisional_ring_start(azimuths: Sequence[np.ndarray]) -> float:
    """A ring start every sweep agrees with: the middle of the common arc from each sweep's last point
    to its first (the only place a ring start can be if each sweep's rings are complete turns)."""
    base = float(azimuths[0][-1])
    lo, hi = -math.inf, math.inf
    for az in azimuths:
        start = base + _wrap(float(az[-1]) - base)
        length = (float(az[0]) - float(az[-1])) % _TWO_PI
        lo, hi = max(lo, start), min(hi, start + length)
    if lo > hi:
        az = azimuths[0]
        return _wrap(float(az[-1]) + 0.5 * ((float(az[0]) - float(az[-1])) % _TWO_PI))
    return _wrap(0.5 * (lo + hi))


def _refine_ring_start(
    azimuths: Sequence[np.ndarray],
    labels: Sequence[np.ndarray],
    starts: Sequence[np.ndarray],
    provisional: float,
    tol: float,
) -> float | None:
    """The ring start that the geometry labels support best.

    For each pair of consecutive rings (k, k+1), the true boundary is the split of the two provisional
    rings that agrees best with the geometry labels; the points either side of it give (a, b), and a
    ring start c splits them right iff the cut-relative azimuth drops there (φ_c(b) − φ_c(a) ≤ −tol).
    Candidates are the b's; the one splitting the most boundaries wins (ties: the first counter-clockwise
    from the provisional start). Every value between the largest a and the smallest b of the boundaries it
    splits explains the data as well; the one with the fewest decimals is returned (KITTI: exactly 0).
    """
    before, after = [], []
    for az, label, ring_start in zip(azimuths, labels, starts, strict=True):
        bounds = np.append(ring_start, az.shape[0])
        for k in range(ring_start.size - 1):
            first, last = int(bounds[k]), int(bounds[k + 2])
            segment = label[first:last]
            upper = np.cumsum(segment == k + 1)
            lower = np.cumsum((segment == k)[::-1])[::-1]
            # split t (1..len-1): points [first, first+t) are laser k, the rest laser k+1
            cost = upper[:-1] + lower[1:]
            t = int(np.argmin(cost)) + 1
            before.append(float(az[first + t - 1]))
            after.append(float(az[first + t]))
    if not after:
        return None
    a, b = np.array(before), np.array(after)

    def splits(cut: float) -> np.ndarray:
        return _cut_relative(b, cut) - _cut_relative(a, cut) <= -tol

    candidates = np.unique(b)
    candidates = candidates[np.argsort(_cut_relative(candidates, provisional), kind="stable")]
    best_count, best = -1, 0.0
    for candidate in candidates:
        count = int(np.count_nonzero(splits(float(candidate))))
        if count > best_count:
            best_count, best = count, float(candidate)
    if best_count <= 0:
        # no ring start splits any boundary (each split the geometry prefers falls between two points of
        # one azimuth: a dual-return sensor's): the geometry does not place it; the caller keeps its own
        return None
    chosen = splits(best)
    # each boundary's cuts run counter-clockwise from its a to its b, through `best`; measured from best
    # each way (not wrapped to ±π: a gap wider than half a turn put the a's ahead of best, lo above hi)
    lo = best - min((best - float(v)) % _TWO_PI for v in a[chosen])
    hi = best + min((float(v) - best) % _TWO_PI for v in b[chosen])
    for digits in range(10):
        cut = round(0.5 * (lo + hi), digits) + 0.0  # + 0.0: no negative zero
        # closed bounds: with −0.0 ending rings, 0.0 can be right; the split count decides exactly
        if lo <= cut <= hi and int(np.count_nonzero(splits(_wrap(cut)))) >= best_count:
            return _wrap(cut)
    return best


def _mounting_height(sweeps: Sequence[np.ndarray]) -> float:
    """Sensor height above the ground: per sweep, the densest 2 cm layer of z among points 4-12 m away
    horizontally (the road dominates there), refined to the median z within ±5 cm of it; the median over
    sweeps, negated, to the millimetre. Assumes level ground around the vehicle (on KITTI the sweeps
    disagree by a few centimetres: the road tilts)."""
    heights = []
    for xyz in sweeps:
        rho = np.hypot(xyz[:, 0], xyz[:, 1])
        z = xyz[(rho > 4.0) & (rho < 12.0), 2].astype(np.float64)
        z = z[(z > -5.0) & (z < 0.0)]
        if z.size < 100:
            continue
        hist, edges = np.histogram(z, bins=np.arange(-5.0, 0.0 + 1e-9, 0.02))
        peak = 0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])
        heights.append(-float(np.median(z[np.abs(z - peak) <= 0.05])))
    if not heights:
        raise InvalidSweepError(
            "cannot estimate the mounting height: too few points 4-12 m away below the sensor; "
            "pass mounting_height"
        )
    return round(float(np.median(heights)), 3)


#: Share of a sweep's points whose ring field must agree with the order's laser ids (the rest: jitter
#: at ring boundaries).
_MIN_FIELD_AGREEMENT = 0.98


def _check_ring_fields(
    rings: Sequence[np.ndarray | None], returns: Sequence[np.ndarray | None], starts: Sequence[np.ndarray]
) -> None:
    """Refuse a sweep whose ring field numbers its lasers otherwise than the order does (a driver's
    ring 0 is often the lowest beam, where the file's first ring is the highest)."""
    for i, (field, kept, found) in enumerate(zip(rings, returns, starts, strict=False)):
        if field is None:
            continue
        field = np.asarray(field) if kept is None else np.asarray(field)[kept]
        labels = _labels_from_starts(found, field.shape[0])
        agree = float(np.mean(field == labels)) if field.size else 1.0
        if agree < _MIN_FIELD_AGREEMENT:
            raise InvalidSweepError(
                f"sweep {i}'s ring field agrees with the ring order of its points for only {agree:.1%} of "
                "them: calibration numbers laser k as the k-th ring of the file, so a model fitted to "
                "these sweeps would put their ring field's points on the wrong lasers (reorder the rings "
                "to the field's numbering, or drop the ring field)"
            )


def _check_one_revolution(elevation: np.ndarray) -> None:
    """Refuse lasers fitted twice: a file holding two revolutions (two sweeps written one after the other,
    or one sweep twice) gives twice the rings, each laser with a twin a fit's noise away. A real sensor's
    closest lasers are not ten times closer than its mean spacing for a quarter of them."""
    num = elevation.size
    if num < 4:
        return
    gaps = np.diff(np.sort(elevation))
    mean_gap = float(elevation.max() - elevation.min()) / (num - 1)
    twins = int(np.count_nonzero(gaps < 0.1 * mean_gap))
    if twins >= num // 4:
        raise InvalidSweepError(
            f"{twins} of the {num} lasers the point order gives have a twin within "
            f"{math.degrees(0.1 * mean_gap):.3f}° (a tenth of the mean spacing): the file holds each laser "
            "twice, probably more than one revolution (two sweeps one after the other); calibrate from "
            "files of one sweep each"
        )


def calibrate_sensor(
    sweeps: Sequence[np.ndarray],
    *,
    name: str,
    mounting_height: float | None = None,
    ring_start_azimuth: float | None = None,
    columns_360: int = 2048,
    min_range: float = 1.0,
    command: str = "",
    frames: Sequence[FrameRecord] = (),
    noise_tolerance: float = DEFAULT_NOISE_TOLERANCE,
    rings: Sequence[np.ndarray | None] = (),
) -> SensorModel:
    """Fit a sensor model to ordered sweeps (stored ring after ring, like KITTI ``.bin`` files).

    Args:
        sweeps: float[N_i, ≥3] points of each sweep, in file order.
        rings: each sweep's ring field (int[N_i]) or None, when the sweeps carry one; the field must
            number the lasers as the fit does (laser k = the file's k-th ring), or the model would put
            those sweeps' points on the wrong lasers.
        name: the model's name.
        mounting_height: metres above the ground; estimated from the ground returns when None
            (see :func:`_mounting_height`).
        ring_start_azimuth: where each ring starts (radians); estimated when None.
        columns_360: azimuth bins per turn to record.
        min_range: points closer than this horizontally (metres) are left out of the fits.
        command, frames: recorded in the model's calibration record.

    Procedure: a provisional ring start from the sweeps' start/end arcs gives a provisional segmentation
    (every sweep must have the same number of rings L); each laser's line z = o + tan(θ)·ρ is fitted to
    its points of all sweeps with a robust (iteratively trimmed) least-squares fit; the ring start is
    then refined so the ring boundaries agree with those lines' labels, and the lines are refitted on the
    final segmentation. Elevation θ = atan(slope), vertical offset o = intercept.

    Raises:
        InvalidSweepError: no sweeps, empty or non-finite sweeps, sweeps whose ring counts differ or
            that are not stored ring after ring (fewer than 2 rings), or a ring field that numbers the
            lasers otherwise.
    """
    if not sweeps:
        raise InvalidSweepError("calibration needs at least one sweep")
    if rings and len(rings) != len(sweeps):
        raise ValueError(f"got {len(rings)} ring fields for {len(sweeps)} sweeps")
    tol = _check_tolerance(noise_tolerance)
    clouds, kept, placeholders_left_out = [], [], []
    for i, xyz in enumerate(sweeps):
        _check_xyz(xyz)
        if xyz.shape[0] < 2:
            raise InvalidSweepError(f"sweep {i} has {xyz.shape[0]} points; calibration needs full sweeps")
        if not np.isfinite(xyz[:, :3]).all():
            raise InvalidSweepError(f"sweep {i} has non-finite coordinates")
        # Without the no-return placeholders, as the range image drops them before it reads the order:
        # each one is at azimuth atan2(0, 0) = 0, so one mid-ring splits its ring (a laser too many).
        returns = returns_of(xyz)
        placeholders_left_out.append(returns)
        if returns is not None:
            xyz = xyz[returns]
            if xyz.shape[0] < 2:
                raise InvalidSweepError(
                    f"sweep {i} has {xyz.shape[0]} points that are not at the origin; calibration needs "
                    "full sweeps"
                )
        kept.append(xyz)
        clouds.append(np.asarray(xyz[:, :3], dtype=np.float64))
    # the same azimuths (and precision) the order method computes at run time
    azimuths = [azimuth(xyz) for xyz in kept]
    rho = [np.hypot(c[:, 0], c[:, 1]) for c in clouds]

    def segment(ring_start: float) -> list[np.ndarray]:
        found = [ring_starts_from_order(az, ring_start, noise_tolerance=tol) for az in azimuths]
        counts = [s.size for s in found]
        if len(set(counts)) != 1:
            raise InvalidSweepError(
                f"the sweeps have different ring counts {counts} (ring start "
                f"{math.degrees(ring_start):.3f}°); calibration needs ordered sweeps of one sensor"
            )
        if counts[0] < 2:
            # A sweep stored in firing order (column after column) crosses the ring start once.
            raise InvalidSweepError(
                f"the point order gives {counts[0]} ring(s): the points are not stored ring after ring "
                "(calibration needs ordered sweeps, such as KITTI .bin files, not a driver's firing order)"
            )
        return found

    def fit(starts: list[np.ndarray]) -> tuple[np.ndarray, ...]:
        num = starts[0].size
        labels = [_labels_from_starts(s, c.shape[0]) for s, c in zip(starts, clouds, strict=True)]
        all_rho = np.concatenate(rho)
        all_z = np.concatenate([c[:, 2] for c in clouds])
        all_label = np.concatenate(labels)
        keep = all_rho >= min_range
        order = np.argsort(all_label[keep], kind="stable")
        r, zz, lab = all_rho[keep][order], all_z[keep][order], all_label[keep][order]
        bounds = np.searchsorted(lab, np.arange(num + 1))
        out = np.zeros((5, num))
        for k in range(num):
            part = slice(bounds[k], bounds[k + 1])
            if bounds[k + 1] - bounds[k] < 2:
                raise InvalidSweepError(
                    f"laser {k} of the {num} rings the point order gives has fewer than 2 points beyond "
                    f"{min_range} m; cannot fit it (are the points stored ring after ring?)"
                )
            offset, slope, rms, inlier = _robust_line(r[part], zz[part])
            out[:, k] = offset, math.atan(slope), rms, float(inlier.mean()), bounds[k + 1] - bounds[k]
        _check_one_revolution(out[1])
        median_rms = float(np.median(out[2]))
        if median_rms > MAX_CALIBRATION_RMS_M:
            # a firing order over more than one turn gives a ring a turn: it passed the ring count's check
            raise InvalidSweepError(
                f"the points of the {num} rings the point order gives do not lie on lines as a laser's "
                f"do (median RMS residual {median_rms:.2f} m, more than {MAX_CALIBRATION_RMS_M:g} m): the "
                "points are not stored ring after ring (calibration needs ordered sweeps, such as KITTI "
                ".bin files, not a driver's firing order)"
            )
        return tuple(out)

    if ring_start_azimuth is None:
        provisional = _provisional_ring_start(azimuths)
        starts = segment(provisional)
        offset, elevation, *_ = fit(starts)
        rough = SensorModel(name=name, elevation=elevation, vertical_offset=offset, mounting_height=0.0)
        labels = [rings_from_geometry(c, rough).astype(np.int64) for c in clouds]
        refined = _refine_ring_start(azimuths, labels, starts, provisional, tol)
        ring_start = provisional if refined is None else refined
        outcome = (
            "kept: no ring start splits the ring boundaries the fitted lines prefer"
            if refined is None
            else f"refined to {math.degrees(ring_start):.6f}° so ring boundaries agree with the fitted lines"
        )
        start_method = (
            f"ring start estimated: provisional {math.degrees(provisional):.4f}° (middle of the sweeps' "
            f"common start/end arc), {outcome}"
        )
    else:
        ring_start = _wrap(float(ring_start_azimuth))
        start_method = f"ring start given: {math.degrees(ring_start):.6f}°"
    starts = segment(ring_start)
    _check_ring_fields(rings, placeholders_left_out, starts)
    offset, elevation, rms, inliers, counts = fit(starts)
    if mounting_height is None:
        height = _mounting_height(clouds)
        height_method = (
            f"mounting height {height:.3f} m estimated from ground returns (densest 2 cm z layer 4-12 m "
            "away, median within ±5 cm, median over sweeps)"
        )
    else:
        height = float(mounting_height)
        height_method = f"mounting height {height:.3f} m given"
    method = (
        f"laser id = ring position in the file (ring 0 first); per laser a robust line z = o + tan(θ)·ρ "
        f"(trimmed least squares, 3.5 robust σ, ρ >= {min_range:g} m) over all sweeps; {start_method}; "
        f"{height_method}"
    )
    record = CalibrationRecord(
        command=command,
        frames=tuple(frames),
        residual_rms=rms,
        inlier_fraction=inliers,
        num_points=counts,
        method=method,
    )
    return SensorModel(
        name=name,
        elevation=elevation,
        vertical_offset=offset,
        mounting_height=height,
        columns_360=columns_360,
        ring_start_azimuth=ring_start,
        provenance=(
            f"calibrated by service.rings.calibrate_sensor on {len(clouds)} ordered sweep(s) "
            f"({sum(c.shape[0] for c in clouds)} points); derived parameters, not sensor data"
        ),
        calibration=record,
    )
