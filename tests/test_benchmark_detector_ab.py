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


def _simulated_sweep(tmp_path):
    """A simulated frame's sweep as a KITTI .bin file."""
    from model_export.data.simulator import simulate_frame

    path = tmp_path / "sweep.bin"
    np.ascontiguousarray(simulate_frame(0).sweep.points, dtype=np.float32).tofile(path)
    return path


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """The script with ``args``, one round of one detection per configuration, glibc's malloc."""
    command = [sys.executable, str(BENCHMARKS / "bench_detector_ab.py"), "--malloc", "default", *args]
    if check:
        command += ["--rounds", "1", "--repeats", "1"]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, check=check)


def _rows(run: subprocess.CompletedProcess, model) -> list[list[str]]:
    """The table rows of ``model``, as cells."""
    rows = [line for line in run.stdout.splitlines() if line.startswith(f"| {model}")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows]


def _work(detector, sweep) -> tuple[str, int]:
    """The foreground cell and the detection count the script's row for ``detector`` must show."""
    from service.sweep import DEFAULT_FIELDS, sweep_from_bytes

    points = sweep_from_bytes(sweep.read_bytes(), DEFAULT_FIELDS)
    image, outputs = detector.network_outputs(points)
    with benchmark_script("bench_detector_ab") as module:
        counts = module.foreground_counts(
            outputs[0][0], image.mask > 0, detector.postprocess_config.thresholds
        )
    assert sum(counts) > 0, "the tiny model must leave some foreground to count"
    return " / ".join(str(n) for n in counts), len(detector.detect(points).detections)


@pytest.mark.parametrize("copies", [2, 3])
def test_a_run_prints_each_models_work(tmp_path, tiny_model_path, copies):
    """Two or three models on one sweep: the table has their timings, the counts a Detector gives
    in-process, and the totals' ratios (first / second for two, each / the last for more)."""
    from service.detector import Detector

    sweep = _simulated_sweep(tmp_path)
    run = _run(
        *(arg for _ in range(copies) for arg in ("--model", str(tiny_model_path))), "--sweep", str(sweep)
    )
    foreground, detections = _work(Detector(tiny_model_path), sweep)
    rows = _rows(run, tiny_model_path)
    assert len(rows) == copies
    for cells in rows:
        assert cells[-2] == foreground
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
    from service.detector import Detector, DetectorSettings

    sweep = _simulated_sweep(tmp_path)
    common = ["--model", str(tiny_model_path), "--sweep", str(sweep)]
    rows = _rows(_run(*common, "--flip-average", "off,on"), tiny_model_path)
    assert [cells[0] for cells in rows] == [str(tiny_model_path), f"{tiny_model_path} [flip-averaged]"]
    counts = []
    for cells, flip in zip(rows, (False, True), strict=True):
        foreground, _ = _work(Detector(tiny_model_path, settings=DetectorSettings(flip_average=flip)), sweep)
        assert cells[-2] == foreground
        counts.append(foreground)
    assert counts[0] != counts[1]
    refused = _run(*common, "--flip-average", "maybe", check=False)
    assert refused.returncode == 2 and "--flip-average takes off, on" in refused.stderr


def test_surround_off_and_on_are_two_configurations(tmp_path, tiny_model_path):
    """--surround off,on: the model twice, the second row detecting all around (its detections the four
    quarters', more than the front's on a 360° sweep); a value other than off or on is refused."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector, DetectorSettings

    sweep = tmp_path / "all-around.bin"
    points = simulate_frame(11, fov="full", stats=builtin_stats()).sweep.points
    np.ascontiguousarray(points, dtype=np.float32).tofile(sweep)
    common = ["--model", str(tiny_model_path), "--sweep", str(sweep)]
    rows = _rows(_run(*common, "--surround", "off,on"), tiny_model_path)
    assert [cells[0] for cells in rows] == [str(tiny_model_path), f"{tiny_model_path} [surround]"]
    found = []
    for cells, around in zip(rows, (False, True), strict=True):
        _, detections = _work(Detector(tiny_model_path, settings=DetectorSettings(surround=around)), sweep)
        assert int(cells[-1]) == detections
        found.append(detections)
    assert found[1] > found[0]
    refused = _run(*common, "--surround", "maybe", check=False)
    assert refused.returncode == 2 and "--surround takes off, on" in refused.stderr


def test_postprocess_variants_are_configurations(tmp_path, tiny_model_path):
    """--postprocess-variant: one row per variant, named by its items, each counting the work of a Detector
    with those overrides in process; a variant a shell could not split is refused with status 2."""
    from service.detector import Detector, DetectorSettings

    sweep = _simulated_sweep(tmp_path)
    common = ["--model", str(tiny_model_path), "--sweep", str(sweep)]
    items = ("max_detections=2", "probability_threshold=0.3")
    rows = _rows(
        _run(*common, "--postprocess-variant", "", "--postprocess-variant", " ".join(items)), tiny_model_path
    )
    names = [cells[0] for cells in rows]
    assert names == [
        str(tiny_model_path),
        f"{tiny_model_path} [max_detections=2] [probability_threshold=0.3]",
    ]
    found = []
    for cells, overrides in zip(rows, ((), items), strict=True):
        settings = DetectorSettings(postprocess_overrides=overrides)
        foreground, detections = _work(Detector(tiny_model_path, settings=settings), sweep)
        assert (cells[-2], cells[-1]) == (foreground, str(detections))
        found.append(detections)
    assert found[1] <= 2 < found[0]
    refused = _run(*common, "--postprocess-variant", "max_detections='2", check=False)
    assert refused.returncode == 2 and "--postprocess-variant" in refused.stderr
