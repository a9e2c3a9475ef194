"""Training data: torch datasets over the simulator and over KITTI-layout folders, augmentation, collation.

A sample is a raw range image ``float32[5, H, W]`` (the channels of :mod:`service.range_image`) and its
:class:`model_export.targets.Targets`; a batch is the stacked images and :class:`BatchTargets`.

Which frames a process sees (so that a run is reproducible, independent of the DataLoader's worker
count, and resumable at any step): process ``rank`` of ``world_size`` takes the global sample positions
``g = n · world_size + rank`` for its local samples ``n = 0, 1, …``, and batch ``b`` holds the local
samples ``b·B … b·B + B − 1``. Batches are made whole inside the workers (worker ``w`` of ``W`` makes
batches ``start + w, start + w + W, …``; the DataLoader's round robin hands them out in order), and
every random draw is keyed by ``g`` alone:

- simulator: sample ``g`` is ``simulate_frame(frame_seed(seed, g, TRAIN_SPLIT), config=sim, quarter=q)``
  with ``sim = simulator_config(data)`` (the default SimConfig unless ``data.vulnerable_draws``) and
  ``q = view_quarter(seed, g, data.turns)`` (0, the front, unless ``data.turns``);
- folder: position ``g`` falls in epoch ``e = g // N`` (N frames) and takes frame ``perm_e[g % N]`` of a
  permutation seeded by ``(seed, e)``: every frame once per epoch, spread over the processes;
- augmentation of sample ``g`` draws from ``SeedSequence(seed, spawn_key=(AUGMENT_KEY, g))``, a key no
  simulator split (0 train, 1 sim-val, 4 sim-dev, 5 sim-calib) uses;
- with ``data.turns``, which quarter simulated sample ``g`` faces (:func:`view_quarter`) draws from
  ``SeedSequence(seed, spawn_key=(TURN_KEY, g))``; without, nothing is drawn, so the frames are those
  of a run before the setting.

Augmentation (:func:`augment`):

- **Flip** mirrors y: the image columns are reversed and the azimuth channel negated (range, height and
  intensity are unchanged), so the image is that of the mirrored sweep (column ``W − 1 − j`` is where
  azimuth −θ falls for both field-of-view layouts). Targets follow: columns reversed, every corner's y
  negated, and the corner order re-labelled (mirroring turns the box's (+l, +w) corner into the mirrored
  box's (+l, −w) one: b1↔b2, b3↔b4), so they equal the targets built from the mirrored boxes.
- **Paired flips** (``paired_flip``): instead of a random flip, each frame is shifted and then comes
  twice, as it is and mirrored (:func:`augment_pair`), next to each other in one batch: batch ``b``
  holds the frames (positions) ``b·B/2 … b·B/2 + B/2 − 1``, each followed by its mirror image. The
  shift is the one :func:`augment` draws for the position (the flip draw is made and unused).
- **Shift** rolls the columns by ``s`` pixels. Each pixel keeps its own azimuth channel, so the points,
  the network's decoding (which uses the channel, never the column index) and the targets stay exactly
  consistent; what changes is only the column ↔ azimuth relation, by s · Δ (0.18° per pixel at 512
  columns over 90°), i.e. the network sees objects at other image positions (a translation
  augmentation). For the 360° image the roll wraps around as the sensor does; for the front image the
  ``|s|`` columns that wrap in from the other edge would put −45° next to +45°, so they are cleared
  (no point, no target).
"""

from __future__ import annotations

import atexit
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, Sampler, get_worker_info

from model_export.data.kitti import (
    KITTI_CLASS_MAP,
    DatasetError,
    KittiDataset,
    boxes_to_array,
    label_to_box,
    read_calib,
    read_label_file,
)
from model_export.data.scene import SceneConfig
from model_export.data.simulator import TRAIN_SPLIT, SimConfig, frame_seed, simulate_frame
from model_export.targets import BatchTargets, Targets, build_targets, collate_targets, targets_from_frame
from model_export.train_config import AugmentConfig, ConfigError, DataConfig
from service.errors import LaserNetError
from service.flip import mirror_corner_planes, mirror_images
from service.range_image import RangeImageConfig, RowMode, build_range_image
from service.sensor import SensorModel, default_sensor_model, load_sensor_model

__all__ = [
    "AUGMENT_KEY",
    "TURN_KEY",
    "Batch",
    "FolderBatchSampler",
    "FolderDataset",
    "ImageSpec",
    "Sample",
    "SimulatorDataset",
    "augment",
    "augment_pair",
    "collate",
    "collate_pairs",
    "end_worker_before_native_teardown",
    "flip_corner_planes",
    "flip_image",
    "flip_sample",
    "image_spec",
    "make_loader",
    "shift_sample",
    "simulated_sample",
    "simulator_classes",
    "simulator_config",
    "view_quarter",
]

#: spawn_key[0] of the augmentation seeds (the simulator's splits use 0, 1, 4 and 5).
AUGMENT_KEY = 2
#: spawn_key[0] of the folder epochs' permutations.
EPOCH_KEY = 3
#: spawn_key[0] of the quarter a simulated training frame faces (``data.turns``; 5 is sim-calib's split).
TURN_KEY = 6


class Sample(NamedTuple):
    """One training example: image float32[5, H, W] raw channels and its targets."""

    image: np.ndarray
    targets: Targets


class Batch(NamedTuple):
    """B examples: images float32[B, 5, H, W] and the collated targets."""

    images: torch.Tensor
    targets: BatchTargets

    def to(self, device: torch.device | str) -> Batch:
        return Batch(self.images.to(device), self.targets.to(device))


@dataclass(frozen=True)
class ImageSpec:
    """What a frame becomes: the sensor, the range image layout and the network's classes."""

    sensor: SensorModel
    range_config: RangeImageConfig
    class_names: tuple[str, ...]


def image_spec(data: DataConfig, class_names: Sequence[str]) -> ImageSpec:
    """The :class:`ImageSpec` of a data config (its sensor file, fov, columns and rows)."""
    try:
        sensor = default_sensor_model() if data.sensor is None else load_sensor_model(data.sensor)
    except FileNotFoundError:
        raise ConfigError(f"data.sensor: {data.sensor} not found") from None
    if data.rows is None:
        range_config = RangeImageConfig(fov=data.fov, columns=data.columns)
    else:
        range_config = RangeImageConfig(
            fov=data.fov, columns=data.columns, row_mode=RowMode.UNIFORM, rows=data.rows
        )
    return ImageSpec(sensor=sensor, range_config=range_config, class_names=tuple(class_names))


def collate(samples: Sequence[Sample]) -> Batch:
    """Stack samples of one H × W into a :class:`Batch`."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    images = torch.from_numpy(np.stack([s.image for s in samples]).astype(np.float32, copy=False))
    return Batch(images, collate_targets([s.targets for s in samples]))


# ------------------------------------------------------------------------------------------ augmentation


def flip_image(image: np.ndarray) -> np.ndarray:
    """float32[5, H, W] range image → that of the sweep mirrored in y: columns reversed, azimuth negated
    (:func:`service.flip.mirror_images`, which flip averaging at inference uses too)."""
    return mirror_images(image)


def flip_corner_planes(corners: np.ndarray) -> np.ndarray:
    """float[..., 8, H, W] BEV corner planes (``service.boxes`` order) → those of the mirrored image: columns
    reversed and every pixel's box mirrored (:func:`service.flip.mirror_corner_planes`). Its own inverse."""
    return mirror_corner_planes(corners)


def flip_sample(sample: Sample) -> Sample:
    """The sample mirrored in y (module docstring): columns reversed, azimuth, y and heading negated."""
    image = flip_image(sample.image)
    t = sample.targets
    targets = Targets(
        labels=t.labels[:, ::-1].copy(),
        object_index=t.object_index[:, ::-1].copy(),
        corners=flip_corner_planes(t.corners),
        valid=t.valid[:, ::-1].copy(),
        ignore=t.ignore[:, ::-1].copy(),
    )
    return Sample(image, targets)


def shift_sample(sample: Sample, shift: int, *, wrap: bool) -> Sample:
    """The sample with its columns rolled right by ``shift`` pixels (negative: left).

    ``wrap=False`` (the front image) clears the ``|shift|`` columns that came round from the other edge.
    """
    width = sample.image.shape[-1]
    if shift == 0:
        return sample
    t = sample.targets
    image = np.roll(sample.image, shift, axis=-1)
    labels = np.roll(t.labels, shift, axis=-1)
    object_index = np.roll(t.object_index, shift, axis=-1)
    corners = np.roll(t.corners, shift, axis=-1)
    valid = np.roll(t.valid, shift, axis=-1)
    ignore = np.roll(t.ignore, shift, axis=-1)
    if not wrap:
        cleared = slice(0, min(shift, width)) if shift > 0 else slice(max(width + shift, 0), width)
        image[..., cleared] = 0.0
        labels[..., cleared] = 0
        object_index[..., cleared] = -1
        corners[..., cleared] = 0.0
        valid[..., cleared] = False
        ignore[..., cleared] = False
    return Sample(image, Targets(labels, object_index, corners, valid, ignore))


def augment(sample: Sample, config: AugmentConfig, rng: np.random.Generator, *, wrap: bool) -> Sample:
    """Random flip (probability ``config.flip``) then a random shift in [−max_shift, max_shift].

    Both draws are always made, so a sample's shift does not depend on whether it was flipped.
    """
    flip = rng.random() < config.flip
    shift = int(rng.integers(-config.max_shift, config.max_shift + 1))
    if flip:
        sample = flip_sample(sample)
    return shift_sample(sample, shift, wrap=wrap)


def augment_pair(
    sample: Sample, config: AugmentConfig, rng: np.random.Generator, *, wrap: bool
) -> tuple[Sample, Sample]:
    """The sample shifted as :func:`augment` would shift it, and that sample mirrored (``paired_flip``).

    Flipping after the shift equals shifting the flipped sample by the opposite amount, cleared columns
    included, so the second is exactly the mirror image of the first.
    """
    rng.random()  # augment's flip draw: the same shift for the same position either way
    shift = int(rng.integers(-config.max_shift, config.max_shift + 1))
    shifted = shift_sample(sample, shift, wrap=wrap)
    return shifted, flip_sample(shifted)


def _augment_rng(seed: int, position: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(AUGMENT_KEY, int(position))))


# ------------------------------------------------------------------------------------------ simulator


def simulator_classes(types: Sequence[str], class_names: Sequence[str]) -> np.ndarray:
    """int64[M] class index of each KITTI type (−1: an ignored type or a class the network lacks)."""
    names = list(class_names)
    mapped = (KITTI_CLASS_MAP.get(t) for t in types)
    return np.array([names.index(c) if c in names else -1 for c in mapped], dtype=np.int64)


def simulator_config(data: DataConfig) -> SimConfig:
    """The simulator's config for a data config (the default but for ``data.vulnerable_draws``)."""
    return SimConfig(scene=SceneConfig(vulnerable_draws=data.vulnerable_draws))


def view_quarter(seed: int, position: int, turns: float) -> int:
    """The quarter (0 front, 1 left, 2 back, 3 right) simulated sample ``position`` of data seed ``seed``
    faces when a share ``turns`` of the frames face the other three (``data.turns``): 0 with probability
    1 − turns, else each of 1, 2, 3 alike. Draws nothing when ``turns`` is 0."""
    if turns <= 0.0:
        return 0
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(TURN_KEY, int(position))))
    if rng.random() >= turns:
        return 0
    return 1 + int(rng.integers(3))


def simulated_sample(
    spec: ImageSpec, seed: int, index: int, sim: SimConfig | None = None, *, quarter: int = 0
) -> Sample:
    """Simulated frame ``index`` of data seed ``seed`` (train split) as an un-augmented sample.

    ``sim``: the simulator's config (None: the default, which sim-val is written with). ``quarter``: the
    quarter of the scene the front view faces (:func:`model_export.data.simulator.simulate_frame`).
    """
    frame = simulate_frame(
        frame_seed(seed, index, TRAIN_SPLIT),
        sensor=spec.sensor,
        fov=spec.range_config.fov,
        config=sim,
        quarter=quarter,
    )
    image = build_range_image(frame.sweep, spec.sensor, spec.range_config).image
    boxes = boxes_to_array(frame.boxes) if frame.boxes else np.zeros((0, 7))
    targets = build_targets(image, boxes, simulator_classes(frame.types, spec.class_names))
    return Sample(image, targets)


def _worker_batches(start_batch: int) -> Iterator[int]:
    info = get_worker_info()
    worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
    batch = start_batch + worker
    while True:
        yield batch
        batch += workers


class SimulatorDataset(IterableDataset):
    """An endless stream of simulated batches (module docstring for which frames and seeds).

    Iterate it through a DataLoader with ``batch_size=None`` (it yields whole :class:`Batch` es). With
    ``augment.paired_flip`` a batch of ``batch_size`` images holds ``batch_size / 2`` frames, each
    followed by its mirror image.
    """

    def __init__(
        self,
        spec: ImageSpec,
        *,
        seed: int,
        batch_size: int,
        augment: AugmentConfig | None = None,
        rank: int = 0,
        world_size: int = 1,
        start_batch: int = 0,
        sim: SimConfig | None = None,
        turns: float = 0.0,
    ) -> None:
        super().__init__()
        if batch_size < 1 or not 0 <= rank < world_size or start_batch < 0:
            raise ValueError("need batch_size ≥ 1, 0 ≤ rank < world_size and start_batch ≥ 0")
        if not 0.0 <= turns <= 1.0 or (turns and spec.range_config.fov != "front"):
            # here, not in a worker at the first batch
            raise ValueError(
                f"turns must be in [0, 1], and 0 for the {spec.range_config.fov} view; got {turns}"
            )
        self.paired = augment is not None and augment.paired_flip
        if self.paired and batch_size % 2:
            raise ValueError(f"paired flips need an even batch_size, got {batch_size}")
        self.spec = spec
        self.seed = seed
        self.batch_size = batch_size
        self.augment = augment
        self.rank = rank
        self.world_size = world_size
        self.start_batch = start_batch
        self.sim = sim
        self.turns = turns

    def positions(self, batch: int) -> list[int]:
        """The global sample positions of local batch ``batch`` (with paired flips: its frames)."""
        frames = self.batch_size // 2 if self.paired else self.batch_size
        return [n * self.world_size + self.rank for n in range(batch * frames, (batch + 1) * frames)]

    def samples(self, position: int) -> list[Sample]:
        """The batch entries of ``position``: its augmented sample, or with paired flips the pair."""
        quarter = view_quarter(self.seed, position, self.turns)
        sample = simulated_sample(self.spec, self.seed, position, self.sim, quarter=quarter)
        if self.augment is None:
            return [sample]
        wrap = self.spec.range_config.fov == "full"
        rng = _augment_rng(self.seed, position)
        if self.paired:
            return list(augment_pair(sample, self.augment, rng, wrap=wrap))
        return [augment(sample, self.augment, rng, wrap=wrap)]

    def __iter__(self) -> Iterator[Batch]:
        for batch in _worker_batches(self.start_batch):
            yield collate([s for p in self.positions(batch) for s in self.samples(p)])


# ------------------------------------------------------------------------------------------ folder


def _check_labelled(frames: KittiDataset) -> None:
    """Every frame has a label file, and each label and calibration file parses (in this process, once).

    :class:`KittiDataset` reads a frame without a label file as one without objects (a testing split):
    trained on, it would be all background. And a malformed file, or a box that cannot be built (negative
    dimensions), found by a loader worker hours into a run would end it there.

    Raises:
        DatasetError, LabelFormatError: naming the file (and line).
    """
    label_dir = frames.label_dir
    if not label_dir.is_dir():
        raise DatasetError(
            f"{label_dir}: no label folder; training needs labels, and {frames.split_dir} has none (a "
            "testing split?) (data.folder)"
        )
    missing = frames.unlabelled()
    if missing:
        raise DatasetError(
            f"{label_dir}: {len(missing)} of {len(frames)} frames have no label file (first: "
            f"{', '.join(missing[:3])}); each would be trained as all background (an empty file says "
            "a frame has no objects)"
        )
    for frame_id in frames.frame_ids:
        label_path = label_dir / f"{frame_id}.txt"
        objects = read_label_file(label_path)
        calib = read_calib(frames.calib_dir / f"{frame_id}.txt")
        # each box built as the frame's loading builds it: a box that cannot be (negative dimensions)
        # parses, and was found by a loader worker mid-run
        for number, obj in enumerate(objects, start=1):
            if obj.is_dontcare:
                continue
            try:
                label_to_box(obj, calib)
            except ValueError as error:
                raise DatasetError(f"{label_path}: object {number} ({obj.type}): {error}") from None


class FolderDataset(Dataset):
    """A KITTI-layout folder as a map-style dataset of samples.

    A folder the simulator did not write (no ``meta.json`` of its format) is taken as real KITTI, labelled
    only in camera 2's view: its points beyond the camera's left and right edges (and outside every box) are
    ignored in the targets (``KittiDataset.camera_labels``).

    ``dataset[i]`` is frame i un-augmented; ``dataset[(i, position)]`` is frame i with the augmentation
    of sample position ``position`` (what :class:`FolderBatchSampler` asks for).
    """

    def __init__(
        self, root: str | Path, spec: ImageSpec, *, augment: AugmentConfig | None = None, seed: int = 0
    ) -> None:
        self.frames = KittiDataset(root)
        if len(self.frames) == 0:
            raise DatasetError(f"{self.frames.split_dir}: no frames in velodyne/ to train on (data.folder)")
        _check_labelled(self.frames)
        self.spec = spec
        self.augment = augment
        self.seed = seed

    def __len__(self) -> int:
        return len(self.frames)

    def _frame(self, index: int) -> Sample:
        frame = self.frames[int(index)]
        image = build_range_image(frame.sweep, self.spec.sensor, self.spec.range_config).image
        return Sample(image, targets_from_frame(image, frame, self.spec.class_names))

    def __getitem__(self, key: int | tuple[int, int]) -> Sample:
        index, position = (key, None) if isinstance(key, (int, np.integer)) else key
        sample = self._frame(index)
        if self.augment is not None and position is not None:
            wrap = self.spec.range_config.fov == "full"
            sample = augment(sample, self.augment, _augment_rng(self.seed, position), wrap=wrap)
        return sample

    def pair(self, key: tuple[int, int]) -> tuple[Sample, Sample]:
        """Frame ``key[0]`` shifted as position ``key[1]`` draws, and its mirror image
        (:func:`augment_pair`)."""
        index, position = key
        wrap = self.spec.range_config.fov == "full"
        config = self.augment if self.augment is not None else AugmentConfig(paired_flip=True)
        return augment_pair(self._frame(index), config, _augment_rng(self.seed, position), wrap=wrap)


class _FolderPairs(Dataset):
    """A :class:`FolderDataset` whose items are mirror pairs (``paired_flip``), for :func:`collate_pairs`."""

    def __init__(self, folder: FolderDataset) -> None:
        self.folder = folder

    def __len__(self) -> int:
        return len(self.folder)

    def __getitem__(self, key: tuple[int, int]) -> tuple[Sample, Sample]:
        return self.folder.pair(key)


def collate_pairs(pairs: Sequence[tuple[Sample, Sample]]) -> Batch:
    """Mirror pairs → one :class:`Batch`, each frame followed by its mirror image."""
    return collate([s for pair in pairs for s in pair])


class FolderBatchSampler(Sampler):
    """Endless batches of ``(frame index, sample position)`` keys (module docstring for the order)."""

    def __init__(
        self,
        num_frames: int,
        *,
        seed: int,
        batch_size: int,
        rank: int = 0,
        world_size: int = 1,
        start_batch: int = 0,
    ) -> None:
        if num_frames < 1 or batch_size < 1 or not 0 <= rank < world_size or start_batch < 0:
            raise ValueError("need num_frames, batch_size ≥ 1, 0 ≤ rank < world_size and start_batch ≥ 0")
        self.num_frames = num_frames
        self.seed = seed
        self.batch_size = batch_size
        self.rank = rank
        self.world_size = world_size
        self.start_batch = start_batch
        self._epoch = -1
        self._perm = np.zeros(0, dtype=np.int64)

    def frame_at(self, position: int) -> int:
        epoch = position // self.num_frames
        if epoch != self._epoch:
            rng = np.random.default_rng(np.random.SeedSequence(int(self.seed), spawn_key=(EPOCH_KEY, epoch)))
            self._perm, self._epoch = rng.permutation(self.num_frames), epoch
        return int(self._perm[position % self.num_frames])

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        batch = self.start_batch
        while True:
            local = range(batch * self.batch_size, (batch + 1) * self.batch_size)
            positions = [n * self.world_size + self.rank for n in local]
            yield [(self.frame_at(p), p) for p in positions]
            batch += 1


def end_worker_before_native_teardown(worker_id: int) -> None:
    """``worker_init_fn`` of every loader here: the worker process ends with ``os._exit(0)`` once
    Python's exit handlers start, before the C++ teardown of process exit.

    With torch 2.13 a spawned worker that ran torch ops aborts now and then in that teardown
    ("terminate called without an active exception", SIGABRT), which the loader's shutdown reports
    as a killed worker: 5 of 36 shutdowns of a 2-worker simulator loader on this VM, 0 of 84 with
    this. By then the worker has nothing left to do: multiprocessing has flushed its queues and
    standard streams. A worker that fails earlier still reports through the loader (its exception
    travels with the data), so exit status 0 hides nothing the loader reads.
    """
    atexit.register(os._exit, 0)
    # A process group of its own: torchrun's agent signals each rank's whole group, and Ctrl-C the
    # terminal's, so a worker would die by the signal (torch's worker handler leaves only its parent's
    # SIGTERM quiet) and the loader would report it as a failure in the middle of the clean stop. Apart,
    # the worker still ends with the loader: its done event, its parent's SIGTERM, its parent watchdog.
    os.setpgrp()


def next_batch(batches: Iterator[Batch]) -> Batch:
    """``next(batches)`` of a :func:`make_loader` loader, a worker's error as the one line it raised.

    torch re-raises a worker's exception as the same type with the worker's whole traceback for its
    message ("Caught DatasetError in DataLoader worker process 0. Original Traceback ..."), which
    ``lasernet train`` would print as 30 lines for a malformed file.
    """
    try:
        return next(batches)
    except LaserNetError as exc:
        text = str(exc)
        if not text.startswith("Caught "):
            raise
        last = text.rstrip().splitlines()[-1]
        _, found, message = last.partition(f"{type(exc).__name__}: ")
        if not found:
            raise
        raise type(exc)(message) from None


def make_loader(
    data: DataConfig,
    spec: ImageSpec,
    *,
    batch_size: int,
    augment_config: AugmentConfig | None,
    rank: int = 0,
    world_size: int = 1,
    start_batch: int = 0,
) -> DataLoader:
    """An endless DataLoader of :class:`Batch` es for the config's source, from batch ``start_batch`` on.

    Workers are started with ``spawn`` (safe with threads and CUDA; everything they get is picklable).
    """
    options = {}
    if data.workers > 0:
        options = {
            "multiprocessing_context": "spawn",
            "prefetch_factor": 2,
            "worker_init_fn": end_worker_before_native_teardown,
        }
    if data.source == "simulator":
        dataset = SimulatorDataset(
            spec,
            seed=data.seed,
            batch_size=batch_size,
            augment=augment_config,
            rank=rank,
            world_size=world_size,
            start_batch=start_batch,
            sim=simulator_config(data),
            turns=data.turns,
        )
        return DataLoader(dataset, batch_size=None, num_workers=data.workers, **options)
    folder = FolderDataset(data.folder, spec, augment=augment_config, seed=data.seed)
    paired = augment_config is not None and augment_config.paired_flip
    if paired and batch_size % 2:
        raise ValueError(f"paired flips need an even batch_size, got {batch_size}")
    sampler = FolderBatchSampler(
        len(folder),
        seed=data.seed,
        batch_size=batch_size // 2 if paired else batch_size,
        rank=rank,
        world_size=world_size,
        start_batch=start_batch,
    )
    if paired:
        return DataLoader(
            _FolderPairs(folder),
            batch_sampler=sampler,
            collate_fn=collate_pairs,
            num_workers=data.workers,
            **options,
        )
    return DataLoader(folder, batch_sampler=sampler, collate_fn=collate, num_workers=data.workers, **options)
