"""benchmarks/surround.py: the per-quarter scoring turns boxes and truth alike (against evaluate on hand-made
frames), and a run scores the three ways of running a model, surround's front the plain detector's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def surround_script():
    with benchmark_script("surround") as module:
        yield module


def test_turned_xy_is_the_rotation_matrix(rng, surround_script) -> None:
    xy = rng.normal(0, 20, (7, 4, 2))
    for k in range(-2, 6):
        a = k * math.pi / 2
        matrix = np.round([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        np.testing.assert_array_equal(surround_script.turned_xy(xy, k), xy @ matrix.T)
    assert surround_script.turned_xy(np.zeros((0, 4, 2)), 1).shape == (0, 4, 2)


def test_a_box_behind_the_sensor_scores_in_the_back_quarter_only(surround_script) -> None:
    """A detection exactly on a ground-truth box behind the sensor is a true positive of the back quarter,
    and neither found nor missed in the others (their region does not hold it)."""
    from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
    from service.boxes import box_corners

    corners = box_corners(np.array([[-20.0, 1.0]]), np.array([[4.0, 1.8]]), np.array([0.3])).reshape(-1, 4, 2)
    gt = GroundTruth(corners=corners, label=[0], ignored=None, num_points=[50], difficulty=None)
    det = FrameDetections(corners=corners, label=[0], score=[1.0])
    config = EvalConfig.for_classes(("vehicle", "pedestrian", "bike"), difficulty=False)
    for k, name in enumerate(surround_script.QUARTER_NAMES):
        turned_gt = surround_script.turned_truth(gt, -k)
        turned_det = FrameDetections(
            corners=surround_script.turned_xy(det.corners, -k), label=[0], score=[1.0]
        )
        result = evaluate([turned_gt], [turned_det], config).get("vehicle")
        assert (result.num_gt, result.num_tp, result.num_fp) == ((1, 1, 0) if name == "back" else (0, 0, 0))


def test_a_run_scores_each_way_and_surrounds_front_is_the_plain_detectors(
    surround_script, tiny_model_path, tmp_path, monkeypatch, capsys
) -> None:
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["--model", str(tiny_model_path), "--frames", "3", "--repeats", "1"]
    assert surround_script.main(argv) == 0
    out = capsys.readouterr().out
    rows = [
        [c.strip() for c in line.strip("|").split("|")] for line in out.splitlines() if line.startswith("| ")
    ]
    accuracy = {(r[0], r[1]): r[2:] for r in rows if r[0] in surround_script.METHODS and len(r) == 5}
    regions = (*surround_script.QUARTER_NAMES, "all around")
    assert set(accuracy) == {(m, region) for m in surround_script.METHODS for region in regions}
    # every way is scored against the same objects of each region
    for region in regions:
        methods = surround_script.METHODS
        counts = {tuple(cell.split("(")[-1] for cell in accuracy[(m, region)]) for m in methods}
        assert len(counts) == 1, (region, counts)
    # the plain detector has nothing behind the sensor: a class with objects there scores 0
    assert all(cell in ("–", f"0.00 ({cell.split('(')[-1]}") for cell in accuracy[("plain", "back")])
    timing = [r for r in rows if r[0] == "simulated 360° frame 0"]
    assert [r[1] for r in timing] == ["plain", "surround"] and all(float(r[2]) > 0 for r in timing)


def test_bad_arguments_are_refused(surround_script, tmp_path) -> None:
    with pytest.raises(SystemExit):
        surround_script.main(["--model", str(tmp_path / "none.onnx")])
    with pytest.raises(SystemExit):
        surround_script.main(["--frames", "0"])
