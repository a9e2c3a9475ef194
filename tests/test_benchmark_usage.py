"""The benchmark scripts refuse what they cannot measure with one line and status 2: counts of zero (the
median of nothing was a traceback), data without labels (scored as scenes without objects), a model or
data that is not there."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.benchmark_scripts import BENCHMARKS

MODELS = BENCHMARKS.parent / "models"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(BENCHMARKS / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def _refused(result: subprocess.CompletedProcess[str], *words: str) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    assert all(word in result.stderr for word in words), result.stderr[-2000:]


@pytest.mark.parametrize(
    "args",
    [
        ("bench_iou.py", "--repeats", "0"),
        ("bench_range_image.py", "--repeat", "0"),
        ("bench_simulator.py", "--frames", "0"),
        ("bench_network.py", "--batch", "0", "--quick"),
        ("bench_detect.py", "--threads", "0"),
        ("bench_onnx_ab.py", "--runs", "0", str(MODELS / "lasernet.onnx")),
        ("bench_detector_ab.py", "--rounds", "0"),
        ("bench_inference_ablation.py", "--model", str(MODELS / "lasernet.onnx"), "--frames", "0"),
        ("false_positives.py", "--model", str(MODELS / "lasernet.onnx"), "--frames", "-1"),
        ("bench_iou.py", "--scene-n", "0"),  # numpy's "zero-size array" once the other cells were timed
    ],
    ids=lambda args: f"{args[0]} {args[-2] if args[-1] == '--quick' else args[-1]}",
)
def test_a_count_below_one_is_a_usage_error(args: tuple[str, ...]) -> None:
    _refused(_run(*args), "must be ≥ 1")


@pytest.mark.parametrize(
    ("args", "words"),
    [
        # tracebacks once the work was done: after the whole soak, after ~19 s of timing, in the p90
        (("bench_soak.py", "--json", "/nonexistent-folder/out.json"), ("--json", "does not exist")),
        (("bench_detect.py", "--int8-model", "/nonexistent.onnx"), ("--int8-model", "is not a file")),
        (("bench_detect.py", "--model", "/nonexistent.onnx"), ("--model", "is not a file")),
        (("bench_rest_dispatch.py", "--requests", "1", "--rounds", "1"), ("at least 2",)),
        (("bench_iou.py", "--large-n", "-3"), ("--large-n must be ≥ 0",)),
    ],
    ids=lambda value: " ".join(value[:2]) if isinstance(value, tuple) and value[0].endswith(".py") else "",
)
def test_what_a_benchmark_would_fail_on_at_its_end_is_refused_at_its_start(args, words) -> None:
    _refused(_run(*args), *words)


def test_a_model_or_bounds_that_are_not_there_are_usage_errors(tmp_path: Path) -> None:
    _refused(_run("bench_inference_ablation.py", "--model", str(tmp_path / "none.onnx")), "none.onnx")
    bounds = ("--bounds", "--max-candidates", "300,abc")
    _refused(
        _run("bench_inference_ablation.py", "--model", str(MODELS / "lasernet.onnx"), *bounds),
        "take 'none' or numbers",
    )


@pytest.mark.kitti
@pytest.mark.parametrize("script", ["false_positives.py", "bench_inference_ablation.py", "ap_bootstrap.py"])
def test_data_without_labels_or_not_there_is_a_usage_error(
    script: str, kitti_dir: Path, tmp_path: Path
) -> None:
    unlabelled = tmp_path / "unlabelled" / "training"
    for folder in ("velodyne", "calib"):
        shutil.copytree(kitti_dir / "training" / folder, unlabelled / folder)
    model = ("--model", str(MODELS / "lasernet.onnx"), "--frames", "2")
    _refused(_run(script, *model, "--data", str(unlabelled.parent)), "no labels to evaluate against")
    # one scored frame without its label file: its objects' detections were all false positives
    (unlabelled / "label_2").mkdir()
    shutil.copy(kitti_dir / "training" / "label_2" / "000000.txt", unlabelled / "label_2")
    _refused(_run(script, *model, "--data", str(unlabelled.parent)), "1 of the 2 frames scored have no label")
    _refused(_run(script, *model, "--data", str(tmp_path / "nowhere")), "--data", "nowhere")
