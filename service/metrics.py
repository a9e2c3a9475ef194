"""Prometheus metrics of the service (``GET /metrics``), one registry per engine.

A registry per :class:`ServiceMetrics` rather than prometheus_client's process-global one, so several
engines (tests, a process serving two models) never collide and a test sees only its own counts.

Names follow Prometheus conventions (base units: seconds, bytes; ``_total`` counters):

- ``lasernet_requests_total{transport, method, outcome}``: requests (and stream frames) by result;
  transport ``rest`` or ``grpc``, method the route's name (``detect`` for ``POST /v1/detect``; the v2
  health and metadata routes, ``/metrics`` and ``/docs`` are not counted) or the gRPC method (``Detect``,
  ``StreamDetect``; not ``GetModel`` or the health service); outcome is one of :data:`OUTCOMES`, what the
  client saw: a gRPC call whose answer is ready after its client's deadline passed counts as
  ``deadline_exceeded``, after its client cancelled (or a REST client closed its connection) as
  ``cancelled``, as do the stream frames still
  waiting when a stream is cancelled. A dropped stream frame counts ``dropped`` when it is dropped. Not
  counted: a gRPC message over ``grpc_max_message_bytes``, which gRPC itself refuses (RESOURCE_EXHAUSTED)
  before the service sees it (but a unary Detect, which the service serves from the call's start, ends
  for it as a call cancelled before its message does, and counts ``cancelled``: gRPC tells it nothing
  else), and a call gRPC itself refuses at its concurrent-call limit ("Concurrent RPC
  limit exceeded!", past ``grpc_max_concurrent_rpcs`` and the control calls; the service's own refusal at
  ``grpc_max_concurrent_rpcs`` is counted ``overloaded``); an HTTP
  request the HTTP layer answers (a head over ``http_max_head_bytes``, 431, or slower than
  ``http_head_timeout_s``, 408). REST's oversize bodies (413) are counted ``invalid_argument``.
- ``lasernet_request_duration_seconds{transport, method, outcome}``: wall time of answered requests, server
  side, by the outcome of ``lasernet_requests_total``: a latency objective reads ``outcome="ok"``, because a
  refusal (a 503 when every slot is busy) is answered in a millisecond and would pull every percentile down
  exactly when the service saturates.
- ``lasernet_stage_duration_seconds{stage}``: decode, range_image, network, postprocess, and queue: from
  arrival to the start of decoding (a stream frame's wait in its queue and for a slot; for REST the
  body's upload too, so a slow client shows there).
- ``lasernet_in_flight_requests``: detections admitted and not finished (bounded by max_in_flight).
- ``lasernet_receiving_bodies``: REST request bodies being received (bounded by max_uploads).
- ``lasernet_points_per_sweep``: sweep sizes seen.
- ``lasernet_stream_dropped_frames_total``: frames dropped by the drop-oldest stream policy.
- ``lasernet_open_streams``: open StreamDetect calls.
- ``lasernet_stream_waiting_frames``: stream frames received and waiting to be detected, all streams
  together (dropped frames' tombstones not counted; under "queue", the frame a full queue's reader holds
  counted). A stream that keeps ``stream_queue_size`` frames (or one more) waiting is sending faster
  than the server detects: under the "queue" policy its sender is being held back, under "drop-oldest"
  its frames are being dropped.
- ``lasernet_detections_total{class_name}``: detections answered, by class, after every score floor (a
  request's own ``min_scores`` included): a class vanishing from the answers shows here. Counted with the
  request's ``ok``: a detection whose client had gone (its deadline passed, it cancelled) answered nobody.
- ``lasernet_truncated_answers_total``: OK answers whose post-processing stopped at the model's
  ``max_detections`` (the list full, and more might have passed): over the OK requests, how often the
  cap, not the model, decides what is answered.
- ``lasernet_model_info{name, version, precision}``: 1 for the loaded model.
- ``lasernet_build_info{version, onnxruntime, python}``: 1; the service's and its runtime's versions.
- ``lasernet_limit{name}``: the configured limits (``max_in_flight``, ``max_uploads``, ``max_points``,
  ``http_max_head_bytes``, ``grpc_max_concurrent_rpcs``, ``stream_queue_size``, ...), so a saturation
  alert divides by the limit instead of writing it down again.
- ``process_*``, ``python_gc_*``, ``python_info``: prometheus_client's process collectors (resident memory,
  CPU seconds, open file descriptors; the memory limit of the container is the tight one).
- ``lasernet_ready``: 1 when ready to serve.
- ``lasernet_oldest_detection_seconds``: how long the longest-running detection has run; past
  ``stuck_detection_s`` liveness fails (a hung onnxruntime holds its slot for good).
"""

from __future__ import annotations

import collections
import logging
import math
import platform
import threading
import time
from collections.abc import Callable, Iterable, Mapping

from prometheus_client import (
    GC_COLLECTOR,
    CollectorRegistry,
    Counter,
    Gauge,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.detection import Timings

__all__ = ["CONTENT_TYPE_LATEST", "OUTCOMES", "RequestSummary", "ServiceMetrics"]

log = logging.getLogger("lasernet.requests")

#: Every outcome label value: one per status code family the transports answer.
OUTCOMES = (
    "ok",
    "invalid_argument",  # 400/413/415/422, INVALID_ARGUMENT: the client's sweep or request
    "unauthenticated",  # 401, UNAUTHENTICATED
    "overloaded",  # 503, RESOURCE_EXHAUSTED: max_in_flight (or REST's max_uploads) reached
    "unavailable",  # 503, UNAVAILABLE: not ready or shutting down
    "deadline_exceeded",  # 504, DEADLINE_EXCEEDED: the server could not start the work in time
    "client_timeout",  # 408: the client's body did not arrive in time (its upload, not the server's load)
    "cancelled",  # 499, CANCELLED: the client went away before its answer (nobody read it)
    "dropped",  # stream frames answered DROPPED
    "internal",  # 500, INTERNAL
)

# 10 Hz sweeps: resolution where it matters (10-300 ms), a tail up to the request timeout.
_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
# Up to the request timeout's default (5 s): a stream frame's queue stage can wait that long for a slot.
_STAGE_BUCKETS = (
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0,
)  # fmt: skip
_POINT_BUCKETS = (0, 1_000, 10_000, 30_000, 60_000, 100_000, 130_000, 200_000, 300_000)


def _version() -> str:
    from service import __version__

    return __version__


def _onnxruntime_version() -> str:
    try:
        import onnxruntime
    except ImportError:  # metrics without a runtime (a test's engine with a stand-in detector)
        return "none"
    return onnxruntime.__version__


class RequestSummary:
    """What was answered since the last summary line, one INFO line per ``interval_s`` at most.

    A line per request would flood a log at 10 Hz per vehicle; none leaves an operator reading logs
    blind. :meth:`add` counts a request by transport and outcome and keeps its time (the first
    ``max_samples`` of the interval, for the percentiles). The interval opens with the first answer after
    the last line, and the answer that comes ``interval_s`` or more after that gets the line, or
    :meth:`flush` does when it is called after that (``lasernet serve`` calls it on a timer and at its
    stop), so a quiet server writes nothing. Thread-safe.

    The percentiles are nearest-rank (p50 the lower median): each is a time some request took, where
    ``lasernet replay``'s summary interpolates (``np.percentile``); the two differ by at most the gap
    between neighbouring times.
    """

    def __init__(
        self,
        interval_s: float = 60.0,
        *,
        max_samples: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(interval_s) and interval_s > 0):
            raise ValueError(f"interval_s must be a finite number > 0, got {interval_s}")
        self._interval_s, self._max_samples, self._clock = interval_s, max_samples, clock
        self._lock = threading.Lock()
        self._since = clock()
        self._counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self._seconds: list[float] = []

    def add(self, transport: str, outcome: str, seconds: float | None) -> str | None:
        with self._lock:
            now = self._clock()
            if not self._counts:  # the first answer after a line (or a quiet spell) opens the interval
                self._since = now
            self._counts[transport, outcome] += 1
            if seconds is not None and outcome == "ok" and len(self._seconds) < self._max_samples:
                self._seconds.append(seconds)
            return self._take_line(now, force=False)

    def flush(self, *, force: bool = False) -> str | None:
        """The line of the interval when it has run ``interval_s`` (or at once with ``force``: a stop) and
        holds any answer; None otherwise. A timer calls it, so a burst followed by silence is reported
        within an interval rather than with the next answer, hours later."""
        with self._lock:
            return self._take_line(self._clock(), force=force)

    def _take_line(self, now: float, *, force: bool) -> str | None:
        """The interval's line, and a new interval, when it is due (under the lock)."""
        if not self._counts or (not force and now - self._since < self._interval_s):
            return None
        line = self._line(now - self._since)
        self._since, self._counts, self._seconds = now, collections.Counter(), []
        return line

    def _line(self, elapsed: float) -> str:
        parts = []
        for transport in sorted({t for t, _ in self._counts}):
            outcomes = {o: n for (t, o), n in self._counts.items() if t == transport}
            detail = ", ".join(f"{o} {outcomes[o]}" for o in OUTCOMES if o in outcomes)
            parts.append(f"{transport} {sum(outcomes.values())} ({detail})")
        line = f"answered in the last {elapsed:.0f} s: " + "; ".join(parts)
        if self._seconds:
            ordered = sorted(self._seconds)
            p50 = ordered[(len(ordered) - 1) // 2]
            p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
            line += f"; ok p50 {1e3 * p50:.0f} ms, p99 {1e3 * p99:.0f} ms"
        return line


class ServiceMetrics:
    """The service's counters, gauges and histograms in their own registry.

    summary_every_s: a :class:`RequestSummary` line (logger ``lasernet.requests``, INFO) at most this
    often while requests are answered; None: no summary lines.
    """

    def __init__(self, summary_every_s: float | None = None) -> None:
        self.summary = None if summary_every_s is None else RequestSummary(summary_every_s)
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "lasernet_requests", "Requests and stream frames by result.",
            ("transport", "method", "outcome"), registry=r,
        )  # fmt: skip
        self.request_seconds = Histogram(
            "lasernet_request_duration_seconds", "Server-side wall time of answered requests, by outcome.",
            ("transport", "method", "outcome"), buckets=_LATENCY_BUCKETS, registry=r,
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
        self.waiting_frames = Gauge(
            "lasernet_stream_waiting_frames", "Stream frames received and waiting to be detected.", registry=r
        )
        self.model_info = Gauge(
            "lasernet_model_info", "The loaded model (value 1).", ("name", "version", "precision"), registry=r
        )
        self.ready = Gauge("lasernet_ready", "1 when the service is ready to serve.", registry=r)
        self.oldest_detection = Gauge(
            "lasernet_oldest_detection_seconds",
            "How long the longest-running detection has run (0: none runs).", registry=r,
        )  # fmt: skip
        self.build_info = Gauge(
            "lasernet_build_info", "The service's version and its runtime's (value 1).",
            ("version", "onnxruntime", "python"), registry=r,
        )  # fmt: skip
        self.build_info.labels(_version(), _onnxruntime_version(), platform.python_version()).set(1)
        self.limits = Gauge(
            "lasernet_limit", "A configured limit of the service, by setting name.", ("name",), registry=r
        )
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        if GC_COLLECTOR is not None:
            GCCollector(registry=r)
        self.detections = Counter(
            "lasernet_detections", "Detections answered, by class (after every score floor).",
            ("class_name",), registry=r,
        )  # fmt: skip
        self.truncated = Counter(
            "lasernet_truncated_answers",
            "Answers whose post-processing stopped at the model's max_detections.", registry=r,
        )  # fmt: skip

    def observe_answer(self, labels: Iterable[str], truncated: bool) -> None:
        """Count one OK answer's detections by class, and whether its list stopped at max_detections: per
        class, boxes a sweep is this rate over the OK requests' (with score floors set, a watch on what the
        model finds, e.g. after a sensor change). The transports call it once the answer is the client's:
        a detection whose client had gone (its deadline passed, it cancelled) is not an answer."""
        for name, count in collections.Counter(labels).items():
            self.detections.labels(name).inc(count)
        if truncated:
            self.truncated.inc()

    def observe_request(self, transport: str, method: str, outcome: str, seconds: float | None) -> None:
        """Count one request (or stream frame); ``seconds`` is its server-side wall time (None: not timed)."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        self.requests.labels(transport, method, outcome).inc()
        if seconds is not None:
            self.request_seconds.labels(transport, method, outcome).observe(seconds)
        if self.summary is not None:
            line = self.summary.add(transport, outcome, seconds)
            if line is not None:
                log.info(line)

    def flush_summary(self, *, force: bool = False) -> None:
        """Log the summary line that is due (:meth:`RequestSummary.flush`); nothing without a summary."""
        line = None if self.summary is None else self.summary.flush(force=force)
        if line is not None:
            log.info(line)

    def set_limits(self, limits: Mapping[str, float]) -> None:
        """Publish the configured limits (``lasernet_limit{name}``)."""
        for name, value in limits.items():
            self.limits.labels(name).set(value)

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
