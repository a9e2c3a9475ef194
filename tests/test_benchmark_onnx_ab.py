"""`benchmarks/bench_onnx_ab.py`'s per-operator profile: the cold first run is left out, as the timed loop's
warm-up runs are (BENCHMARKS.md "ONNX A/B")."""

from __future__ import annotations

import numpy as np
import pytest

from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def ab():
    with benchmark_script("bench_onnx_ab") as module:
        yield module


def _run(ts: int, dur: int) -> dict:
    return {"cat": "Session", "name": "model_run", "ts": ts, "dur": dur}


def _kernel(op: str, ts: int, dur: int) -> dict:
    return {"cat": "Node", "name": f"/{op}_kernel_time", "ts": ts, "dur": dur, "args": {"op_name": op}}


def test_the_first_run_is_left_out_of_the_means(ab):
    # run 1 (cold): Conv 50 ms; runs 2 and 3: Conv 30 and 32 ms, Relu 2 ms each
    events = [
        _run(0, 60_000),
        _kernel("Conv", 1_000, 50_000),
        _run(70_000, 40_000),
        _kernel("Conv", 71_000, 30_000),
        _kernel("Relu", 101_000, 2_000),
        _run(120_000, 40_000),
        _kernel("Conv", 121_000, 32_000),
        _kernel("Relu", 153_000, 2_000),
    ]
    assert ab.kernel_ms_per_run(events) == pytest.approx({"Conv": 31.0, "Relu": 2.0})
    assert list(ab.kernel_ms_per_run(events)) == ["Conv", "Relu"]  # by descending time
    with pytest.raises(ValueError, match="1 run"):
        ab.kernel_ms_per_run(events[:2])


def test_a_real_profile_gives_each_operator_type_its_time(ab, tiny_model_path):
    from service.detector import Detector

    metadata = Detector(tiny_model_path).metadata
    image = np.random.default_rng(0).normal(size=(1, 5, metadata.height, metadata.width)).astype(np.float32)
    profile = ab.op_profile(tiny_model_path, image, threads=1, runs=2)
    assert "Conv" in profile and all(ms > 0 for ms in profile.values())
