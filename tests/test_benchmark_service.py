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


def test_unary_rows_take_turns_and_pool_their_rounds(service_script, monkeypatch) -> None:
    calls: list[str] = []

    def rest(base, body, requests, media, client):
        calls.append(f"{client} {media}")
        return [float(len(calls))] * requests, [1.0] * requests, [0.0] * requests

    def grpc(target, data, requests):
        calls.append("grpc")
        return [float(len(calls))] * requests, [1.0] * requests

    monkeypatch.setattr(service_script, "_rest_rtts", rest)
    monkeypatch.setattr(service_script, "grpc_rtts", grpc)
    monkeypatch.setattr(service_script, "_clients", lambda: ("httpx",))
    server = SimpleNamespace(http="http://127.0.0.1:1", grpc="127.0.0.1:1")
    rows = service_script._unary(server, np.zeros((3, 4), "<f4").tobytes(), requests=6, rounds=3)

    binary, json_body = "httpx application/octet-stream", "httpx application/json"
    assert calls == [binary, json_body, "grpc", json_body, "grpc", binary, "grpc", binary, json_body]
    assert [r["name"] for r in rows] == [
        "REST, binary body (httpx)",
        "REST, JSON body (httpx)",
        "gRPC Detect",
    ]
    # 2 requests a round, 3 rounds, pooled: the binary row ran 1st, 6th and 8th, so its median is 6.
    assert [r["p50"] for r in rows] == [6.0, 4.0, 5.0]
    assert [r["overhead"] for r in rows] == [5.0, 3.0, 4.0]


def test_a_run_stops_when_the_server_does_not_run_surround_as_asked(service_script, tiny_model_path) -> None:
    """The rows are labelled with what the server says it runs (a real REST server on loopback): asked for
    surround, a plain server stops the run, and each server passes when asked for what it runs."""
    from service.detector import Detector, DetectorSettings
    from service.engine import DetectionEngine
    from service.rest import create_app
    from service.settings import ServiceSettings
    from tests.service.rest_helpers import running_server

    for surround in (False, True):
        detector = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=surround))
        engine = DetectionEngine(ServiceSettings(), detector=detector)
        engine.load()
        with running_server(create_app(engine=engine)) as url:
            service_script.check_served_surround(url, surround)
            with pytest.raises(SystemExit, match="asked for surround"):
                service_script.check_served_surround(url, not surround)
