"""BEV AP by range and difficulty, the Laplace calibration, and KITTI result files.

The AP and matching are compared with a slow reference written here from the rules of the
module docstring (plain loops, shapely IoU, the PR curve walked detection by detection); hand
computed APs and one test per ignore rule pin the conventions; the calibration is checked on
samples drawn from the predicted distribution (calibrated) and from a 3× wider one (not).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model_export.data.kitti import (
    CLASS_NAMES,
    Box3D,
    Calibration,
    DatasetError,
    IgnoreRegions,
    KittiDataset,
    LabelObject,
    box_to_label,
    write_frame,
)
from model_export.evaluation import (
    OPERATING_PRECISIONS,
    CurveResult,
    EvalConfig,
    FrameDetections,
    GroundTruth,
    _threshold_text,
    align_corners,
    curve_counts,
    evaluate,
    format_calibration,
    format_operating_points,
    format_table,
    greedy_match,
    interpolated_ap,
    interpolated_steps,
    laplace_calibration,
    operating_points,
    plot_calibration,
    plot_pr_curves,
    precision_recall_curve,
)
from model_export.kitti_results import (
    DEFAULT_MOUNTING_HEIGHT,
    TYPICAL_HEIGHT,
    add_evaluate_command,
    detections_to_boxes,
    read_kitti_result_file,
    read_kitti_results,
    write_kitti_results,
)
from service.boxes import box_corners
from service.reference.geometry import iou_shapely
from service.sweep import Sweep

CONFIG = EvalConfig()
LEVEL_MAX = {"easy": 0, "moderate": 1, "hard": 2}


def _box(x: float, y: float, l: float = 4.0, w: float = 2.0, heading: float = 0.0) -> np.ndarray:  # noqa: E741
    return box_corners(np.array([x, y]), np.array([l, w]), heading)


def _gt(boxes, label=None, ignored=None, num_points=None, difficulty=None, regions=None) -> GroundTruth:
    corners = np.array(boxes, dtype=np.float64).reshape(-1, 4, 2)
    n = corners.shape[0]
    return GroundTruth(
        corners=corners,
        label=np.zeros(n, np.int64) if label is None else label,
        ignored=ignored,
        num_points=num_points,
        difficulty=difficulty,
        regions=regions,
    )


def _det(boxes, score, label=None, sigma=None) -> FrameDetections:
    corners = np.array(boxes, dtype=np.float64).reshape(-1, 4, 2)
    n = corners.shape[0]
    return FrameDetections(
        corners=corners,
        label=np.zeros(n, np.int64) if label is None else label,
        score=np.asarray(score, dtype=np.float64),
        sigma=sigma,
    )


# --------------------------------------------------------------------------------------------------
# The slow reference


def _ref_region_bin(corners: np.ndarray) -> tuple[bool, int | None]:
    """(inside the front 90° up to 70 m, range-bin index or None)."""
    x = sum(float(c[0]) for c in corners) / 4
    y = sum(float(c[1]) for c in corners) / 4
    r = math.sqrt(x * x + y * y)
    inside = r <= 70.0 and abs(math.degrees(math.atan2(y, x))) <= 45.0
    if not inside:
        return False, None
    if r < 30:
        return True, 0
    if r < 50:
        return True, 1
    return True, 2


def _ref_match(iou: np.ndarray, scores: list[float], threshold: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    taken: set[int] = set()
    match = [-1] * len(scores)
    for i in order:
        best, best_iou = -1, -1.0
        for j in range(iou.shape[1]):
            if j not in taken and iou[i, j] >= threshold and iou[i, j] > best_iou:
                best, best_iou = j, iou[i, j]
        if best >= 0:
            match[i] = best
            taken.add(best)
    return match


def _ref_ap(pairs: list[tuple[float, bool]], num_gt: int, grid: list[float]) -> float:
    if num_gt == 0:
        return math.nan
    pairs = sorted(pairs, key=lambda p: -p[0])
    curve = []
    tp = fp = 0
    for k, (score, hit) in enumerate(pairs):
        tp += hit
        fp += not hit
        if k == len(pairs) - 1 or pairs[k + 1][0] != score:
            curve.append((tp / (tp + fp), tp / num_gt))
    total = 0.0
    for r in grid:
        total += max([p for p, rec in curve if rec >= r - 1e-12], default=0.0)
    return total / len(grid)


GRID40 = [k / 40 for k in range(1, 41)]
GRID11 = [k / 10 for k in range(11)]


def _ref_care(gt: GroundTruth, j: int, c: int, level: str) -> bool:
    inside, _ = _ref_region_bin(gt.corners[j])
    ok = gt.label[j] == c and not gt.ignored[j] and gt.num_points[j] > 0 and inside
    if level != "all":
        ok = ok and 0 <= gt.difficulty[j] <= LEVEL_MAX[level]
    return bool(ok)


def _ref_in_bin(corners: np.ndarray, b: int) -> bool:
    """Whether a box counts in column b (0 = the whole region, b ≥ 1 = range bin b − 1)."""
    inside, k = _ref_region_bin(corners)
    return inside and (b == 0 or k == b - 1)


def _reference_evaluate(frames_gt, frames_det, config=CONFIG):
    """(level, class, bin) → (ap40, ap11, num_gt, num_tp, num_fp), with plain loops."""
    out = {}
    bins = config.bin_names
    for c, name in enumerate(config.class_names):
        threshold = config.iou_thresholds[c]
        for level in config.levels:
            for b, bin_name in enumerate(bins):
                pairs: list[tuple[float, bool]] = []
                num_gt = 0
                for gt, det in zip(frames_gt, frames_det, strict=True):
                    pool = [
                        j for j in range(len(gt)) if gt.label[j] == c or (gt.label[j] == -1 and gt.ignored[j])
                    ]

                    num_gt += sum(
                        1 for j in pool if _ref_care(gt, j, c, level) and _ref_in_bin(gt.corners[j], b)
                    )
                    mine = [i for i in range(len(det)) if det.label[i] == c]
                    if not mine:
                        continue
                    iou = (
                        iou_shapely(det.corners[mine], gt.corners[pool]) if pool else np.zeros((len(mine), 0))
                    )
                    match = _ref_match(iou, [float(det.score[i]) for i in mine], threshold)
                    for k, i in enumerate(mine):
                        if match[k] >= 0:
                            j = pool[match[k]]
                            if _ref_care(gt, j, c, level) and _ref_in_bin(gt.corners[j], b):
                                pairs.append((float(det.score[i]), True))
                            continue
                        centre = det.corners[i].mean(axis=0)
                        if gt.regions is not None:
                            z = config.default_center_z if det.center_z is None else det.center_z[i]
                            if gt.regions.contains_points(np.array([[centre[0], centre[1], z]]))[0]:
                                continue
                        if _ref_in_bin(det.corners[i], b):
                            pairs.append((float(det.score[i]), False))
                out[(level, name, bin_name)] = (
                    _ref_ap(pairs, num_gt, GRID40),
                    _ref_ap(pairs, num_gt, GRID11),
                    num_gt,
                    sum(1 for _, hit in pairs if hit),
                    sum(1 for _, hit in pairs if not hit),
                )
    return out


def _random_scene(rng: np.random.Generator, calib: Calibration | None = None):
    """A frame with GT of every kind (classes, ignored types, zero points, difficulties, all
    ranges, some outside the region), detections near most of them plus clutter, tied scores."""
    g = int(rng.integers(0, 12))
    distance = rng.uniform(2, 80, g)
    azimuth = rng.uniform(-1.0, 1.0, g)
    centres = np.column_stack([distance * np.cos(azimuth), distance * np.sin(azimuth)])
    sizes = np.column_stack([rng.uniform(0.6, 5, g), rng.uniform(0.5, 2.2, g)])
    headings = rng.uniform(-np.pi, np.pi, g)
    corners = box_corners(centres, sizes, headings) if g else np.zeros((0, 4, 2))
    label = rng.integers(-1, 3, g)
    ignored = (label == -1) & (rng.random(g) < 0.7) | (rng.random(g) < 0.1)
    regions = None
    if calib is not None:
        regions = IgnoreRegions(bboxes=np.array([[400.0, 150, 600, 200], [800, 100, 900, 250]]), calib=calib)
    gt = GroundTruth(
        corners=corners,
        label=label,
        ignored=ignored,
        num_points=rng.integers(0, 3, g) * rng.integers(1, 50, g),
        difficulty=rng.integers(-1, 3, g),
        regions=regions,
    )
    dets, labels = [], []
    for j in range(g):
        for _ in range(int(rng.integers(0, 3))):
            noise = rng.normal(0, 0.25, 2)
            dets.append(box_corners(centres[j] + noise, sizes[j] * rng.uniform(0.85, 1.15, 2), headings[j]))
            labels.append(label[j] if label[j] >= 0 and rng.random() < 0.9 else rng.integers(0, 3))
    for _ in range(int(rng.integers(0, 5))):
        r, a = rng.uniform(1, 80), rng.uniform(-1.0, 1.0)
        dets.append(
            box_corners(np.array([r * np.cos(a), r * np.sin(a)]), np.array([4.0, 1.8]), rng.uniform(-3, 3))
        )
        labels.append(rng.integers(0, 3))
    d = len(dets)
    score = np.round(rng.random(d), 1)  # coarse: many ties
    det = FrameDetections(
        corners=np.array(dets).reshape(-1, 4, 2),
        label=np.array(labels, dtype=np.int64),
        score=score,
        center_z=rng.uniform(-1.5, 0.5, d) if rng.random() < 0.5 else None,
    )
    return gt, det


def _assert_matches_reference(result, reference):
    for key, (ap40, ap11, num_gt, num_tp, num_fp) in reference.items():
        metric = result.metrics[key]
        assert (metric.num_gt, metric.num_tp, metric.num_fp) == (num_gt, num_tp, num_fp), key
        np.testing.assert_allclose(metric.ap40, ap40, atol=1e-12, err_msg=str(key))
        np.testing.assert_allclose(metric.ap11, ap11, atol=1e-12, err_msg=str(key))


def test_evaluate_matches_reference_on_random_scenes(rng):
    calib = Calibration.canonical()
    frames = [_random_scene(rng, calib if k % 2 else None) for k in range(25)]
    gts, dets = zip(*frames, strict=True)
    result = evaluate(list(gts), list(dets))
    reference = _reference_evaluate(gts, dets)
    assert set(result.metrics) == set(reference)
    _assert_matches_reference(result, reference)
    # The scenes exercise every kind of outcome (a test whose scenes counted nothing could not fail).
    assert sum(m.num_tp for m in result.metrics.values()) > 50
    assert sum(m.num_fp for m in result.metrics.values()) > 50
    assert 0 < result.get("vehicle").ap40 < 1


def test_greedy_match_matches_reference(rng):
    for _ in range(200):
        d, g = rng.integers(0, 7, 2)
        iou = np.round(rng.random((d, g)), 1)
        score = np.round(rng.random(d), 1)
        assert greedy_match(iou, score, 0.5).tolist() == _ref_match(iou, score.tolist(), 0.5)


def test_greedy_match_is_greedy_by_score_not_optimal():
    # Detection 0 (higher score) takes GT 0, its best; detection 1 then has nothing left above 0.5,
    # although giving detection 0 GT 1 would have matched both.
    iou = np.array([[0.9, 0.6], [0.8, 0.1]])
    assert greedy_match(iou, np.array([0.9, 0.5]), 0.5).tolist() == [0, -1]
    assert greedy_match(np.zeros((0, 3)), np.zeros(0), 0.5).tolist() == []
    assert greedy_match(np.zeros((2, 0)), np.zeros(2), 0.5).tolist() == [-1, -1]
    with pytest.raises(ValueError, match="score"):
        greedy_match(np.zeros((2, 2)), np.zeros(3), 0.5)


def test_interpolated_ap_matches_reference(rng):
    for _ in range(200):
        n = int(rng.integers(0, 15))
        num_gt = int(rng.integers(1, 12))
        score = np.round(rng.random(n), 1)
        hit = rng.random(n) < 0.5
        hit[np.cumsum(hit) > num_gt] = False
        precision, recall, _ = precision_recall_curve(score, hit, num_gt)
        pairs = list(zip(score.tolist(), hit.tolist(), strict=True))
        assert interpolated_ap(precision, recall, 40) == pytest.approx(
            _ref_ap(pairs, num_gt, GRID40), abs=1e-12
        )
        assert interpolated_ap(precision, recall, 11) == pytest.approx(
            _ref_ap(pairs, num_gt, GRID11), abs=1e-12
        )


def _ref_operating_points(score: np.ndarray, hit: np.ndarray, num_gt: int) -> dict[str, tuple | None]:
    """Every distinct score tried as a threshold, the detections at or above it counted by hand:
    {key: (threshold, precision, recall, tp, fp) or None}."""
    rows = []
    for t in sorted(set(score.tolist()), reverse=True):
        kept = score >= t
        tp = int(hit[kept].sum())
        fp = int(kept.sum()) - tp
        p, r = tp / (tp + fp), tp / num_gt
        rows.append((t, p, r, tp, fp, 2 * p * r / (p + r) if p + r > 0 else 0.0))
    best = None
    for row in rows:  # from the highest threshold down: only a strictly better F1 replaces it
        if best is None or row[5] > best[5]:
            best = row
    out = {"best_f1": best[:5] if best is not None and best[3] > 0 else None}
    for target in OPERATING_PRECISIONS:
        chosen = None
        for row in rows:
            if row[1] >= target and (chosen is None or row[2] > chosen[2]):
                chosen = row
        out[f"precision_{target:g}"] = None if chosen is None else chosen[:5]
    return out


def test_operating_points_match_reference(rng):
    for _ in range(300):
        n = int(rng.integers(0, 25))
        num_gt = int(rng.integers(1, 15))
        score = np.round(rng.random(n), 1)  # ties
        hit = rng.random(n) < rng.random()
        hit[np.cumsum(hit) > num_gt] = False
        got = operating_points(CurveResult.from_scores(score, hit, num_gt))
        expected = _ref_operating_points(score, hit, num_gt)
        assert got.keys() == expected.keys()
        for name, point in got.items():
            want = expected[name]
            if want is None:
                assert point is None, name
                continue
            assert point is not None, name
            assert (point.threshold, point.num_tp, point.num_fp) == (want[0], want[3], want[4]), name
            assert (point.precision, point.recall) == pytest.approx((want[1], want[2]), abs=1e-12), name
    # no detection, or no ground truth: no operating point at all
    assert set(operating_points(CurveResult.from_scores(np.zeros(0), np.zeros(0, bool), 3)).values()) == {
        None
    }
    assert set(operating_points(CurveResult.from_scores(np.ones(2), np.ones(2, bool), 0)).values()) == {None}
    # detections but never a true positive: precision never reached, no best F1
    only_fp = operating_points(CurveResult.from_scores(np.array([0.9, 0.4]), np.zeros(2, bool), 2))
    assert set(only_fp.values()) == {None}
    tp, fp, threshold = curve_counts(np.array([0.5, 0.9, 0.5]), np.array([True, False, False]))
    assert (tp.tolist(), fp.tolist(), threshold.tolist()) == ([0, 1], [1, 2], [0.9, 0.5])


def test_threshold_text_rounds_down_to_four_digits(rng):
    for value in 10.0 ** rng.uniform(-4, 4, 2000):
        text = _threshold_text(float(value))
        shown = float(text)
        assert shown <= value and value - shown <= value * 1e-3, (value, text)
        assert len(text.replace(".", "").replace("-", "").lstrip("0").split("e")[0]) <= 4, text
    assert [_threshold_text(v) for v in (0.5, 1.234, 1.23456, 1234.5, 0.0)] == [
        "0.5",
        "1.234",
        "1.234",
        "1234",
        "0",
    ]
    # values of four digits or fewer are themselves (0.3 / 1e-4 is 2999.99...: 0.2999 was printed)
    exact = [0.3, 0.6, 0.7, 0.35, 0.2999, 1.001, 0.1234]
    assert [_threshold_text(v) for v in exact] == [f"{v:g}" for v in exact]
    # result files from elsewhere score below 0 too (logits): all were printed "0"
    for value in -(10.0 ** rng.uniform(-4, 4, 2000)):
        shown = float(_threshold_text(float(value)))
        assert shown <= value and value - shown <= -value * 1e-3, (value, shown)
    assert [_threshold_text(-v) for v in exact] == [f"{-v:g}" for v in exact]
    # subnormal scores (whose four-digit step underflows to 0: a ZeroDivisionError) are printed exactly
    for value in (5e-324, -5e-324, 1e-320, -2.5e-310):
        assert float(_threshold_text(value)) == value


def test_operating_points_of_scores_below_zero():
    """A true positive scored −1.25 is one: the table said "score ≥ 0" and "no class has a true positive";
    the suggested floor is 0, below which the runtime's scores never are."""
    gt = _gt([_box(10, 0), _box(20, 5)])
    det = _det([_box(10, 0), _box(20, 5), _box(40, 0)], [-1.25, -1.5, -2.0])
    text = format_operating_points(evaluate([gt], [det]))
    assert "| vehicle (0.7) | score ≥ -1.5: P 1.00, R 1.00 |" in text
    assert "no true positive" not in text and "class_min_scores=[0,0,0]" in text


def test_a_printed_threshold_keeps_no_more_than_its_point(rng):
    """Four digits rounded down could reach past the next lower score (1.183 for 1.18359 kept a detection at
    1.18331 too: another precision than printed); the printed floor keeps exactly its point's detections."""
    gt = _gt([_box(10, 0), _box(20, 5)])
    det = _det([_box(10, 0), _box(40, 0), _box(20, 5)], [1.183589, 1.1833057, 0.5])
    text = format_operating_points(evaluate([gt], [det]))
    assert "| score ≥ 1.1835: P 1.00, R 0.50 |" in text and "1.183:" not in text, text
    assert _threshold_text(1.183589) == "1.183"  # four digits where they keep the point apart
    # on random dense curves: every point's text keeps its own score and excludes the next lower one
    for _ in range(20):
        score = np.round(rng.uniform(0, 3, 300), int(rng.integers(3, 8)))
        hit = rng.random(300) < 0.5
        curve = CurveResult.from_scores(score, hit, 200)
        for point in operating_points(curve).values():
            if point is not None:
                floor = float(_threshold_text(point.threshold, below=point.below))
                assert point.below < floor <= point.threshold, (point, floor)
                assert (score >= floor).sum() == point.num_tp + point.num_fp


def test_precision_recall_curve_empty_and_bad_input():
    precision, recall, threshold = precision_recall_curve(np.zeros(0), np.zeros(0, bool), 3)
    assert precision.size == recall.size == threshold.size == 0
    assert interpolated_ap(precision, recall, 40) == 0.0
    _, recall, _ = precision_recall_curve(np.ones(2), np.zeros(2, bool), 0)
    assert np.isnan(recall).all()
    with pytest.raises(ValueError, match="same length"):
        precision_recall_curve(np.ones(2), np.ones(3, bool), 1)
    with pytest.raises(ValueError, match="num_points"):
        interpolated_ap(np.ones(1), np.ones(1), 1)


# --------------------------------------------------------------------------------------------------
# Hand-computed cases and the rules


def test_hand_computed_ap_three_gt_four_detections():
    # 3 vehicles; detections by score: 0.9 on GT 0 (TP), 0.8 on nothing (FP), 0.7 on GT 1 (TP),
    # 0.6 on nothing (FP); GT 2 is missed.
    # PR points: (p 1, r 1/3), (1/2, 1/3), (2/3, 2/3), (1/2, 2/3).
    # Interpolated precision: 1 for r ≤ 1/3, 2/3 for 1/3 < r ≤ 2/3, 0 above.
    # AP@11: r = 0, .1, .2, .3 → 1 (4 points); .4, .5, .6 → 2/3 (3); .7 … 1 → 0 (4):
    #        (4 + 3·2/3) / 11 = 6/11.
    # AP@40: r = k/40 ≤ 1/3 ⇔ k ≤ 13 → 1 (13 points); k = 14 … 26 (26/40 = .65 ≤ 2/3) → 2/3 (13);
    #        k = 27 … 40 → 0: (13 + 13·2/3) / 40 = 13/24.
    gt = _gt([_box(10, 0), _box(20, 5), _box(25, -5)])
    det = _det([_box(10, 0), _box(40, 0), _box(20, 5), _box(15, 10)], [0.9, 0.8, 0.7, 0.6])
    metric = evaluate([gt], [det]).get("vehicle")
    assert metric.ap11 == pytest.approx(6 / 11, abs=1e-12)
    assert metric.ap40 == pytest.approx(13 / 24, abs=1e-12)
    assert metric.recall == pytest.approx(2 / 3)
    assert (metric.num_gt, metric.num_tp, metric.num_fp) == (3, 2, 2)
    np.testing.assert_allclose(metric.precision_curve, [1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(metric.recall_curve, [1 / 3, 1 / 3, 2 / 3, 2 / 3])


def test_tied_scores_enter_together():
    # A TP and an FP with the same score: one PR point (p 1/2, r 1/2), whichever comes first.
    # AP@11 = 6 points (r ≤ .5) of 1/2 / 11 = 3/11.
    gt = _gt([_box(10, 0), _box(20, 0)])
    for order in ([0, 1], [1, 0]):
        boxes = [_box(10, 0), _box(10, 8)]
        det = _det([boxes[k] for k in order], [0.5, 0.5])
        metric = evaluate([gt], [det]).get("vehicle")
        assert metric.ap11 == pytest.approx(3 / 11, abs=1e-12)
        assert metric.precision_curve.tolist() == [0.5]


def test_detection_on_zero_point_gt_is_neither_tp_nor_fp():
    gt = _gt([_box(10, 0), _box(20, 0)], num_points=np.array([10, 0]))
    det = _det([_box(10, 0), _box(20, 0)], [0.5, 0.9])
    metric = evaluate([gt], [det]).get("vehicle")
    assert (metric.num_gt, metric.num_tp, metric.num_fp) == (1, 1, 0)
    assert metric.ap40 == 1.0
    # The same detection on nothing would be a false positive ranked first.
    det_far = _det([_box(10, 0), _box(20, 9)], [0.5, 0.9])
    assert evaluate([gt], [det_far]).get("vehicle").num_fp == 1


def test_detection_on_ignored_type_is_neither_for_every_class():
    gt = _gt([_box(10, 0)], label=np.array([-1]), ignored=np.array([True]))
    for c, name in enumerate(CONFIG.class_names):
        det = _det([_box(10, 0)], [0.9], label=np.array([c]))
        metric = evaluate([gt], [det]).get(name)
        assert (metric.num_gt, metric.num_tp, metric.num_fp) == (0, 0, 0)
        assert math.isnan(metric.ap40)
    # An object of a class not evaluated (label −1, not ignored) is just another object: FP.
    other = _gt([_box(10, 0)], label=np.array([-1]), ignored=np.array([False]))
    assert evaluate([other], [_det([_box(10, 0)], [0.9])]).get("vehicle").num_fp == 1


def test_unmatched_detection_in_dontcare_is_neither():
    calib = Calibration.canonical()
    centre = np.array([20.0, 3.0])
    (u, v), _ = calib.project_velo(np.array([*centre, CONFIG.default_center_z]))
    regions = IgnoreRegions(bboxes=np.array([[u - 20, v - 20, u + 20, v + 20]]), calib=calib)
    gt = _gt([_box(10, -3)], regions=regions)
    det = _det([_box(10, -3), _box(*centre)], [0.5, 0.9])
    metric = evaluate([gt], [det]).get("vehicle")
    assert (metric.num_tp, metric.num_fp, metric.ap40) == (1, 0, 1.0)
    no_regions = _gt([_box(10, -3)])
    assert evaluate([no_regions], [det]).get("vehicle").num_fp == 1
    # The centre height matters: high above the region, the detection projects outside it.
    high = FrameDetections(
        corners=det.corners, label=det.label, score=det.score, center_z=np.array([0.0, 30.0])
    )
    assert evaluate([gt], [high]).get("vehicle").num_fp == 1


def test_a_detection_beyond_the_camera_s_view_of_a_camera_labelled_frame_is_neither():
    # Real KITTI labels only what camera 2 sees (about ±41°); the evaluation region spans ±45°. A car at
    # 43° has no label there, and a detection of it is no false positive; in the camera's view it is.
    calib = Calibration.canonical()
    edge = np.array([20 * math.cos(math.radians(43)), 20 * math.sin(math.radians(43))])
    seen = np.array([20.0, 3.0])
    assert not calib.in_view(np.array([[*edge, CONFIG.default_center_z]]))[0]
    assert calib.in_view(np.array([[*seen, CONFIG.default_center_z]]))[0]
    view_only = IgnoreRegions(bboxes=np.zeros((0, 4)), calib=calib, outside_view=True)
    det = _det([_box(10, 0), _box(*edge), _box(*seen)], [0.5, 0.9, 0.8])
    metric = evaluate([_gt([_box(10, 0)], regions=view_only)], [det]).get("vehicle")
    assert (metric.num_tp, metric.num_fp) == (1, 1)  # the one in view still counts
    whole = IgnoreRegions(bboxes=np.zeros((0, 4)), calib=calib)  # the simulator's: labelled everywhere
    assert evaluate([_gt([_box(10, 0)], regions=whole)], [det]).get("vehicle").num_fp == 2


def test_turned_ground_truth_is_the_rotation_matrix_applied_to_every_corner(rng):
    corners = rng.uniform(-60, 60, (5, 4, 2))
    gt = GroundTruth(
        corners=corners, label=[0, 1, 2, 0, -1], ignored=None, num_points=[3] * 5, difficulty=None
    )
    for k in range(-1, 5):
        angle = k * math.pi / 2
        matrix = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        turned = gt.turned(k)
        np.testing.assert_allclose(turned.corners, corners @ matrix.T, atol=1e-12)
        np.testing.assert_array_equal(turned.label, gt.label)
        np.testing.assert_array_equal(turned.num_points, gt.num_points)
    np.testing.assert_array_equal(gt.turned(4).corners, corners)  # exact: swaps and sign changes
    assert len(GroundTruth.empty().turned(1)) == 0
    calib = Calibration.canonical()
    empty_regions = IgnoreRegions(bboxes=np.zeros((0, 4)), calib=calib)
    assert _gt([_box(10, 0)], regions=empty_regions).turned(2).regions is None
    regions = IgnoreRegions(bboxes=np.array([[0.0, 0.0, 10.0, 10.0]]), calib=calib)
    with pytest.raises(ValueError, match="DontCare regions or labels only in the camera's view cannot"):
        _gt([_box(10, 0)], regions=regions).turned(1)
    view_only = IgnoreRegions(bboxes=np.zeros((0, 4)), calib=calib, outside_view=True)
    with pytest.raises(ValueError, match="cannot be turned"):  # the camera does not turn with the sweep
        _gt([_box(10, 0)], regions=view_only).turned(1)
    # whole turns move nothing: the regions stay where they are
    whole = _gt([_box(10, 0)], regions=regions)
    assert whole.turned(0) is whole and whole.turned(-4) is whole


def test_gt_in_dontcare_is_ignored():
    gt = _gt([_box(10, 0)], ignored=np.array([True]))
    metric = evaluate([gt], [_det([_box(10, 0)], [0.9])]).get("vehicle")
    assert (metric.num_gt, metric.num_tp, metric.num_fp) == (0, 0, 0)


def test_evaluation_region():
    side = 60.0  # degrees of azimuth: outside the front 90°
    outside = [
        _box(20 * math.cos(math.radians(side)), 20 * math.sin(math.radians(side))),
        _box(75, 0),
        _box(-20, 0),
    ]
    # Unmatched detections outside the region are neither; GT outside are not counted (and not missed).
    metric = evaluate([_gt(outside)], [_det(outside[:0], [])]).get("vehicle")
    assert metric.num_gt == 0
    metric = evaluate([_gt([_box(10, 0)])], [_det([_box(10, 0), *outside], [0.1, 0.9, 0.9, 0.9])]).get(
        "vehicle"
    )
    assert (metric.num_gt, metric.num_tp, metric.num_fp, metric.ap40) == (1, 1, 0, 1.0)
    # A detection inside the region on a GT just outside it is neither (the edge is not a cliff).
    gt = _gt([_box(10, 0), _box(70.2, 0)])
    det = _det([_box(10, 0), _box(69.9, 0)], [0.1, 0.9])
    metric = evaluate([gt], [det]).get("vehicle")
    assert (metric.num_gt, metric.num_tp, metric.num_fp) == (1, 1, 0)


def test_range_bins():
    # GT at 29.9 m matched by a detection centred at 30.1 m (IoU 3.8/4.2): a TP of 0–30 and not
    # counted in 30–50; GT at 40 m matched at 40 m; an FP at 60 m counts in 50–70 only.
    gt = _gt([_box(29.9, 0), _box(40, 0)])
    det = _det([_box(30.1, 0), _box(40, 0), _box(60, 0)], [0.9, 0.8, 0.7])
    result = evaluate([gt], [det])
    counts = {b: (m.num_gt, m.num_tp, m.num_fp) for b in CONFIG.bin_names for m in [result.get("vehicle", b)]}
    assert counts == {"0-70": (2, 2, 1), "0-30": (1, 1, 0), "30-50": (1, 1, 0), "50-70": (0, 0, 1)}
    assert result.get("vehicle", "0-30").ap40 == 1.0
    assert math.isnan(result.get("vehicle", "50-70").ap40)
    # 30 m exactly is in 30–50; 70 m exactly is in 50–70.
    edges = evaluate([_gt([_box(30, 0), _box(70, 0)])], [FrameDetections.empty()])
    assert [edges.get("vehicle", b).num_gt for b in CONFIG.bin_names] == [2, 0, 1, 1]


def test_difficulty_levels_are_cumulative():
    # Difficulties easy, moderate, hard, none; all detected, the easy one with the lowest score.
    gt = _gt([_box(10, y) for y in (-6, -2, 2, 6)], difficulty=np.array([0, 1, 2, -1]))
    det = _det([_box(10, y) for y in (-6, -2, 2, 6)], [0.1, 0.9, 0.8, 0.7])
    result = evaluate([gt], [det])
    assert [result.get("vehicle", level=lv).num_gt for lv in ("all", "easy", "moderate", "hard")] == [
        4,
        1,
        2,
        3,
    ]
    for level in ("all", "easy", "moderate", "hard"):
        metric = result.get("vehicle", level=level)
        assert (metric.num_fp, metric.ap40) == (0, 1.0)  # harder GT are ignored, their detections too
    no_levels = evaluate([gt], [det], EvalConfig(difficulty=False))
    assert {key[0] for key in no_levels.metrics} == {"all"}


def test_empty_frames_give_nan_shown_as_dash(tmp_path):
    result = evaluate([GroundTruth.empty()], [FrameDetections.empty()])
    assert all(
        math.isnan(m.ap40) and math.isnan(m.ap11) and math.isnan(m.recall) for m in result.metrics.values()
    )
    table = format_table(result)
    assert table.count("—") == 12
    data = json.loads(result.to_json())
    assert data["levels"]["all"]["vehicle"]["0-70"]["ap40"] is None
    assert evaluate([], []).num_frames == 0
    # Ground truth but no detections: AP 0, not NaN.
    missed = evaluate([_gt([_box(10, 0)])], [FrameDetections.empty()]).get("vehicle")
    assert (missed.ap40, missed.ap11, missed.recall) == (0.0, 0.0, 0.0)
    # False positives without ground truth: still NaN (nothing to recall), counted.
    spurious = evaluate([GroundTruth.empty()], [_det([_box(10, 0)], [0.5])]).get("vehicle")
    assert math.isnan(spurious.ap40) and spurious.num_fp == 1


def test_perfect_detections_give_ap_one(rng):
    frames_gt, frames_det = [], []
    for _ in range(10):
        g = 8
        distance, azimuth = rng.uniform(2, 69, g), rng.uniform(-0.7, 0.7, g)
        centres = np.column_stack([distance * np.cos(azimuth), distance * np.sin(azimuth)])
        corners = box_corners(
            centres, np.column_stack([rng.uniform(1, 5, g), rng.uniform(0.5, 2, g)]), rng.uniform(-3, 3, g)
        )
        label = rng.integers(0, 3, g)
        frames_gt.append(_gt(corners, label=label))
        frames_det.append(_det(corners, rng.random(g), label=label))
    result = evaluate(frames_gt, frames_det)
    scored = [metric for metric in result.metrics.values() if metric.num_gt]
    assert len(scored) >= 3  # every class has boxes (else the loop below checks nothing)
    for metric in scored:
        assert (metric.ap40, metric.ap11, metric.recall, metric.num_fp) == (1.0, 1.0, 1.0, 0)


def test_table_layout_and_json():
    gt = _gt([_box(10, 0), _box(40, 0)])
    result = evaluate([gt], [_det([_box(10, 0)], [0.9])])
    lines = format_table(result).splitlines()
    assert lines[2] == "| class (IoU) | 0–70 m | 0–30 m | 30–50 m | 50–70 m |"
    assert lines[4] == "| vehicle (0.7) | 50.00 | 100.00 | 0.00 | — |"
    assert lines[5].startswith("| pedestrian (0.5) | — |")
    # AP@11 of recall 1/2 at precision 1: 6 of 11 points.
    assert "54.55" in format_table(result, metric="ap11")
    data = json.loads(result.to_json())
    vehicle = data["levels"]["all"]["vehicle"]["0-70"]
    assert vehicle["num_gt"] == 2 and vehicle["precision_curve"] == [1.0] and vehicle["recall_curve"] == [0.5]
    with pytest.raises(ValueError, match="metric"):
        format_table(result, metric="ap")


def test_from_raw_detections():
    from service.postprocess import RawDetections

    assert len(FrameDetections.from_raw(RawDetections.empty())) == 0
    corners = np.stack([_box(10, 0), _box(20, 3)])
    raw = RawDetections(
        label=np.array([0, 2]),
        probability=np.array([0.9, 0.8]),
        alpha=np.ones(2),
        sigma=np.array([0.2, 0.4]),
        score=np.array([2.5, 1.25]),
        corners=corners,
        component=np.zeros(2, np.int64),
        num_points=np.array([3, 4]),
        member_indptr=np.array([0, 3, 7]),
        member_pixels=np.arange(7),
    )
    det = FrameDetections.from_raw(raw)
    assert (
        det.label.tolist() == [0, 2]
        and det.score.tolist() == [2.5, 1.25]
        and det.sigma.tolist() == [0.2, 0.4]
    )
    np.testing.assert_array_equal(det.corners, corners)


def test_bad_inputs():
    with pytest.raises(ValueError, match="corners"):
        GroundTruth(
            corners=np.zeros((2, 3, 2)), label=np.zeros(2), ignored=None, num_points=None, difficulty=None
        )
    with pytest.raises(ValueError, match="label"):
        _gt([_box(0, 0)], label=np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        _det([np.full((4, 2), np.nan)], [0.5])
    with pytest.raises(ValueError, match="sigma"):
        _det([_box(0, 0)], [0.5], sigma=np.array([0.0]))
    with pytest.raises(ValueError, match="frames"):
        evaluate([GroundTruth.empty()], [])
    with pytest.raises(ValueError, match="labels"):
        evaluate([GroundTruth.empty()], [_det([_box(0, 0)], [0.5], label=np.array([3]))])
    with pytest.raises(ValueError, match="iou_thresholds"):
        EvalConfig(iou_thresholds=(0.7,))


def test_a_config_for_a_models_classes_goes_by_name_not_position() -> None:
    """Vehicles need IoU 0.7 and pedestrians 4 calibration turns wherever they sit in the class list; in
    the standard order that is the defaults."""
    swapped = EvalConfig.for_classes(["pedestrian", "bike", "vehicle"], difficulty=False)
    assert swapped.iou_thresholds == (0.5, 0.5, 0.7) and swapped.calibration_turns == (4, 2, 2)
    assert swapped.class_names == ("pedestrian", "bike", "vehicle") and not swapped.difficulty
    assert EvalConfig.for_classes(CLASS_NAMES) == EvalConfig()


# --------------------------------------------------------------------------------------------------
# Calibration


def _laplace_boxes(rng, n: int, sigma_scale: float, x0: float = 0.0):
    centres = rng.uniform(-20, 20, (n, 2))
    centres[:, 0] += x0
    pred = box_corners(centres, np.tile([4.0, 2.0], (n, 1)), rng.uniform(-np.pi, np.pi, n))
    sigma = rng.uniform(0.05, 0.2, n)
    gt = pred + rng.laplace(0.0, 1.0, pred.shape) * (sigma_scale * sigma)[:, None, None]
    return pred, sigma, gt


def test_calibration_of_samples_from_the_predicted_laplace_is_small(rng):
    pred, sigma, gt = _laplace_boxes(rng, 5000, 1.0)
    result = laplace_calibration(pred, sigma, gt)
    assert result.num_boxes == 5000
    assert result.error < 0.02
    # The 180° turned prediction is the same distribution over footprints: same answer.
    turned = laplace_calibration(pred[:, [2, 3, 0, 1]], sigma, gt)
    np.testing.assert_allclose(turned.observed, result.observed)


def test_calibration_with_sigma_three_times_too_small_is_large(rng):
    pred, sigma, gt = _laplace_boxes(rng, 5000, 3.0)
    result = laplace_calibration(pred, sigma, gt)
    assert result.error > 0.15
    # Analytically |gt − μ|/σ = 3·Exp(1), so P(1 − exp(−3E) ≤ p) = 1 − (1 − p)^(1/3).
    np.testing.assert_allclose(result.observed, 1 - (1 - result.expected) ** (1 / 3), atol=0.02)
    # Over-estimated σ is as visible (observed above the diagonal).
    wide = laplace_calibration(pred, 3 * sigma, pred + (gt - pred) / 3)
    assert wide.error > 0.15 and np.all(wide.observed[10:-10] > wide.expected[10:-10])


@pytest.mark.parametrize("truth", [0.5, 1.0, 3.0])
def test_calibration_scale_is_the_factor_sigma_is_off_by(rng, truth):
    pred, sigma, gt = _laplace_boxes(rng, 3000, truth)
    result = laplace_calibration(pred, sigma, gt)
    # The Laplace MLE of s in b = s·σ, written out coordinate by coordinate, turned corners included.
    total, count = 0.0, 0
    for p, s, g in zip(pred, sigma, gt, strict=True):
        use = p if ((p - g) ** 2).sum() <= ((p[[2, 3, 0, 1]] - g) ** 2).sum() else p[[2, 3, 0, 1]]
        for a, b in zip(use.reshape(-1), g.reshape(-1), strict=True):
            total += abs(b - a) / s
            count += 1
    assert result.scale == pytest.approx(total / count, rel=1e-9)
    assert result.scale == pytest.approx(truth, rel=0.05)
    assert result.to_dict()["scale"] == pytest.approx(result.scale)


@pytest.mark.parametrize("turns", [1, 2, 4])
def test_align_corners_against_a_loop_over_the_allowed_orders(rng, turns):
    n = 200
    truth = box_corners(rng.uniform(-20, 20, (n, 2)), rng.uniform(1, 5, (n, 2)), rng.uniform(-3, 3, n))
    shift = rng.integers(0, 4, n)  # each prediction renumbered by 0–3 places, then moved a little
    pred = np.stack([np.roll(b, -s, axis=0) for b, s in zip(truth, shift, strict=True)])
    pred = pred + rng.normal(0, 0.05, pred.shape)
    allowed = {1: [0], 2: [0, 2], 4: [0, 2, 1, 3]}[turns]
    expected = []
    for p, g in zip(pred, truth, strict=True):
        best = None
        for s in allowed:  # the first order of smallest squared distance wins ties
            q = np.roll(p, -s, axis=0)
            d = ((q - g) ** 2).sum()
            if best is None or d < best[0]:
                best = (d, q)
        expected.append(best[1])
    got = align_corners(pred, truth, turns)
    np.testing.assert_array_equal(got, np.array(expected))
    # back in the order the noise came from, where that order is allowed (a side ≥ 1 m moves some
    # coordinate ≥ 0.7 m under any other order)
    back = np.abs(got - truth).max(axis=(1, 2)) < 0.35
    reachable = np.isin((-shift) % 4, allowed)
    np.testing.assert_array_equal(back, reachable)
    assert align_corners(np.zeros((0, 4, 2)), np.zeros((0, 4, 2)), turns).shape == (0, 4, 2)


def test_a_pedestrian_turned_90_degrees_calibrates_as_its_twin(rng):
    centres = np.column_stack([rng.uniform(10, 40, 30), rng.uniform(-5, 5, 30)])
    truth = box_corners(centres, np.tile([0.8, 0.6], (30, 1)), rng.uniform(-3, 3, 30))
    pred = truth + rng.laplace(0, 0.02, truth.shape)
    sigma = np.full(30, 0.02)
    turned = np.roll(pred, -1, axis=1)  # the same rectangles, headings +90°, l and w swapped
    ped = np.ones(30, np.int64)
    frames = [_gt(truth, label=ped)], [_det(turned, np.ones(30), sigma=sigma, label=ped)]
    by_default = evaluate(*frames).calibration["pedestrian"]
    twin = laplace_calibration(pred, sigma, truth)
    assert by_default.num_boxes == 30
    assert by_default.scale == pytest.approx(twin.scale) and by_default.error == pytest.approx(twin.error)
    # Modulo 180° only, the turned corners sit a side's length (≥ 0.6 m) from the true ones.
    strict = evaluate(*frames, EvalConfig(calibration_turns=(2, 2, 2))).calibration["pedestrian"]
    assert strict.scale > 10 * twin.scale


def test_calibration_empty_and_bad_input():
    empty = laplace_calibration(np.zeros((0, 4, 2)), np.zeros(0), np.zeros((0, 4, 2)))
    assert empty.num_boxes == 0 and math.isnan(empty.error) and np.isnan(empty.observed).all()
    assert math.isnan(empty.scale) and empty.to_dict()["scale"] is None
    with pytest.raises(ValueError, match="sigma"):
        laplace_calibration(np.zeros((1, 4, 2)), np.array([-1.0]), np.zeros((1, 4, 2)))
    with pytest.raises(ValueError, match="levels"):
        laplace_calibration(np.zeros((1, 4, 2)), np.ones(1), np.zeros((1, 4, 2)), levels=[0.0, 0.5])
    with pytest.raises(ValueError, match="same shape"):
        align_corners(np.zeros((1, 4, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="turns"):
        align_corners(np.zeros((1, 4, 2)), np.zeros((1, 4, 2)), 3)
    with pytest.raises(ValueError, match="calibration_turns"):
        EvalConfig(calibration_turns=(2, 4))
    with pytest.raises(ValueError, match="calibration_turns"):
        EvalConfig(calibration_turns=(2, 3, 2))


def test_evaluate_collects_calibration_from_matched_detections(rng):
    pred, sigma, gt_corners = _laplace_boxes(rng, 400, 1.0, x0=45.0)  # all in the front region
    frames_gt = [_gt(gt_corners[k : k + 20]) for k in range(0, 400, 20)]
    frames_det = [_det(pred[k : k + 20], np.ones(20), sigma=sigma[k : k + 20]) for k in range(0, 400, 20)]
    result = evaluate(frames_gt, frames_det)
    calibration = result.calibration["vehicle"]
    tp = result.get("vehicle").num_tp
    assert calibration.num_boxes == tp > 300
    assert calibration.error < 0.05
    assert result.calibration["bike"].num_boxes == 0
    rows = {line.split(" | ")[0].strip("| "): line for line in format_calibration(result).splitlines()}
    assert rows["vehicle"] == f"| vehicle | {tp} | {calibration.error:.3f} | {calibration.scale:.2f} |"
    assert rows["bike"] == "| bike | 0 | — | — |"


def test_the_pr_plot_draws_the_interpolated_precision_that_ap_averages(rng):
    """The plot drew the raw precision joined point to point (dipping to 0.5 between two true positives
    where AP counts 0.667); its docstring said the step curve of interpolated precision."""
    x, y = interpolated_steps(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3]))
    np.testing.assert_allclose(x, [0, 0.5, 0.5, 0.5, 0.5, 1.0])
    np.testing.assert_allclose(y, [1, 1, 2 / 3, 2 / 3, 2 / 3, 2 / 3])
    assert interpolated_steps(np.zeros(0), np.zeros(0))[0].size == 0
    grid = np.arange(1, 41) / 40.0
    for _ in range(200):
        n = int(rng.integers(1, 30))
        recall = np.sort(rng.choice(np.arange(1, 21) / 20.0, n))
        precision = rng.random(n)
        x, y = interpolated_steps(recall, precision)
        assert np.all(np.diff(y) <= 1e-12)  # never rises: an envelope

        # the step curve's value at each AP40 recall (slowly: the first segment that reaches it) is what
        # interpolated_ap averages
        ends = x[1::2]
        values = []
        for r in grid:
            reached = np.flatnonzero(ends >= r - 1e-9)
            values.append(float(y[2 * reached[0]]) if reached.size else 0.0)
        expected = interpolated_ap(precision, recall, 40)
        assert np.mean(values) == pytest.approx(expected, abs=1e-12)


def test_plots_are_pngs(tmp_path, rng):
    from PIL import Image

    pred, sigma, gt_corners = _laplace_boxes(rng, 50, 1.0, x0=45.0)
    result = evaluate([_gt(gt_corners)], [_det(pred, rng.random(50), sigma=sigma)])
    for path in (
        plot_calibration(result, tmp_path / "c" / "calibration.png"),
        plot_pr_curves(result, tmp_path / "pr.png"),
    ):
        image = np.asarray(Image.open(path).convert("RGB"))
        assert image.shape == (480, 480, 3)
        coloured = (np.abs(image.astype(int) - image.mean(axis=2, keepdims=True)) > 40).any(axis=2)
        assert coloured.sum() > 200  # the class curve was drawn, not only black axes


def test_modules_do_not_import_torch():
    code = (
        "import sys; import model_export.evaluation, model_export.kitti_results; "
        "assert 'torch' not in sys.modules, 'torch imported'; assert 'PIL' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parent)


# --------------------------------------------------------------------------------------------------
# KITTI result files


def test_result_files_round_trip(tmp_path, rng):
    calib = Calibration.canonical()
    n = 12
    distance, azimuth = rng.uniform(5, 60, n), rng.uniform(-0.6, 0.6, n)
    centres = np.column_stack([distance * np.cos(azimuth), distance * np.sin(azimuth)])
    corners = box_corners(
        centres, np.column_stack([rng.uniform(1, 5, n), rng.uniform(0.5, 2, n)]), rng.uniform(-3, 3, n)
    )
    det = _det(corners, rng.random(n), label=rng.integers(0, 3, n))
    path = write_kitti_results(tmp_path, "000007", det, calib)
    types = [line.split()[0] for line in path.read_text().splitlines()]
    assert types == [("Car", "Pedestrian", "Cyclist")[k] for k in det.label]
    back = read_kitti_results(tmp_path, {"000007": calib})["000007"]
    assert back.label.tolist() == det.label.tolist()
    np.testing.assert_allclose(back.score, det.score, rtol=1e-5)
    # Labels are written to 0.01 m and 0.01 rad: corners agree to a few centimetres (up to the
    # 180° ambiguity of rotation_y, which the IoU ignores).
    np.testing.assert_allclose(align_corners(back.corners, det.corners), det.corners, atol=0.05)
    # Default bottom on the road, default height per class.
    heights = np.array([TYPICAL_HEIGHT[("vehicle", "pedestrian", "bike")[k]] for k in det.label])
    np.testing.assert_allclose(back.center_z, -DEFAULT_MOUNTING_HEIGHT + heights / 2, atol=0.02)
    # No detections: an empty file, read back as no detections.
    write_kitti_results(tmp_path, "000008", FrameDetections.empty(), calib)
    assert (tmp_path / "000008.txt").read_text() == ""
    assert len(read_kitti_results(tmp_path, {"000007": calib, "000008": calib})["000008"]) == 0


def test_result_files_are_read_as_the_devkit_reads_them(tmp_path):
    calib = Calibration.canonical()
    det = _det([_box(10, 2), _box(20, -3)], [0.9, 0.4], label=np.array([0, 2]))
    path = write_kitti_results(tmp_path / "a", "000001", det, calib)
    exact = read_kitti_result_file(path, calib)
    # the devkit compares types ignoring case: lower-case lines were dropped, every class scoring 0
    lower = tmp_path / "lower.txt"
    lower.write_text(path.read_text().replace("Car", "car").replace("Cyclist", "CYCLIST"))
    read = read_kitti_result_file(lower, calib)
    assert read.label.tolist() == exact.label.tolist() == [0, 2]
    np.testing.assert_array_equal(read.corners, exact.corners)
    unknown = tmp_path / "unknown.txt"
    unknown.write_text(path.read_text().replace("Car", "Automobile"))
    with pytest.raises(DatasetError, match=r"unknown\.txt: line 1: type 'Automobile' is not one of KITTI's"):
        read_kitti_result_file(unknown, calib)
    # a 2D-only line (the devkit's -1 -1 -1 -1000 -1000 -1000 -10): one line naming the file, no traceback
    flat = tmp_path / "flat.txt"
    flat.write_text(path.read_text() + "Car -1 -1 -10 100 100 200 200 -1 -1 -1 -1000 -1000 -1000 -10 0.5\n")
    with pytest.raises(DatasetError, match=r"flat\.txt: line 3: .*non-negative"):
        read_kitti_result_file(flat, calib)


def test_detections_to_boxes_uses_given_bottom_and_height():
    det = _det([_box(10, 2, heading=0.3)], [0.5], label=np.array([1]))
    (box,) = detections_to_boxes(det, z_bottom=np.array([-1.5]), height=2.0)
    assert box.bottom_z == pytest.approx(-1.5) and box.size[2] == pytest.approx(2.0)
    np.testing.assert_allclose(box.corners_bev(), det.corners[0], atol=1e-12)
    assert detections_to_boxes(FrameDetections.empty()) == []
    with pytest.raises(ValueError, match="z_bottom"):
        detections_to_boxes(det, z_bottom=np.array([1.0, 2.0]))


def _write_gt_as_results(frames, out_dir: Path, shift_y: float = 0.0) -> None:
    for frame in frames:
        objects = [o for o in frame.objects if o.cls is not None]
        gt = GroundTruth.from_kitti_frame(frame)
        keep = gt.label >= 0
        corners = gt.corners[keep] + np.array([0.0, shift_y])
        det = FrameDetections(corners=corners, label=gt.label[keep], score=np.ones(int(keep.sum())))
        write_kitti_results(
            out_dir,
            frame.frame_id,
            det,
            frame.calib,
            z_bottom=np.array([o.box.bottom_z for o in objects]),
            height=np.array([o.box.size[2] for o in objects]),
        )


@pytest.mark.kitti
def test_real_frames_ground_truth_as_results(kitti_dir, tmp_path):
    dataset = KittiDataset(kitti_dir)
    frames = list(dataset)
    gts = [GroundTruth.from_kitti_frame(f) for f in frames]
    present = {
        CONFIG.class_names[k]
        for g in gts
        for k, n in zip(g.label, g.num_points, strict=True)
        if k >= 0 and n > 0
    }
    assert present == {"vehicle", "pedestrian", "bike"}
    _write_gt_as_results(frames, tmp_path / "exact")
    read = read_kitti_results(tmp_path / "exact", dataset.calib_dir)
    result = evaluate(gts, [read[f.frame_id] for f in frames])
    for name in present:
        metric = result.get(name)
        assert metric.num_gt > 0 and (metric.ap40, metric.ap11, metric.num_fp) == (1.0, 1.0, 0), name
    # 0.5 m sideways: a car's IoU falls to ~(w − 0.5)/(w + 0.5) < 0.7.
    _write_gt_as_results(frames, tmp_path / "shifted", shift_y=0.5)
    read = read_kitti_results(tmp_path / "shifted", dataset.calib_dir)
    shifted = evaluate(gts, [read[f.frame_id] for f in frames])
    assert shifted.get("vehicle").ap40 < 1.0
    # Frame 000001 has DontCare regions; its ground truth carries them.
    assert len(gts[1].regions) == 4


@pytest.mark.kitti
def test_cli_evaluate(kitti_dir, tmp_path, capsys):
    dataset = KittiDataset(kitti_dir)
    _write_gt_as_results(list(dataset)[:2], tmp_path / "results")  # frame 000002 has no result file
    parser = argparse.ArgumentParser()
    add_evaluate_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "m" / "metrics.json"
    args = parser.parse_args(
        [
            "evaluate",
            "--detections",
            str(tmp_path / "results"),
            "--data",
            str(kitti_dir),
            "--out",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
        ]
    )
    assert args.handler(args) == 0
    captured = capsys.readouterr()
    assert "| class (IoU) | 0–70 m | 0–30 m | 30–50 m | 50–70 m |" in captured.out
    assert "1 frame(s) have no result file" in captured.err
    assert "| vehicle | 0 | — | — |" in captured.out  # KITTI result files carry no σ to calibrate
    data = json.loads(out.read_text())
    assert data["num_frames"] == 3 and data["frames_without_results"] == 1
    assert data["levels"]["all"]["pedestrian"]["0-70"]["ap40"] == 1.0
    # Frame 000002's car is missed: vehicle recall < 1.
    assert data["levels"]["all"]["vehicle"]["0-70"]["recall"] < 1.0
    assert (tmp_path / "plots" / "pr_curves.png").is_file()
    args = parser.parse_args(
        [
            "evaluate",
            "--detections",
            str(tmp_path / "results"),
            "--data",
            str(kitti_dir),
            "--out",
            str(out),
            "--frames",
            "1",
            "--no-difficulty",
        ]
    )
    assert args.handler(args) == 0
    data = json.loads(out.read_text())
    assert data["num_frames"] == 1 and set(data["levels"]) == {"all"}
    capsys.readouterr()
    more = ["evaluate", "--detections", str(tmp_path / "results"), "--data", str(kitti_dir)]
    args = parser.parse_args([*more, "--out", str(out), "--frames", "100"])
    assert args.handler(args) == 0
    assert json.loads(out.read_text())["num_frames"] == 3
    assert "has 3 frame(s), fewer than --frames 100: scoring those" in capsys.readouterr().err


def test_recall_reaching_a_grid_point_counts_it():
    # 3 of 10 found at precision 1: recall 3/10 must reach r = 0.3, which np.linspace(0, 1, 11) gives
    # as 0.30000000000000004. AP@11 = r ∈ {0, .1, .2, .3} = 4/11; AP@40 = k ≤ 12 = 12/40.
    precision, recall, _ = precision_recall_curve(np.ones(3), np.ones(3, bool), 10)
    assert interpolated_ap(precision, recall, 11) == pytest.approx(4 / 11, abs=1e-12)
    assert interpolated_ap(precision, recall, 40) == pytest.approx(12 / 40, abs=1e-12)


def _synthetic_layout(root: Path) -> tuple[list[Box3D], Calibration]:
    """One KITTI-layout frame: a car (with points), a pedestrian under a DontCare region, a tram."""
    calib = Calibration.canonical()
    boxes = [
        Box3D(center=(15.0, -2.0, -0.9), size=(4.0, 1.7, 1.6), heading=0.2),
        Box3D(center=(12.0, 4.0, -0.85), size=(0.8, 0.7, 1.75), heading=0.0),
        Box3D(center=(30.0, 8.0, -0.2), size=(12.0, 2.6, 3.0), heading=0.0),
    ]
    labels = [box_to_label(b, t, calib) for b, t in zip(boxes, ("Car", "Pedestrian", "Tram"), strict=True)]
    (u, v), _ = calib.project_velo(boxes[1].center)
    labels.append(
        LabelObject(
            type="DontCare",
            truncated=-1,
            occluded=-1,
            alpha=-10,
            bbox=np.array([u - 30, v - 30, u + 30, v + 30]),
            h=-1,
            w=-1,
            l=-1,
            location=np.full(3, -1000.0),
            rotation_y=-10,
        )
    )
    rng = np.random.default_rng(5)
    points = [rng.uniform(-0.4, 0.4, (25, 3)) * [b.size[0], b.size[1], b.size[2]] + b.center for b in boxes]
    xyz = np.concatenate([*points, rng.uniform(-50, 50, (100, 3))])
    sweep = Sweep(points=np.column_stack([xyz, np.full(len(xyz), 0.5)]).astype(np.float32))
    write_frame(root / "training", "000000", sweep, calib, labels)
    return boxes, calib


def test_ground_truth_from_kitti_frame(tmp_path):
    boxes, _ = _synthetic_layout(tmp_path)
    frame = KittiDataset(tmp_path).load_frame("000000")
    gt = GroundTruth.from_kitti_frame(frame)
    assert gt.label.tolist() == [0, 1, -1]
    assert gt.ignored.tolist() == [
        False,
        True,
        True,
    ]  # the pedestrian is in the DontCare region, the tram a type
    assert gt.num_points.tolist() == [o.num_points for o in frame.objects] and (gt.num_points >= 20).all()
    np.testing.assert_allclose(gt.corners, [b.corners_bev() for b in boxes], atol=0.02)
    assert gt.regions is not None and len(gt.regions) == 1
    vehicle_only = GroundTruth.from_kitti_frame(frame, class_names=("vehicle",))
    assert vehicle_only.label.tolist() == [0, -1, -1] and vehicle_only.ignored.tolist() == [False, True, True]


def test_cli_evaluate_on_a_synthetic_layout(tmp_path, capsys):
    boxes, calib = _synthetic_layout(tmp_path)
    # The car found, and a false positive on the tram's and the pedestrian's spot (both neither).
    det = _det(
        [boxes[0].corners_bev(), boxes[2].corners_bev(), boxes[1].corners_bev()],
        [0.9, 0.8, 0.7],
        label=np.array([0, 0, 1]),
    )
    write_kitti_results(tmp_path / "results", "000000", det, calib)
    out = tmp_path / "metrics.json"
    from service.cli import main  # through the real `lasernet` entry point

    assert (
        main(
            [
                "evaluate",
                "--detections",
                str(tmp_path / "results"),
                "--data",
                str(tmp_path),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    vehicle = data["levels"]["all"]["vehicle"]["0-70"]
    assert (vehicle["ap40"], vehicle["num_tp"], vehicle["num_fp"]) == (1.0, 1, 0)
    assert data["levels"]["all"]["pedestrian"]["0-70"]["num_fp"] == 0
    captured = capsys.readouterr()
    assert "| vehicle (0.7) | 100.00 | 100.00 | — | — |" in captured.out
    # the car at 0.9 is every vehicle there is: all four operating points keep it; the pedestrian under
    # the DontCare region does not count, so that class has none, and its floor is none (0)
    assert "| vehicle (0.7) | " + " | ".join(["score ≥ 0.9: P 1.00, R 1.00"] * 4) + " |" in captured.out
    assert "| pedestrian (0.5) | — | — | — | — |" in captured.out
    assert "class_min_scores=[0.9,0,0]" in captured.out
    best = data["operating_points"]["vehicle"]["best_f1"]
    assert (best["min_score"], best["precision"], best["recall"], best["num_tp"]) == (0.9, 1.0, 1.0, 1)
    assert data["operating_points"]["pedestrian"] == {k: None for k in data["operating_points"]["vehicle"]}
    # Progress in a log (not a terminal): whole lines, the last one the total.
    assert [line.split(",")[0] for line in captured.err.splitlines()] == ["evaluate: 1/1 frames"]

    # Paths that cannot be written are refused before a frame is scored, each in one line.
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    base = ["evaluate", "--detections", str(tmp_path / "results"), "--data", str(tmp_path)]
    for flags, message in (
        (["--out", str(tmp_path)], "is a directory; name the metrics file"),
        (["--out", str(out), "--plots", str(a_file)], "--plots " + str(a_file) + " is a file"),
        (["--data", str(a_file), "--out", str(out)], "is a file, not a KITTI root folder"),
        # two outputs at one path: the second written took the first's place after the scoring
        (["--out", str(tmp_path / "p"), "--plots", str(tmp_path / "p")], "is also --plots"),
        (["--out", str(tmp_path / "p" / "pr_curves.png"), "--plots", str(tmp_path / "p")], "a file --plots"),
        # the metrics in place of a result file scored, or of a label file (exit 0 before, the input gone)
        (["--out", str(tmp_path / "results" / "000000.txt")], "is inside --detections"),
        (["--out", str(tmp_path / "training" / "label_2" / "000000.txt")], "is inside the data's"),
        # under a file: named by the flag (the folder's mkdir said "File exists: a-file", then "Not a
        # directory" after the scoring)
        (["--out", str(a_file / "m.json")], f"--out {a_file / 'm.json'}: the folder {a_file} is a file"),
        (["--out", str(out), "--plots", str(a_file / "p")], "--plots " + str(a_file / "p")),
    ):
        assert main(base + flags) == 2
        err = capsys.readouterr().err
        assert message in err and "frames" not in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "results" / "000000.txt").read_text().startswith("Car ")  # the inputs are whole
    # a folder holding none of the frames' result files (the devkit's results/<name>/ with them in data/)
    (tmp_path / "empty").mkdir()
    empty = ["evaluate", "--detections", str(tmp_path / "empty"), "--data", str(tmp_path), "--out", str(out)]
    assert main(empty) == 2
    assert "none of the 1 frames has a result file" in capsys.readouterr().err
    # a frame without a label file would be scored as one without objects: refused, naming it
    (tmp_path / "training" / "label_2" / "000000.txt").rename(tmp_path / "label.txt")
    assert main([*base, "--out", str(out)]) == 2
    assert "1 of the 1 frames scored have no label file (first: 000000)" in capsys.readouterr().err
    (tmp_path / "label.txt").rename(tmp_path / "training" / "label_2" / "000000.txt")


def test_cli_evaluate_scores_a_model_of_other_classes_in_its_own_order(tmp_path, capsys, monkeypatch):
    """A model of (pedestrian, vehicle) is scored in that order, vehicles at IoU 0.7 and pedestrians at 0.5,
    its vehicle boxes against the vehicles (the classes by name, never by position); a class KITTI's
    labels have no name for is refused in one line."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    import torch

    from model_export.data.simulator import write_frames
    from model_export.export import export_onnx
    from model_export.network import LaserNet, LaserNetConfig
    from service.cli import main

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    data = write_frames(tmp_path / "sim", 2, seed=5, progress=False)

    def export(names: tuple[str, ...], path: Path) -> Path:
        torch.manual_seed(0)
        priors = {"vehicle": (4.0, 1.7), "pedestrian": (0.8, 0.66), "bike": (1.76, 0.6)}
        config = LaserNetConfig(
            channels=(4, 4, 8), extraction_blocks=1, aggregation_blocks=1, class_names=names,
            components_per_class=tuple(3 if n == "vehicle" else 1 for n in names),
            size_priors=tuple(priors.get(n, (1.0, 1.0)) for n in names),
        )  # fmt: skip
        export_onnx(LaserNet(config).eval(), path)
        return path

    model = export(("pedestrian", "vehicle"), tmp_path / "pv.onnx")
    out = tmp_path / "pv.json"
    assert main(["evaluate", "--model", str(model), "--data", str(data), "--out", str(out)]) == 0
    metrics = json.loads(out.read_text())
    assert metrics["config"]["class_names"] == ["pedestrian", "vehicle"]
    assert metrics["config"]["iou_thresholds"] == [0.5, 0.7]
    default = tmp_path / "default.json"
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(export_tiny_default(tmp_path)),
                "--data",
                str(data),
                "--out",
                str(default),
            ]
        )
        == 0
    )
    truth = json.loads(default.read_text())["levels"]["all"]
    for name in ("pedestrian", "vehicle"):  # the same objects counted under the same names
        assert metrics["levels"]["all"][name]["0-70"]["num_gt"] == truth[name]["0-70"]["num_gt"]
    capsys.readouterr()
    odd = export(("vehicle", "truck"), tmp_path / "vt.onnx")
    assert (
        main(["evaluate", "--model", str(odd), "--data", str(data), "--out", str(tmp_path / "vt.json")]) == 2
    )
    err = capsys.readouterr().err
    assert "detects truck, which KITTI's labels do not map to" in err and len(err.strip().splitlines()) == 1


def export_tiny_default(tmp_path: Path) -> Path:
    from tests.model_fixtures import export_tiny

    return export_tiny(tmp_path / "tiny-default.onnx")


def test_cli_evaluate_a_mean_only_model_has_no_calibration_and_leaves_no_stale_plot(
    tmp_path, capsys, monkeypatch
):
    """A mean-only network predicts no σ (a constant 1 m): no calibration is scored, printed or plotted,
    and a calibration.png an earlier run left in --plots goes (it sat beside metrics without one). A
    front model scored --region around without --surround is warned about."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.data.simulator import write_frames
    from model_export.export import export_onnx
    from service.cli import main
    from tests.model_fixtures import tiny_model

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    model = tmp_path / "mean-only.onnx"
    export_onnx(tiny_model(0, predict_sigma=False, foreground=0.03), model)
    data = write_frames(tmp_path / "sim", 2, seed=5, progress=False)
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "calibration.png").write_bytes(b"an earlier run's")
    out = tmp_path / "m.json"
    args = ["evaluate", "--model", str(model), "--data", str(data), "--out", str(out), "--plots", str(plots)]
    assert main(args) == 0
    metrics = json.loads(out.read_text())
    assert sum(c["num_boxes"] for c in metrics["calibration"].values()) == 0
    assert (plots / "pr_curves.png").is_file() and not (plots / "calibration.png").exists()
    # the detections scored carry no σ (they carried the constant 1 m into the calibration before)
    from model_export.data.kitti import KittiDataset
    from model_export.kitti_results import _model_source
    from service.detector import Detector, DetectorSettings

    frame = KittiDataset(data).load_frame("000000")
    source, _ = _model_source(Detector(model, settings=DetectorSettings(warmup=False)))
    found = source(frame)
    assert len(found.score) > 0 and found.sigma is None
    capsys.readouterr()
    full = write_frames(tmp_path / "sim-full", 2, seed=5, fov="full", progress=False)
    around = ["evaluate", "--model", str(model), "--data", str(full), "--out", str(out), "--region", "around"]
    assert main(around) == 0
    assert "--region around with a model of the front 90° and no --surround" in capsys.readouterr().err


def test_cli_evaluate_a_model_on_simulated_frames(tmp_path, capsys, monkeypatch):
    """`--model` runs the Detector over every frame's sweep: the metrics carry σ, so the calibration is
    computed; `--kitti-results` writes the same detections as KITTI files, which score the same AP; and
    `--data sim-val` generates the named split on demand."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.data.simulator import write_frames
    from service.cli import main
    from tests.model_fixtures import export_tiny

    # The built-in scene statistics, so the frames (and what the tiny model finds in them) do not depend
    # on whether LASERNET_KITTI_STATS is set.
    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    model = export_tiny(tmp_path / "tiny.onnx")
    data = write_frames(tmp_path / "sim", 3, seed=5, progress=False)
    out, results = tmp_path / "model.json", tmp_path / "results"
    args = ["evaluate", "--model", str(model), "--data", str(data), "--out", str(out)]
    assert main([*args, "--kitti-results", str(results)]) == 0
    by_model = json.loads(out.read_text())
    assert by_model["num_frames"] == 3 and by_model["detections"] == str(model)
    assert sorted(p.name for p in results.iterdir()) == ["000000.txt", "000001.txt", "000002.txt"]
    vehicle = by_model["levels"]["all"]["vehicle"]["0-70"]
    assert vehicle["num_gt"] > 0
    assert sum(len(p.read_text().splitlines()) for p in results.iterdir()) > 0  # the model found something
    # Every true positive of a σ-carrying detector enters the calibration.
    tps = sum(by_model["levels"]["all"][c]["0-70"]["num_tp"] for c in ("vehicle", "pedestrian", "bike"))
    assert sum(c["num_boxes"] for c in by_model["calibration"].values()) == tps

    assert (
        main(
            ["evaluate", "--detections", str(results), "--data", str(data), "--out", str(tmp_path / "f.json")]
        )
        == 0
    )
    by_files = json.loads((tmp_path / "f.json").read_text())
    # Result files round the boxes to centimetres: the counts agree, AP to rounding.
    assert by_files["levels"]["all"]["vehicle"]["0-70"]["num_gt"] == vehicle["num_gt"]
    assert by_files["levels"]["all"]["vehicle"]["0-70"]["ap40"] == pytest.approx(vehicle["ap40"], abs=0.02)

    assert (
        main(
            [
                "evaluate",
                "--detections",
                str(results),
                "--data",
                str(data),
                "--out",
                str(out),
                "--kitti-results",
                "x",
            ]
        )
        == 2
    )
    assert "needs --model" in capsys.readouterr().err
    # --out and --kitti-results at one path: the results folder took the metrics file's place
    same = tmp_path / "same"
    both = ["--out", str(same), "--kitti-results", str(same)]
    assert main(["evaluate", "--model", str(model), "--data", str(data), *both]) == 2
    assert "is also --kitti-results" in capsys.readouterr().err and not same.exists()
    # the model is opened before a split is generated: a missing one fails at once, nothing simulated
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    missing = ["evaluate", "--model", str(tmp_path / "none.onnx"), "--data", "sim-dev", "--frames", "2"]
    assert main([*missing, "--out", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "simulate" not in err and not (tmp_path / "cache").exists()
    flip = ["evaluate", "--data", str(data), "--out", str(tmp_path / "flip.json"), "--flip-average"]
    assert main([*flip, "--detections", str(results)]) == 2
    assert "--flip-average needs --model" in capsys.readouterr().err
    # flip averaging: the Detector with DetectorSettings(flip_average=True) scores the frames, and says so
    assert main([*flip, "--model", str(model)]) == 0
    flipped = json.loads((tmp_path / "flip.json").read_text())
    assert flipped["flip_average"] is True and by_model["flip_average"] is False
    from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
    from service.detector import Detector, DetectorSettings

    detector = Detector(model, settings=DetectorSettings(flip_average=True))
    dataset = KittiDataset(data)
    frames = [dataset.load_frame(i) for i in dataset.frame_ids]
    names = detector.metadata.class_names
    expected = evaluate(
        [GroundTruth.from_kitti_frame(f, names) for f in frames],
        [FrameDetections.from_detections(detector.detect(f.sweep).detections, names) for f in frames],
        EvalConfig(),
    ).get("vehicle")
    assert flipped["levels"]["all"]["vehicle"]["0-70"]["ap40"] == pytest.approx(expected.ap40, abs=1e-9)
    assert flipped["levels"]["all"]["vehicle"]["0-70"]["num_tp"] == expected.num_tp
    # a post-processing override for this evaluation: no pixel passes 0.999, so nothing is found
    strict = ["evaluate", "--data", str(data), "--out", str(tmp_path / "strict.json")]
    assert main([*strict, "--postprocess", "probability_threshold=0.999", "--detections", str(results)]) == 2
    assert "--postprocess needs --model" in capsys.readouterr().err
    assert main([*strict, "--model", str(model), "--postprocess", "probability_threshold=0.999"]) == 0
    none = json.loads((tmp_path / "strict.json").read_text())
    assert (
        none["postprocess_overrides"] == ["probability_threshold=0.999"]
        and by_model["postprocess_overrides"] == []
    )

    def found(metrics: dict) -> int:
        cells = [metrics["levels"]["all"][c]["0-70"] for c in ("vehicle", "pedestrian", "bike")]
        return sum(cell["num_tp"] + cell["num_fp"] for cell in cells)

    assert found(none) == 0 < found(by_model)

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    assert (
        main(["evaluate", "--model", str(model), "--data", "sim-val", "--frames", "2", "--out", str(out)])
        == 0
    )
    assert json.loads(out.read_text())["num_frames"] == 2
    assert any((tmp_path / "cache").iterdir())


def test_kitti_results_appear_whole_or_not_at_all(tmp_path, capsys, monkeypatch):
    """A run that fails part way (a corrupt sweep at the second frame) leaves no result files, neither in
    the named folder nor beside it: the devkit would score a partial folder as the whole run. A folder
    holding files already is refused before any frame is scored; an empty one is filled."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.data.simulator import write_frames
    from service.cli import main
    from tests.model_fixtures import export_tiny

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    model = export_tiny(tmp_path / "tiny.onnx")
    data = write_frames(tmp_path / "sim", 3, seed=5, progress=False)
    base = ["evaluate", "--model", str(model), "--data", str(data), "--out", str(tmp_path / "m.json")]
    sweep = data / "velodyne" / "000001.bin"
    good = sweep.read_bytes()
    sweep.write_bytes(good[:15])  # not a whole point
    out = tmp_path / "out" / "results"
    assert main([*base, "--kitti-results", str(out)]) != 0
    assert "000001" in capsys.readouterr().err
    assert list((tmp_path / "out").iterdir()) == [] and not (tmp_path / "m.json").exists()

    sweep.write_bytes(good)
    out.mkdir()
    (out / "000000.txt").write_text("")  # an earlier run's
    assert main([*base, "--kitti-results", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err
    (out / "000000.txt").unlink()
    assert main([*base, "--kitti-results", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["000000.txt", "000001.txt", "000002.txt"]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["results"]
    # the folder may hold the run's own metrics; "." is the working folder, filled in place
    both = tmp_path / "both"
    args = ["evaluate", "--model", str(model), "--data", str(data), "--kitti-results", str(both)]
    assert main([*args, "--out", str(both / "metrics.json")]) == 0
    names = ["000000.txt", "000001.txt", "000002.txt"]
    assert sorted(p.name for p in both.iterdir()) == [*names, "metrics.json"]
    # but not as a frame's result file: the frames' files moved over it, the metrics lost and exit 0
    clash = tmp_path / "clash"
    assert main([*args[:-1], str(clash), "--out", str(clash / "000001.txt")]) == 2
    assert "result file of frame 000001" in capsys.readouterr().err and not list(clash.glob("*"))
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    args = ["evaluate", "--model", str(model), "--data", str(data), "--kitti-results", "."]
    assert main([*args, "--out", str(tmp_path / "here.json")]) == 0
    assert sorted(p.name for p in here.iterdir()) == names
    assert not list(tmp_path.glob(".*.partial"))


def test_cli_evaluate_all_around_with_surround(tmp_path, capsys, monkeypatch):
    """`--region around` scores the 360° (sim-val cast all around), `--surround` runs the model on each
    quarter: the metrics are those of the surround Detector's detections against every object, and say
    so; without `--surround` the front model misses what lies behind."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    import math

    from model_export.data.simulator import SIM_VAL, ensure_sim_val
    from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
    from service.cli import main
    from service.detector import Detector, DetectorSettings
    from tests.model_fixtures import export_tiny

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    model = export_tiny(tmp_path / "tiny.onnx")
    base = ["evaluate", "--model", str(model), "--data", "sim-val", "--frames", "2", "--no-difficulty"]
    out, plain_out = tmp_path / "around.json", tmp_path / "plain.json"
    assert main([*base, "--region", "around", "--surround", "--out", str(out)]) == 0
    assert main([*base, "--region", "around", "--out", str(plain_out)]) == 0
    # KITTI's levels need a box in camera 2's image: all around, "hard" scored the camera's objects against
    # every false positive in 360°; only level all is scored, and said so
    capsys.readouterr()
    levels = tmp_path / "levels.json"
    assert main([*base[:-1], "--region", "around", "--surround", "--out", str(levels)]) == 0
    assert "--region around scores level all only" in capsys.readouterr().err
    assert set(json.loads(levels.read_text())["levels"]) == {"all"}
    around, plain = json.loads(out.read_text()), json.loads(plain_out.read_text())
    assert (around["surround"], around["region"], plain["surround"]) == (True, "around", False)
    assert around["config"]["half_fov_deg"] == pytest.approx(180.0)

    detector = Detector(model, settings=DetectorSettings(surround=True))
    dataset = KittiDataset(ensure_sim_val(frames=2, split=SIM_VAL, fov="full", progress=False))
    frames = [dataset.load_frame(i) for i in dataset.frame_ids]
    names = detector.metadata.class_names
    expected = evaluate(
        [GroundTruth.from_kitti_frame(f, names) for f in frames],
        [FrameDetections.from_detections(detector.detect(f.sweep).detections, names) for f in frames],
        EvalConfig.for_classes(names, difficulty=False, half_fov=math.pi),
    )
    for name in names:
        cell = around["levels"]["all"][name]["0-70"]
        assert (cell["num_gt"], cell["num_tp"], cell["num_fp"]) == (
            expected.get(name).num_gt, expected.get(name).num_tp, expected.get(name).num_fp
        )  # fmt: skip
    vehicles = [m["levels"]["all"]["vehicle"]["0-70"] for m in (around, plain)]
    assert vehicles[0]["num_gt"] == vehicles[1]["num_gt"] > 0  # the same objects, all around
    assert vehicles[0]["num_tp"] + vehicles[0]["num_fp"] > vehicles[1]["num_tp"] + vehicles[1]["num_fp"]
    assert (
        main(
            ["evaluate", "--detections", str(tmp_path), "--data", "sim-val", "--surround", "--out", "x.json"]
        )
        == 2
    )
    assert "--surround needs --model" in capsys.readouterr().err
    # a folder simulated over the front only: every detection beyond it counted as false
    front = ensure_sim_val(frames=2, split=SIM_VAL, fov="front", progress=False)
    front_run = ["evaluate", "--model", str(model), "--data", str(front), "--region", "around", "--surround"]
    assert main([*front_run, "--out", str(tmp_path / "front.json")]) == 2
    assert "simulated over the front 90° only" in capsys.readouterr().err
    assert not (tmp_path / "front.json").exists()
    # the 360° folder without its meta.json reads as real KITTI, labelled in camera 2's view: "around" scored
    # about that view (vehicles counted 251 → 47 on ten frames), unsaid; refused, and --labels all says
    import shutil

    copy = tmp_path / "around360"
    shutil.copytree(ensure_sim_val(frames=2, split=SIM_VAL, fov="full", progress=False), copy)
    (copy / "meta.json").unlink()
    copy_run = ["evaluate", "--model", str(model), "--data", str(copy), "--region", "around", "--surround"]
    capsys.readouterr()
    assert main([*copy_run, "--no-difficulty", "--out", str(tmp_path / "copy.json")]) == 2
    err = capsys.readouterr().err
    assert "are taken as camera 2's view only" in err and "pass --labels all" in err
    assert not (tmp_path / "copy.json").exists()
    assert main([*copy_run, "--no-difficulty", "--labels", "all", "--out", str(tmp_path / "copy.json")]) == 0
    copied = json.loads((tmp_path / "copy.json").read_text())
    assert (copied["labels"], around["labels"]) == ("all", "all")
    assert copied["levels"]["all"]["vehicle"]["0-70"] == around["levels"]["all"]["vehicle"]["0-70"]
    # a folder named as a generated split: it was ignored for the split, unsaid
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sim-val").mkdir()
    assert main([*base, "--out", str(tmp_path / "amb.json")]) == 2
    assert "a folder of that name is here too: give the folder as ./sim-val" in capsys.readouterr().err


def test_score_floors_at_a_curve_threshold_keep_what_the_curve_counts(tmp_path, monkeypatch, capsys):
    """What the operating points promise: the runtime's per-class score floors (``class_min_scores``,
    through ``--postprocess``) set to a threshold of the curve give exactly that point's true and false
    positives, while the detection cap does not bind."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.data.simulator import write_frames
    from service.cli import main
    from tests.model_fixtures import export_tiny

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    model = export_tiny(tmp_path / "tiny.onnx")
    data = write_frames(tmp_path / "sim", 3, seed=5, progress=False)
    base = ["evaluate", "--model", str(model), "--data", str(data), "--no-difficulty"]
    uncapped = "max_detections=null"
    assert main([*base, "--out", str(tmp_path / "all.json"), "--postprocess", uncapped]) == 0
    # the suggested floors line: none when no class has a best F1 (the tiny model's boxes are all false)
    printed = capsys.readouterr().out
    points = json.loads((tmp_path / "all.json").read_text())["operating_points"]
    if all(p["best_f1"] is None for p in points.values()):
        assert "no class has a true positive at any threshold: no floor to suggest" in printed
    else:
        assert "best-F1 floors as a post-processing override: class_min_scores=[" in printed
    full = json.loads((tmp_path / "all.json").read_text())["levels"]["all"]
    names = ("vehicle", "pedestrian", "bike")
    # a threshold in the middle of each class's curve (none where the class has no detection)
    middle = {c: len(full[c]["0-70"].get("threshold_curve", [])) // 2 for c in names}
    floors = [
        full[c]["0-70"]["threshold_curve"][middle[c]] if full[c]["0-70"]["threshold_curve"] else 0.0
        for c in names
    ]
    assert any(full[c]["0-70"]["threshold_curve"] for c in names)
    item = "class_min_scores=" + json.dumps(floors)
    assert (
        main(
            [*base, "--out", str(tmp_path / "floored.json"), "--postprocess", uncapped, "--postprocess", item]
        )
        == 0
    )
    floored = json.loads((tmp_path / "floored.json").read_text())["levels"]["all"]
    for c in names:
        curve = full[c]["0-70"]
        if not curve["threshold_curve"]:
            continue
        cell = floored[c]["0-70"]
        assert (cell["num_tp"], cell["num_fp"]) == (
            curve["tp_curve"][middle[c]],
            curve["fp_curve"][middle[c]],
        ), c
        assert (
            cell["num_tp"] + cell["num_fp"] < curve["num_tp"] + curve["num_fp"]
            or middle[c] == len(curve["threshold_curve"]) - 1
        )
