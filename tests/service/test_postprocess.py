"""The post-processing pipeline on synthetic network outputs built from known boxes."""

from __future__ import annotations

import csv
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.boxes import box_centers, box_corners, rotated_iou_bev
from service.meanshift import mean_shift_clusters
from service.postprocess import NmsMode, PostprocessConfig, RawDetections, postprocess
from service.reference.postprocess import (
    adaptive_nms_shapely_reference,
    fuse_clusters_reference,
    nms_shapely_reference,
    soft_nms_shapely_reference,
)

H, W, C, K = 16, 64, 3, 3
HARD = PostprocessConfig(nms=NmsMode.ADAPTIVE_HARD)


Box = tuple[tuple[float, float], tuple[float, float], float]  # centre (x, y), size (l, w), heading


@dataclass
class Obj:
    label: int
    rows: slice
    cols: slice
    boxes: list[Box]  # one per component
    alpha: tuple[float, ...]
    best: int  # the component whose box is the truth and whose score wins


# Box centres sit in bin interiors (x.25 / x.75) so that noise of 3 cm keeps each in one 0.5 m bin.
OBJECTS = [
    Obj(0, slice(2, 7), slice(4, 14), [((15.25, 3.25), (4.2, 1.8), 0.3),
                                       ((15.75, 3.25), (4.2, 1.8), 0.3),
                                       ((14.75, 3.75), (4.0, 1.7), 0.35)], (0.6, 0.3, 0.1), 0),
    Obj(0, slice(8, 12), slice(20, 32), [((30.25, -7.75), (4.5, 1.9), 1.9),
                                         ((30.25, -8.25), (4.5, 1.9), -1.2),
                                         ((30.75, -8.25), (4.5, 1.9), -1.3)], (0.2, 0.7, 0.1), 1),
    Obj(1, slice(1, 5), slice(40, 46), [((8.25, -2.25), (0.8, 0.66), 0.5)], (1.0,), 0),
    Obj(2, slice(10, 14), slice(50, 56), [((12.25, 6.25), (1.76, 0.6), -2.0)], (1.0,), 0),
]  # fmt: skip


@dataclass
class Outputs:
    class_probs: np.ndarray
    corners: np.ndarray
    log_sigma: np.ndarray
    mixture_weights: np.ndarray
    valid: np.ndarray

    def run(self, config: PostprocessConfig | None = None) -> RawDetections:
        return postprocess(
            self.class_probs, self.corners, self.log_sigma, self.mixture_weights, self.valid, config
        )


def pixels_of(obj: Obj, valid: np.ndarray | None = None) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[obj.rows, obj.cols] = True
    if valid is not None:
        mask &= valid
    return np.flatnonzero(mask)


def make_outputs(rng: np.random.Generator, objects: list[Obj] = OBJECTS, noise: float = 0.03) -> Outputs:
    """Float32 outputs: background everywhere except the objects' pixels, whose k-th boxes are the
    object's k-th box plus noise. Every plane a pipeline must not read holds NaN."""
    probs = np.zeros((C + 1, H, W), dtype=np.float32)
    probs[0], probs[1:] = 0.94, 0.02
    corners = np.full((C, K, 8, H, W), np.nan, dtype=np.float32)
    log_sigma = np.full((C, K, H, W), np.nan, dtype=np.float32)
    weights = np.full((C, K, H, W), np.nan, dtype=np.float32)
    valid = np.ones((H, W), dtype=bool)
    for obj in objects:
        pix = pixels_of(obj)
        r, c = np.unravel_index(pix, (H, W))
        valid[r[::7], c[::7]] = False  # a few pixels inside the object hold no LiDAR point
        probs[:, r, c] = 0.05
        probs[0, r, c] = 0.2
        probs[1 + obj.label, r, c] = rng.uniform(0.6, 0.75, r.size)
        for k, (centre, size, heading) in enumerate(obj.boxes):
            n = len(pix)
            box = box_corners(
                np.asarray(centre) + rng.normal(0.0, noise, (n, 2)),
                np.asarray(size) + rng.normal(0.0, noise, (n, 2)),
                heading + rng.normal(0.0, noise / 4, n),
            )
            corners[obj.label, k][:, r, c] = box.reshape(n, 8).T
            log_sigma[obj.label, k][r, c] = np.log(rng.uniform(0.1, 0.2, n))
            weights[obj.label, k][r, c] = obj.alpha[k] + rng.uniform(-0.02, 0.02, n)
    return Outputs(probs, corners, log_sigma, weights, valid)


def truth_corners(obj: Obj, k: int) -> np.ndarray:
    centre, size, heading = obj.boxes[k]
    return box_corners(np.asarray(centre), np.asarray(size), heading)


def test_one_detection_per_object_with_fused_sigma(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    det = out.run(HARD)
    assert len(det) == len(OBJECTS)
    assert np.all(np.diff(det.score) <= 0)
    assert det.member_indptr[-1] == det.member_pixels.size == det.num_points.sum()
    matched = set()
    for obj in OBJECTS:
        centre = np.asarray(obj.boxes[obj.best][0])
        (i,) = np.flatnonzero(np.linalg.norm(box_centers(det.corners) - centre, axis=1) < 0.2)
        matched.add(int(i))
        members = pixels_of(obj, out.valid)
        assert det.label[i] == obj.label
        assert det.component[i] == obj.best
        assert det.num_points[i] == members.size
        np.testing.assert_array_equal(det.members(i), members)
        np.testing.assert_allclose(det.corners[i], truth_corners(obj, obj.best), atol=0.05)
        sigma = np.exp(out.log_sigma[obj.label, obj.best].reshape(-1)[members].astype(np.float64))
        assert det.sigma[i] == pytest.approx(np.sum(sigma**-2.0) ** -0.5, rel=1e-6)
        alpha = out.mixture_weights[obj.label, obj.best].reshape(-1)[members].astype(np.float64)
        assert det.alpha[i] == pytest.approx(alpha.mean(), rel=1e-6)
        assert det.score[i] == pytest.approx(alpha.mean() / (2 * det.sigma[i]), rel=1e-9)
        probability = out.class_probs[1 + obj.label].reshape(-1)[members].astype(np.float64)
        assert det.probability[i] == pytest.approx(probability.mean(), rel=1e-6)
    assert matched == set(range(len(OBJECTS)))


def reference_pipeline(out: Outputs, config: PostprocessConfig) -> dict[tuple, tuple]:
    """The documented steps with separate calls and the loop/shapely references:
    {(label, component, member pixels): (σ, score, corners, probability)}."""
    found = {}
    for c in range(C):
        p = out.class_probs[1 + c].reshape(-1)
        fg = np.flatnonzero(out.valid.reshape(-1) & (p > config.threshold))
        if fg.size == 0:
            continue
        cands = []
        for k in range(config.components_per_class[c]):
            boxes = out.corners[c, k].reshape(8, -1)[:, fg].T.astype(np.float64).reshape(-1, 4, 2)
            sigma = np.exp(out.log_sigma[c, k].reshape(-1)[fg].astype(np.float64))
            alpha = out.mixture_weights[c, k].reshape(-1)[fg].astype(np.float64)
            labels = mean_shift_clusters(box_centers(boxes)) if config.mean_shift else np.arange(fg.size)
            fused, fused_sigma = fuse_clusters_reference(labels, boxes, sigma)
            for j in range(labels.max() + 1):
                members = labels == j
                cands.append(
                    (k, tuple(fg[members].tolist()), fused[j], fused_sigma[j], alpha[members].mean())
                )
        corners = np.array([cand[2] for cand in cands])
        sigma = np.array([cand[3] for cand in cands])
        alpha = np.array([cand[4] for cand in cands])
        if config.nms is NmsMode.FIXED:
            score = alpha / (2 * sigma)
            keep = nms_shapely_reference(corners, score, iou_threshold=config.fixed_iou_threshold)
            kept_sigma, kept_score = sigma[keep], score[keep]
        elif config.nms is NmsMode.SOFT:
            taken = soft_nms_shapely_reference(corners, alpha / (2 * sigma))
            keep = [j for j, _ in taken]
            kept_sigma, kept_score = sigma[keep], [v for _, v in taken]
        else:
            keep, kept_sigma, kept_score = adaptive_nms_shapely_reference(
                corners,
                sigma,
                alpha,
                mean_width=config.mean_widths[c],
                soft=config.nms is NmsMode.ADAPTIVE_SOFT,
            )
        for i, s_i, score_i in zip(keep, kept_sigma, kept_score, strict=True):
            members = list(cands[i][1])
            found[(c, cands[i][0], cands[i][1])] = (s_i, score_i, cands[i][2], p[members].mean())
    return found


@pytest.mark.parametrize("mode", list(NmsMode))
def test_matches_the_documented_steps_on_noisy_crowded_outputs(
    rng: np.random.Generator, mode: NmsMode
) -> None:
    # Noise of 80 cm: components split into many overlapping clusters, so NMS has work to do.
    out = make_outputs(rng, noise=0.8)
    config = PostprocessConfig(nms=mode)
    det = out.run(config)
    expected = reference_pipeline(out, config)
    got = {
        (int(det.label[i]), int(det.component[i]), tuple(det.members(i).tolist())): i for i in range(len(det))
    }
    assert set(got) == set(expected)
    assert len(det) > 2 * len(OBJECTS)
    for key, i in got.items():
        sigma, score, corners, probability = expected[key]
        assert det.probability[i] == pytest.approx(probability, rel=1e-6)
        assert det.sigma[i] == pytest.approx(sigma, rel=1e-6)
        assert det.score[i] == pytest.approx(score, rel=1e-6)
        np.testing.assert_allclose(det.corners[i], corners, rtol=1e-9, atol=1e-9)
        assert det.num_points[i] == len(key[2])


def test_float64_outputs_give_the_same_detections(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    wide = Outputs(*(a.astype(np.float64) if a.dtype == np.float32 else a for a in dataclasses.astuple(out)))
    a, b = out.run(HARD), wide.run(HARD)
    np.testing.assert_array_equal(a.member_pixels, b.member_pixels)
    np.testing.assert_allclose(a.corners, b.corners, rtol=1e-12)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-12)


def test_result_types_and_shapes(rng: np.random.Generator) -> None:
    det = make_outputs(rng).run()
    m = len(det)
    for name in ("label", "component", "num_points", "member_pixels", "member_indptr"):
        assert getattr(det, name).dtype == np.int64, name
    for name in ("probability", "alpha", "sigma", "score"):
        assert getattr(det, name).dtype == np.float64 and getattr(det, name).shape == (m,), name
    assert det.corners.shape == (m, 4, 2) and det.member_indptr.shape == (m + 1,)
    with pytest.raises(dataclasses.FrozenInstanceError):
        det.label = det.label  # type: ignore[misc]


def test_soft_nms_keeps_every_cluster_and_inflates_the_duplicates(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    det = out.run(PostprocessConfig(nms=NmsMode.ADAPTIVE_SOFT))
    # One candidate per object and component (each component's noisy centres share one bin).
    assert len(det) == sum(len(obj.boxes) for obj in OBJECTS)
    assert np.all(np.diff(det.score) <= 0)
    hard = out.run(HARD)
    for i in range(len(det)):
        same = (hard.label == det.label[i]) & (hard.component == det.component[i])
        same &= np.array([np.array_equal(hard.members(j), det.members(i)) for j in range(len(hard))])
        if same.any():  # a hard-NMS survivor: soft NMS leaves it as it is
            assert det.sigma[i] == pytest.approx(hard.sigma[same][0])
        else:  # suppressed under hard NMS: soft raised its σ above the fused σ̂
            members = det.members(i)
            log_s = out.log_sigma[det.label[i], det.component[i]].reshape(-1)[members].astype(np.float64)
            assert det.sigma[i] > np.sum(np.exp(-2.0 * log_s)) ** -0.5


def test_fixed_nms_with_a_high_threshold_keeps_all_and_a_low_one_removes(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    keep_all = out.run(PostprocessConfig(nms=NmsMode.FIXED, fixed_iou_threshold=1.0))
    assert len(keep_all) == sum(len(obj.boxes) for obj in OBJECTS)
    fixed = out.run(PostprocessConfig(nms=NmsMode.FIXED, fixed_iou_threshold=0.1))
    assert len(fixed) == len(OBJECTS)
    iou = rotated_iou_bev(fixed.corners, fixed.corners)
    assert np.all(iou[~np.eye(len(fixed), dtype=bool)] <= 0.1)


def test_probability_threshold_is_strict(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    ped = OBJECTS[2]
    members = pixels_of(ped, out.valid)
    low = members[::2]
    r, c = np.unravel_index(low, (H, W))
    out.class_probs[2, r, c] = np.float32(0.3)
    threshold = float(np.float32(0.3))

    def pedestrian_points(config: PostprocessConfig) -> int:
        det = out.run(config)
        return int(det.num_points[det.label == 1].sum())

    assert PostprocessConfig().threshold == pytest.approx(0.25)  # 1 / (C + 1)
    assert pedestrian_points(HARD) == members.size
    at = dataclasses.replace(HARD, probability_threshold=threshold)
    assert pedestrian_points(at) == members.size - low.size
    below = dataclasses.replace(HARD, probability_threshold=np.nextafter(threshold, 0.0))
    assert pedestrian_points(below) == members.size
    nothing = out.run(dataclasses.replace(HARD, probability_threshold=0.75))
    assert len(nothing) == 0


def test_planes_beyond_components_per_class_are_ignored(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    # Plausible but wrong boxes, with α = 1, in the padding planes of pedestrians and bikes.
    for obj in OBJECTS[2:]:
        r, c = np.unravel_index(pixels_of(obj), (H, W))
        n = r.size
        garbage = box_corners(np.tile([50.25, 50.25], (n, 1)), np.tile([1.0, 1.0], (n, 1)), np.zeros(n))
        for k in (1, 2):
            out.corners[obj.label, k][:, r, c] = garbage.reshape(n, 8).T
            out.log_sigma[obj.label, k][r, c] = -3.0
            out.mixture_weights[obj.label, k][r, c] = 1.0
    det = out.run(PostprocessConfig(nms=NmsMode.ADAPTIVE_SOFT))
    assert np.all(det.component[det.label >= 1] == 0)
    assert np.all(np.linalg.norm(box_centers(det.corners) - 50.25, axis=1) > 10.0)
    # …and reading the planes' NaN (make_outputs leaves them NaN elsewhere) would have raised.
    one_plane = PostprocessConfig(components_per_class=(1, 1, 1), nms=NmsMode.ADAPTIVE_SOFT)
    assert set(out.run(one_plane).component.tolist()) == {0}


def test_reading_a_nan_plane_raises(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    with pytest.raises(ValueError):
        out.run(PostprocessConfig(components_per_class=(3, 2, 1)))


def test_without_mean_shift_every_pixel_is_a_candidate(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    soft = out.run(PostprocessConfig(mean_shift=False, nms=NmsMode.ADAPTIVE_SOFT))
    expected = sum(pixels_of(obj, out.valid).size * len(obj.boxes) for obj in OBJECTS)
    assert len(soft) == expected
    assert np.all(soft.num_points == 1)

    hard = out.run(PostprocessConfig(mean_shift=False, nms=NmsMode.ADAPTIVE_HARD))
    assert len(hard) == len(OBJECTS)
    for obj in OBJECTS:
        pix = pixels_of(obj, out.valid)
        likelihood = np.stack(
            [
                out.mixture_weights[obj.label, k].reshape(-1)[pix].astype(np.float64)
                / (2 * np.exp(out.log_sigma[obj.label, k].reshape(-1)[pix].astype(np.float64)))
                for k in range(len(obj.boxes))
            ]
        )
        k_best, p_best = np.unravel_index(np.argmax(likelihood), likelihood.shape)
        (i,) = np.flatnonzero(hard.member_pixels == pix[p_best])
        assert hard.component[i] == k_best and hard.label[i] == obj.label
        assert hard.score[i] == pytest.approx(likelihood.max(), rel=1e-6)
        box = out.corners[obj.label, k_best].reshape(8, -1)[:, pix[p_best]].reshape(4, 2)
        np.testing.assert_allclose(hard.corners[i], box, rtol=1e-6)


def test_min_sigma_floors_underflowing_sigma(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    for obj in OBJECTS:
        r, c = np.unravel_index(pixels_of(obj), (H, W))
        out.log_sigma[obj.label, : len(obj.boxes)][:, r, c] = -200.0  # exp underflows to 0
    det = out.run(HARD)
    assert np.all(np.isfinite(det.corners)) and np.all(np.isfinite(det.score))
    np.testing.assert_allclose(det.sigma, 1e-3 / np.sqrt(det.num_points), rtol=1e-9)


def test_empty_outputs(rng: np.random.Generator) -> None:
    out = make_outputs(rng, objects=[])
    for config in (None, PostprocessConfig(mean_shift=False), PostprocessConfig(nms=NmsMode.FIXED)):
        det = out.run(config)
        assert len(det) == 0
        assert det.corners.shape == (0, 4, 2) and det.member_indptr.tolist() == [0]
        assert det.label.dtype == np.int64 and det.score.dtype == np.float64
    full = make_outputs(rng)
    full.valid[:] = False
    assert len(full.run()) == 0


def test_shape_mismatches_raise(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    cases = [
        dataclasses.replace(out, class_probs=out.class_probs[1:]),
        dataclasses.replace(out, corners=out.corners[:, :2]),
        dataclasses.replace(out, log_sigma=out.log_sigma[:, :2]),
        dataclasses.replace(out, mixture_weights=out.mixture_weights[..., 1:]),
        dataclasses.replace(out, valid=out.valid.reshape(-1)),
        dataclasses.replace(out, corners=out.corners.reshape(C, K, 4, 2, H, W)),
    ]
    for case in cases:
        with pytest.raises(ValueError):
            case.run()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"class_names": ()},
        {"components_per_class": (3, 1)},
        {"components_per_class": (3, 0, 1)},
        {"mean_widths": (1.7, 0.6, -1.0)},
        {"probability_threshold": 1.0},
        {"bin_size": 0.0},
        {"iterations": -1},
        {"nms": "adaptive_soft"},
        {"fixed_iou_threshold": 1.5},
        {"min_sigma": 0.0},
        {"min_sigma": 2.0, "max_sigma": 1.0},
    ],
)
def test_config_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PostprocessConfig(**kwargs)


@pytest.mark.kitti
def test_default_mean_widths_are_the_kitti_label_means(kitti_dir: Path) -> None:
    table = kitti_dir.parent / "kitti_train_labels_lidar.csv"
    if not table.is_file():
        pytest.skip(f"{table} not found")
    groups = {"Car": 0, "Van": 0, "Truck": 0, "Pedestrian": 1, "Person_sitting": 1, "Cyclist": 2}
    widths: list[list[float]] = [[], [], []]
    with table.open(newline="") as handle:
        for row in csv.DictReader(handle):
            if row["cls"] in groups:
                widths[groups[row["cls"]]].append(float(row["w"]))
    means = [sum(w) / len(w) for w in widths]
    np.testing.assert_allclose(PostprocessConfig().mean_widths, means, atol=5e-4)
