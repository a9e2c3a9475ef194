"""Procedural street scenes for the LiDAR simulator, deterministic by the generator passed in.

A scene (sensor frame: x forward, y left, z up, metres; the sensor origin sits ``mounting_height`` above
the road under it) is:

- a :class:`~model_export.data.raycast.Ground`: a road with a slight slope and roughness, lane markings,
  curbs stepping up to sidewalks and verges;
- labelled objects (:class:`SceneObject`): KITTI types with their ground-truth :class:`Box3D`, built as
  composite shapes (vehicles: wheels, body, glass cabin, roof, plates; pedestrians: legs, torso, head;
  cyclists: wheels, frame, rider). Their kinds, sizes, positions and headings come from KITTI's label
  statistics (:mod:`model_export.data.kitti_stats`) and are then fitted to the street: vehicles on the
  road are parked along the curb or moving in a lane, heading along the street. Besides the front view
  that KITTI labels, objects are placed all around the sensor (statistics turned by ±90° and 180°), plus
  rows of parked cars along the curbs;
- scenery solids (unlabelled): building facades along the street with gaps, walls/fences, poles with
  signs, trees (trunk + crown) and bushes.

No two footprints (labelled boxes, scenery, the ego vehicle) overlap in the bird's-eye view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from model_export.data.kitti import Box3D
from model_export.data.kitti_stats import ObjectStats, SampledObject
from model_export.data.raycast import Box, Cylinder, Ellipsoid, Ground, Part, Solid

#: owner id of scenery solids (negative: not a labelled object; see raycast.NO_HIT / GROUND)
SCENERY = -3
#: what a scenery solid is (:attr:`Scene.scenery_kinds`): facades and the row behind them, low walls
#: and fences, poles (some with a sign), trees (trunk and crown), bushes
SCENERY_KINDS = ("building", "wall", "pole", "tree", "bush")

#: the KITTI types :attr:`SceneConfig.vulnerable_draws` adds
VULNERABLE_KINDS = ("Pedestrian", "Cyclist")
VEHICLE_KINDS = ("Car", "Van", "Truck", "Tram", "Misc")


@dataclass(frozen=True)
class Reflectivity:
    """Surface reflectivities in KITTI's intensity scale at normal incidence and short range ([0, 1])."""

    asphalt: float = 0.38
    marking: float = 0.75
    curb: float = 0.36
    sidewalk: float = 0.38
    verge: float = 0.40
    facade: tuple[float, float] = (0.15, 0.65)
    paint: tuple[float, float] = (0.08, 0.55)
    glass: float = 0.06
    tyre: float = 0.03
    plate: float = 0.90
    clothes: tuple[float, float] = (0.08, 0.45)
    skin: float = 0.30
    bark: float = 0.28
    foliage: tuple[float, float] = (0.35, 0.6)
    metal: float = 0.25
    sign: float = 0.95
    fence: float = 0.22


@dataclass(frozen=True)
class SceneConfig:
    """What goes into a scene.

    Attributes:
        object_scale: multiplies the number of labelled objects drawn from the statistics (0: none).
        vulnerable_draws: extra draws from the statistics per direction of which only the pedestrians
            and cyclists are kept (:data:`VULNERABLE_KINDS`): more of the rare classes per frame, at
            their KITTI sizes and positions, without crowding the street with vehicles (the idea of
            SECOND's ground-truth sampling, done in the scene so the occlusions stay right). 0: none,
            and no random draw moves (sim-val is written with 0).
        surround: also place objects behind and beside the sensor (not only KITTI's front view).
        parked_rows: add rows of parked cars along the curbs outside the front view.
        scenery: buildings, walls, poles, trees and bushes.
        street_half_length: (min, max) metres the building rows reach along the street.
        ego_footprint: (x_min, x_max, half_width) metres of the vehicle carrying the sensor (kept free).
        reflectivity: surface reflectivities.
    """

    object_scale: float = 1.0
    vulnerable_draws: int = 0
    surround: bool = True
    parked_rows: bool = True
    scenery: bool = True
    street_half_length: tuple[float, float] = (55.0, 110.0)
    ego_footprint: tuple[float, float, float] = (-2.7, 2.1, 0.9)
    reflectivity: Reflectivity = field(default_factory=Reflectivity)

    def __post_init__(self) -> None:
        if self.object_scale < 0:
            raise ValueError(f"object_scale must be ≥ 0, got {self.object_scale}")
        if self.vulnerable_draws < 0:
            raise ValueError(f"vulnerable_draws must be ≥ 0, got {self.vulnerable_draws}")


@dataclass(frozen=True, eq=False)
class SceneObject:
    """A labelled object: KITTI type, its box (LiDAR frame, volume centre) and its shape."""

    kind: str
    box: Box3D
    solid: Solid


@dataclass(frozen=True, eq=False)
class Scene:
    """Ground, labelled objects (owner id = index) and scenery.

    ``scenery_kinds`` names each scenery solid (same order): one of :data:`SCENERY_KINDS`.
    """

    ground: Ground
    objects: tuple[SceneObject, ...]
    scenery: tuple[Solid, ...]
    scenery_kinds: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.scenery_kinds) != len(self.scenery):
            raise ValueError(f"{len(self.scenery)} scenery solids but {len(self.scenery_kinds)} kinds")
        unknown = set(self.scenery_kinds) - set(SCENERY_KINDS)
        if unknown:
            raise ValueError(f"unknown scenery kinds {sorted(unknown)}; known: {', '.join(SCENERY_KINDS)}")

    def solids(self) -> list[Solid]:
        """Every solid, labelled objects first (in index order)."""
        return [obj.solid for obj in self.objects] + list(self.scenery)


# ------------------------------------------------------------------------------------------- footprints


class _Occupancy:
    """BEV rectangles placed so far, with an exact separating-axis overlap test."""

    def __init__(self) -> None:
        self._corners: list[np.ndarray] = []
        self._centers: list[tuple[float, float]] = []
        self._radii: list[float] = []

    @staticmethod
    def corners(cx: float, cy: float, length: float, width: float, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = 0.5 * length, 0.5 * width
        local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
        return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])

    def overlaps(self, cx: float, cy: float, length: float, width: float, yaw: float, margin: float) -> bool:
        if not self._corners:
            return False
        radius = 0.5 * math.hypot(length, width) + margin
        centers = np.array(self._centers)
        near = np.flatnonzero(
            np.hypot(centers[:, 0] - cx, centers[:, 1] - cy) < np.array(self._radii) + radius
        )
        if near.size == 0:
            return False
        mine = self.corners(cx, cy, length + 2 * margin, width + 2 * margin, yaw)
        for index in near:
            if _quads_overlap(mine, self._corners[index]):
                return True
        return False

    def add(self, cx: float, cy: float, length: float, width: float, yaw: float) -> None:
        self._corners.append(self.corners(cx, cy, length, width, yaw))
        self._centers.append((cx, cy))
        self._radii.append(0.5 * math.hypot(length, width))

    def try_add(
        self, cx: float, cy: float, length: float, width: float, yaw: float, margin: float = 0.2
    ) -> bool:
        if self.overlaps(cx, cy, length, width, yaw, margin):
            return False
        self.add(cx, cy, length, width, yaw)
        return True


def _quads_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals (float[4, 2]); touching counts as apart."""
    for quad in (a, b):
        edges = np.roll(quad, -1, axis=0) - quad
        axes = np.column_stack([-edges[:, 1], edges[:, 0]])
        pa = a @ axes.T
        pb = b @ axes.T
        if np.any((pa.max(axis=0) <= pb.min(axis=0)) | (pb.max(axis=0) <= pa.min(axis=0))):
            return False
    return True


# ---------------------------------------------------------------------------------------- composite shapes


def _to_world(
    local: tuple[float, float, float], cx: float, cy: float, z0: float, yaw: float
) -> tuple[float, float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return (cx + c * local[0] - s * local[1], cy + s * local[0] + c * local[1], z0 + local[2])


def _box(local_center, half, frame, refl: float) -> Box:
    cx, cy, z0, yaw = frame
    return Box(_to_world(local_center, cx, cy, z0, yaw), tuple(half), yaw, refl)


def _ell(local_center, radii, frame, refl: float) -> Ellipsoid:
    cx, cy, z0, yaw = frame
    return Ellipsoid(_to_world(local_center, cx, cy, z0, yaw), tuple(radii), yaw, refl)


def _cyl(local_xy, radius: float, z_range, frame, refl: float) -> Cylinder:
    cx, cy, z0, yaw = frame
    x, y, _ = _to_world((local_xy[0], local_xy[1], 0.0), cx, cy, z0, yaw)
    return Cylinder(x, y, radius, z0 + z_range[0], z0 + z_range[1], refl)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def vehicle_parts(
    kind: str,
    size: np.ndarray,
    frame: tuple[float, float, float, float],
    rng: np.random.Generator,
    refl: Reflectivity,
) -> tuple[Part, ...]:
    """Composite shape of a vehicle of ``size`` (l, w, h) standing at frame (x, y, bottom z, heading).

    Every part lies inside the box shrunk by a small margin, so noisy returns stay inside the label.
    """
    length, width, height = (float(v) for v in size)
    m = 0.04
    hl, hw = 0.5 * length - m, 0.5 * width - m
    paint = _uniform(rng, refl.paint)
    parts: list[Part] = []
    if kind == "Misc":
        return (_box((0.0, 0.0, 0.5 * height), (hl, hw, 0.5 * height - m), frame, paint),)
    wheel_r = min(0.36, 0.22 * height, 0.25 * length)
    axles = 2 if kind in ("Car", "Van") else 3
    wheel_x = np.linspace(
        hl - max(0.18 * length, wheel_r + 0.1), -hl + max(0.18 * length, wheel_r + 0.1), axles
    )
    if kind != "Tram":
        for x in wheel_x:
            for side in (-1.0, 1.0):
                parts.append(
                    _ell((x, side * (hw - 0.12), wheel_r), (wheel_r, 0.11, wheel_r), frame, refl.tyre)
                )
    if kind == "Car":
        body_top = 0.58 * height
        parts.append(
            _box(
                (0.0, 0.0, 0.5 * (0.22 * height + body_top)),
                (hl, hw, 0.5 * (body_top - 0.22 * height)),
                frame,
                paint,
            )
        )
        cabin_l = 0.5 * length
        cabin_x = -0.05 * length
        parts.append(
            _box(
                (cabin_x, 0.0, 0.5 * (body_top + height - m)),
                (0.5 * cabin_l, hw - 0.08, 0.5 * (height - m - body_top)),
                frame,
                refl.glass,
            )
        )
        parts.append(
            _box(
                (cabin_x - 0.03 * length, 0.0, height - m - 0.03),
                (0.4 * cabin_l, hw - 0.1, 0.03),
                frame,
                paint,
            )
        )
        for side in (-1.0, 1.0):
            parts.append(
                _box(
                    (side * (hl - 0.005), 0.0, 0.42 * height), (0.01, min(0.26, hw), 0.06), frame, refl.plate
                )
            )
    elif kind == "Van":
        body_top = 0.5 * height
        parts.append(
            _box(
                (0.0, 0.0, 0.5 * (0.18 * height + body_top)),
                (hl, hw, 0.5 * (body_top - 0.18 * height)),
                frame,
                paint,
            )
        )
        parts.append(
            _box(
                (-0.08 * length, 0.0, 0.5 * (body_top + height - m)),
                (0.42 * length - m, hw, 0.5 * (height - m - body_top)),
                frame,
                paint,
            )
        )
        parts.append(
            _box(
                (0.36 * length - m, 0.0, 0.5 * (body_top + 0.85 * height)),
                (0.08 * length, hw - 0.05, 0.5 * (0.85 * height - body_top)),
                frame,
                refl.glass,
            )
        )
        parts.append(_box((-(hl - 0.005), 0.0, 0.4 * height), (0.01, min(0.26, hw), 0.06), frame, refl.plate))
    elif kind == "Truck":
        cab_l = min(2.3, 0.35 * length)
        parts.append(
            _box(
                (hl - 0.5 * cab_l, 0.0, 0.5 * (0.25 * height + 0.82 * height)),
                (0.5 * cab_l, hw, 0.5 * 0.57 * height),
                frame,
                paint,
            )
        )
        cargo_l = 2 * hl - cab_l - 0.2
        cargo = _uniform(rng, (0.25, 0.6))
        parts.append(
            _box(
                (-hl + 0.5 * cargo_l, 0.0, 0.5 * (0.3 * height + height - m)),
                (0.5 * cargo_l, hw, 0.5 * (0.7 * height - m)),
                frame,
                cargo,
            )
        )
    else:  # Tram
        parts.append(
            _box(
                (0.0, 0.0, 0.5 * (0.12 * height + 0.9 * height)), (hl, hw, 0.5 * 0.78 * height), frame, paint
            )
        )
        parts.append(
            _box(
                (0.0, 0.0, 0.5 * (0.45 * height + 0.8 * height)),
                (hl + 0.005, hw + 0.005, 0.5 * 0.35 * height),
                frame,
                refl.glass,
            )
        )
        parts.append(
            _box(
                (0.0, 0.0, 0.5 * (0.9 * height + height - m)),
                (0.3 * hl, 0.5 * hw, 0.5 * (0.1 * height - m)),
                frame,
                refl.metal,
            )
        )
    return tuple(parts)


def person_parts(
    kind: str,
    size: np.ndarray,
    frame: tuple[float, float, float, float],
    rng: np.random.Generator,
    refl: Reflectivity,
) -> tuple[Part, ...]:
    """Composite shape of a pedestrian, a sitting person or a cyclist (legs, torso, head; bike)."""
    length, width, height = (float(v) for v in size)
    m = 0.03
    top_clothes = _uniform(rng, refl.clothes)
    trousers = _uniform(rng, refl.clothes)
    head_r = min(0.11, 0.5 * width - m, 0.08 * height)
    parts: list[Part] = []
    if kind == "Cyclist":
        wheel_r = min(0.34, 0.5 * length / 2.6, 0.25 * height)
        wx = 0.5 * length - m - wheel_r
        for x in (wx, -wx):
            parts.append(_ell((x, 0.0, wheel_r), (wheel_r, 0.025, wheel_r), frame, refl.tyre))
        parts.append(_box((0.0, 0.0, 1.4 * wheel_r), (wx * 0.8, 0.03, 0.35 * wheel_r), frame, refl.metal))
        seat = 2.0 * wheel_r + 0.15
        for side in (-1.0, 1.0):
            parts.append(_cyl((0.05 * side, side * 0.12), 0.06, (wheel_r, seat), frame, trousers))
        torso_top = height - 2 * head_r - m
        parts.append(
            _ell(
                (0.05, 0.0, 0.5 * (seat + torso_top)),
                (0.22, min(0.2, 0.5 * width - m), 0.5 * (torso_top - seat)),
                frame,
                top_clothes,
            )
        )
        parts.append(_ell((0.15, 0.0, height - m - head_r), (head_r, head_r, head_r), frame, refl.skin))
        return tuple(parts)
    if kind == "Person_sitting":
        seat = 0.38 * height
        parts.append(
            _box(
                (0.1, 0.0, 0.5 * seat),
                (min(0.3, 0.5 * length - m), min(0.18, 0.5 * width - m), 0.5 * seat),
                frame,
                trousers,
            )
        )
        torso_top = height - 2 * head_r - m
        parts.append(
            _ell(
                (-0.1, 0.0, 0.5 * (seat + torso_top)),
                (0.14, min(0.2, 0.5 * width - m), 0.5 * (torso_top - seat)),
                frame,
                top_clothes,
            )
        )
        parts.append(_ell((-0.08, 0.0, height - m - head_r), (head_r, head_r, head_r), frame, refl.skin))
        return tuple(parts)
    hip = 0.48 * height
    stride = min(0.5 * length - 0.1, _uniform(rng, (0.0, 0.2)))
    for side in (-1.0, 1.0):
        parts.append(_cyl((side * stride, side * 0.1), 0.07, (0.0, hip + 0.05), frame, trousers))
    torso_top = height - 2 * head_r - m - 0.02
    parts.append(
        _ell(
            (0.0, 0.0, 0.5 * (hip + torso_top)),
            (min(0.14, 0.5 * length - m), min(0.22, 0.5 * width - m), 0.5 * (torso_top - hip) + 0.03),
            frame,
            top_clothes,
        )
    )
    parts.append(_ell((0.0, 0.0, height - m - head_r), (head_r, head_r * 0.9, head_r), frame, refl.skin))
    return tuple(parts)


# --------------------------------------------------------------------------------------------- the street


def make_ground(rng: np.random.Generator, mounting_height: float, refl: Reflectivity) -> Ground:
    """A random street the sensor stands on (in a lane), with curbs, sidewalks and markings."""
    half_width = _uniform(rng, (3.5, 7.0))
    lane = float(np.clip(-0.5 * half_width + rng.normal(0.0, 0.6), -half_width + 1.3, half_width - 1.3))
    yaw = float(rng.normal(0.0, 0.04))
    terms = 4
    wavelength = rng.uniform(4.0, 20.0, terms)
    direction = rng.uniform(0.0, 2 * math.pi, terms)
    k = 2 * math.pi / wavelength
    return Ground(
        base=-mounting_height,
        slope_x=float(rng.normal(0.0, 0.012)),
        slope_y=float(rng.normal(0.0, 0.008)),
        rough_amplitude=tuple(float(a) for a in rng.uniform(0.002, 0.008, terms)),
        rough_kx=tuple(float(v) for v in k * np.cos(direction)),
        rough_ky=tuple(float(v) for v in k * np.sin(direction)),
        rough_phase=tuple(float(v) for v in rng.uniform(0.0, 2 * math.pi, terms)),
        street_yaw=yaw,
        street_offset=-lane / math.cos(yaw),
        road_half_width=half_width,
        sidewalk_width=_uniform(rng, (1.5, 3.5)),
        curb_height=_uniform(rng, (0.08, 0.18)),
        marking_offsets=(0.0,) if half_width > 4.5 else (),
        dash_period=_uniform(rng, (6.0, 12.0)),
        road_reflectivity=refl.asphalt * _uniform(rng, (0.85, 1.15)),
        marking_reflectivity=refl.marking,
        curb_reflectivity=refl.curb,
        sidewalk_reflectivity=refl.sidewalk * _uniform(rng, (0.85, 1.15)),
        verge_reflectivity=refl.verge,
    )


class _Street:
    """Street-frame helpers: (s along, u across) ↔ sensor (x, y)."""

    def __init__(self, ground: Ground) -> None:
        self.ground = ground
        self.c, self.s = math.cos(ground.street_yaw), math.sin(ground.street_yaw)

    def to_street(self, x: float, y: float) -> tuple[float, float]:
        g = self.ground
        return float(g.along(x, y)), float(g.lateral(x, y))

    def to_xy(self, s: float, u: float) -> tuple[float, float]:
        return (self.c * s - self.s * u, self.s * s + self.c * u + self.ground.street_offset)

    def ground_z(self, x: float, y: float) -> float:
        return float(self.ground.height(np.float64(x), np.float64(y)))


def _fit_to_street(
    sample: SampledObject, street: _Street, rng: np.random.Generator
) -> tuple[float, float, float]:
    """(x, y, heading) of a sampled object moved onto a plausible place of this street."""
    g = street.ground
    x, y = sample.xy
    s, u = street.to_street(x, y)
    length, width, _ = sample.size
    heading = sample.heading
    road = g.road_half_width
    if sample.kind in VEHICLE_KINDS:
        if abs(u) < road - 0.3:
            side = 1.0 if u >= 0 else -1.0
            if abs(u) > road - 2.6 or sample.kind == "Misc":
                u = side * (road - 0.5 * width - 0.25)
                heading = g.street_yaw + (math.pi if rng.random() < 0.2 else 0.0)
            else:
                u = float(np.clip(u, -road + 0.5 * width + 0.3, road - 0.5 * width - 0.3))
                heading = g.street_yaw + (math.pi if u > 0 else 0.0)
            heading += float(rng.normal(0.0, 0.03))
        else:
            side = 1.0 if u >= 0 else -1.0
            u = side * max(abs(u), road + g.sidewalk_width + 0.5 * max(length, width) + 0.3)
    elif sample.kind == "Cyclist" and abs(u) < road:
        heading = g.street_yaw + (math.pi if rng.random() < 0.4 else 0.0) + float(rng.normal(0.0, 0.1))
    x, y = street.to_xy(s, u)
    return x, y, heading


def _turn(sample: SampledObject, angle: float) -> SampledObject:
    c, s = math.cos(angle), math.sin(angle)
    x, y = sample.xy
    return SampledObject(sample.kind, sample.size, (c * x - s * y, s * x + c * y), sample.heading + angle)


def _place_objects(
    samples: list[SampledObject],
    street: _Street,
    occupancy: _Occupancy,
    rng: np.random.Generator,
    refl: Reflectivity,
) -> list[SceneObject]:
    out = []
    for sample in samples:
        x, y, heading = _fit_to_street(sample, street, rng)
        length, width, height = sample.size
        for attempt in range(4):
            if attempt:
                # a nudge along the street usually finds a free slot (parked rows are dense)
                dx, dy = street.to_xy(float(rng.normal(0.0, 2.5)), 0.0)
                x, y = x + dx, y + dy - street.ground.street_offset
            if math.hypot(x, y) < 2.0 or math.hypot(x, y) > 110.0:
                continue
            if occupancy.try_add(x, y, length, width, heading):
                bottom = street.ground_z(x, y)
                size = np.array(sample.size)
                frame = (x, y, bottom, heading)
                if sample.kind in VEHICLE_KINDS:
                    parts = vehicle_parts(sample.kind, size, frame, rng, refl)
                else:
                    parts = person_parts(sample.kind, size, frame, rng, refl)
                box = Box3D(center=np.array([x, y, bottom + 0.5 * height]), size=size, heading=heading)
                solid = Solid(parts, (x, y), (length, width), heading, bottom, bottom + height, len(out))
                out.append(SceneObject(sample.kind, box, solid))
                break
    return out


def _parked_rows(street: _Street, rng: np.random.Generator, half_length: float) -> list[SampledObject]:
    g = street.ground
    out = []
    for side in (-1.0, 1.0):
        if rng.random() > 0.6:
            continue
        s = -half_length + _uniform(rng, (0.0, 10.0))
        while s < half_length:
            length = float(rng.normal(4.1, 0.4))
            kind = "Van" if rng.random() < 0.1 else "Car"
            size = (
                length + (1.0 if kind == "Van" else 0.0),
                float(rng.normal(1.7, 0.08)),
                float(rng.normal(1.55, 0.1)),
            )
            s += 0.5 * size[0]
            x, y = street.to_xy(s, side * (g.road_half_width - 1.1))
            if abs(math.atan2(y, x)) > math.radians(50.0):
                out.append(SampledObject(kind, size, (x, y), g.street_yaw))
            s += (
                0.5 * size[0]
                + _uniform(rng, (0.5, 2.5))
                + (_uniform(rng, (5.0, 20.0)) if rng.random() < 0.15 else 0.0)
            )
    return out


def _scenery(
    street: _Street, occupancy: _Occupancy, rng: np.random.Generator, config: SceneConfig
) -> list[tuple[str, Solid]]:
    g = street.ground
    refl = config.reflectivity
    yaw = g.street_yaw
    out: list[tuple[str, Solid]] = []  # (kind, solid)
    half_length = _uniform(rng, config.street_half_length)
    sidewalk_outer = g.road_half_width + g.sidewalk_width

    def add_box(
        s: float,
        u: float,
        length: float,
        width: float,
        z0: float,
        height: float,
        refl_value: float,
        margin: float = 0.2,
        kind: str = "building",
    ) -> bool:
        x, y = street.to_xy(s, u)
        if not occupancy.try_add(x, y, length, width, yaw, margin):
            return False
        part = Box((x, y, z0 + 0.5 * height), (0.5 * length, 0.5 * width, 0.5 * height), yaw, refl_value)
        out.append((kind, Solid((part,), (x, y), (length, width), yaw, z0, z0 + height, SCENERY)))
        return True

    walk_z = g.base + g.curb_height
    for side in (-1.0, 1.0):
        s = -half_length
        while s < half_length:
            if rng.random() < 0.15:
                s += _uniform(rng, (4.0, 15.0))
                continue
            length = _uniform(rng, (8.0, 35.0))
            depth = _uniform(rng, (8.0, 20.0))
            setback = 0.0 if rng.random() < 0.6 else _uniform(rng, (1.0, 6.0))
            height = _uniform(rng, (5.0, 25.0))
            u = side * (sidewalk_outer + setback + 0.5 * depth)
            z0 = walk_z + g.slope_x * street.to_xy(s + 0.5 * length, u)[0] - 0.3
            add_box(s + 0.5 * length, u, length, depth, z0, height + 0.3, _uniform(rng, refl.facade))
            if setback > 1.5 and rng.random() < 0.6:
                wall_h = _uniform(rng, (0.7, 2.0))
                wall_refl = refl.fence if rng.random() < 0.5 else _uniform(rng, refl.facade)
                add_box(
                    s + 0.5 * length,
                    side * (sidewalk_outer + 0.3),
                    length * 0.9,
                    0.2,
                    z0,
                    wall_h + 0.3,
                    wall_refl,
                    0.05,
                    kind="wall",
                )
            s += length
        # a second row behind the facades: real streets rarely open onto nothing through a gap
        s = -half_length
        while s < half_length:
            length = _uniform(rng, (15.0, 40.0))
            if rng.random() > 0.1:
                u = side * (sidewalk_outer + _uniform(rng, (27.0, 35.0)) + 5.0)
                z0 = walk_z + g.slope_x * street.to_xy(s + 0.5 * length, u)[0] - 0.5
                add_box(
                    s + 0.5 * length,
                    u,
                    length,
                    10.0,
                    z0,
                    _uniform(rng, (6.0, 30.0)),
                    _uniform(rng, refl.facade),
                )
            s += length
    # the far ends: a facade across the street closes the view in most scenes
    for end in (-1.0, 1.0):
        if rng.random() < 0.7:
            add_box(
                end * (half_length + 10.0),
                0.0,
                12.0,
                2 * sidewalk_outer + 20.0,
                g.base - 0.3 + g.slope_x * end * half_length,
                _uniform(rng, (6.0, 25.0)),
                _uniform(rng, refl.facade),
            )

    for side in (-1.0, 1.0):
        s = -half_length + _uniform(rng, (0.0, 15.0))
        while s < half_length:
            u = side * (g.road_half_width + 0.45)
            x, y = street.to_xy(s, u)
            r = _uniform(rng, (0.06, 0.15))
            height = _uniform(rng, (3.0, 9.0))
            # the footprint holds the sign plate too (0.35 m either side of the pole)
            if occupancy.try_add(x, y, 0.8, 0.8, yaw, 0.1):
                z0 = street.ground_z(x, y)
                parts: list[Part] = [Cylinder(x, y, r, z0, z0 + height, refl.metal)]
                if rng.random() < 0.4:
                    parts.append(
                        Box((x, y, z0 + 0.8 * height), (0.03, 0.35, 0.35), yaw + math.pi / 2, refl.sign)
                    )
                out.append(
                    ("pole", Solid(tuple(parts), (x, y), (0.8, 0.8), yaw, z0, z0 + height + 0.4, SCENERY))
                )
            s += _uniform(rng, (12.0, 35.0))
        s = -half_length + _uniform(rng, (0.0, 10.0))
        while s < half_length:
            u = side * (
                sidewalk_outer - _uniform(rng, (0.6, 1.2))
                if rng.random() < 0.6
                else sidewalk_outer + _uniform(rng, (1.0, 5.0))
            )
            x, y = street.to_xy(s, u)
            crown = _uniform(rng, (1.0, 3.0))
            if occupancy.try_add(x, y, 2 * crown, 2 * crown, 0.0, 0.1):
                z0 = street.ground_z(x, y)
                trunk_h = _uniform(rng, (1.8, 4.0))
                crown_h = _uniform(rng, (1.0, 2.5))
                trunk_r = _uniform(rng, (0.1, 0.3))
                parts = [
                    Cylinder(x, y, trunk_r, z0, z0 + trunk_h + 0.5 * crown_h, refl.bark),
                    Ellipsoid(
                        (x, y, z0 + trunk_h + crown_h),
                        (crown, crown * _uniform(rng, (0.8, 1.0)), crown_h),
                        float(rng.uniform(0, math.pi)),
                        _uniform(rng, refl.foliage),
                    ),
                ]
                out.append(
                    (
                        "tree",
                        Solid(
                            tuple(parts),
                            (x, y),
                            (2 * crown, 2 * crown),
                            0.0,
                            z0,
                            z0 + trunk_h + 2 * crown_h,
                            SCENERY,
                        ),
                    )
                )
            s += _uniform(rng, (6.0, 25.0))
        s = -half_length
        while s < half_length:
            u = side * (sidewalk_outer + _uniform(rng, (0.6, 4.0)))
            x, y = street.to_xy(s, u)
            radius = _uniform(rng, (0.4, 1.3))
            if occupancy.try_add(x, y, 2 * radius, 2 * radius, 0.0, 0.05):
                z0 = street.ground_z(x, y)
                height = _uniform(rng, (0.5, 1.5))
                part = Ellipsoid(
                    (x, y, z0 + 0.4 * height),
                    (radius, radius, 0.6 * height),
                    0.0,
                    _uniform(rng, refl.foliage),
                )
                out.append(
                    ("bush", Solid((part,), (x, y), (2 * radius, 2 * radius), 0.0, z0, z0 + height, SCENERY))
                )
            s += _uniform(rng, (3.0, 20.0))
    return out


def generate_scene(
    rng: np.random.Generator, *, stats: ObjectStats, mounting_height: float, config: SceneConfig | None = None
) -> Scene:
    """A random street scene (see the module docstring); the same generator state gives the same scene.

    Args:
        rng: the generator every random choice draws from.
        stats: where labelled objects' kinds, sizes and positions come from.
        mounting_height: the sensor origin's height above the road under it (metres).
        config: what to put in (default :class:`SceneConfig`).
    """
    config = SceneConfig() if config is None else config
    refl = config.reflectivity
    ground = make_ground(rng, mounting_height, refl)
    street = _Street(ground)
    occupancy = _Occupancy()
    x_min, x_max, half_w = config.ego_footprint
    occupancy.add(0.5 * (x_min + x_max), 0.0, x_max - x_min, 2 * half_w, 0.0)

    samples: list[SampledObject] = []
    if config.object_scale > 0:
        draws = [0.0] + ([math.pi, 0.5 * math.pi, -0.5 * math.pi] if config.surround else [])
        for angle in draws:
            frame = stats.sample_frame(rng)
            keep = [s for s in frame if rng.random() < config.object_scale]
            while config.object_scale > 1.0 and len(keep) < config.object_scale * len(frame):
                keep.append(frame[int(rng.integers(len(frame)))])
            for _ in range(config.vulnerable_draws):
                keep.extend(s for s in stats.sample_frame(rng) if s.kind in VULNERABLE_KINDS)
            samples.extend(_turn(s, angle) if angle else s for s in keep)
    # near objects first: they matter most and would otherwise lose their slot to far ones
    samples.sort(key=lambda s: math.hypot(*s.xy))
    half_length = _uniform(rng, config.street_half_length)
    if config.parked_rows and config.object_scale > 0:
        samples.extend(_parked_rows(street, rng, min(half_length, 70.0)))
    objects = _place_objects(samples, street, occupancy, rng, refl)
    scenery = _scenery(street, occupancy, rng, config) if config.scenery else []
    return Scene(
        ground=ground,
        objects=tuple(objects),
        scenery=tuple(solid for _, solid in scenery),
        scenery_kinds=tuple(kind for kind, _ in scenery),
    )
