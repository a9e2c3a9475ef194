"""A simulated Velodyne HDL-64E in procedural street scenes, written in the KITTI object layout.

One frame (:func:`simulate_frame`): a scene (:mod:`model_export.data.scene`) is cast against the
sensor's firing grid (:mod:`model_export.data.raycast`): every laser of the :class:`SensorModel` fires
``columns_360`` times per turn (each laser with its own small azimuth phase, as real lasers are not
aligned), from its own vertical offset. The ``front`` field of view fires only the ±45° wedge plus a margin.
The sensor's own vehicle blocks rays (no return). Then, per ray:

- range noise (Gaussian, σ = ``range_noise`` metres, along the ray);
- returns dropped by a received-power model: ``P = reflectivity · cos(incidence) / r²`` against a soft
  threshold (so dark surfaces, grazing ground and far targets drop more), plus a small random dropout;
  nothing beyond ``max_range``;
- intensity = reflectivity · (a + (1 − a)·cos) · range falloff, with multiplicative and additive noise,
  clipped to [0, 1] and quantised to 0.01 as KITTI's reflectance.

Points are in the sensor frame and written ring after ring like KITTI's ``.bin`` (laser id 0 first; each
ring one counter-clockwise turn starting at the sensor's ``ring_start_azimuth``), so
``service.rings.recover_rings(method="order")`` gives back the laser ids (when every laser has returns;
``rings/NNNNNN.npy`` carries the exact ids regardless).

Seeds. Frame ``i`` of a data set with seed ``S`` draws from ``np.random.SeedSequence(S, spawn_key=(split,
i))``: ``split`` 0 (:data:`TRAIN_SPLIT`) for ``write_frames`` / ``lasernet simulate``, 1
(:data:`SIM_VAL_SPLIT`) for the sim-val evaluation split, 4 (:data:`SIM_DEV_SPLIT`) for the sim-dev
split and 5 (:data:`SIM_CALIB_SPLIT`) for int8 calibration (all seed :data:`SIM_VAL_SEED`), so no training
seed ever yields an evaluation frame, the two evaluation splits share none, and the output does not depend
on the worker count. sim-val is the split the model card's figures are measured on; sim-dev, made the same
way, is for choosing among checkpoints or settings without looking at sim-val.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from model_export.data.kitti import (
    Box3D,
    Calibration,
    box_to_label,
    count_points_in_boxes,
    write_calib,
    write_label_file,
)
from model_export.data.kitti_stats import STATS_ENV, ObjectStats, builtin_stats, load_object_stats
from model_export.data.raycast import Box, Hits, RayGrid, Solid, cast, make_ray_grid
from model_export.data.scene import Scene, SceneConfig, generate_scene
from service.errors import InvalidSweepError, LaserNetError
from service.files import SIMULATION_FORMAT, replacing, simulation_meta
from service.progress import ProgressLine
from service.range_image import RangeImageConfig, column_of_azimuth
from service.sensor import SensorModel, default_sensor_model, load_sensor_model
from service.surround import QUARTERS, turn_xy
from service.sweep import DEFAULT_MAX_POINTS, Sweep, read_sweep, write_kitti_bin

#: 2 (2026-12-22): front frames label the objects the front image shows, centres beyond ±45° included.
SIMULATOR_VERSION = 2
#: seeds the sensor's per-laser firing phase; kept at version 1's value, so version 2's sweeps are
#: version 1's point for point and only the labels differ
_PHASE_SEED = 1
TRAIN_SPLIT = 0
SIM_VAL_SPLIT = 1
#: 4, not 2 or 3: model_export.dataset keys its augmentation and folder epochs with those
SIM_DEV_SPLIT = 4
#: int8 calibration frames (model_export.quantize, ``--calibration sim-calib``): neither split evaluated on
SIM_CALIB_SPLIT = 5
SIM_VAL_SEED = 20190615
SIM_VAL_FRAMES = 500
FOVS = ("front", "full")
#: the front image whose view decides which objects of a front frame are labelled
FRONT_IMAGE = RangeImageConfig(fov="front")
#: owner id of the sensor's own vehicle (its returns are removed)
EGO = -4


@dataclass(frozen=True)
class SimConfig:
    """Sensor behaviour beyond the geometry of the :class:`SensorModel`.

    Attributes:
        firings_per_turn: firings of each laser per turn; None: the sensor's ``columns_360``. The default
            matches the real KITTI sweeps: a complete ring holds up to 2157 points over 360° (mean step
            0.167°; KITTI's rings have steps of 0.18° with an extra point about every 7th step), so a
            64 × 2048 range image sees about one point per cell and some cells with two, as real ones do.
        front_margin_deg: degrees fired beyond ±45° in the ``front`` field of view.
        range_noise: σ of the range noise, metres.
        max_range: no returns beyond this, metres.
        min_range: no returns nearer than this, metres.
        power_threshold: received power (reflectivity · cos / r², r in metres) returned half of the time.
        power_softness: width of the return-probability logistic in ln(power).
        dropout: share of returns lost at random regardless of power.
        intensity_cos_weight: the cos(incidence) share of the intensity (the rest is diffuse).
        intensity_falloff: range (metres) at which intensity has fallen to half, with the falloff
            ``1 / (1 + (r / falloff)^power)``; fitted by eye to the real sweeps, whose mean intensity is
            about 0.3 within 20 m, 0.2–0.3 at 20–40 m and 0.05–0.07 at 40–80 m (ground and objects alike).
        intensity_noise: σ of the multiplicative intensity noise; intensity_floor_noise: additive σ.
        ego_boxes: the sensor's own vehicle as boxes (x0, x1, half width, z0, z1) in the sensor frame,
            z relative to the road (metres above it).
        labelled_min_points: label an object only with at least this many points in its box.
        scene: what the scenes hold.
    """

    firings_per_turn: int | None = 2160
    front_margin_deg: float = 5.0
    range_noise: float = 0.015
    max_range: float = 120.0
    min_range: float = 1.0
    power_threshold: float = 2.5e-6
    power_softness: float = 0.6
    dropout: float = 0.015
    intensity_cos_weight: float = 0.3
    intensity_falloff: float = 38.0
    intensity_falloff_power: float = 4.0
    intensity_noise: float = 0.3
    intensity_floor_noise: float = 0.02
    ego_boxes: tuple[tuple[float, float, float, float, float], ...] = (
        (-2.7, 2.1, 0.9, 0.3, 0.95),
        (-1.5, 0.5, 0.75, 0.95, 1.30),
    )
    labelled_min_points: int = 1
    scene: SceneConfig = field(default_factory=SceneConfig)


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One simulated sweep and its ground truth.

    Attributes:
        points: float32[N, 4] x, y, z (sensor frame, metres), intensity [0, 1]; ring after ring.
        laser: int16[N] the laser id of each point.
        boxes: the labelled objects' boxes (LiDAR frame, volume centre).
        types: their KITTI types.
        truncated: float64[M] in [0, 1] (share of the projected box outside camera 2's image; 1 behind it).
        occluded: int64[M] KITTI levels 0 (visible ≥ 80 %), 1 (≥ 40 %), 2 (less) by the share of the
            object's rays it wins against the rest of the scene.
        visibility: float64[M] that share; num_points: int64[M] points inside each box.
        scene: the scene the sweep was cast from.
    """

    points: np.ndarray
    laser: np.ndarray
    boxes: tuple[Box3D, ...]
    types: tuple[str, ...]
    truncated: np.ndarray
    occluded: np.ndarray
    visibility: np.ndarray
    num_points: np.ndarray
    scene: Scene

    @property
    def sweep(self) -> Sweep:
        return Sweep(points=self.points, ring=self.laser)


def frame_seed(seed: int, index: int, split: int = TRAIN_SPLIT) -> np.random.SeedSequence:
    """The seed sequence of frame ``index`` of the data set ``seed`` in ``split`` (see the module docs)."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative, got {seed}, {index}")
    return np.random.SeedSequence(int(seed), spawn_key=(int(split), int(index)))


@functools.lru_cache(maxsize=8)
def _ray_grid(
    sensor: SensorModel, fov: str, margin_deg: float, firings: int | None, quarter: int = 0
) -> RayGrid:
    # a fixed per-laser phase (not per frame): it is a property of the sensor's firing pattern
    phase = np.random.default_rng(_PHASE_SEED).random(sensor.num_lasers)
    span = None
    if fov == "front":
        # quarter q's wedge is the front wedge turned by q × 90°; the partial grid keeps the full
        # turn's firing positions, so its rays are those of a 360° sweep in that wedge
        half = math.radians(45.0 + margin_deg)
        middle = quarter * 0.5 * math.pi  # 3π/2 for the right: raycast.column_slices looks a turn either way
        span = (middle - half, middle + half)
    columns = sensor.columns_360 if firings is None else int(firings)
    return make_ray_grid(sensor.elevation, sensor.vertical_offset, columns, azimuth_range=span, phase=phase)


def _ego_solid(sensor: SensorModel, config: SimConfig) -> Solid:
    base = -sensor.mounting_height
    parts = tuple(
        Box((0.5 * (x0 + x1), 0.0, base + 0.5 * (z0 + z1)), (0.5 * (x1 - x0), hw, 0.5 * (z1 - z0)), 0.0, 0.0)
        for x0, x1, hw, z0, z1 in config.ego_boxes
    )
    x0 = min(b[0] for b in config.ego_boxes)
    x1 = max(b[1] for b in config.ego_boxes)
    hw = max(b[2] for b in config.ego_boxes)
    z1 = max(b[4] for b in config.ego_boxes)
    return Solid(parts, (0.5 * (x0 + x1), 0.0), (x1 - x0, 2 * hw), 0.0, base, base + z1, EGO)


def _turned_box(box: Box3D, quarter_turns: int) -> Box3D:
    """``box`` turned counter-clockwise about the sensor's z axis by ``quarter_turns`` × 90°, exactly."""
    if quarter_turns % 4 == 0:
        return box
    x, y = turn_xy(float(box.center[0]), float(box.center[1]), quarter_turns)
    return Box3D((x, y, box.center[2]), box.size, box.heading + quarter_turns * 0.5 * math.pi)


def _truncation(box: Box3D, calib: Calibration) -> float:
    uv, depth = calib.project_velo(box.corners_3d())
    if not (depth > 0.1).all():
        return 1.0
    width, height = calib.image_size
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    full = float(np.prod(hi - lo))
    clipped = np.clip(hi, 0, [width, height]) - np.clip(lo, 0, [width, height])
    if full <= 0.0:
        return 1.0
    return float(np.clip(1.0 - np.prod(np.maximum(clipped, 0.0)) / full, 0.0, 1.0))


def _returns(
    hits: Hits, grid: RayGrid, rng: np.random.Generator, config: SimConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(laser int64[n], column int64[n], noisy range float32[n], intensity float32[n]) of kept returns."""
    candidate = np.isfinite(hits.t) & (hits.owner != EGO)
    laser, column = np.nonzero(candidate)
    t = hits.t[laser, column]
    refl = hits.reflectivity[laser, column]
    cos = np.maximum(hits.cos_incidence[laser, column], 1e-3)
    noisy = t + np.float32(config.range_noise) * rng.standard_normal(t.shape[0], dtype=np.float32)
    power = refl * cos / np.maximum(noisy, 0.5) ** 2
    # logistic in ln(power): dark, grazing and far surfaces fade out gradually, as real returns do
    p_return = 1.0 / (
        1.0 + (config.power_threshold / np.maximum(power, 1e-12)) ** (1.0 / config.power_softness)
    )
    p_return *= 1.0 - config.dropout
    keep = (
        (rng.random(t.shape[0], dtype=np.float32) < p_return)
        & (noisy >= config.min_range)
        & (noisy <= config.max_range)
    )
    laser, column, noisy, refl, cos = laser[keep], column[keep], noisy[keep], refl[keep], cos[keep]
    w = config.intensity_cos_weight
    intensity = (
        refl
        * ((1.0 - w) + w * cos)
        / (1.0 + (noisy / config.intensity_falloff) ** config.intensity_falloff_power)
    )
    intensity *= 1.0 + np.float32(config.intensity_noise) * rng.standard_normal(
        intensity.shape[0], dtype=np.float32
    )
    intensity += np.float32(config.intensity_floor_noise) * rng.standard_normal(
        intensity.shape[0], dtype=np.float32
    )
    intensity = np.round(np.clip(intensity, 0.0, 1.0), 2).astype(np.float32)
    return laser, column, noisy.astype(np.float32), intensity


def simulate_frame(
    seed: int | np.random.SeedSequence,
    *,
    sensor: SensorModel | None = None,
    fov: str = "front",
    config: SimConfig | None = None,
    stats: ObjectStats | None = None,
    quarter: int = 0,
) -> SimFrame:
    """Simulate one sweep.

    Args:
        seed: an int or a SeedSequence (see :func:`frame_seed`); the same seed gives identical output.
        sensor: the sensor model (default: the shipped HDL-64E calibrated on KITTI).
        fov: ``front`` (±45° plus a margin) or ``full`` (360°).
        config: sensor behaviour and scene content.
        stats: object statistics (default :func:`load_object_stats`: ``$LASERNET_KITTI_STATS`` or built-in).
        quarter: ``front`` only: the quarter of the scene the sensor faces (0 front, 1 left, 2 back,
            3 right; :data:`service.surround.QUARTERS`), as surround detection turns a sweep: the rays of
            that quarter are cast, then the points and boxes are turned by −quarter × 90° (exactly: swaps
            and sign changes), so the quarter lies in front. A training view of the sides and the back
            for a front-view model (``data.turns``); the frame's ``scene`` stays unturned.

    Returns:
        A :class:`SimFrame`; it may have no points (e.g. an empty scene) or no labelled objects.
        Labelled are the objects with at least ``config.labelled_min_points`` points in their box; for
        ``front``, points inside the front image (azimuth [−45°, +45°)), whatever the box centre's
        azimuth: as KITTI labels a truncated object at the camera's edge. The evaluation region (box
        centres within ±45°) decides later what is scored; an object beyond it is neither missed nor a
        false positive's cause.
    """
    if fov not in FOVS:
        raise ValueError(f"fov must be one of {', '.join(FOVS)}, got {fov!r}")
    if isinstance(quarter, bool) or quarter not in QUARTERS or (quarter and fov != "front"):
        raise ValueError(f"quarter must be one of 0, 1, 2, 3, and 0 for fov {fov!r}; got {quarter!r}")
    sensor = default_sensor_model() if sensor is None else sensor
    config = SimConfig() if config is None else config
    stats = _default_stats() if stats is None else stats
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    # The children spawn() would give a fresh sequence, made without spawning: spawn() advances the
    # caller's sequence, and the same SeedSequence passed twice gave two different frames.
    scene_rng, sensor_rng = (
        np.random.default_rng(
            np.random.SeedSequence(
                sequence.entropy, spawn_key=(*sequence.spawn_key, k), pool_size=sequence.pool_size
            )
        )
        for k in (0, 1)
    )
    scene = generate_scene(
        scene_rng, stats=stats, mounting_height=sensor.mounting_height, config=config.scene
    )
    grid = _ray_grid(sensor, fov, config.front_margin_deg, config.firings_per_turn, quarter)
    solids = [*scene.solids(), _ego_solid(sensor, config)]
    hits = cast(grid, scene.ground, solids, max_range=config.max_range + 1.0)
    laser, column, distance, intensity = _returns(hits, grid, sensor_rng, config)

    origin_z = grid.origin_z[laser]
    xyz = np.empty((laser.shape[0], 3), dtype=np.float32)
    xyz[:, 0] = distance * grid.dx[laser, column]
    xyz[:, 1] = distance * grid.dy[laser, column]
    xyz[:, 2] = origin_z + distance * grid.dz[laser, column]
    if quarter:
        xyz[:, 0], xyz[:, 1] = turn_xy(xyz[:, 0].copy(), xyz[:, 1].copy(), -quarter)
    # KITTI's order: laser after laser, each ring counter-clockwise from the ring start azimuth (of the
    # turned sweep, as a sensor facing the quarter would write it)
    azimuth = grid.azimuth[laser, column].astype(np.float64) - quarter * 0.5 * math.pi
    phi = (azimuth - sensor.ring_start_azimuth) % (2 * math.pi)
    order = np.lexsort((phi, laser))
    points = np.column_stack([xyz, intensity])[order].astype(np.float32)
    laser_ids = laser[order].astype(np.int16)

    count = len(scene.objects)
    won = np.bincount(hits.owner[hits.owner >= 0], minlength=count)[:count]
    visibility = np.where(hits.unoccluded[:count] > 0, won / np.maximum(hits.unoccluded[:count], 1), 0.0)
    boxes = [_turned_box(obj.box, -quarter) for obj in scene.objects]
    if fov == "front" and count:
        # Labelled by what the front image shows, not by where the box centre lies: a car whose centre
        # is just beyond ±45° still fills the image's edge columns, and unlabelled its pixels would be
        # trained as background (12 % of the vehicle pixels of 60 training frames under version 1;
        # BENCHMARKS.md "Labels at the front image's edge").
        _, in_view = column_of_azimuth(
            np.arctan2(points[:, 1], points[:, 0]), FRONT_IMAGE, FRONT_IMAGE.width(sensor)
        )
        beyond = np.ones(points.shape[0], dtype=bool)
        beyond[in_view] = False
        # the points beyond the image (the simulated margin) counted apart: one pass over every point
        seen = count_points_in_boxes(points[in_view, :3], boxes)
        inside = seen + count_points_in_boxes(points[beyond, :3], boxes)
    else:
        inside = count_points_in_boxes(points[:, :3], boxes) if count else np.zeros(0, dtype=np.int64)
        seen = inside
    calib = Calibration.canonical()
    keep = [index for index in range(count) if seen[index] >= config.labelled_min_points]
    vis = visibility[keep] if keep else np.zeros(0)
    occluded = np.where(vis >= 0.8, 0, np.where(vis >= 0.4, 1, 2)).astype(np.int64)
    return SimFrame(
        points=points,
        laser=laser_ids,
        boxes=tuple(boxes[i] for i in keep),
        types=tuple(scene.objects[i].kind for i in keep),
        truncated=np.array([_truncation(boxes[i], calib) for i in keep], dtype=np.float64),
        occluded=occluded,
        visibility=np.asarray(vis, dtype=np.float64),
        num_points=np.asarray(inside[keep] if keep else np.zeros(0), dtype=np.int64),
        scene=scene,
    )


@functools.lru_cache(maxsize=4)
def _stats_from(path: str | None, env: str | None) -> ObjectStats:
    return load_object_stats(path)


def _default_stats() -> ObjectStats:
    # keyed by the variable's value so that a changed environment is honoured
    return _stats_from(None, os.environ.get(STATS_ENV))


@functools.lru_cache(maxsize=4)
def _file_digest(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def stats_identity() -> str:
    """Which object statistics the simulator samples its scenes from now (``$LASERNET_KITTI_STATS``):
    ``"builtin"``, or ``"sha256:"`` and 16 hex digits of the CSV's contents, the same wherever the file
    lies (a device's copy, this machine's original). A checkpoint records it, so that a resume on other
    statistics, whose scenes differ, says so."""
    stats = _default_stats()
    return "builtin" if stats.source == "builtin" else f"sha256:{_file_digest(stats.source)}"


# ------------------------------------------------------------------------------------------------ writing


def write_frame(split_dir: Path, frame_id: str, frame: SimFrame) -> None:
    """Write one frame's velodyne/, label_2/, calib/ and rings/ files under ``split_dir``."""
    calib = Calibration.canonical()
    write_kitti_bin(split_dir / "velodyne" / f"{frame_id}.bin", frame.sweep)
    np.save(split_dir / "rings" / f"{frame_id}.npy", frame.laser.astype(np.int16), allow_pickle=False)
    write_calib(split_dir / "calib" / f"{frame_id}.txt", calib)
    labels = [
        box_to_label(box, kind, calib, truncated=round(float(trunc), 2), occluded=int(occ))
        for box, kind, trunc, occ in zip(
            frame.boxes, frame.types, frame.truncated, frame.occluded, strict=True
        )
    ]
    write_label_file(split_dir / "label_2" / f"{frame_id}.txt", labels)


@dataclass(frozen=True)
class _Job:
    out_dir: str
    seed: int
    split: int
    fov: str
    sensor_json: str
    stats_path: str | None
    builtin_stats: bool
    config: SimConfig


def _job_stats(job: _Job) -> ObjectStats:
    if job.builtin_stats:
        return builtin_stats()
    return _stats_from(job.stats_path, os.environ.get(STATS_ENV))


def _run_one(job: _Job, index: int) -> int:
    sensor = _sensor_from_json(job.sensor_json)
    frame = simulate_frame(
        frame_seed(job.seed, index, job.split),
        sensor=sensor,
        fov=job.fov,
        config=job.config,
        stats=_job_stats(job),
    )
    write_frame(Path(job.out_dir), f"{index:06d}", frame)
    return int(frame.points.shape[0])


@functools.lru_cache(maxsize=4)
def _sensor_from_json(text: str) -> SensorModel:
    return SensorModel.from_json(text)


def _run_star(args: tuple[_Job, int]) -> int:
    return _run_one(*args)


def write_frames(
    out_dir: str | os.PathLike[str],
    frames: int,
    *,
    seed: int,
    fov: str = "front",
    workers: int = 1,
    sensor: SensorModel | None = None,
    split: int = TRAIN_SPLIT,
    stats_path: str | os.PathLike[str] | None = None,
    builtin_statistics: bool = False,
    config: SimConfig | None = None,
    progress: bool = True,
) -> Path:
    """Simulate ``frames`` sweeps into a KITTI layout under ``out_dir`` (``training/`` is not added).

    Writes ``velodyne/``, ``label_2/``, ``calib/``, ``rings/`` (one file per frame ``000000``...) and
    ``meta.json`` (seed, split, sensor name, fov, simulator version, frame count, stats source, and
    ``complete``: false from before the first frame until the last is written, so that an interrupted
    run's folder is refused by :class:`~model_export.data.kitti.KittiDataset`).
    Object statistics: the CSV ``stats_path``, else ``$LASERNET_KITTI_STATS``, else the built-in summary;
    ``builtin_statistics`` forces the built-in summary (output then independent of the machine's files).
    ``workers`` > 1 uses a spawn-context process pool; the output is identical for any worker count.
    A progress line goes to stderr when ``progress`` is true. Returns ``out_dir`` as a Path.

    Writing into a set written before replaces it: its frames from ``frames`` on are removed.

    Raises:
        ValueError: a bad ``fov``, ``frames`` or ``workers``, a malformed statistics CSV, or ``out_dir``
            a file or holding sweeps the simulator did not write (no ``meta.json`` of its format, finished or
            not).
        FileNotFoundError: ``stats_path`` does not exist.
    """
    if fov not in FOVS:
        raise ValueError(f"fov must be one of {', '.join(FOVS)}, got {fov!r}")
    if frames < 0 or workers < 1:
        raise ValueError(f"frames must be >= 0 and workers >= 1, got {frames}, {workers}")
    sensor = default_sensor_model() if sensor is None else sensor
    config = SimConfig() if config is None else config
    out = Path(out_dir)
    if out.exists() and not out.is_dir():  # it was "Not a directory: out/velodyne"
        raise ValueError(f"{out} is a file: the simulated frames go into a folder")
    velodyne = out / "velodyne"
    if velodyne.is_dir() and any(velodyne.iterdir()) and simulation_meta(out) is None:
        # every set the simulator writes has its meta.json (marked so before its first frame): these
        # sweeps are someone else's (a KITTI copy: one with rings/ and a meta.json of its own was replaced)
        raise ValueError(
            f"{out} holds sweeps the simulator did not write (no meta.json of format lasernet-sim); "
            "simulate into an empty folder"
        )
    # read before any folder is made: bad statistics leave nothing behind
    if builtin_statistics:
        stats = builtin_stats()
    else:
        stats = load_object_stats(stats_path) if stats_path is not None else _default_stats()
    for name in ("velodyne", "label_2", "calib", "rings"):
        (out / name).mkdir(parents=True, exist_ok=True)
    meta = {
        "format": SIMULATION_FORMAT,
        "version": SIMULATOR_VERSION,
        "seed": int(seed),
        "split": int(split),
        "frames": int(frames),
        "fov": fov,
        "sensor": sensor.name,
        "stats": stats.source,
        "config": asdict(config),
    }
    # Marked the simulator's, and incomplete, before a frame is written: an interrupted run leaves a
    # folder that readers refuse (KittiDataset), not one that reads as real KITTI (no meta.json) or as a
    # mix of two runs' frames taken for a whole set.
    _write_meta(out, {**meta, "complete": False})
    job = _Job(
        str(out),
        int(seed),
        int(split),
        fov,
        sensor.to_json(),
        None if stats_path is None else str(stats_path),
        builtin_statistics,
        config,
    )
    line = ProgressLine("simulate", max(frames, 1), sys.stderr if progress else None)
    try:
        if workers == 1 or frames <= 1:
            for index in range(frames):
                _run_one(job, index)
                line.update(index + 1)
        else:
            context = multiprocessing.get_context("spawn")
            # Ctrl-C reaches the whole process group: the workers leave it to this process, which ends
            # them (the pool's exit), instead of each printing a KeyboardInterrupt traceback
            with context.Pool(min(workers, frames), initializer=_ignore_sigint) as pool:
                jobs = [(job, i) for i in range(frames)]
                for done, _ in enumerate(pool.imap_unordered(_run_star, jobs), 1):
                    line.update(done)
    finally:
        line.close()  # a failed frame's traceback starts on a line of its own
    # A set written again with fewer frames: the old run's later frames would still be read with it.
    for name, suffix in (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt"), ("rings", ".npy")):
        for path in (out / name).glob(f"[0-9][0-9][0-9][0-9][0-9][0-9]{suffix}"):
            if int(path.stem) >= frames:
                path.unlink()
    _write_meta(out, {**meta, "complete": True})
    return out


def _write_meta(out: Path, meta: dict[str, object]) -> None:
    with replacing(out / "meta.json") as temporary:  # whole or not at all
        temporary.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _is_default(stored: object, default: object) -> bool:
    """Whether a ``meta.json`` config is the default one. A key missing from ``stored`` takes its default:
    a folder written before a setting was added (at a default that keeps every random draw) still
    regenerates; a key the default lacks does not."""
    if isinstance(default, dict):
        return (
            isinstance(stored, dict)
            and set(stored) <= set(default)
            and all(_is_default(stored.get(key, value), value) for key, value in default.items())
        )
    return stored == default


def resimulate(split_dir: str | os.PathLike[str], frame_id: str) -> SimFrame:
    """Frame ``frame_id`` of a folder that :func:`write_frames` wrote, simulated again from its ``meta.json``.

    The files hold the points and labels but not the scene they were cast from (which surface each point
    lies on, the unlabelled objects): this gives the scene back. Only folders written with this simulator
    version, the default sensor and the default :class:`SimConfig` can be regenerated; the points are
    compared with the folder's sweep file, so a frame that differs is an error, never a wrong scene.

    Raises:
        DatasetError: no readable ``meta.json`` of a simulated folder, a version, sensor or configuration
            this build cannot reproduce, a statistics CSV that is not at hand, or a regenerated sweep that
            differs from the file.
    """
    from model_export.data.kitti import DatasetError

    split = Path(split_dir)
    try:
        meta = json.loads((split / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{split}: no readable meta.json of a simulated folder ({exc})") from exc
    if meta.get("format") != SIMULATION_FORMAT or meta.get("version") != SIMULATOR_VERSION:
        raise DatasetError(
            f"{split}: written by simulator {meta.get('format')!r} version {meta.get('version')!r}; "
            f"this build regenerates lasernet-sim version {SIMULATOR_VERSION} only"
        )
    sensor = default_sensor_model()
    if meta.get("sensor") != sensor.name:
        raise DatasetError(f"{split}: sensor {meta.get('sensor')!r}, not the default {sensor.name!r}")
    if not _is_default(meta.get("config"), json.loads(json.dumps(asdict(SimConfig())))):
        raise DatasetError(f"{split}: written with a non-default SimConfig, which meta.json cannot rebuild")
    source = meta.get("stats")
    if source == "builtin":
        stats = builtin_stats()
    elif isinstance(source, str) and Path(source).is_file():
        stats = load_object_stats(source)
    else:
        raise DatasetError(f"{split}: its object statistics {source!r} are not at hand")
    index = int(frame_id)
    frame = simulate_frame(
        frame_seed(int(meta["seed"]), index, int(meta["split"])), sensor=sensor, fov=meta["fov"], stats=stats
    )
    sweep_path = split / "velodyne" / f"{frame_id}.bin"
    try:
        stored = read_sweep(sweep_path, max_points=max(DEFAULT_MAX_POINTS, frame.points.shape[0])).points
    except (OSError, InvalidSweepError) as exc:
        raise DatasetError(f"{sweep_path}: not the frame's sweep ({exc})") from exc
    if not np.array_equal(stored, frame.points):
        raise DatasetError(
            f"{sweep_path}: differs from its regeneration "
            f"({stored.shape[0]} points in the file, {frame.points.shape[0]} regenerated)"
        )
    return frame


# ------------------------------------------------------------------------------------------------ sim-val


@dataclass(frozen=True)
class EvalSplit:
    """A simulated evaluation split: frame ``i`` is ``simulate_frame(frame_seed(seed, i, split))``."""

    name: str
    seed: int
    split: int

    @property
    def folder_name(self) -> str:
        """Its cache folder's name: the name and the simulator version (``sim-val-v2``)."""
        return f"{self.name}-v{SIMULATOR_VERSION}"


#: the split every reported figure is measured on
SIM_VAL = EvalSplit("sim-val", SIM_VAL_SEED, SIM_VAL_SPLIT)
SIM_VAL_NAME = SIM_VAL.folder_name
#: made the same way, disjoint from sim-val: for choosing checkpoints and settings
SIM_DEV = EvalSplit("sim-dev", SIM_VAL_SEED, SIM_DEV_SPLIT)
EVAL_SPLITS = (SIM_VAL, SIM_DEV)


def eval_split(name: str) -> EvalSplit | None:
    """The evaluation split called ``name`` (``sim-val``, ``sim-dev``), or None."""
    return next((s for s in EVAL_SPLITS if s.name == name), None)


def sim_val_dir(
    cache_dir: str | os.PathLike[str] | None = None,
    frames: int = SIM_VAL_FRAMES,
    fov: str = "front",
    *,
    split: EvalSplit = SIM_VAL,
) -> Path:
    """Where an evaluation split lives: ``cache_dir`` as given, else ``$LASERNET_CACHE_DIR/sim-val-v2``
    (or ``~/.cache/lasernet/sim-val-v2``; ``sim-dev-v2`` for :data:`SIM_DEV`). A non-default frame count or
    field of view gets its own folder (``sim-val-v2-n20``, ``sim-val-v2-full``), so asking for a small split
    never clobbers the real one."""
    if cache_dir is not None:
        return Path(cache_dir)
    base = os.environ.get("LASERNET_CACHE_DIR")
    root = Path(base) if base else Path.home() / ".cache" / "lasernet"
    name = split.folder_name
    if fov != "front":
        name += f"-{fov}"
    if frames != SIM_VAL_FRAMES:
        name += f"-n{frames}"
    return root / name


def _sim_val_complete(path: Path, frames: int, fov: str, split: EvalSplit) -> bool:
    try:
        meta = json.loads((path / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if (
        meta.get("complete", True) is not True
        or meta.get("version") != SIMULATOR_VERSION
        or meta.get("seed") != split.seed
        or meta.get("split") != split.split
        or meta.get("frames") != frames
        or meta.get("fov") != fov
        or meta.get("stats") != "builtin"
    ):
        return False
    return all(
        (path / "velodyne" / f"{i:06d}.bin").is_file() and (path / "label_2" / f"{i:06d}.txt").is_file()
        for i in range(frames)
    )


def ensure_sim_val(
    cache_dir: str | os.PathLike[str] | None = None,
    frames: int = SIM_VAL_FRAMES,
    *,
    fov: str = "front",
    workers: int = 1,
    progress: bool = True,
    split: EvalSplit = SIM_VAL,
) -> Path:
    """The sim-val evaluation split (or ``split``, e.g. :data:`SIM_DEV`), generated into the cache when
    missing or incomplete; returns its folder (see :func:`sim_val_dir`).

    Frame ``i`` is ``simulate_frame(frame_seed(split.seed, i, split.split))`` with the default sensor and
    configuration and the BUILT-IN object statistics, so the split is the same on every machine whether or
    not the statistics CSV is present; the split key keeps it disjoint from every training seed.
    """
    path = sim_val_dir(cache_dir, frames, fov, split=split)
    if not _sim_val_complete(path, frames, fov, split):
        write_frames(
            path,
            frames,
            seed=split.seed,
            split=split.split,
            fov=fov,
            workers=workers,
            builtin_statistics=True,
            progress=progress,
        )
    return path


# ------------------------------------------------------------------------------------------------ the CLI


def add_simulate_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lasernet simulate`` on a CLI's sub-parsers (handler :func:`_cmd_simulate`)."""
    parser = subparsers.add_parser(
        "simulate",
        help="write simulated HDL-64E sweeps with labels in the KITTI layout",
        description="Simulate street-scene sweeps (velodyne/, label_2/, calib/, rings/, meta.json).",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder (the KITTI split folder)")
    parser.add_argument("--frames", required=True, type=int, help="number of frames")
    parser.add_argument(
        "--seed", required=True, type=int, help="data set seed (frame i: SeedSequence(seed, (0, i)))"
    )
    parser.add_argument("--fov", choices=FOVS, default="front", help="front ±45° (default) or full 360°")
    parser.add_argument(
        "--workers", type=int, default=1, help="worker processes (output does not depend on it)"
    )
    parser.add_argument(
        "--sensor", type=Path, default=None, help="sensor model JSON (default: shipped HDL-64E)"
    )
    parser.add_argument(
        "--stats", type=Path, default=None, help="KITTI statistics CSV (default $LASERNET_KITTI_STATS)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.set_defaults(handler=_cmd_simulate)
    return parser


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.frames < 0:
        raise LaserNetError(f"--frames must be >= 0, got {args.frames}")
    if args.workers < 1:
        raise LaserNetError(f"--workers must be >= 1, got {args.workers}")
    if args.seed < 0:
        raise LaserNetError(f"--seed must be >= 0, got {args.seed}")
    if args.sensor is not None and not args.sensor.is_file():
        raise LaserNetError(f"{args.sensor}: sensor model file not found")
    if args.stats is not None and not args.stats.is_file():
        raise LaserNetError(f"{args.stats}: statistics CSV not found")
    sensor = load_sensor_model(args.sensor) if args.sensor is not None else default_sensor_model()
    try:
        out = write_frames(
            args.out,
            args.frames,
            seed=args.seed,
            fov=args.fov,
            workers=args.workers,
            sensor=sensor,
            stats_path=args.stats,
            progress=not args.quiet,
        )
    except ValueError as exc:
        # a malformed statistics CSV: report it as the CLI's one-line error
        raise LaserNetError(str(exc)) from None
    print(f"wrote {args.frames} frame(s) to {out}")
    return 0


# ------------------------------------------------------------------------------------------------ realism

#: distance bins (metres, horizontal) of :func:`points_per_object_table`
DISTANCE_BINS = (0.0, 10.0, 20.0, 30.0, 50.0, 80.0)


@dataclass(frozen=True)
class SweepStats:
    """Realism figures of one 360° sweep.

    Attributes:
        num_points: points in the sweep.
        fill_full: share of filled cells of the 64 × 2048 (full) range image; fill_front: of the 64 × 512
            front image.
        ground_fraction: share of points with z < −1.5 m (sensor frame: about 0.2 m above the road).
        intensity_hist: float64[10] share of points per intensity bin of width 0.1 over [0, 1].
        row_fill: float64[L] fill of each full-image row (highest laser first).
    """

    num_points: int
    fill_full: float
    fill_front: float
    ground_fraction: float
    intensity_hist: np.ndarray
    row_fill: np.ndarray


def sweep_stats(sweep: Sweep, sensor: SensorModel, *, ring_method: str = "auto") -> SweepStats:
    """The :class:`SweepStats` of a sweep (points float32[N, 4]); ring ids by ``ring_method``
    (see :func:`service.range_image.build_range_image`). N = 0 gives zeros."""
    from service.range_image import RangeImageConfig, build_range_image

    points = sweep.points
    full = build_range_image(sweep, sensor, RangeImageConfig(fov="full"), ring_method=ring_method)
    front = build_range_image(sweep, sensor, RangeImageConfig(fov="front"), ring_method=ring_method)
    n = int(points.shape[0])
    hist = np.histogram(np.clip(points[:, 3], 0.0, 1.0), bins=10, range=(0.0, 1.0))[0] / max(n, 1)
    return SweepStats(
        num_points=n,
        fill_full=float(full.image[4].mean()),
        fill_front=float(front.image[4].mean()),
        ground_fraction=float(np.mean(points[:, 2] < -1.5)) if n else 0.0,
        intensity_hist=hist.astype(np.float64),
        row_fill=full.image[4].mean(axis=1).astype(np.float64),
    )


def points_per_object(
    points: np.ndarray, boxes: list[Box3D] | tuple[Box3D, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal distance float64[M] metres of each box centre, points inside each box int64[M])."""
    if not boxes:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    distance = np.array([math.hypot(b.center[0], b.center[1]) for b in boxes])
    return distance, count_points_in_boxes(points[:, :3], list(boxes))
