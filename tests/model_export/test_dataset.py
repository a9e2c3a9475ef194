"""Training data: augmentation against targets rebuilt from mirrored / shifted inputs, the sample-position
plan (ranks, resuming, epochs), the simulator stream and the folder dataset."""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
import signal
import sys

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from model_export.data.kitti import boxes_to_array
from model_export.data.scene import SceneConfig
from model_export.data.simulator import SimConfig, frame_seed, simulate_frame, write_frames
from model_export.dataset import (
    AUGMENT_KEY,
    FolderBatchSampler,
    FolderDataset,
    Sample,
    SimulatorDataset,
    augment,
    augment_pair,
    collate,
    end_worker_before_native_teardown,
    flip_sample,
    image_spec,
    make_loader,
    next_batch,
    shift_sample,
    simulated_sample,
    simulator_classes,
    simulator_config,
    view_quarter,
)
from model_export.targets import Targets, build_targets
from model_export.train_config import AugmentConfig, DataConfig
from service.range_image import build_range_image
from service.sweep import Sweep

CLASSES = ("vehicle", "pedestrian", "bike")
SPEC_DATA = DataConfig(columns=64, rows=16)
SPEC = image_spec(SPEC_DATA, CLASSES)


def _frame_and_sample(index: int):
    frame = simulate_frame(frame_seed(5, index), sensor=SPEC.sensor, fov="front")
    boxes = boxes_to_array(frame.boxes) if frame.boxes else np.zeros((0, 7))
    classes = simulator_classes(frame.types, CLASSES)
    image = build_range_image(frame.sweep, SPEC.sensor, SPEC.range_config).image
    return frame, boxes, classes, Sample(image, build_targets(image, boxes, classes))


def _assert_targets_equal(actual: Targets, expected: Targets) -> None:
    np.testing.assert_array_equal(actual.labels, expected.labels)
    np.testing.assert_array_equal(actual.object_index, expected.object_index)
    np.testing.assert_array_equal(actual.valid, expected.valid)
    np.testing.assert_array_equal(actual.ignore, expected.ignore)
    np.testing.assert_allclose(actual.corners, expected.corners, atol=1e-5)


@pytest.fixture(scope="module")
def frames():
    return [_frame_and_sample(i) for i in range(3)]


def test_flip_matches_targets_of_the_mirrored_boxes(frames):
    for _, boxes, classes, sample in frames:
        flipped = flip_sample(sample)
        mirrored = boxes.copy()
        mirrored[:, 1] *= -1.0
        mirrored[:, 6] *= -1.0
        _assert_targets_equal(flipped.targets, build_targets(flipped.image, mirrored, classes))
        assert flipped.targets.num_objects == sample.targets.num_objects > 0


def test_flipped_image_is_the_image_of_the_mirrored_sweep(frames):
    for frame, _, _, sample in frames:
        points = frame.points.copy()
        points[:, 1] *= -1.0
        mirrored = build_range_image(Sweep(points, frame.laser), SPEC.sensor, SPEC.range_config).image
        flipped = flip_sample(sample).image
        same = np.all(np.isclose(flipped, mirrored, atol=1e-6), axis=0)
        # only points on a column boundary may land in the neighbouring column
        assert same.mean() > 0.99


def test_flip_corner_planes_mirrors_every_pixels_box_and_is_its_own_inverse(rng):
    from model_export.dataset import flip_corner_planes
    from service.boxes import box_corners, corners_to_flat, mirror_corners

    # [C=2, K=3, 8, H=4, W=5] planes of random boxes, as the network's corners output
    boxes = box_corners(
        rng.normal(0, 10, (2, 3, 4, 5, 2)),
        rng.uniform(0.5, 5, (2, 3, 4, 5, 2)),
        rng.uniform(-3, 3, (2, 3, 4, 5)),
    )
    planes = np.moveaxis(corners_to_flat(boxes), -1, 2)  # [..., H, W, 8] → [..., 8, H, W]
    flipped = flip_corner_planes(planes)
    expected = np.moveaxis(corners_to_flat(mirror_corners(boxes)), -1, 2)[..., ::-1]  # and columns reversed
    np.testing.assert_array_equal(flipped, expected)
    np.testing.assert_array_equal(flip_corner_planes(flipped), planes)


def test_flip_twice_is_the_identity(frames):
    sample = frames[0][3]
    back = flip_sample(flip_sample(sample))
    np.testing.assert_array_equal(back.image, sample.image)
    _assert_targets_equal(back.targets, sample.targets)


@pytest.mark.parametrize("shift", [3, -5])
@pytest.mark.parametrize("wrap", [True, False])
def test_shift_matches_targets_of_the_shifted_image(frames, shift, wrap):
    for _, boxes, classes, sample in frames:
        shifted = shift_sample(sample, shift, wrap=wrap)
        # every pixel keeps its own azimuth: the targets of the shifted image are the shifted targets
        _assert_targets_equal(shifted.targets, build_targets(shifted.image, boxes, classes))
        rolled = np.roll(sample.image, shift, axis=-1)
        cleared = np.zeros(sample.image.shape[-1], dtype=bool)
        if not wrap:
            cleared[slice(0, shift) if shift > 0 else slice(shift, None)] = True
        np.testing.assert_array_equal(shifted.image[..., ~cleared], rolled[..., ~cleared])
        assert not shifted.image[..., cleared].any()
        assert not shifted.targets.valid[:, cleared].any()


def test_shift_zero_and_wrapped_round_trip(frames):
    sample = frames[1][3]
    assert shift_sample(sample, 0, wrap=False) is sample
    back = shift_sample(shift_sample(sample, 7, wrap=True), -7, wrap=True)
    np.testing.assert_array_equal(back.image, sample.image)
    _assert_targets_equal(back.targets, sample.targets)


def test_augment_of_an_empty_image():
    image = np.zeros((5, 16, 64), dtype=np.float32)
    sample = Sample(image, build_targets(image, np.zeros((0, 7)), np.zeros(0, dtype=np.int64)))
    rng = np.random.default_rng(0)
    out = augment(sample, AugmentConfig(flip=1.0, max_shift=4), rng, wrap=False)
    assert not out.image.any() and not out.targets.valid.any()
    assert out.targets.num_objects == 0


def test_augment_draws_depend_on_the_config():
    sample = _frame_and_sample(0)[3]
    never = augment(sample, AugmentConfig(flip=0.0, max_shift=0), np.random.default_rng(1), wrap=False)
    np.testing.assert_array_equal(never.image, sample.image)
    always = augment(sample, AugmentConfig(flip=1.0, max_shift=0), np.random.default_rng(1), wrap=False)
    np.testing.assert_array_equal(always.image, flip_sample(sample).image)


def test_augment_pair_is_a_shifted_sample_and_its_exact_mirror_image(frames):
    """The pair's first sample is the frame shifted as ``augment`` shifts that position (never flipped),
    the second its mirror image, to the bit, cleared columns included."""
    config = AugmentConfig(max_shift=6, paired_flip=True)
    for seed, (_, _, _, sample) in enumerate(frames):
        first, mirrored = augment_pair(sample, config, np.random.default_rng(seed), wrap=False)
        rng = np.random.default_rng(seed)
        rng.random()
        shift = int(rng.integers(-6, 7))
        expected = shift_sample(sample, shift, wrap=False)
        np.testing.assert_array_equal(first.image, expected.image)
        _assert_targets_equal(first.targets, expected.targets)
        # the same shift as augment's for this draw, whichever way augment's flip went
        plain = augment(sample, config, np.random.default_rng(seed), wrap=False)
        assert np.array_equal(plain.image, first.image) or np.array_equal(
            plain.image, shift_sample(flip_sample(sample), shift, wrap=False).image
        )
        reference = shift_sample(flip_sample(sample), -shift, wrap=False)
        np.testing.assert_array_equal(mirrored.image, reference.image)
        _assert_targets_equal(mirrored.targets, reference.targets)


def test_augment_pair_of_an_empty_image():
    image = np.zeros((5, 16, 64), dtype=np.float32)
    sample = Sample(image, build_targets(image, np.zeros((0, 7)), np.zeros(0, dtype=np.int64)))
    pair = augment_pair(
        sample, AugmentConfig(max_shift=4, paired_flip=True), np.random.default_rng(0), wrap=False
    )
    assert all(not s.image.any() and s.targets.num_objects == 0 for s in pair)


def test_paired_stream_puts_each_frame_next_to_its_mirror_image():
    """batch_size counts images: a batch of 4 holds 2 frames, positions b·2 … b·2 + 1, each followed by
    its mirror; ranks share the frames out as they share samples, and a resume picks up the same batch."""
    config = AugmentConfig(max_shift=3, paired_flip=True)
    stream = SimulatorDataset(SPEC, seed=3, batch_size=4, augment=config, rank=1, world_size=2)
    assert stream.positions(0) == [1, 3] and stream.positions(1) == [5, 7]
    iterator = iter(stream)
    first, second = next(iterator), next(iterator)
    assert first.images.shape[0] == 4
    for i, position in enumerate((1, 3)):
        pair = augment_pair(
            simulated_sample(SPEC, 3, position),
            config,
            np.random.default_rng(np.random.SeedSequence(3, spawn_key=(AUGMENT_KEY, position))),
            wrap=False,
        )
        assert torch.equal(first.images[2 * i], torch.from_numpy(pair[0].image))
        assert torch.equal(first.images[2 * i + 1], torch.from_numpy(pair[1].image))
        assert torch.equal(first.targets.labels[2 * i + 1], first.targets.labels[2 * i].flip(-1))
    resumed = SimulatorDataset(
        SPEC, seed=3, batch_size=4, augment=config, rank=1, world_size=2, start_batch=1
    )
    assert torch.equal(next(iter(resumed)).images, second.images)
    with pytest.raises(ValueError, match="even batch_size"):
        SimulatorDataset(SPEC, seed=3, batch_size=3, augment=config)


def test_simulator_classes():
    got = simulator_classes(["Car", "Van", "Tram", "Pedestrian", "Cyclist", "Misc"], CLASSES)
    np.testing.assert_array_equal(got, [0, 0, -1, 1, 2, -1])
    np.testing.assert_array_equal(simulator_classes(["Car", "Cyclist"], ("bike",)), [-1, 0])
    assert simulator_classes([], CLASSES).shape == (0,)


def test_collate_shapes_and_empty():
    samples = [_frame_and_sample(i)[3] for i in range(2)]
    batch = collate(samples)
    assert batch.images.shape == (2, 5, 16, 64) and batch.images.dtype == torch.float32
    assert batch.targets.labels.shape == (2, 16, 64)
    with pytest.raises(ValueError):
        collate([])


def test_simulator_stream_positions_ranks_and_resume():
    ranks = [SimulatorDataset(SPEC, seed=3, batch_size=2, rank=r, world_size=2) for r in range(2)]
    seen = [p for b in range(3) for d in ranks for p in d.positions(b)]
    assert sorted(seen) == list(range(12))  # every position once, no rank overlap
    stream = SimulatorDataset(SPEC, seed=3, batch_size=2, rank=1, world_size=2)
    first, second = next(iter(stream)), None
    resumed = SimulatorDataset(SPEC, seed=3, batch_size=2, rank=1, world_size=2, start_batch=1)
    iterator = iter(stream)
    next(iterator)
    second = next(iterator)
    assert torch.equal(next(iter(resumed)).images, second.images)
    expected = collate([simulated_sample(SPEC, 3, p) for p in (1, 3)])
    assert torch.equal(first.images, expected.images)
    assert torch.equal(first.targets.labels, expected.targets.labels)


def test_the_stream_simulates_frames_with_the_data_configs_vulnerable_draws():
    """``data.vulnerable_draws`` reaches the simulator: the stream's frames are those of a SimConfig with
    it, and 0 (the default) gives the frames sim-val is written with."""
    assert simulator_config(DataConfig()) == SimConfig()
    sim = simulator_config(DataConfig(vulnerable_draws=3))
    assert sim == SimConfig(scene=SceneConfig(vulnerable_draws=3))
    batch = next(iter(SimulatorDataset(SPEC, seed=3, batch_size=2, sim=sim)))
    expected = collate([simulated_sample(SPEC, 3, p, sim) for p in (0, 1)])
    plain = collate([simulated_sample(SPEC, 3, p) for p in (0, 1)])
    assert torch.equal(batch.targets.labels, expected.targets.labels)
    assert not torch.equal(batch.targets.labels, plain.targets.labels)


def test_view_quarter_turns_the_share_of_frames_asked_each_other_quarter_alike():
    assert {view_quarter(3, p, 0.0) for p in range(200)} == {0}
    turned = [view_quarter(3, p, 1.0) for p in range(300)]
    assert set(turned) == {1, 2, 3}
    assert min(turned.count(q) for q in (1, 2, 3)) > 70  # 100 each expected; 70 is 3.5 sigma below
    half = [view_quarter(3, p, 0.5) for p in range(2000)]
    assert abs(half.count(0) - 1000) < 120  # binomial sigma 22
    assert half == [view_quarter(3, p, 0.5) for p in range(2000)]  # keyed by (seed, position) alone
    assert half != [view_quarter(4, p, 0.5) for p in range(2000)]


def test_the_stream_simulates_each_frame_facing_its_drawn_quarter():
    """``data.turns`` reaches the stream: sample g is the frame facing ``view_quarter(seed, g, turns)``,
    and with turns 0 the stream's frames are those of a run before the setting."""
    batch = next(iter(SimulatorDataset(SPEC, seed=3, batch_size=4, turns=1.0)))
    quarters = [view_quarter(3, p, 1.0) for p in range(4)]
    expected = collate([simulated_sample(SPEC, 3, p, quarter=q) for p, q in enumerate(quarters)])
    plain = collate([simulated_sample(SPEC, 3, p) for p in range(4)])
    assert torch.equal(batch.images, expected.images)
    assert torch.equal(batch.targets.labels, expected.targets.labels)
    assert not torch.equal(batch.images, plain.images)
    default = next(iter(SimulatorDataset(SPEC, seed=3, batch_size=4)))
    assert torch.equal(default.images, plain.images)
    # the training loader passes data.turns on
    loader = make_loader(
        dataclasses.replace(SPEC_DATA, seed=3, turns=1.0), SPEC, batch_size=4, augment_config=None
    )
    assert torch.equal(next(iter(loader)).images, expected.images)
    for bad in (1.5, -0.5):
        with pytest.raises(ValueError, match="turns must be in"):
            SimulatorDataset(SPEC, seed=3, batch_size=2, turns=bad)
    full = image_spec(DataConfig(columns=64, rows=16, fov="full"), CLASSES)
    with pytest.raises(ValueError, match="0 for the full view"):
        SimulatorDataset(full, seed=3, batch_size=2, turns=0.5)


def test_simulator_stream_with_augmentation_is_deterministic():
    config = AugmentConfig(flip=0.5, max_shift=3)
    a = next(iter(SimulatorDataset(SPEC, seed=4, batch_size=2, augment=config)))
    b = next(iter(SimulatorDataset(SPEC, seed=4, batch_size=2, augment=config)))
    assert torch.equal(a.images, b.images) and torch.equal(a.targets.corners, b.targets.corners)


def test_folder_sampler_epochs_cover_every_frame_once():
    samplers = [FolderBatchSampler(5, seed=1, batch_size=3, rank=r, world_size=2) for r in range(2)]
    iterators = [iter(s) for s in samplers]
    keys = [key for _ in range(5) for it in iterators for key in next(it)]  # 30 positions: 6 epochs
    positions = sorted(p for _, p in keys)
    assert positions == list(range(30))
    by_position = dict((p, f) for f, p in keys)
    for epoch in range(6):
        assert sorted(by_position[p] for p in range(5 * epoch, 5 * epoch + 5)) == list(range(5))
    resumed = FolderBatchSampler(5, seed=1, batch_size=3, rank=1, world_size=2, start_batch=2)
    again = iter(FolderBatchSampler(5, seed=1, batch_size=3, rank=1, world_size=2))
    next(again), next(again)
    assert next(iter(resumed)) == next(again)
    with pytest.raises(ValueError):
        FolderBatchSampler(0, seed=1, batch_size=1)


def test_folder_dataset_and_loader(tmp_path):
    write_frames(tmp_path / "sim", 3, seed=9, progress=False)
    data = DataConfig(source="folder", folder=str(tmp_path / "sim"), columns=64, rows=16)
    folder = FolderDataset(data.folder, SPEC)
    assert len(folder) == 3
    sample = folder[1]
    assert sample.image.shape == (5, 16, 64) and sample.targets.labels.shape == (16, 64)
    # the labels written with the frame give back the simulator's objects (KITTI rounds to 1 cm)
    frame = simulate_frame(frame_seed(9, 1), sensor=SPEC.sensor, fov="front")
    reference = build_targets(
        sample.image, boxes_to_array(frame.boxes), simulator_classes(frame.types, CLASSES)
    )
    assert np.mean(sample.targets.labels == reference.labels) > 0.99
    loader = make_loader(data, SPEC, batch_size=2, augment_config=None)
    batch = next(iter(loader))
    assert batch.images.shape == (2, 5, 16, 64)
    # paired flips: 4 images are the sampler's first 2 frames, each followed by its mirror image
    paired = AugmentConfig(max_shift=2, paired_flip=True)
    batch = next(iter(make_loader(data, SPEC, batch_size=4, augment_config=paired)))
    keys = next(iter(FolderBatchSampler(3, seed=data.seed, batch_size=2)))
    augmented = FolderDataset(data.folder, SPEC, augment=paired, seed=data.seed)
    expected = collate([s for key in keys for s in augmented.pair(key)])
    assert torch.equal(batch.images, expected.images)
    assert torch.equal(batch.images[1, 0], batch.images[0, 0].flip(-1))
    with pytest.raises(ValueError, match="even batch_size"):
        make_loader(data, SPEC, batch_size=3, augment_config=paired)


def test_an_empty_folder_is_a_dataset_error_naming_it(tmp_path):
    from model_export.data.kitti import DatasetError

    write_frames(tmp_path / "empty", 0, seed=9, progress=False)
    with pytest.raises(DatasetError, match="no frames in velodyne/ to train on"):
        FolderDataset(tmp_path / "empty", SPEC)


def test_a_folder_without_labels_is_refused_before_training(tmp_path):
    from model_export.data.kitti import DatasetError, LabelFormatError

    write_frames(tmp_path / "sim", 3, seed=9, progress=False)
    labels = tmp_path / "sim" / "label_2"
    (labels / "000001.txt").unlink()  # lost in a copy: that frame would teach "no objects here"
    with pytest.raises(DatasetError, match=r"1 of 3 frames have no label file \(first: 000001\)"):
        FolderDataset(tmp_path / "sim", SPEC)
    (labels / "000001.txt").write_text("")  # empty: a frame without objects, which is fine
    FolderDataset(tmp_path / "sim", SPEC)
    # a malformed label is found at once, not by a loader worker hours in
    (labels / "000002.txt").write_text("Car 0.00 0 -1.57\n")
    with pytest.raises(LabelFormatError, match=r"000002\.txt: line 1"):
        FolderDataset(tmp_path / "sim", SPEC)
    # a line that parses but whose box cannot be built (a 2D-only line's -1 sizes), after a DontCare's
    (labels / "000002.txt").write_text(
        "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n"
        "Car 0.00 0 -1.57 0 0 10 10 -1 -1 -1 1 1.7 20 0\n"
    )
    with pytest.raises(DatasetError, match=r"000002\.txt: object 2 \(Car\): "):
        FolderDataset(tmp_path / "sim", SPEC)
    shutil.rmtree(labels)  # a testing split: every frame would be all background
    with pytest.raises(DatasetError, match="no label folder; training needs labels"):
        FolderDataset(tmp_path / "sim", SPEC)


def test_only_a_folder_the_simulator_did_not_write_is_labelled_in_the_camera_s_view_only(tmp_path):
    write_frames(tmp_path / "sim", 2, seed=9, progress=False)
    assert FolderDataset(tmp_path / "sim", SPEC).frames.camera_labels is False  # it labels the whole image
    simulated = FolderDataset(tmp_path / "sim", SPEC)[0]
    (tmp_path / "sim" / "meta.json").unlink()  # now as any KITTI folder
    real = FolderDataset(tmp_path / "sim", SPEC)
    assert real.frames.camera_labels is True
    sample = real[0]
    np.testing.assert_array_equal(sample.targets.labels, simulated.targets.labels)
    assert sample.targets.ignore.sum() > simulated.targets.ignore.sum()


def test_a_loader_worker_s_error_is_the_one_line_it_raised(tmp_path):
    from model_export.data.kitti import DatasetError

    write_frames(tmp_path / "sim", 2, seed=9, progress=False)
    for sweep in (tmp_path / "sim" / "velodyne").iterdir():
        with sweep.open("ab") as fp:
            fp.write(b"\0")  # not whole rows
    data = DataConfig(source="folder", folder=str(tmp_path / "sim"), columns=64, rows=16, workers=1)
    with pytest.raises(DatasetError) as info:
        next_batch(iter(make_loader(data, SPEC, batch_size=1, augment_config=None)))
    message = str(info.value)
    assert "not a multiple of 16" in message and ".bin" in message
    assert "Traceback" not in message and len(message.splitlines()) == 1, message


def test_loader_workers_give_the_same_stream():
    data = DataConfig(columns=64, rows=16, seed=2)
    augment_config = AugmentConfig(max_shift=2)
    plain = iter(make_loader(data, SPEC, batch_size=1, augment_config=augment_config))
    parallel = iter(
        make_loader(dataclasses.replace(data, workers=2), SPEC, batch_size=1, augment_config=augment_config)
    )
    for _ in range(3):
        assert torch.equal(next(plain).images, next(parallel).images)


class _AbortsInNativeTeardown(IterableDataset):
    """Yields a tensor after registering abort() the way C++ registers its static destructors, so the worker
    aborts in the native teardown of process exit, where torch 2.13's workers sometimes do."""

    def __iter__(self):
        libc = ctypes.CDLL(None)
        libc["__cxa_atexit"](ctypes.cast(libc.abort, ctypes.c_void_p), None, None)
        yield torch.zeros(2)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="registers with glibc's __cxa_atexit")
@pytest.mark.parametrize("guarded", [False, True])
def test_a_worker_ends_before_the_native_teardown_that_can_abort(guarded):
    init = end_worker_before_native_teardown if guarded else None
    loader = DataLoader(
        _AbortsInNativeTeardown(),
        batch_size=None,
        num_workers=1,
        multiprocessing_context="spawn",
        worker_init_fn=init,
    )
    it = iter(loader)
    assert torch.equal(next(it), torch.zeros(2))
    with pytest.raises(StopIteration):
        next(it)
    worker = it._workers[0]  # the loader has let go of it; its exit status is the point
    worker.join(timeout=30)
    assert worker.exitcode == (0 if guarded else -signal.SIGABRT)


def test_make_loader_guards_its_workers():
    loader = make_loader(DataConfig(columns=64, rows=16, workers=1), SPEC, batch_size=1, augment_config=None)
    assert loader.worker_init_fn is end_worker_before_native_teardown


def test_missing_sensor_file_is_a_config_error(tmp_path):
    from model_export.train_config import ConfigError

    with pytest.raises(ConfigError, match=r"data\.sensor"):
        image_spec(DataConfig(sensor=str(tmp_path / "none.json")), CLASSES)
