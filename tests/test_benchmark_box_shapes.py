"""`benchmarks/box_shapes.py`'s per-object point statistics (BENCHMARKS.md "Corner symmetry") against
network outputs built so that every figure is known, and empty input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.boxes import box_corners
from tests.benchmark_scripts import benchmark_script

C, K, H, W = 3, 3, 2, 6


@pytest.fixture(scope="module")
def shapes():
    with benchmark_script("box_shapes") as module:
        yield module


def test_statistics_of_outputs_made_to_measure(shapes):
    gt = box_corners(
        np.array([[20.0, 0.0], [10.0, 2.0], [30.0, 0.0]]),
        np.array([[4.0, 2.0], [0.8, 0.6], [4.0, 2.0]]),
        np.array([0.0, 0.5, 0.0]),
    )
    labels = np.zeros((H, W), np.int64)
    index = np.full((H, W), -1)
    labels[0, :3], index[0, :3] = 1, 0  # three vehicle pixels
    labels[1, :2], index[1, :2] = 2, 1  # two pedestrian pixels
    labels[1, 5], index[1, 5] = 0, 2  # object 2's only pixel is ignored: no row
    probs = np.full((C + 1, H, W), 0.25)
    probs[:, 0, :3] = np.array([0.1, 0.6, 0.2, 0.1])[:, None]  # the vehicle wins its pixels
    probs[:, 1, 0] = [0.5, 0.1, 0.3, 0.1]  # pedestrian pixel 0: background wins, P(ped) 0.3
    probs[:, 1, 1] = [0.2, 0.1, 0.6, 0.1]  # pedestrian pixel 1: pedestrian wins
    corners = np.zeros((C, K, 8, H, W))
    weights = np.zeros((C, K, H, W))
    weights[0, 2] = 1.0  # vehicle pixels read component 2
    log_sigma = np.zeros((C, K, H, W))
    log_sigma[0, 0] = -5.0  # a confident box in a component not chosen must not enter the fusion
    # vehicle: half length, true width, shifted 1 m in x, 10° turned, at every pixel
    corners[0, 2, :, 0, :3] = box_corners([21.0, 0.0], [2.0, 2.0], math.radians(10)).reshape(8)[:, None]
    corners[0, 0, :, 0, :3] = gt[0].reshape(8)[:, None]  # the exact box in a component not chosen
    # pedestrian: pixel 0 exact but turned 180° (0° modulo 180°), pixel 1 twice the size
    corners[1, 0, :, 1, 0] = box_corners([10.0, 2.0], [0.8, 0.6], 0.5 + math.pi).reshape(8)
    corners[1, 0, :, 1, 1] = box_corners([10.0, 2.0], [1.6, 1.2], 0.5).reshape(8)
    weights[1, 0] = 1.0
    rows = shapes.object_rows(
        probs, corners, log_sigma, weights, labels, index, gt, np.array([True, True, True])
    )
    assert rows.shape == (2, len(shapes.COLUMNS))
    vehicle, ped = rows
    np.testing.assert_allclose(vehicle[:4], [0, 3, 0.6, 1.0])
    np.testing.assert_allclose(vehicle[4:8], [0.5, 1.0, 1.0, 10.0], atol=1e-9)
    assert 0.0 < vehicle[8] < 0.5
    np.testing.assert_allclose(ped[:4], [1, 2, 0.45, 0.5])
    np.testing.assert_allclose(ped[4:8], [1.5, 1.5, 0.0, 0.0], atol=1e-9)  # medians of (1, 2)
    assert ped[8] == pytest.approx(1.0)
    # fusion in the corners' own order: the vehicle's identical boxes fuse to themselves; the pedestrian's
    # 180°-turned exact box and its twice-sized one average corner by corner to half the size
    np.testing.assert_allclose(vehicle[9:], [0.5, 1.0], atol=1e-9)
    np.testing.assert_allclose(ped[9:], [0.5, 0.5], atol=1e-9)
    # with weights 1/σ²: the twice-sized box 9 times as sure gives (9 · 2 − 1) / 10 = 1.7 of the size
    sure = log_sigma.copy()
    sure[1, 0, 1, 0], sure[1, 0, 1, 1] = 0.0, -math.log(3.0)
    weighted = shapes.object_rows(probs, corners, sure, weights, labels, index, gt, np.ones(3, bool))
    np.testing.assert_allclose(weighted[1, 9:], [1.7, 1.7], atol=1e-9)
    # an object left out by the region mask gets no row
    only = shapes.object_rows(
        probs, corners, log_sigma, weights, labels, index, gt, np.array([False, True, False])
    )
    np.testing.assert_array_equal(only, rows[1:])


def test_the_fusion_keeps_the_components_apart_as_the_runtime_does(shapes):
    # One car, exact in both of two components: half its pixels prefer the 0° one, half the 180° one, whose
    # corners are numbered from the other end. Averaged together the corners cancel (a box of size 0);
    # the runtime fuses each component on its own, and ranks the surer one first.
    gt = box_corners(np.array([[20.0, 0.0]]), np.array([[4.0, 2.0]]), np.array([0.0]))
    labels = np.zeros((H, W), np.int64)
    index = np.full((H, W), -1)
    labels[0, :4], index[0, :4] = 1, 0
    probs = np.full((C + 1, H, W), 0.25)
    corners = np.zeros((C, K, 8, H, W))
    corners[0, 0, :, 0, :4] = gt[0].reshape(8)[:, None]
    corners[0, 1, :, 0, :4] = box_corners([20.0, 0.0], [4.0, 2.0], math.pi).reshape(8)[:, None]
    weights = np.zeros((C, K, H, W))
    weights[0, 0, 0, :2], weights[0, 1, 0, :2] = 0.9, 0.1
    weights[0, 0, 0, 2:4], weights[0, 1, 0, 2:4] = 0.2, 0.8
    log_sigma = np.zeros((C, K, H, W))
    log_sigma[0, 2] = -20.0  # a sure plane beyond K_c = 2 is never read
    row = shapes.object_rows(
        probs, corners, log_sigma, weights, labels, index, gt, np.ones(1, bool), components=(2, 1, 1)
    )
    np.testing.assert_allclose(row[0, 9:], [1.0, 1.0], atol=1e-9)


def test_no_objects(shapes):
    empty = shapes.object_rows(
        np.zeros((C + 1, H, W)),
        np.zeros((C, K, 8, H, W)),
        np.zeros((C, K, H, W)),
        np.zeros((C, K, H, W)),
        np.zeros((H, W), np.int64),
        np.full((H, W), -1),
        np.zeros((0, 4, 2)),
        np.zeros(0, bool),
    )
    assert empty.shape == (0, len(shapes.COLUMNS))


def test_object_table_lists_every_object_and_its_match(shapes):
    from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth

    corners = box_corners(np.array([[30.0, 0.0], [10.0, 2.0]]), np.array([[4.0, 2.0], [0.8, 0.6]]), 0.0)
    gt = GroundTruth(corners=corners, label=np.array([0, 1]), ignored=None, num_points=None, difficulty=None)
    found = box_corners(np.array([[30.5, 0.0], [31.0, 0.0]]), np.array([[3.0, 2.0], [4.0, 2.0]]), 0.0)
    dets = FrameDetections(corners=found, label=np.array([0, 0]), score=np.array([0.2, 0.7]))
    names = ("vehicle", "pedestrian", "bike")
    config = EvalConfig(class_names=names, difficulty=False)
    matched = tuple(shapes.matched_objects([gt], [dets], config, c) for c in range(3))
    errors = tuple(shapes.summarize(m) for m in matched)
    result = shapes.ModelShapes(names, np.zeros((0, 11)), matched, errors, (gt,), (dets,))
    lines = shapes.object_table("m", result, ["000042"]).splitlines()
    # the vehicle's best-scoring detection within 1.5 m is the 4 × 2 one 1 m off (IoU 3/5), the frame's first
    vehicle = "| 000042 | vehicle | 30.0 | 4.00 × 2.00 | 4.00 × 2.00 | 1.00 | 0.0° | 0.60 | 0.700 | 1 |"
    assert lines[-2] == vehicle
    assert lines[-1] == "| 000042 | pedestrian | 10.2 | 0.80 × 0.60 | — | — | — | — | — | — |"
