"""benchmarks/surround.py: the per-quarter scoring turns boxes and truth alike (against evaluate on hand-made
frames), and a run scores the three ways of running a model, surround's front the plain detector's."""

from __future__ import annotations

import numpy as np
import pytest

from service.surround import turn_corners
from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def surround_script():
    with benchmark_script("surround") as module:
        yield module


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
        turned_gt = gt.turned(-k)
        turned_det = FrameDetections(corners=turn_corners(det.corners, -k), label=[0], score=[1.0])
        result = evaluate([turned_gt], [turned_det], config).get("vehicle")
        assert (result.num_gt, result.num_tp, result.num_fp) == ((1, 1, 0) if name == "back" else (0, 0, 0))


class _Oracle:
    """A detector that answers each frame's ground truth itself (score 1), or only the boxes whose centre
    lies in the front quarter."""

    def __init__(self, frames, classes, *, front_only: bool) -> None:
        from model_export.evaluation import GroundTruth
        from service.detection import Detection
        from service.surround import quarter_of

        self._answers = {}
        for frame in frames:
            gt = GroundTruth.from_kitti_frame(frame, classes)
            boxes = []
            for corners, label in zip(gt.corners, gt.label, strict=True):
                centre = corners.mean(axis=0)
                if label < 0 or (front_only and quarter_of(centre) != 0):
                    continue
                boxes.append(
                    Detection(
                        label=classes[label], score=1.0, probability=1.0, center=tuple(centre), z=0.0,
                        size=(1.0, 1.0, 1.0), heading=0.0, corners=tuple(map(tuple, corners)), sigma=0.1,
                        variance=0.01, component=0, num_points=10,
                    )
                )  # fmt: skip
            self._answers[id(frame.sweep)] = tuple(boxes)

    def detect(self, sweep):
        from types import SimpleNamespace

        return SimpleNamespace(detections=self._answers[id(sweep)])


def test_scoring_turns_boxes_and_truth_alike(surround_script, tmp_path, monkeypatch) -> None:
    """A detector that answers the truth scores 100 in every quarter that has objects and all around; one
    that answers the front's truth alone scores 100 in front and 0 in the others."""
    from model_export.data.kitti import KittiDataset
    from model_export.data.simulator import SIM_VAL, ensure_sim_val

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    dataset = KittiDataset(ensure_sim_val(frames=3, split=SIM_VAL, fov="full", progress=False))
    frames = [dataset.load_frame(i) for i in dataset.frame_ids]
    classes = ("vehicle", "pedestrian", "bike")
    detectors = {
        "surround": _Oracle(frames, classes, front_only=False),
        "plain": _Oracle(frames, classes, front_only=True),
    }
    results = surround_script.score(frames, detectors, classes)
    for region in (*surround_script.QUARTER_NAMES, "all around"):
        vehicles = results[("surround", region)].get("vehicle")
        assert vehicles.num_gt > 0, region  # the simulator puts vehicles in every quarter
        assert vehicles.ap40 == pytest.approx(1.0), region
        plain = results[("plain", region)].get("vehicle").ap40
        assert plain == (pytest.approx(1.0) if region == "front" else 0.0) or region == "all around", region
    assert 0 < results[("plain", "all around")].get("vehicle").ap40 < 1


def test_a_run_scores_each_way_against_the_same_objects(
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
