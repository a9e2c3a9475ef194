"""The post-processing pipeline on synthetic network outputs built from known boxes."""

from __future__ import annotations

import csv
import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.boxes import box_centers, box_corners, rotated_iou_bev
from service.meanshift import mean_shift_clusters
from service.postprocess import (
    NmsMode,
    PostprocessConfig,
    RawDetections,
    cluster_stages,
    foreground_pixels,
    parse_score_floors,
    postprocess,
    with_overrides,
    with_score_floors,
)
from service.reference.postprocess import (
    adaptive_nms_shapely_reference,
    fuse_clusters_reference,
    nms_shapely_reference,
    soft_nms_shapely_reference,
)

H, W, C, K = 16, 64, 3, 3
HARD = PostprocessConfig(nms=NmsMode.ADAPTIVE_HARD)
UNBOUNDED = PostprocessConfig(max_candidates=None, max_detections=None, min_score=None)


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


def reference_candidates(out: Outputs, config: PostprocessConfig) -> dict[int, list[tuple]]:
    """The documented steps 1–2 with separate calls and the loop fusion, per class c:
    [(component, member pixels, fused corners, fused σ, mean α)] in cluster order."""
    found = {}
    for c in range(C):
        p = out.class_probs[1 + c].reshape(-1)
        fg = np.flatnonzero(out.valid.reshape(-1) & (p > config.thresholds[c]))
        if fg.size == 0:
            continue
        cands = []
        for k in range(config.components_per_class[c]):
            boxes = out.corners[c, k].reshape(8, -1)[:, fg].T.astype(np.float64).reshape(-1, 4, 2)
            sigma = np.exp(out.log_sigma[c, k].reshape(-1)[fg].astype(np.float64))
            alpha = out.mixture_weights[c, k].reshape(-1)[fg].astype(np.float64)
            if config.mean_shift:
                labels = mean_shift_clusters(box_centers(boxes), bin_size=config.bin_sizes[c])
            else:
                labels = np.arange(fg.size)
            fused, fused_sigma = fuse_clusters_reference(labels, boxes, sigma)
            for j in range(labels.max() + 1):
                members = labels == j
                cands.append(
                    (k, tuple(fg[members].tolist()), fused[j], fused_sigma[j], alpha[members].mean())
                )
        found[c] = cands
    return found


def reference_pipeline(out: Outputs, config: PostprocessConfig) -> list[tuple[tuple, tuple]]:
    """The documented steps with separate calls, plain sorting for the bounds and the shapely NMS:
    [((label, component, member pixels), (σ, score, corners, probability))] in the output order."""
    found = []
    for c, cands in reference_candidates(out, config).items():
        p = out.class_probs[1 + c].reshape(-1)
        # The box's weight in its likelihood: mean α, times the members' mean p_c with probability_score.
        weight = [cand[4] * (p[list(cand[1])].mean() if config.probability_score else 1.0) for cand in cands]
        score = [weight[i] / (2 * cand[3]) for i, cand in enumerate(cands)]
        if config.mean_only:  # no σ: the members' mean class probability
            score = [p[list(cand[1])].mean() for cand in cands]
        floor = config.class_min_scores[c] if config.class_min_scores is not None else config.min_score
        entering = [i for i in range(len(cands)) if floor is None or score[i] >= floor]
        if config.max_candidates is not None:
            best = sorted(entering, key=lambda i: (-score[i], i))[: config.max_candidates]
            entering = sorted(best)
        corners = np.array([cands[i][2] for i in entering]).reshape(-1, 4, 2)
        sigma = np.array([cands[i][3] for i in entering])
        alpha = np.array([weight[i] for i in entering])
        nms_score = np.array([score[i] for i in entering])
        if config.nms is NmsMode.FIXED:
            keep = nms_shapely_reference(corners, nms_score, iou_threshold=config.fixed_iou_threshold)
            kept_sigma, kept_score = sigma[keep], nms_score[keep]
        elif config.nms is NmsMode.SOFT:
            taken = soft_nms_shapely_reference(corners, nms_score)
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
            k, members, fused, _, _ = cands[entering[i]]
            found.append(((c, k, members), (s_i, score_i, fused, p[list(members)].mean())))
    # Classes in order, each in NMS order; a stable sort by score keeps that order among ties.
    found.sort(key=lambda item: -item[1][1])
    floors = config.class_min_scores or (config.min_score,) * C
    found = [item for item in found if floors[item[0][0]] is None or item[1][1] >= floors[item[0][0]]]
    return found[: config.max_detections]


def assert_matches_reference(det: RawDetections, expected: list[tuple[tuple, tuple]]) -> None:
    got = [
        (int(det.label[i]), int(det.component[i]), tuple(det.members(i).tolist())) for i in range(len(det))
    ]
    assert got == [key for key, _ in expected]
    for i, (key, (sigma, score, corners, probability)) in enumerate(expected):
        assert det.probability[i] == pytest.approx(probability, rel=1e-6)
        assert det.sigma[i] == pytest.approx(sigma, rel=1e-6)
        assert det.score[i] == pytest.approx(score, rel=1e-6)
        np.testing.assert_allclose(det.corners[i], corners, rtol=1e-9, atol=1e-9)
        assert det.num_points[i] == len(key[2])


@pytest.mark.parametrize("mode", list(NmsMode))
def test_matches_the_documented_steps_on_noisy_crowded_outputs(
    rng: np.random.Generator, mode: NmsMode
) -> None:
    # Noise of 80 cm: components split into many overlapping clusters, so NMS has work to do.
    out = make_outputs(rng, noise=0.8)
    config = dataclasses.replace(UNBOUNDED, nms=mode)
    det = out.run(config)
    expected = reference_pipeline(out, config)
    assert len(det) > 2 * len(OBJECTS)
    assert_matches_reference(det, expected)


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


@pytest.mark.parametrize(
    ("plane", "value"),
    [(p, v) for p in ("log_sigma", "mixture_weights") for v in (np.nan, np.inf, -np.inf)]
    # a NaN or -inf probability makes no foreground pixel (the foreground test): only +inf reaches the score
    + [("class_probs", np.inf)],
)
@pytest.mark.parametrize("floor", [None, 0.1])
@pytest.mark.parametrize("probability_score", [False, True])
def test_a_non_finite_output_at_a_foreground_pixel_raises_whatever_the_bounds(
    rng: np.random.Generator, plane: str, value: float, floor: float | None, probability_score: bool
) -> None:
    """Not dropped below a score floor (NaN compares false) nor clipped into [min_sigma, max_sigma] (±inf):
    a broken network is an error, with or without bounds."""
    out = make_outputs(rng)
    # the probability is checked also when only reported, not scored (a +inf would be reported)
    config = dataclasses.replace(UNBOUNDED, min_score=floor, probability_score=probability_score)
    obj = OBJECTS[0]
    r, c = np.unravel_index(pixels_of(obj, out.valid)[0], (H, W))
    array = getattr(out, plane).copy()
    if plane == "class_probs":
        array[obj.label + 1, r, c] = value
    else:
        array[obj.label, 0, r, c] = value
    with pytest.raises(ValueError, match=f"{plane} must be finite at foreground pixels"):
        dataclasses.replace(out, **{plane: array}).run(config)


@pytest.mark.parametrize("value", [np.nan, np.inf])
@pytest.mark.parametrize("mean_shift", [True, False])
def test_a_non_finite_corner_at_a_foreground_pixel_is_named_as_such_with_or_without_mean_shift(
    rng: np.random.Generator, value: float, mean_shift: bool
) -> None:
    """With mean shift the error named the centres' range ("within 2147483648 bins ... y in [nan, nan] m"),
    which sent an operator to mean shift's bounds rather than to the network's output."""
    out = make_outputs(rng)
    obj = OBJECTS[0]
    r, c = np.unravel_index(pixels_of(obj, out.valid)[0], (H, W))
    corners = out.corners.copy()
    corners[obj.label, 0, 3, r, c] = value
    config = dataclasses.replace(UNBOUNDED, mean_shift=mean_shift)
    with pytest.raises(ValueError, match=r"^corners must be finite at foreground pixels$"):
        dataclasses.replace(out, corners=corners).run(config)


def test_without_mean_shift_every_pixel_is_a_candidate(rng: np.random.Generator) -> None:
    out = make_outputs(rng)
    soft = out.run(dataclasses.replace(UNBOUNDED, mean_shift=False, nms=NmsMode.ADAPTIVE_SOFT))
    expected = sum(pixels_of(obj, out.valid).size * len(obj.boxes) for obj in OBJECTS)
    assert len(soft) == expected
    assert np.all(soft.num_points == 1)

    hard = out.run(dataclasses.replace(UNBOUNDED, mean_shift=False, nms=NmsMode.ADAPTIVE_HARD))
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


@pytest.mark.parametrize(
    ("thresholds", "bins"),
    # object pixels' probabilities lie in [0.6, 0.75]: thresholds in there cut some of them
    [((0.25, 0.7, 0.65), None), (None, (0.5, 0.25, 0.75)), ((0.68, 0.25, 0.7), (0.3, 0.6, 0.3))],
)
def test_per_class_thresholds_and_bin_sizes_match_the_documented_steps(
    rng: np.random.Generator, thresholds: tuple | None, bins: tuple | None
) -> None:
    out = make_outputs(rng, noise=0.8)
    config = dataclasses.replace(UNBOUNDED, class_thresholds=thresholds, class_bin_sizes=bins)
    det = out.run(config)
    assert_matches_reference(det, reference_pipeline(out, config))
    # against the one value for all: the per-class settings do change the detections
    assert len(det) != len(out.run(UNBOUNDED)) or not np.array_equal(det.corners, out.run(UNBOUNDED).corners)
    # and one value per class that is the same for all is the one value
    same = dataclasses.replace(
        UNBOUNDED, class_thresholds=(UNBOUNDED.threshold,) * C, class_bin_sizes=(0.5,) * C
    )
    assert_same_detections(out.run(same), out.run(UNBOUNDED))


@pytest.mark.parametrize("bins", [(0.5, 0.5, 0.5), (0.5, 0.25, 0.75)])
@pytest.mark.parametrize("empty_class", [None, 1])
def test_cluster_stages_is_each_stage_clustered_alone_with_its_class_bin_size(
    rng: np.random.Generator, bins: tuple[float, ...], empty_class: int | None
) -> None:
    stage_class = np.array([0, 0, 0, 1, 2, 2])  # vehicles K = 3, pedestrians, bikes in two stages
    sizes = rng.integers(1, 60, stage_class.size)
    if empty_class is not None:
        sizes[stage_class == empty_class] = 0  # a class whose stages hold no point
    stage_of_point = np.repeat(np.arange(stage_class.size), sizes)
    xy = rng.normal(0.0, 1.5, (2, stage_of_point.size))
    config = PostprocessConfig(class_bin_sizes=bins)
    labels = cluster_stages(xy, stage_of_point, stage_class, config)
    assert labels.shape == stage_of_point.shape
    for stage, c in enumerate(stage_class.tolist()):
        mine = stage_of_point == stage
        if not mine.any():
            continue
        alone = mean_shift_clusters(xy[:, mine].T, bin_size=bins[c], iterations=config.iterations)
        # the same partition of the stage's points, and no cluster shared with another stage
        _, expected = np.unique(alone, return_inverse=True)
        _, got = np.unique(labels[mine], return_inverse=True)
        np.testing.assert_array_equal(got, expected)
        assert not set(labels[mine].tolist()) & set(labels[~mine].tolist())
    empty = cluster_stages(np.zeros((2, 0)), np.zeros(0, np.int64), np.zeros(0, np.int64), config)
    assert empty.shape == (0,) and empty.dtype == np.int64


def key(det: RawDetections, i: int) -> tuple[int, int, tuple[int, ...]]:
    """A detection by what it is made of: class, component, member pixels."""
    return int(det.label[i]), int(det.component[i]), tuple(det.members(i).tolist())


@pytest.mark.parametrize("mode", list(NmsMode))
def test_probability_score_matches_the_documented_steps(rng: np.random.Generator, mode: NmsMode) -> None:
    """probability_score multiplies each cluster's likelihood by its members' mean class probability
    everywhere the score counts: candidates, NMS order, the floor, the reported score; the mixture
    weight reported stays α."""
    out = make_outputs(rng, noise=0.8)
    # Probabilities that vary per pixel (so a max, min or median would not pass for the mean) around a
    # level that differs by object (so the weighting reorders the clusters).
    for i, obj in enumerate(OBJECTS):
        pix = pixels_of(obj)
        level = 0.35 + 0.5 * i / max(len(OBJECTS) - 1, 1)
        out.class_probs[1 + obj.label].reshape(-1)[pix] = level + rng.uniform(-0.08, 0.08, pix.size)
    for config in (
        dataclasses.replace(UNBOUNDED, nms=mode, probability_score=True),
        dataclasses.replace(
            PostprocessConfig(), nms=mode, probability_score=True, max_candidates=5, min_score=0.1
        ),
    ):
        det = out.run(config)
        assert_matches_reference(det, reference_pipeline(out, config))
        plain = out.run(dataclasses.replace(config, probability_score=False))
        alpha_of = {key(plain, j): plain.alpha[j] for j in range(len(plain))}
        shared = [i for i in range(len(det)) if key(det, i) in alpha_of]
        assert shared
        for i in shared:
            assert det.alpha[i] == pytest.approx(alpha_of[key(det, i)], rel=1e-12)
        if mode is not NmsMode.SOFT:  # Soft-NMS decays the score itself; the others change σ alone
            # the reported score is the reported probability times the likelihood at the reported σ
            np.testing.assert_allclose(det.score, det.probability * det.alpha / (2 * det.sigma), rtol=1e-6)
    weighted = out.run(dataclasses.replace(UNBOUNDED, nms=mode, probability_score=True))
    plain = out.run(dataclasses.replace(UNBOUNDED, nms=mode))
    assert [key(weighted, i) for i in range(len(weighted))] != [key(plain, i) for i in range(len(plain))]


@pytest.mark.parametrize("mode", [NmsMode.FIXED, NmsMode.SOFT])
def test_mean_only_scores_by_the_class_probability(rng: np.random.Generator, mode: NmsMode) -> None:
    """A network without σ (σ = 1 m everywhere: the paper's mean-only ablation) is scored by its clusters'
    mean class probability (paper §4), not by α/(2σ̂) = √n/2, the cluster's size: a confident small
    cluster outranks a large weak one."""
    out = make_outputs(rng, noise=0.8)
    out.log_sigma[...] = 0.0
    for i, obj in enumerate(OBJECTS):
        pix = pixels_of(obj)
        level = 0.35 + 0.5 * i / max(len(OBJECTS) - 1, 1)
        out.class_probs[1 + obj.label].reshape(-1)[pix] = level + rng.uniform(-0.08, 0.08, pix.size)
    config = dataclasses.replace(UNBOUNDED, nms=mode, mean_only=True)
    det = out.run(config)
    assert len(det) > len(OBJECTS)
    assert_matches_reference(det, reference_pipeline(out, config))
    if mode is NmsMode.FIXED:  # Soft-NMS decays the score itself
        np.testing.assert_allclose(det.score, det.probability, rtol=1e-12)
    by_size = out.run(dataclasses.replace(UNBOUNDED, nms=mode))
    assert [key(det, i) for i in range(len(det))] != [key(by_size, i) for i in range(len(by_size))]
    assert config.score_formula == "probability"


@pytest.mark.parametrize(
    "changes",
    [
        {"nms": NmsMode.ADAPTIVE_SOFT},
        {"nms": NmsMode.ADAPTIVE_HARD},
        {"nms": NmsMode.FIXED, "probability_score": True},
    ],
)
def test_mean_only_refuses_what_needs_sigma(changes: dict) -> None:
    with pytest.raises(ValueError, match="mean_only"):
        PostprocessConfig(mean_only=True, **changes)
    with pytest.raises(ValueError, match="mean_only is the network's"):
        with_overrides(PostprocessConfig(), ["mean_only=true"])


def assert_same_detections(a: RawDetections, b: RawDetections) -> None:
    """The same detections in the same order: members exactly, values to rounding (the IoU kernel's
    last bit depends on which pairs it computes together)."""
    for name in ("label", "component", "num_points", "member_indptr", "member_pixels"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("probability", "alpha", "sigma", "score", "corners"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=0, err_msg=name)


def take(det: RawDetections, rows: np.ndarray) -> RawDetections:
    """The detections ``rows`` of ``det`` (a boolean mask or indices), in that order."""
    rows = np.arange(len(det))[rows]
    members = [det.members(int(i)) for i in rows]
    counts = np.array([m.size for m in members], dtype=np.int64)
    return RawDetections(
        label=det.label[rows],
        probability=det.probability[rows],
        alpha=det.alpha[rows],
        sigma=det.sigma[rows],
        score=det.score[rows],
        corners=det.corners[rows],
        component=det.component[rows],
        num_points=det.num_points[rows],
        member_indptr=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        member_pixels=np.concatenate([np.zeros(0, dtype=np.int64), *members]),
    )


def candidate_scores(out: Outputs, config: PostprocessConfig) -> dict[int, np.ndarray]:
    """Per class, every fused cluster's likelihood α/(2σ̂) before NMS (from the reference steps)."""
    cands = reference_candidates(out, config)
    return {c: np.array([alpha / (2 * sigma) for *_, sigma, alpha in rows]) for c, rows in cands.items()}


@pytest.mark.parametrize("mode", list(NmsMode))
@pytest.mark.parametrize(
    "bound", ["max_candidates", "max_detections", "min_score", "class_min_scores", "all"]
)
def test_bounded_pipeline_matches_the_reference(rng: np.random.Generator, mode: NmsMode, bound: str) -> None:
    out = make_outputs(rng, noise=0.8)
    unbounded = dataclasses.replace(UNBOUNDED, nms=mode)
    scores = candidate_scores(out, unbounded)
    # Bounds that bind: about half of the vehicle candidates, of the detections, of the score range
    # (and of each class's own score range).
    values = {
        "max_candidates": max(1, scores[0].size // 2),
        "max_detections": max(1, len(out.run(unbounded)) // 2),
        "min_score": float(np.median(np.concatenate(list(scores.values())))),
        "class_min_scores": tuple(float(np.median(scores[c])) if c in scores else 0.0 for c in range(C)),
    }
    config = dataclasses.replace(unbounded, **(values if bound == "all" else {bound: values[bound]}))
    det = out.run(config)
    expected = reference_pipeline(out, config)
    assert 0 < len(expected) < len(reference_pipeline(out, unbounded))
    assert_matches_reference(det, expected)


@pytest.mark.parametrize("mode", list(NmsMode))
def test_bounds_keep_the_unbounded_top_detections(rng: np.random.Generator, mode: NmsMode) -> None:
    out = make_outputs(rng, noise=0.8)
    unbounded = dataclasses.replace(UNBOUNDED, nms=mode)
    full = out.run(unbounded)
    assert len(full) > 10

    # max_detections: exactly the first ones, and the answer says it was cut.
    assert not full.truncated
    for m in (1, 7, len(full) - 1):
        capped = out.run(dataclasses.replace(unbounded, max_detections=m))
        assert_same_detections(capped, take(full, slice(m)))
        assert capped.truncated

    # min_score: exactly the unbounded detections at or above the floor (soft NMS lowers scores).
    floor = float(np.median(full.score))
    floored = out.run(dataclasses.replace(unbounded, min_score=floor))
    assert_same_detections(floored, take(full, full.score >= floor))
    # class_min_scores: the same per class, each class with its own floor (one of them none at all).
    floors = np.array(
        [np.median(full.score[full.label == c]) if (full.label == c).any() else 0.0 for c in range(C)]
    )
    floors[1] = 0.0
    per_class = out.run(dataclasses.replace(unbounded, class_min_scores=tuple(floors.tolist())))
    kept = full.score >= floors[full.label]
    assert 0 < kept.sum() < len(full) and kept[full.label == 1].all()
    assert_same_detections(per_class, take(full, kept))

    # max_candidates: above the best discarded candidate's score nothing changes.
    scores = candidate_scores(out, unbounded)
    n = max(1, scores[0].size // 3)
    bounded = out.run(dataclasses.replace(unbounded, max_candidates=n))
    cut = np.full(C, -np.inf)
    for c, values in scores.items():
        if values.size > n:
            cut[c] = np.sort(values)[::-1][n]  # the best discarded candidate
    assert np.isfinite(cut[0])
    above_b, above_f = bounded.score > cut[bounded.label], full.score > cut[full.label]
    assert above_f.sum() >= 3
    assert_same_detections(take(bounded, above_b), take(full, above_f))
    if mode in (NmsMode.ADAPTIVE_HARD, NmsMode.FIXED):
        # Hard NMS: the kept set is the unbounded one, restricted to the candidates that entered.
        entered = set()
        for c, rows in reference_candidates(out, unbounded).items():
            best = sorted(range(len(rows)), key=lambda i: (-scores[c][i], i))[:n]
            entered |= {(c, rows[i][0], rows[i][1]) for i in best}
        keys = [
            (int(full.label[i]), int(full.component[i]), tuple(full.members(i).tolist()))
            for i in range(len(full))
        ]
        assert_same_detections(bounded, take(full, np.array([key in entered for key in keys])))


@pytest.mark.parametrize("mode", list(NmsMode))
def test_bounds_at_or_above_the_counts_change_nothing(rng: np.random.Generator, mode: NmsMode) -> None:
    out = make_outputs(rng, noise=0.8)
    unbounded = dataclasses.replace(UNBOUNDED, nms=mode)
    full = out.run(unbounded)
    most = max(values.size for values in candidate_scores(out, unbounded).values())
    for scale in (1, 10):
        config = dataclasses.replace(
            unbounded, max_candidates=scale * most, max_detections=scale * len(full), min_score=0.0
        )
        bounded = out.run(config)
        for name in dataclasses.fields(RawDetections):
            np.testing.assert_array_equal(getattr(bounded, name.name), getattr(full, name.name))


def test_default_bounds_are_on() -> None:
    config = PostprocessConfig()
    assert config.max_candidates is not None and config.max_detections is not None


def test_empty_outputs(rng: np.random.Generator) -> None:
    out = make_outputs(rng, objects=[])
    configs = (
        None,
        UNBOUNDED,
        PostprocessConfig(mean_shift=False),
        PostprocessConfig(nms=NmsMode.FIXED),
        PostprocessConfig(max_candidates=1, max_detections=1, min_score=0.5),
    )
    for config in configs:
        det = out.run(config)
        assert len(det) == 0
        assert det.corners.shape == (0, 4, 2) and det.member_indptr.tolist() == [0]
        assert det.label.dtype == np.int64 and det.score.dtype == np.float64
    full = make_outputs(rng)
    full.valid[:] = False
    assert len(full.run()) == 0
    # A floor above every candidate: nothing enters NMS, and the result is empty all the same.
    above = full.run(PostprocessConfig(min_score=1e9))
    assert len(above) == 0 and above.member_indptr.tolist() == [0]
    crowded = make_outputs(rng)
    nothing = crowded.run(PostprocessConfig(min_score=1e9))
    assert len(nothing) == 0 and nothing.corners.shape == (0, 4, 2)


def test_bounds_round_trip_through_model_metadata() -> None:
    import json

    from service.model_metadata import HeightRule, ModelMetadata
    from service.range_image import RangeImageConfig
    from service.sensor import default_sensor_model

    sensor, image = default_sensor_model(), RangeImageConfig()

    def metadata(postprocess: PostprocessConfig) -> ModelMetadata:
        return ModelMetadata(
            model_name="m",
            model_version="1",
            sensor=sensor,
            image=image,
            height=image.height(sensor),
            width=image.width(sensor),
            postprocess=postprocess,
            heights=HeightRule(),
            training_digest="0" * 64,
            exported_at="2026-01-01T00:00:00Z",
        )

    for config in (UNBOUNDED, PostprocessConfig(max_candidates=7, max_detections=3, min_score=0.25)):
        read = ModelMetadata.from_props(metadata(config).to_props()).postprocess
        assert (read.max_candidates, read.max_detections, read.min_score) == (
            config.max_candidates,
            config.max_detections,
            config.min_score,
        )
        assert read == config
    # A file written before the bounds existed has none of the keys: this runtime's defaults apply.
    props = metadata(UNBOUNDED).to_props()
    stored = json.loads(props["lasernet.postprocess"])
    for name in ("max_candidates", "max_detections", "min_score"):
        del stored[name]
    props["lasernet.postprocess"] = json.dumps(stored)
    assert ModelMetadata.from_props(props).postprocess == PostprocessConfig()
    # Per-class settings round-trip, and a file without them has none of their keys.
    per_class = PostprocessConfig(
        class_thresholds=(0.25, 0.3, 0.2), class_bin_sizes=(0.5, 0.25, 0.25), class_min_scores=(0.5, 0, 1.5)
    )
    assert ModelMetadata.from_props(metadata(per_class).to_props()).postprocess == per_class
    stored = json.loads(metadata(PostprocessConfig()).to_props()["lasernet.postprocess"])
    assert (
        not {"class_thresholds", "class_bin_sizes", "class_min_scores", "probability_score"} & stored.keys()
    )
    # The probability-weighted score round-trips; a file without the key has the paper's score.
    weighted = PostprocessConfig(probability_score=True)
    assert ModelMetadata.from_props(metadata(weighted).to_props()).postprocess == weighted
    props = metadata(PostprocessConfig()).to_props()
    stored["probability_score"] = 1
    props["lasernet.postprocess"] = json.dumps(stored)
    from service.errors import ModelError

    with pytest.raises(ModelError, match="probability_score must be true or false"):
        ModelMetadata.from_props(props)
    # A network without σ says so (written only when true: other files stay as they were)
    sigma_free = PostprocessConfig(mean_only=True, nms=NmsMode.FIXED)
    assert ModelMetadata.from_props(metadata(sigma_free).to_props()).postprocess == sigma_free
    assert "mean_only" not in stored
    del stored["probability_score"]
    stored["mean_only"] = "true"
    props["lasernet.postprocess"] = json.dumps(stored)
    with pytest.raises(ModelError, match="mean_only must be true or false"):
        ModelMetadata.from_props(props)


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
        {"min_sigma": 1e-200},  # 1/σ² of a cluster could overflow
        {"max_sigma": 1e200},  # σ² overflows: every weight 0, the fused corners 0/0
        {"max_sigma": float("inf")},
        {"max_candidates": 0},
        {"max_candidates": 2.5},
        {"max_candidates": True},
        {"max_detections": 0},
        {"max_detections": -3},
        {"min_score": -0.1},
        {"min_score": float("nan")},
        {"min_score": float("inf")},
        {"class_thresholds": (0.2, 0.3)},
        {"class_thresholds": (0.2, 0.3, 1.0)},
        {"class_thresholds": (0.2, 0.3, -0.1)},
        {"class_thresholds": "0.2"},
        {"class_bin_sizes": (0.5, 0.5, 0.0)},
        {"class_bin_sizes": (0.5, 0.5, float("nan"))},
        {"class_bin_sizes": (0.5, 0.5, True)},
        {"class_bin_sizes": (0.5, 0.5, 0.5, 0.5)},
        {"class_thresholds": 0.2},
        {"class_bin_sizes": {"a": 1, "b": 2, "c": 3}},
        {"probability_score": 1},
        {"probability_score": "true"},
        {"class_bin_sizes": b"abc"},
        {"class_min_scores": (0.1, 0.2)},
        {"class_min_scores": (0.1, 0.2, -0.1)},
        {"class_min_scores": (0.1, 0.2, float("inf"))},
        {"class_min_scores": (0.1, 0.2, None)},
    ],
)
def test_config_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PostprocessConfig(**kwargs)


@pytest.mark.kitti
def test_default_mean_widths_are_the_kitti_label_means(kitti_stats: Path) -> None:
    table = kitti_stats
    groups = {"Car": 0, "Van": 0, "Truck": 0, "Pedestrian": 1, "Person_sitting": 1, "Cyclist": 2}
    widths: list[list[float]] = [[], [], []]
    with table.open(newline="") as handle:
        for row in csv.DictReader(handle):
            if row["cls"] in groups:
                widths[groups[row["cls"]]].append(float(row["w"]))
    means = [sum(w) / len(w) for w in widths]
    np.testing.assert_allclose(PostprocessConfig().mean_widths, means, atol=5e-4)


def test_foreground_pixels_match_a_loop(rng: np.random.Generator) -> None:
    """The foreground rule, pixel by pixel: valid and p_c strictly above the threshold; NaN never."""
    probs = rng.dirichlet(np.ones(4), size=(5, 7)).transpose(2, 0, 1)
    probs[2, 1, 3] = np.nan
    probs[1, 0, 0] = 0.25  # exactly the threshold: not foreground
    valid = rng.random((5, 7)) < 0.8
    valid[1, 3] = valid[0, 0] = True
    got = foreground_pixels(probs, valid, 0.25)
    for c in range(3):
        expected = [
            i * 7 + j for i in range(5) for j in range(7) if valid[i, j] and probs[c + 1, i, j] > 0.25
        ]
        assert got[c].tolist() == expected
    assert 0 not in got[0].tolist() and 1 * 7 + 3 not in got[1].tolist()
    assert all(g.size for g in got), "every class must have some foreground here"
    empty = foreground_pixels(np.zeros((4, 0, 7)), np.zeros((0, 7), bool), 0.25)
    assert [e.size for e in empty] == [0, 0, 0]
    # one threshold per class
    per_class = foreground_pixels(probs, valid, (0.25, 0.5, 0.1))
    for c, t in enumerate((0.25, 0.5, 0.1)):
        expected = [i * 7 + j for i in range(5) for j in range(7) if valid[i, j] and probs[c + 1, i, j] > t]
        assert per_class[c].tolist() == expected
    with pytest.raises(ValueError, match="2 thresholds for 3 classes"):
        foreground_pixels(probs, valid, (0.25, 0.5))


def test_overrides_change_the_named_fields_and_keep_the_rest() -> None:
    base = PostprocessConfig()
    changed = with_overrides(
        base,
        [
            "bin_size=0.25",
            "probability_threshold=0.3",
            "nms=fixed",
            "max_candidates=null",
            "mean_widths=[2,1,1]",
        ],
    )
    assert changed == dataclasses.replace(
        base,
        bin_size=0.25,
        probability_threshold=0.3,
        nms=NmsMode.FIXED,
        max_candidates=None,
        mean_widths=(2, 1, 1),
    )
    assert with_overrides(base, []) == base
    assert with_overrides(base, ["mean_shift=false"]).mean_shift is False
    assert with_overrides(base, ["probability_score=true"]).probability_score is True
    # the one value for every class clears the per-class values, unless they are given too
    per_class = PostprocessConfig(class_thresholds=(0.25, 0.25, 0.2), class_bin_sizes=(0.5, 0.25, 0.25))
    one = with_overrides(per_class, ["probability_threshold=0.3", "bin_size=0.4"])
    assert one.thresholds == (0.3, 0.3, 0.3) and one.bin_sizes == (0.4, 0.4, 0.4)
    both = with_overrides(per_class, ["bin_size=0.4", "class_bin_sizes=[0.5,0.3,0.3]"])
    assert both.bin_sizes == (0.5, 0.3, 0.3) and both.thresholds == (0.25, 0.25, 0.2)
    # null sets a field whose default is None back to it
    assert with_overrides(per_class, ["class_thresholds=null", "class_bin_sizes=null"]) == PostprocessConfig()
    # score floors: one per class, and min_score for all clears them as the other single values do
    floored = with_overrides(base, ["class_min_scores=[0.5,1,0]"])
    assert floored.class_min_scores == (0.5, 1.0, 0.0) and floored.min_scores == (0.5, 1.0, 0.0)
    assert with_overrides(floored, ["min_score=0.2"]).min_scores == (0.2, 0.2, 0.2)
    assert with_overrides(floored, ["min_score=null"]).min_scores == (None, None, None)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("bin_size", "is NAME=VALUE"),
        ("=0.3", "is NAME=VALUE"),
        ("bin_siz=0.3", "unknown post-processing field 'bin_siz'; one of mean_widths"),
        ('class_names=["a","b","c"]', "class_names is the network's"),
        ("components_per_class=[1,1,1]", "components_per_class is the network's"),
        ("nms=hard", "nms must be one of adaptive_hard, adaptive_soft, fixed, soft"),
        ("bin_size=abc", "not a JSON value"),
        ('bin_size="0.3"', "bin_size takes a number"),
        ("mean_shift=1", "mean_shift takes true or false"),
        ("probability_score=1", "probability_score takes true or false"),
        ("iterations=true", "iterations takes a number"),
        ("probability_threshold=false", "probability_threshold takes a number"),
        ("mean_widths=0.6", "mean_widths takes a list of 3 numbers"),
        ("mean_widths=[1,2]", "one entry per class"),
        ("bin_size=-1", "bin_size must be at least 0.001 m"),
        ("bin_size=1e-300", "bin_size must be at least 0.001 m"),  # mean shift refused every request
        ("max_candidates=0", "max_candidates must be a positive integer (at most 4194304) or None"),
        # past the answers' uint32: GetModel failed INTERNAL on every call
        ("max_detections=4294967296", "max_detections must be a positive integer (at most 4194304)"),
        # a list or null where one number belongs was a TypeError traceback out of detect and serve
        ("min_score=[0.4,1,0.9]", "min_score must be a number or None, got (0.4, 1, 0.9)"),
        ("bin_size=[1]", "bin_size must be a number, got (1,)"),
        ("fixed_iou_threshold=[0.1]", "fixed_iou_threshold must be a number, got (0.1,)"),
        ("min_sigma=[1]", "min_sigma must be a number, got (1,)"),
        ("bin_size=null", "bin_size must be a number, got None"),
        # true passed as 1 m (an exported model with it was refused at load)
        ("mean_widths=[true,1,1]", "mean_widths must be a list of numbers, one per class, got (True, 1, 1)"),
        # adaptive NMS raises σ towards the mean width: σ² was an infinite variance
        ("mean_widths=[1e200,1,1]", "mean_widths must be positive metres, at most 10000"),
        ("class_thresholds=0.2", "class_thresholds must be None or 3 probabilities in [0, 1), one per class"),
        (
            "class_min_scores=[1,2]",
            "class_min_scores must be None or 3 non-negative scores (1/m), one per class",
        ),
    ],
)
def test_overrides_refuse_what_the_config_cannot_take(item: str, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        with_overrides(PostprocessConfig(), [item])


def test_score_floors_parse_from_text() -> None:
    assert parse_score_floors("vehicle:0.4,pedestrian:1") == {"vehicle": 0.4, "pedestrian": 1.0}
    assert parse_score_floors(" bike : 2.5e-1 ") == {"bike": 0.25}
    assert parse_score_floors("") == parse_score_floors("  ") == {}
    for text, words in (
        ("vehicle=0.4", "'vehicle=0.4' is not CLASS:SCORE"),
        ("vehicle:0.4,", "'' is not CLASS:SCORE"),
        (":0.4", "':0.4' is not CLASS:SCORE"),
        ("bike:high", "'bike:high': 'high' is not a number"),
        ("bike:1,bike:2", "'bike' has two floors"),
        ("bike:-1", "the floor of 'bike' must be a finite score ≥ 0 (1/m), got -1.0"),
        ("bike:inf", "the floor of 'bike' must be a finite score ≥ 0 (1/m), got inf"),
        # float() reads these as 5 and 1: a REST query's ?min_scores=vehicle:0_5 became a floor of 5
        ("vehicle:0_5", "'vehicle:0_5': '0_5' is not a number"),
        ("vehicle:\u0661", "is not a number"),
    ):
        with pytest.raises(ValueError, match=re.escape(words)):
            parse_score_floors(text)


def test_with_score_floors_takes_the_higher_floor_per_class(rng: np.random.Generator) -> None:
    names = ("vehicle", "pedestrian", "bike")
    for _ in range(200):
        own = [None if rng.random() < 0.3 else float(rng.uniform(0, 2)) for _ in names]
        base = PostprocessConfig(class_min_scores=None if None in own else tuple(own))
        if None in own and rng.random() < 0.5:
            base = PostprocessConfig(min_score=float(rng.uniform(0, 2)))
        asked = {n: float(rng.uniform(0, 2)) for n in names if rng.random() < 0.6}
        merged = with_score_floors(base, asked)
        for c, name in enumerate(names):  # by hand: the larger of the two, a missing one counting as 0
            mine = base.min_scores[c] or 0.0
            assert (merged.min_scores[c] or 0.0) == max(mine, asked.get(name, 0.0)), (base, asked)
        assert merged.score_floors == {n: f for n, f in zip(names, merged.min_scores, strict=True) if f}
        # everything else is the base's
        assert dataclasses.replace(merged, class_min_scores=base.class_min_scores) == base
    base = PostprocessConfig(min_score=0.3)
    assert with_score_floors(base, {}) is base
    for floors, words in (
        (
            {"car": 1.0, "bus": 2.0},
            "no class 'bus', 'car'; the model's classes are vehicle, pedestrian, bike",
        ),
        ({"bike": -1.0}, "the floor of 'bike' must be a finite score ≥ 0 (1/m), got -1.0"),
        ({"bike": float("nan")}, "the floor of 'bike' must be a finite score ≥ 0"),
        ({"bike": True}, "the floor of 'bike' must be a finite score ≥ 0"),
    ):
        with pytest.raises(ValueError, match=re.escape(words)):
            with_score_floors(base, floors)


def test_score_floors_text_round_trips(rng: np.random.Generator) -> None:
    """Floors written CLASS:SCORE (repr of the float) read back exactly, whatever the spacing."""
    for _ in range(200):
        names = [n for n in ("vehicle", "pedestrian", "bike", "cyclist_2") if rng.random() < 0.6]
        floors = {n: float(10.0 ** rng.uniform(-6, 6)) for n in names}
        pad = " " * int(rng.integers(0, 3))
        text = ",".join(f"{pad}{n}{pad}:{pad}{v!r}{pad}" for n, v in floors.items())
        assert parse_score_floors(text) == floors, text


@pytest.mark.parametrize("mode", [NmsMode.FIXED, NmsMode.ADAPTIVE_SOFT])
def test_one_class_filling_max_detections_says_whether_it_was_cut(rng: np.random.Generator, mode) -> None:
    """With one class, NMS stops at ``max_detections`` inside the class: whether more boxes were left is
    decided there, not by the merge across classes (which never holds more than the limit then)."""
    # pedestrians (one mixture component), six apart from each other
    objects = [
        Obj(1, slice(2, 6), slice(4 + 10 * i, 10 + 10 * i),
            [((10.25 + 3 * i, 0.25), (0.8, 0.66), 0.0)], (1.0,), 0)
        for i in range(6)
    ]  # fmt: skip
    out = make_outputs(rng, objects)
    unbounded = dataclasses.replace(UNBOUNDED, nms=mode)
    full = out.run(unbounded)
    assert len(full) == 6 and set(full.label.tolist()) == {1} and not full.truncated
    assert out.run(dataclasses.replace(unbounded, max_detections=5)).truncated  # one box was left out
    assert not out.run(dataclasses.replace(unbounded, max_detections=6)).truncated  # all fit: nothing cut


@pytest.mark.parametrize("mode", [NmsMode.ADAPTIVE_SOFT, NmsMode.SOFT])
def test_truncated_says_whether_the_floored_list_may_have_been_cut(mode) -> None:
    """``truncated``: the list is full, and a box beyond it might have passed the floor too; always when
    more than ``max_detections`` pass it unbounded. A short list was called cut when soft NMS had lowered
    a kept box below the floor (the candidates left score no higher)."""
    ctr = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]])  # three overlapping vehicles, one pixel each
    corners = box_corners(ctr, np.array([[4.0, 1.7]] * 3), np.zeros(3)).reshape(3, 8).T.reshape(1, 1, 8, 1, 3)
    log_sigma = np.log(np.array([0.1, 0.11, 0.12], np.float32)).reshape(1, 1, 1, 3)
    inputs = (
        np.array([[[0.1] * 3], [[0.9] * 3]], np.float32),
        corners.astype(np.float32),
        log_sigma,
        np.ones((1, 1, 1, 3), np.float32),
        np.ones((1, 3), bool),
    )
    base = PostprocessConfig(
        class_names=("vehicle",), components_per_class=(1,), mean_widths=(1.685,), mean_shift=False,
        max_candidates=None, max_detections=None, min_score=None, nms=mode,
    )  # fmt: skip
    scores = postprocess(*inputs, base).score
    assert scores.size >= 2
    # floors at, between and beyond the unbounded scores
    floors = sorted({0.0, *scores.tolist(), *(scores[:-1] + np.diff(scores) / 2).tolist(), scores[0] * 2})
    for floor in floors:
        passing = postprocess(*inputs, dataclasses.replace(base, min_score=floor))
        for limit in (1, 2, 3):
            got = postprocess(*inputs, dataclasses.replace(base, min_score=floor, max_detections=limit))
            if len(passing) > limit:
                assert got.truncated, (floor, limit, passing.score)
            if got.truncated:
                assert len(got) == limit, (floor, limit, got.score)
            np.testing.assert_array_equal(got.score, passing.score[:limit])


def test_equal_scores_keep_class_order_then_nms_order(rng: np.random.Generator) -> None:
    """The documented order: by score, ties by class, then in each class as NMS kept them (what
    ``max_detections`` cuts among tied boxes depends on it)."""
    # pedestrians and bikes (one mixture component each), 21 of each, each class in its own rows
    objects = [
        Obj(label, slice(6 * label - 4, 6 * label), slice(3 * i, 3 * i + 3),
            [((10.25 + 3 * i, 0.25 + 20 * label), (0.8, 0.66), 0.0)], (1.0,), 0)
        for label in (1, 2) for i in range(21)
    ]  # fmt: skip
    out = make_outputs(rng, objects, noise=0.0)
    # every pixel the same probability and σ, and one of three mixture weights by object: three score
    # levels, each shared by seven boxes of each class
    out.class_probs[2:4][out.class_probs[2:4] > 0.5] = 0.7
    out.log_sigma[np.isfinite(out.log_sigma)] = np.log(0.15)
    level = np.array([1.0, 0.8, 0.6], np.float32)[(np.arange(W) // 3) % 3]
    for label in (1, 2):
        plane = out.mixture_weights[label, 0]
        plane[np.isfinite(plane)] = np.broadcast_to(level, (H, W))[np.isfinite(plane)]
    out.valid[:] = True
    det = out.run(dataclasses.replace(UNBOUNDED, nms=NmsMode.FIXED))
    assert len(det) == 42 and np.unique(det.score).size == 3
    centres = box_centers(det.corners)
    for value in np.unique(det.score):
        tied = det.score == value
        assert det.label[tied].tolist() == [1] * 7 + [2] * 7  # class order among equal scores
        for label in (1, 2):  # then NMS order: the lower index first, i.e. in the objects' order
            xs = centres[tied & (det.label == label), 0]
            assert np.all(np.diff(xs) > 0), xs


def test_more_than_65536_clusters_keep_their_own_pixels(rng: np.random.Generator) -> None:
    """Without mean shift every pixel is its own cluster: past 2¹⁶ clusters the labels no longer fit the
    uint16 sort of the membership grouping, and each detection must still name its own pixel."""
    h, w = 64, 1100  # 70 400 pixels, each a cluster
    ys, xs = np.divmod(np.arange(h * w), w)
    centre = np.column_stack([5.0 + 0.5 * xs, -16.0 + 0.5 * ys])  # one box per pixel, none overlapping
    corners = box_corners(centre, np.array([0.3, 0.2]), 0.0).reshape(h * w, 8).T.reshape(8, h, w)
    probs = np.zeros((2, h, w), dtype=np.float32)
    probs[1] = rng.uniform(0.6, 0.9, (h, w))
    probs[0] = 1 - probs[1]
    config = PostprocessConfig(
        class_names=("vehicle",), components_per_class=(1,), mean_widths=(1.0,), probability_threshold=0.5,
        mean_shift=False, nms=NmsMode.FIXED, max_candidates=None, max_detections=300,
    )  # fmt: skip
    det = postprocess(
        probs, corners[None, None].astype(np.float32), np.full((1, 1, h, w), np.log(0.1), np.float32),
        np.ones((1, 1, h, w), np.float32), np.ones((h, w), bool), config,
    )  # fmt: skip
    assert len(det) == 300 and np.all(det.num_points == 1)
    own = det.member_pixels  # one pixel each: the pixel whose box it is
    np.testing.assert_allclose(box_centers(det.corners), centre[own], atol=1e-4)
