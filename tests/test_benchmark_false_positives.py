"""`benchmarks/false_positives.py`: the inside-or-near and footprint-distance tests against shapely, false
positives put in the category (and background ones on the surface) a frame built for it says, the counts
against `lasernet evaluate`'s on random frames, and a real run."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import shapely

from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
from service.boxes import box_corners
from tests.benchmark_scripts import BENCHMARKS, benchmark_script
from tests.eval_frames import random_eval_frame

NAMES = ("vehicle", "pedestrian", "bike")


@pytest.fixture(scope="module")
def fps():
    with benchmark_script("false_positives") as module:
        yield module


def test_near_or_inside_matches_shapely(fps, rng):
    corners = box_corners(
        rng.uniform(-10, 10, (7, 2)), rng.uniform(0.3, 6.0, (7, 2)), rng.uniform(-math.pi, math.pi, 7)
    )
    points = rng.uniform(-14, 14, (300, 2))
    got = fps.near_or_inside(points, corners, radius=1.5)
    for g, box in enumerate(corners):
        polygon = shapely.Polygon(box)
        centre = box.mean(axis=0)
        for p, point in enumerate(points):
            expected = polygon.covers(shapely.Point(point)) or np.hypot(*(point - centre)) < 1.5
            assert got[p, g] == expected, (p, g)
    assert got.any() and not got.all(), "the random points must fall both in and out"


def test_near_or_inside_empty(fps):
    assert fps.near_or_inside(np.zeros((0, 2)), np.zeros((3, 4, 2))).shape == (0, 3)
    assert fps.near_or_inside(np.zeros((4, 2)), np.zeros((0, 4, 2))).shape == (4, 0)


def test_footprint_distance_matches_shapely(fps, rng):
    g = 6
    center, size, yaw = rng.uniform(-10, 10, (g, 2)), rng.uniform(0.1, 8.0, (g, 2)), rng.uniform(-4, 4, g)
    points = rng.uniform(-14, 14, (200, 2))
    got = fps.footprint_distance(points, center, size, yaw)
    for k, box in enumerate(box_corners(center, size, yaw)):
        polygon = shapely.Polygon(box)
        expected = [polygon.distance(shapely.Point(point)) for point in points]
        np.testing.assert_allclose(got[:, k], expected, atol=1e-9)
    assert (got == 0).any() and (got > 0).any(), "the random points must fall both in and out"
    assert fps.footprint_distance(np.zeros((0, 2)), center, size, yaw).shape == (0, g)
    assert fps.footprint_distance(points, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)).shape == (200, 0)


def _scene():
    """A hand-built scene: a pole at (10, 3), a tree of crown radius 2 at (20, -5), a 30 × 10 m building
    at (40, 12), and one Misc object at (30, 0) (owner ids and parts do not matter to the test)."""
    from model_export.data.kitti import Box3D
    from model_export.data.raycast import Box, Cylinder, Ellipsoid, Solid
    from model_export.data.scene import SCENERY, Scene, SceneObject

    pole = Solid((Cylinder(10.0, 3.0, 0.1, 0.0, 4.0, 0.5),), (10.0, 3.0), (0.8, 0.8), 0.0, 0.0, 4.4, SCENERY)
    crown = Ellipsoid((20.0, -5.0, 3.0), (2.0, 2.0, 1.0), 0.0, 0.3)
    tree = Solid(
        (Cylinder(20.0, -5.0, 0.2, 0.0, 3.0, 0.3), crown), (20.0, -5.0), (4.0, 4.0), 0.0, 0.0, 4.0, SCENERY
    )
    building = Solid(
        (Box((40.0, 12.0, 5.0), (15.0, 5.0, 5.0), 0.0, 0.4),),
        (40.0, 12.0),
        (30.0, 10.0),
        0.0,
        0.0,
        10.0,
        SCENERY,
    )
    misc_box = Box3D(center=np.array([30.0, 0.0, 0.8]), size=np.array([2.0, 1.0, 1.6]), heading=0.0)
    misc = SceneObject("Misc", misc_box, Solid((), (30.0, 0.0), (2.0, 1.0), 0.0, 0.0, 1.6, 0))
    # Scene checks its scenery kinds only: no ground is needed to ask what stands where.
    return Scene(
        ground=None,
        objects=(misc,),
        scenery=(pole, tree, building),
        scenery_kinds=("pole", "tree", "building"),
    )


def test_surfaces_under_names_the_nearest_footprint(fps):
    points = np.array(
        [
            [10.5, 3.0],  # inside the pole's 0.8 m footprint
            [10.0, 4.3],  # 0.9 m beyond the pole's footprint edge
            [10.0, 4.5],  # 1.1 m beyond it: nothing
            [21.0, -4.0],  # under the crown
            [40.0, 6.5],  # 0.5 m in front of the building
            [31.5, 0.0],  # 0.5 m off the Misc object
            [0.0, -20.0],  # open ground
        ]
    )
    got = [fps.SURFACES[k] for k in fps.surfaces_under(points, _scene())]
    assert got == ["pole", "pole", "nothing", "tree", "building", "object", "nothing"]
    assert fps.surfaces_under(np.zeros((0, 2)), _scene()).shape == (0,)
    empty = dataclasses.replace(_scene(), objects=(), scenery=(), scenery_kinds=())
    assert [fps.SURFACES[k] for k in fps.surfaces_under(points[:2], empty)] == ["nothing", "nothing"]


def test_background_false_positives_get_their_surface(fps):
    """With the frame's scene a background false positive is split by what it stands on; the others are
    not, and without a scene there is no split to report."""
    config = EvalConfig(class_names=NAMES, difficulty=False)
    gt = GroundTruth(
        corners=_boxes([(15.0, -4.0, 0.8, 0.6, 0.0)]),  # one pedestrian
        label=np.array([1]),
        ignored=None,
        num_points=None,
        difficulty=None,
    )
    det = FrameDetections(
        corners=_boxes(
            [
                (15.0, -4.0, 0.8, 0.6, 0.0),  # the pedestrian: true positive
                (10.3, 3.0, 0.8, 0.6, 0.0),  # by the pole
                (21.0, -5.5, 0.8, 0.6, 0.0),  # by the tree
                (45.0, -20.0, 0.8, 0.6, 0.0),  # open ground
                (15.2, -4.1, 0.8, 0.6, 0.0),  # a duplicate of the pedestrian: not background
            ]
        ),
        label=np.ones(5, dtype=np.int64),
        score=np.array([0.9, 0.95, 0.8, 0.7, 0.6]),
        sigma=np.array([0.2, 0.1, 0.3, 0.4, 0.25]),
    )
    out = fps.frame_outcome(gt, det, 1, config, _scene(), num_points=np.array([30, 200, 50, 10, 40]))
    np.testing.assert_array_equal(out.fp_category, [fps.BACKGROUND] * 3 + [fps.DUPLICATE])
    assert [fps.SURFACES[k] if k >= 0 else None for k in out.fp_surface] == ["pole", "tree", "nothing", None]

    summary = fps.summarize([out], NAMES, 1)
    expected = dict.fromkeys(fps.SURFACES, 0) | {"pole": 1, "tree": 1, "nothing": 1}
    assert summary.surfaces == tuple(expected.values())
    assert summary.surfaces_above == tuple(int(k == "pole") for k in fps.SURFACES)  # 0.95 > the TP's 0.9
    text = fps.table("m", NAMES, [summary, summary, summary])
    assert (
        "| background, within 1 m of | count | building | wall | pole | tree | bush | object | nothing |"
        in text
    )
    assert "| above the median TP | 1 | 0 | " not in text
    # the true positive's traits, then per category those of the false positives above it: the pole's alone
    nan = float("nan")
    np.testing.assert_array_equal(summary.median_points, [30, nan, nan, nan, nan, 200])
    np.testing.assert_array_equal(summary.median_sigma, [0.2, nan, nan, nan, nan, 0.1])
    assert "| member pixels | 30 | – | – | – | – | 200 |" in text
    assert "| fused σ (m) | 0.200 | – | – | – | – | 0.100 |" in text

    unknown = fps.summarize([fps.frame_outcome(gt, det, 1, config)], NAMES, 1)
    assert unknown.surfaces is None and unknown.surfaces_above is None
    assert np.isnan(unknown.median_points).all(), "no member pixels given: no median"
    assert unknown.median_sigma[0] == 0.2
    assert "background, within" not in fps.table("m", NAMES, [unknown, unknown, unknown])


def _boxes(rows):
    """float[N, 4, 2] from (x, y, l, w, heading) rows."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    return box_corners(rows[:, :2], rows[:, 2:4], rows[:, 4])


def test_each_false_positive_gets_its_category(fps):
    config = EvalConfig(class_names=NAMES, difficulty=False)
    gt = GroundTruth(
        corners=_boxes(
            [
                (20.0, 0.0, 4.0, 1.8, 0.0),  # 0: a car, found well
                (30.0, 5.0, 4.0, 1.8, 0.0),  # 1: a car whose only box is turned 90°
                (15.0, -4.0, 0.8, 0.6, 0.0),  # 2: a pedestrian
                (40.0, -8.0, 1.8, 0.6, 0.0),  # 3: a bike
            ]
        ),
        label=np.array([0, 0, 1, 2]),
        ignored=None,
        num_points=None,
        difficulty=None,
    )
    det = FrameDetections(
        corners=_boxes(
            [
                (20.0, 0.0, 4.0, 1.8, 0.0),  # true positive on car 0
                (20.4, 0.1, 4.0, 1.8, 0.0),  # a second box on car 0: duplicate
                (30.0, 5.0, 4.0, 1.8, math.pi / 2),  # car 1, IoU ≈ 0.3: localisation
                (15.2, -4.1, 4.0, 1.8, 0.0),  # a vehicle box on the pedestrian
                (40.5, -8.0, 4.0, 1.8, 0.0),  # a vehicle box on the bike
                (50.0, 20.0, 4.0, 1.8, 0.0),  # nothing there: background
                (-20.0, 0.0, 4.0, 1.8, 0.0),  # behind the car: outside the region, not counted
            ]
        ),
        label=np.zeros(7, dtype=np.int64),
        score=np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.95]),
    )
    out = fps.frame_outcome(gt, det, 0, config)
    np.testing.assert_array_equal(out.tp_score, [0.9])
    np.testing.assert_array_equal(out.fp_score, [0.8, 0.7, 0.6, 0.5, 0.4])
    np.testing.assert_array_equal(out.fp_category, [fps.DUPLICATE, fps.LOCALISATION, 1, 2, fps.BACKGROUND])

    summary = fps.summarize([out, out], NAMES, 0)
    assert (summary.true_positives, summary.false_positives) == (2, 10)
    names = [name for name, _ in fps.categories(NAMES, 0)]
    assert names == ["duplicate", "localisation", "on pedestrian", "on bike", "background"]
    assert summary.counts == (2, 2, 2, 2, 2)
    assert summary.above_median_tp == 0  # every false positive scores below the true positive's 0.9
    assert summary.surfaces is None, "without the frame's scene there is no split of the background"

    # A class without detections and one without true positives: zero counts, nothing above a median.
    none = fps.summarize([fps.frame_outcome(gt, det, 2, config)], NAMES, 2)
    assert (none.true_positives, none.false_positives, sum(none.counts)) == (0, 0, 0)
    text = fps.table("m", NAMES, [summary, summary, none])
    assert "vehicle: 2 true positives, 10 false positives" in text
    assert "| all | 10 | 2 (20 %) | 2 (20 %) | 2 (20 %) | 2 (20 %) | 2 (20 %) |" in text


def test_a_box_that_outranks_the_one_that_matched_its_object_is_localisation_not_a_duplicate(fps):
    # Greedy by score: the 1 m-off box comes first and misses the IoU, the exact one after it matches.
    # The off box is no second box on a found object but a badly placed one ranked above the good one.
    config = EvalConfig(class_names=NAMES, difficulty=False)
    gt = GroundTruth(
        corners=_boxes([(20.0, 0.0, 4.0, 1.8, 0.0)]),
        label=np.array([0]),
        ignored=None,
        num_points=None,
        difficulty=None,
    )
    boxes = _boxes([(21.0, 0.0, 4.0, 1.8, 0.0), (20.0, 0.0, 4.0, 1.8, 0.0)])
    off_first = FrameDetections(corners=boxes, label=np.zeros(2, np.int64), score=np.array([0.9, 0.5]))
    out = fps.frame_outcome(gt, off_first, 0, config)
    np.testing.assert_array_equal(out.tp_score, [0.5])
    np.testing.assert_array_equal(out.fp_category, [fps.LOCALISATION])
    exact_first = dataclasses.replace(off_first, score=np.array([0.5, 0.9]))  # now it is the second box
    np.testing.assert_array_equal(fps.frame_outcome(gt, exact_first, 0, config).fp_category, [fps.DUPLICATE])
    tied = dataclasses.replace(off_first, score=np.array([0.7, 0.7]))  # ties: the input order ranks
    np.testing.assert_array_equal(fps.frame_outcome(gt, tied, 0, config).fp_category, [fps.LOCALISATION])


@pytest.mark.parametrize(("x", "points"), [(70.6, None), (40.0, 0)])
def test_a_second_box_on_an_object_matched_without_a_true_positive_is_a_duplicate(fps, x, points):
    """A car just past 70 m, or one without points, is matched by the first box (counted neither way); a
    second box on it was called localisation, as if the object had stood unmatched."""
    config = EvalConfig(class_names=NAMES, difficulty=False)
    gt = GroundTruth(
        corners=_boxes([(x, 0.0, 4.0, 1.8, 0.0)]),
        label=np.array([0]),
        ignored=None,
        num_points=None if points is None else np.array([points]),
        difficulty=None,
    )
    det = FrameDetections(
        corners=_boxes([(x, 0.0, 4.0, 1.8, 0.0), (x - 0.9, 0.0, 4.0, 1.8, 0.0)]),
        label=np.zeros(2, np.int64),
        score=np.array([0.9, 0.5]),
    )
    out = fps.frame_outcome(gt, det, 0, config)
    assert out.tp_score.size == 0
    np.testing.assert_array_equal(out.fp_category, [fps.DUPLICATE])


def test_counts_agree_with_evaluate(fps, rng):
    config = EvalConfig(class_names=NAMES, difficulty=False)
    frames = [random_eval_frame(rng) for _ in range(40)]
    result = evaluate([g for g, _ in frames], [d for _, d in frames], config)
    for c, name in enumerate(NAMES):
        summary = fps.summarize([fps.frame_outcome(g, d, c, config) for g, d in frames], NAMES, c)
        metric = result.get(name)
        assert (summary.true_positives, summary.false_positives) == (metric.num_tp, metric.num_fp), name
        assert sum(summary.counts) == summary.false_positives
        assert sum(summary.counts_above) == summary.above_median_tp
    assert result.get("vehicle").num_tp > 0 and result.get("vehicle").num_fp > 0


def test_a_real_run(tiny_model_path, monkeypatch, tmp_path):
    """The script end to end on simulated frames with a tiny random model: one table per class."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    run = subprocess.run(
        [
            sys.executable,
            str(BENCHMARKS / "false_positives.py"),
            "--model",
            str(tiny_model_path),
            "--frames",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    assert "false positives on the first 2 frames of sim-val" in run.stdout
    for name in NAMES:
        assert f"{name}: " in run.stdout
    assert run.stdout.count("| above the median TP |") == 6, "sim-val: each class's categories and surfaces"
    assert run.stdout.count("| background, within 1 m of |") == 3
    assert run.stdout.count("| member pixels |") == 3


def test_mirror_adds_each_models_tables_on_the_mirrored_sweeps(monkeypatch, tmp_path):
    """--mirror: after the model's tables, its tables on the mirrored sweeps, whose detections are mirrored
    back before matching. The shipped fp32 model finds most of the same vehicles there; a box left at −y
    would match nothing, and every vehicle would count as missed."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    model = BENCHMARKS.parent / "models" / "lasernet-fp32.onnx"
    script = str(BENCHMARKS / "false_positives.py")
    run = subprocess.run(
        [sys.executable, script, "--model", str(model), "--frames", "4", "--mirror"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    titles = [line for line in run.stdout.splitlines() if line.startswith("#### ")]
    assert titles == [f"#### {model}", f"#### {model} [mirrored]"]
    found = [
        int(line.split()[1]) for line in run.stdout.splitlines() if line.startswith("vehicle: ")
    ]  # "vehicle: N true positives, ..." per table
    assert len(found) == 2 and found[0] >= 5 and found[1] >= 0.5 * found[0], found


def test_a_real_kitti_folder_with_its_own_meta_json_has_no_scene(fps, tmp_path, capsys):
    """Any meta.json made the folder the simulator's: every frame was regenerated in vain, "no scene for
    frame ..." printed for each."""
    (tmp_path / "meta.json").write_text('{"notes": "KITTI object training, frames 0-2"}')
    assert fps._scene(tmp_path, "000000") is None
    assert capsys.readouterr().err == ""
