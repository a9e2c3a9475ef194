"""benchmarks/bench_service.py's throughput rows against a real gRPC server on loopback: a stream the server
breaks is counted (its unanswered frames as errors), and the percentiles pool every stream's answers."""

from __future__ import annotations

import statistics
from types import SimpleNamespace

import numpy as np
import pytest

from tests.benchmark_scripts import benchmark_script
from tests.service.grpc_helpers import ready_engine, serving, sweep_bytes, target


@pytest.fixture(scope="module")
def service_script():
    with benchmark_script("bench_service") as module:
        yield module


@pytest.fixture(scope="module")
def detector(tiny_model_path):
    from service.detector import Detector, DetectorSettings

    return Detector(tiny_model_path, settings=DetectorSettings(warmup=False))


def test_throughput_pools_the_streams_answers(service_script, detector, monkeypatch) -> None:
    streams: list[dict] = []
    real = service_script._stream

    def recording(*args, **kwargs):
        streams.append(real(*args, **kwargs))
        return streams[-1]

    monkeypatch.setattr(service_script, "_stream", recording)
    data = sweep_bytes(np.random.default_rng(3), 2000)
    with serving(ready_engine(detector, stream_policy="queue")) as server:
        total = service_script._throughput(SimpleNamespace(grpc=target(server)), data, 2, 1.0, 2)
    assert len(streams) == 2 and total["broken"] == 0 and total["errors"] == 0
    assert total["ok"] == sum(s["ok"] for s in streams) > 0
    pooled = [ms for s in streams for ms in s["latency"]]
    assert total["p50"] == statistics.median(pooled)
    assert total["p99"] == service_script.percentile(pooled, 99)


def test_a_stream_the_server_breaks_is_counted_not_dropped(service_script, detector) -> None:
    # frames over the server's message limit: gRPC ends each stream with RESOURCE_EXHAUSTED
    data = sweep_bytes(np.random.default_rng(4), 5000)  # 80 kB
    with serving(ready_engine(detector, grpc_max_message_bytes=64 * 1024)) as server:
        total = service_script._throughput(SimpleNamespace(grpc=target(server)), data, 2, 1.0, 2)
    assert total["broken"] == 2 and total["ok"] == 0
    assert total["sent"] >= 2 and total["errors"] == total["sent"]  # every frame sent went unanswered
