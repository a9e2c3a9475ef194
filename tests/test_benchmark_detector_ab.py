"""benchmarks/bench_detector_ab.py: the foreground count against a per-pixel loop, and a real A/B run."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from tests.benchmark_scripts import BENCHMARKS, benchmark_script


@pytest.fixture(scope="module")
def ab():
    with benchmark_script("bench_detector_ab") as module:
        yield module


def reference_foreground(class_probs, valid, threshold):
    counts = [0] * (class_probs.shape[0] - 1)
    for c in range(1, class_probs.shape[0]):
        for i in range(class_probs.shape[1]):
            for j in range(class_probs.shape[2]):
                if valid[i, j] and class_probs[c, i, j] > threshold:
                    counts[c - 1] += 1
    return counts


@pytest.mark.parametrize("seed", range(4))
def test_foreground_counts_match_a_loop(ab, seed):
    rng = np.random.default_rng(seed)
    probs = rng.dirichlet(np.ones(4), size=(6, 9)).transpose(2, 0, 1).astype(np.float32)
    valid = rng.random((6, 9)) < 0.7
    threshold = float(rng.uniform(0.2, 0.4))
    assert ab.foreground_counts(probs, valid, threshold) == reference_foreground(probs, valid, threshold)


def test_foreground_counts_empty_image_and_none_valid(ab):
    assert ab.foreground_counts(np.zeros((4, 0, 5), np.float32), np.zeros((0, 5), bool), 0.25) == [0, 0, 0]
    probs = np.ones((4, 3, 3), np.float32)
    assert ab.foreground_counts(probs, np.zeros((3, 3), bool), 0.25) == [0, 0, 0]


def test_threshold_is_strict(ab):
    probs = np.full((2, 1, 2), 0.5, np.float32)
    assert ab.foreground_counts(probs, np.ones((1, 2), bool), 0.5) == [0]


@pytest.mark.parametrize("copies", [2, 3])
def test_a_run_prints_each_models_work(tmp_path, tiny_model_path, copies):
    """Two or three models on one sweep: the table has their timings, the counts a Detector gives
    in-process, and the totals' ratios (first / second for two, each / the last for more)."""
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector
    from service.sweep import DEFAULT_FIELDS, sweep_from_bytes

    tiny_onnx = tiny_model_path
    simulated_bin = tmp_path / "sweep.bin"
    np.ascontiguousarray(simulate_frame(0).sweep.points, dtype=np.float32).tofile(simulated_bin)

    run = subprocess.run(
        [
            sys.executable,
            str(BENCHMARKS / "bench_detector_ab.py"),
            *(arg for _ in range(copies) for arg in ("--model", str(tiny_onnx))),
            "--malloc",
            "default",
            "--sweep",
            str(simulated_bin),
            "--rounds",
            "1",
            "--repeats",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    detector = Detector(tiny_onnx)
    sweep = sweep_from_bytes(simulated_bin.read_bytes(), DEFAULT_FIELDS)
    image, outputs = detector.network_outputs(sweep)
    with benchmark_script("bench_detector_ab") as module:
        expected = module.foreground_counts(
            outputs[0][0], image.mask > 0, detector.postprocess_config.threshold
        )
    detections = len(detector.detections_from_outputs(outputs, image, sweep))
    assert sum(expected) > 0, "the tiny model must leave some foreground to count"
    rows = [line for line in run.stdout.splitlines() if line.startswith(f"| {tiny_onnx}")]
    assert len(rows) == copies
    for row in rows:
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[-2] == " / ".join(str(n) for n in expected)
        assert cells[-1] == str(detections)
        assert all(re.fullmatch(r"\d+\.\d", cell) for cell in cells[2:7])
    if copies == 2:
        assert re.search(r"total, first / second: \d+\.\d{3}", run.stdout)
    else:
        for k in range(1, copies):
            assert re.search(rf"total, configuration {k} / the last: \d+\.\d{{3}}", run.stdout)
        assert "first / second" not in run.stdout


def test_flip_average_off_and_on_are_two_configurations(tmp_path, tiny_model_path):
    """--flip-average off,on: the model twice, the second row flip-averaged, each counting the work its own
    Detector does in process (flip averaging changes the foreground)."""
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector, DetectorSettings
    from service.sweep import DEFAULT_FIELDS, sweep_from_bytes

    simulated_bin = tmp_path / "sweep.bin"
    np.ascontiguousarray(simulate_frame(0).sweep.points, dtype=np.float32).tofile(simulated_bin)
    script = str(BENCHMARKS / "bench_detector_ab.py")
    common = ["--model", str(tiny_model_path), "--malloc", "default", "--sweep", str(simulated_bin)]
    run = subprocess.run(
        [sys.executable, script, *common, "--flip-average", "off,on", "--rounds", "1", "--repeats", "1"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    rows = [line for line in run.stdout.splitlines() if line.startswith(f"| {tiny_model_path}")]
    names = [row.strip("|").split("|")[0].strip() for row in rows]
    assert names == [str(tiny_model_path), f"{tiny_model_path} [flip-averaged]"]
    sweep = sweep_from_bytes(simulated_bin.read_bytes(), DEFAULT_FIELDS)
    counts = []
    for row, flip in zip(rows, (False, True), strict=True):
        detector = Detector(tiny_model_path, settings=DetectorSettings(flip_average=flip))
        image, outputs = detector.network_outputs(sweep)
        with benchmark_script("bench_detector_ab") as module:
            expected = module.foreground_counts(
                outputs[0][0], image.mask > 0, detector.postprocess_config.threshold
            )
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[-2] == " / ".join(str(n) for n in expected)
        counts.append(expected)
    assert counts[0] != counts[1]
    refused = subprocess.run(
        [sys.executable, script, *common, "--flip-average", "maybe"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert refused.returncode == 2 and "--flip-average takes off, on" in refused.stderr
