"""The INFO summary of what was answered: one line per interval while requests come, counts by transport
and outcome, nearest-rank percentiles of the answered ones; and on a real server."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from service.metrics import RequestSummary, ServiceMetrics


def nearest_rank(values: list[float], q: float) -> float:
    """The smallest value with at least q of the values at or below it (the slow, plain definition)."""
    ordered = sorted(values)
    for value in ordered:
        if sum(v <= value for v in ordered) >= q * len(ordered):
            return value
    return ordered[-1]


def test_one_line_per_interval_with_counts_and_percentiles(rng: np.random.Generator) -> None:
    now = [0.0]
    summary = RequestSummary(60.0, clock=lambda: now[0])
    times = list(rng.uniform(0.02, 0.4, 250))
    for k, seconds in enumerate(times):
        now[0] = 59.0 * k / len(times)  # all inside the first minute: no line yet
        assert summary.add("grpc", "ok", float(seconds)) is None
    assert summary.add("rest", "invalid_argument", 0.001) is None
    assert summary.add("grpc", "dropped", None) is None
    now[0] = 60.0
    line = summary.add("rest", "ok", None)  # untimed: counted, not in the percentiles
    assert line is not None and line.startswith("answered in the last 60 s: ")
    assert "grpc 251 (ok 250, dropped 1)" in line and "rest 2 (ok 1, invalid_argument 1)" in line
    p50, p99 = (1e3 * nearest_rank(times, q) for q in (0.5, 0.99))
    assert f"ok p50 {p50:.0f} ms, p99 {p99:.0f} ms" in line
    # the counts start again with the next answer, however long the quiet spell was
    now[0] = 200.0
    assert summary.add("rest", "unavailable", 0.002) is None
    now[0] = 261.0
    assert summary.add("rest", "unavailable", 0.002) == "answered in the last 61 s: rest 2 (unavailable 2)"


def test_flush_writes_a_due_line_without_a_next_answer_and_everything_when_forced() -> None:
    now = [0.0]
    summary = RequestSummary(10.0, clock=lambda: now[0])
    assert summary.flush() is None and summary.flush(force=True) is None  # nothing answered: no line
    summary.add("grpc", "dropped", None)
    now[0] = 9.0
    assert summary.flush() is None  # the interval is not over
    now[0] = 10.5
    assert summary.flush() == "answered in the last 10 s: grpc 1 (dropped 1)"
    assert summary.flush() is None  # counted once
    summary.add("rest", "ok", 0.25)
    now[0] = 11.0
    assert summary.flush(force=True) == "answered in the last 0 s: rest 1 (ok 1); ok p50 250 ms, p99 250 ms"
    now[0] = 30.0
    assert summary.add("rest", "ok", None) is None  # a new interval opens with the next answer


def test_bad_intervals_are_refused() -> None:
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="interval_s"):
            RequestSummary(bad)
    assert ServiceMetrics().summary is None  # off unless asked for


def test_a_server_logs_the_summary_of_its_answers(
    tiny_model_path, caplog: pytest.LogCaptureFixture, rng: np.random.Generator
) -> None:
    """Through the real REST app on loopback: the line comes with the first answer after the interval,
    counting every answer of the interval by outcome."""
    import httpx

    from service.detector import Detector
    from service.engine import DetectionEngine
    from service.rest import create_app
    from service.settings import ServiceSettings
    from tests.service.grpc_helpers import sweep_bytes
    from tests.service.rest_helpers import running_server

    caplog.set_level(logging.INFO, logger="lasernet.requests")
    engine = DetectionEngine(ServiceSettings(request_summary_s=0.5), detector=Detector(tiny_model_path))
    engine.load()
    body = sweep_bytes(rng, 500)
    with running_server(create_app(engine=engine)) as url:
        for content in (body, body, b"\0" * 17):  # two sweeps, one body that is no whole rows
            httpx.post(f"{url}/v1/detect", content=content, timeout=30)
        time.sleep(0.6)
        assert httpx.post(f"{url}/v1/detect", content=body, timeout=30).status_code == 200
    lines = [r.getMessage() for r in caplog.records if r.name == "lasernet.requests"]
    assert len(lines) == 1 and "rest 4 (ok 3, invalid_argument 1); ok p50 " in lines[0], lines
    assert DetectionEngine(ServiceSettings(request_summary_s=0)).metrics.summary is None
