"""`benchmarks/sigma_calibration.py`: the centre match's pairs on frames built so that each pair is known,
the cluster-size bins, empty input, and a run of the script on a small random model."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, laplace_calibration
from service.boxes import box_corners
from tests.benchmark_scripts import benchmark_script

NAMES = ("vehicle", "pedestrian", "bike")


@pytest.fixture(scope="module")
def sigcal():
    with benchmark_script("sigma_calibration") as module:
        yield module


def _frame():
    gt_corners = box_corners(
        np.array([[20.0, 0.0], [40.0, 5.0], [10.0, 1.0]]),
        np.array([[4.0, 2.0], [4.0, 2.0], [0.8, 0.6]]),
        np.zeros(3),
    )
    label = np.array([0, 0, 1])
    gt = GroundTruth(corners=gt_corners, label=label, ignored=None, num_points=None, difficulty=None)
    det_corners = box_corners(
        np.array([[20.5, 0.0], [21.0, 0.5], [30.0, 0.0], [10.2, 1.0]]),
        np.array([[4.0, 2.0], [3.0, 2.0], [4.0, 2.0], [0.8, 0.6]]),
        np.zeros(4),
    )
    det = FrameDetections(
        corners=det_corners,
        label=np.array([0, 0, 0, 1]),
        score=np.array([0.9, 0.3, 0.8, 0.5]),
        sigma=np.array([0.2, 0.1, 0.3, 0.05]),
    )
    return gt, det, np.array([40, 7, 12, 3])


def test_centre_pairs_take_the_best_scoring_detection_within_reach(sigcal):
    gt, det, points = _frame()
    config = EvalConfig(class_names=NAMES, difficulty=False)
    vehicles = sigcal.centre_pairs([gt, gt], [det, det], [points, points], config, 0)
    # Vehicle 0 gets detection 0 (score 0.9 beats 0.3; detection 2 is 10 m away); vehicle 1 has none.
    assert vehicles.size == 2
    np.testing.assert_array_equal(vehicles.pred, det.corners[[0, 0]])
    np.testing.assert_array_equal(vehicles.gt, gt.corners[[0, 0]])
    np.testing.assert_array_equal(vehicles.sigma, [0.2, 0.2])
    np.testing.assert_array_equal(vehicles.points, [40, 40])
    ped = sigcal.centre_pairs([gt], [det], [points], config, 1)
    np.testing.assert_array_equal(ped.points, [3])
    # |error| 0.2 m on the 4 x coordinates, 0 on the 4 y: the mean of |e|/σ is 0.1 / 0.05
    assert ped.calibration().scale == pytest.approx(0.1 / 0.05)
    bikes = sigcal.centre_pairs([gt], [det], [points], config, 2)
    assert bikes.size == 0 and bikes.pred.shape == (0, 4, 2) and bikes.calibration().num_boxes == 0
    with pytest.raises(ValueError, match="σ"):
        no_sigma = FrameDetections(corners=det.corners, label=det.label, score=det.score)
        sigcal.centre_pairs([gt], [no_sigma], [points], config, 0)


def test_a_mask_calibrates_its_subset(sigcal, rng):
    n = 50
    pred = box_corners(rng.uniform(-20, 20, (n, 2)), np.tile([4.0, 2.0], (n, 1)), rng.uniform(-3, 3, n))
    sigma = rng.uniform(0.05, 0.3, n)
    gt = pred + rng.laplace(0, 1, pred.shape) * sigma[:, None, None]
    pairs = sigcal.Pairs(pred=pred, sigma=sigma, gt=gt, points=rng.integers(1, 200, n))
    keep = pairs.points >= 20
    expected = laplace_calibration(pred[keep], sigma[keep], gt[keep])
    got = pairs.calibration(keep)
    assert got.num_boxes == int(keep.sum()) and got.scale == pytest.approx(expected.scale)
    assert got.error == pytest.approx(expected.error)


def test_size_bins_partition_the_cluster_sizes(sigcal):
    points = np.array([1, 4, 5, 19, 20, 79, 80, 5000])
    bins = sigcal.size_bin_masks(points)
    assert [label for label, _ in bins] == ["1–4", "5–19", "20–79", "≥ 80"]
    masks = np.array([mask for _, mask in bins])
    np.testing.assert_array_equal(masks.sum(axis=0), np.ones(points.size))
    np.testing.assert_array_equal(masks.argmax(axis=0), [0, 0, 1, 1, 2, 2, 3, 3])
    assert all(mask.size == 0 for _, mask in sigcal.size_bin_masks(np.zeros(0, np.int64)))


def test_the_script_runs_on_a_small_model(sigcal, tmp_path, capsys, monkeypatch):
    pytest.importorskip("torch")
    from model_export.data.simulator import write_frames
    from tests.model_fixtures import export_tiny

    monkeypatch.delenv("LASERNET_KITTI_STATS", raising=False)
    model = export_tiny(tmp_path / "tiny.onnx")
    data = write_frames(tmp_path / "sim", 2, seed=5, progress=False)
    assert sigcal.main(["--model", str(model), "--data", str(data), "--frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "σ calibration on the first 2 frames" in out
    for name in NAMES:
        for mode in ("adaptive_soft", "adaptive_hard"):
            assert sum(line.startswith(f"| {name} | {mode} |") for line in out.splitlines()) == 2
    with pytest.raises(SystemExit):
        sigcal.main(["--model", str(tmp_path / "missing.onnx")])
    with pytest.raises(SystemExit):
        sigcal.main(["--model", str(model), "--frames", "0"])


def test_models_it_cannot_score_are_refused_in_one_line_before_any_frame(
    sigcal, tmp_path, capsys, monkeypatch
):
    """A file that is no model, or a mean-only model (no σ to score): exit 2 naming it, before the frames
    are simulated (minutes for sim-val), not a traceback after them."""
    pytest.importorskip("torch")
    from model_export.export import export_onnx
    from tests.model_fixtures import tiny_model

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    mean_only = tmp_path / "mean-only.onnx"
    export_onnx(tiny_model(predict_sigma=False), mean_only)
    for model, message in ((junk, "is not a loadable ONNX model"), (mean_only, "is a mean-only model")):
        with pytest.raises(SystemExit) as exit_info:
            sigcal.main(["--model", str(model), "--frames", "2"])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert str(model) in err and message in err and "Traceback" not in err
    assert not (tmp_path / "cache").exists()  # refused before sim-val was generated
