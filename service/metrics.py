"""Prometheus metrics of the service (``GET /metrics``), one registry per engine.

A registry per :class:`ServiceMetrics` rather than prometheus_client's process-global one, so several
engines (tests, a process serving two models) never collide and a test sees only its own counts.

Names follow Prometheus conventions (base units: seconds, bytes; ``_total`` counters):

- ``lasernet_requests_total{transport, method, outcome}``: requests (and stream frames) by result;
  outcome is one of :data:`OUTCOMES`. A gRPC Detect whose client deadline passed while it ran counts
  as ``deadline_exceeded``, what the client saw. Not counted: a gRPC message over
  ``grpc_max_message_bytes``, which gRPC itself refuses (RESOURCE_EXHAUSTED) before the service sees
  it; REST's oversize bodies (413) are counted ``invalid_argument``.
- ``lasernet_request_duration_seconds{transport, method}``: wall time of answered requests, server side.
- ``lasernet_stage_duration_seconds{stage}``: decode, range_image, network, postprocess, and queue: from
  arrival to the start of decoding (a stream frame's wait in its queue and for a slot; for REST the
  body's upload too, so a slow client shows there).
- ``lasernet_in_flight_requests``: detections admitted and not finished (bounded by max_in_flight).
- ``lasernet_receiving_bodies``: REST request bodies being received (bounded by max_uploads).
- ``lasernet_points_per_sweep``: sweep sizes seen.
- ``lasernet_stream_dropped_frames_total``: frames dropped by the drop-oldest stream policy.
- ``lasernet_open_streams``: open StreamDetect calls.
- ``lasernet_model_info{name, version, precision}``: 1 for the loaded model.
- ``lasernet_ready``: 1 when ready to serve.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.detection import Timings

__all__ = ["CONTENT_TYPE_LATEST", "OUTCOMES", "ServiceMetrics"]

#: Every outcome label value: one per status code family the transports answer.
OUTCOMES = (
    "ok",
    "invalid_argument",  # 400/413/415/422, INVALID_ARGUMENT: the client's sweep or request
    "unauthenticated",  # 401, UNAUTHENTICATED
    "overloaded",  # 503, RESOURCE_EXHAUSTED: max_in_flight (or REST's max_uploads) reached
    "unavailable",  # 503, UNAVAILABLE: not ready or shutting down
    "deadline_exceeded",  # 504, DEADLINE_EXCEEDED
    "dropped",  # stream frames answered DROPPED
    "internal",  # 500, INTERNAL
)

# 10 Hz sweeps: resolution where it matters (10-300 ms), a tail up to the request timeout.
_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
_STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0)
_POINT_BUCKETS = (0, 1_000, 10_000, 30_000, 60_000, 100_000, 130_000, 200_000, 300_000)


class ServiceMetrics:
    """The service's counters, gauges and histograms in their own registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "lasernet_requests", "Requests and stream frames by result.",
            ("transport", "method", "outcome"), registry=r,
        )  # fmt: skip
        self.request_seconds = Histogram(
            "lasernet_request_duration_seconds", "Server-side wall time of answered requests.",
            ("transport", "method"), buckets=_LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        self.stage_seconds = Histogram(
            "lasernet_stage_duration_seconds", "Time per detection stage.",
            ("stage",), buckets=_STAGE_BUCKETS, registry=r,
        )  # fmt: skip
        self.in_flight = Gauge(
            "lasernet_in_flight_requests", "Detections admitted and not finished.", registry=r
        )
        self.receiving = Gauge("lasernet_receiving_bodies", "REST request bodies being received.", registry=r)
        self.points = Histogram(
            "lasernet_points_per_sweep", "Points per decoded sweep.", buckets=_POINT_BUCKETS, registry=r
        )
        self.dropped = Counter(
            "lasernet_stream_dropped_frames", "Frames dropped by the drop-oldest stream policy.", registry=r
        )
        self.open_streams = Gauge("lasernet_open_streams", "Open StreamDetect calls.", registry=r)
        self.model_info = Gauge(
            "lasernet_model_info", "The loaded model (value 1).", ("name", "version", "precision"), registry=r
        )
        self.ready = Gauge("lasernet_ready", "1 when the service is ready to serve.", registry=r)

    def observe_request(self, transport: str, method: str, outcome: str, seconds: float | None) -> None:
        """Count one request (or stream frame); ``seconds`` is its server-side wall time (None: not timed)."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        self.requests.labels(transport, method, outcome).inc()
        if seconds is not None:
            self.request_seconds.labels(transport, method).observe(seconds)

    def observe_timings(self, timings: Timings, queue_ms: float = 0.0) -> None:
        """Record one detection's stage times (milliseconds in, seconds out)."""
        for stage, ms in (
            ("decode", timings.decode),
            ("range_image", timings.range_image),
            ("network", timings.network),
            ("postprocess", timings.postprocess),
            ("queue", queue_ms),
        ):
            self.stage_seconds.labels(stage).observe(ms / 1e3)

    def exposition(self) -> bytes:
        """The registry in the Prometheus text format (serve with :data:`CONTENT_TYPE_LATEST`)."""
        return generate_latest(self.registry)
