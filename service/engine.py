"""The transport-neutral core of ``lasernet serve``: one Detector, admission, decoding, auth, metrics.

REST (:mod:`service.rest`) and gRPC (:mod:`service.grpc_server`) are thin adapters over one
:class:`DetectionEngine`: they turn bytes into calls of :meth:`DetectionEngine.decode`,
:meth:`DetectionEngine.admit` and :meth:`DetectionEngine.detect`, and the domain errors those raise into
status codes with the one table below. Nothing here knows about HTTP or gRPC.

Lifecycle (:class:`EngineState`)::

    STARTING --load()--> READY --begin_drain()--> DRAINING --(in-flight work done)--> stopped by the caller
        \\--load() fails--> FAILED

Admission is a non-blocking counter, not a queue: when ``max_in_flight`` detections are running (or
waiting for a core) the next request is refused at once with :class:`OverloadedError`, so overload shows
up as fast 503s / RESOURCE_EXHAUSTED a load balancer can act on, instead of a growing, invisible queue.

Error → status (the transports use exactly this):

=============================  ====  ==================  =====================
error                          HTTP  gRPC                metrics outcome
=============================  ====  ==================  =====================
UnsupportedMediaTypeError      415   INVALID_ARGUMENT    invalid_argument
BodyTooLargeError              413   INVALID_ARGUMENT    invalid_argument
InvalidSweepError              400   INVALID_ARGUMENT    invalid_argument
UnauthenticatedError           401   UNAUTHENTICATED     unauthenticated
OverloadedError                503   RESOURCE_EXHAUSTED  overloaded
NotReadyError                  503   UNAVAILABLE         unavailable
DeadlineExceededError          504   DEADLINE_EXCEEDED   deadline_exceeded
ClientTimeoutError             408   DEADLINE_EXCEEDED   client_timeout
ClientGoneError                499   CANCELLED           cancelled
any other LaserNetError        500   INTERNAL            internal
=============================  ====  ==================  =====================

REST receives a body whole under a slot of its own (:meth:`DetectionEngine.receiving`, ``max_uploads``)
before its detection takes an in-flight slot, so a slow upload never holds a detection slot; it answers
408 (``client_timeout``) for a body that has not fully arrived by the deadline
(:class:`service.rest.RequestBodyTimeoutError`); gRPC's Detect answers DEADLINE_EXCEEDED
(``client_timeout``) for a call whose message has not arrived by then. Both adapters run
:meth:`DetectionEngine.check_body` before they take the in-flight slot and :meth:`DetectionEngine.decode`
inside it.
"""

from __future__ import annotations

import enum
import hmac
import itertools
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from prometheus_client import Gauge

from service.detection import DetectionResult
from service.detector import Detector, DetectorSettings, default_model_path
from service.errors import (
    ClientGoneError,
    ClientTimeoutError,
    DeadlineExceededError,
    InvalidSweepError,
    LaserNetError,
    ModelFailedError,
    NotReadyError,
    OverloadedError,
    SensorModelError,
    UnauthenticatedError,
)
from service.log_budget import LogBudget
from service.metrics import ServiceMetrics
from service.postprocess import PostprocessConfig
from service.range_image import RowMode
from service.rings import FIELD_WITHOUT_RING
from service.settings import ServiceSettings
from service.sweep import (
    DEFAULT_FIELDS,
    MAX_FRAME_ID,
    Sweep,
    check_frame_id,
    check_npy_header,
    check_packed_size,
    quoted,
    sweep_from_bytes,
    sweep_from_json_points,
    sweep_from_npy_bytes,
)

__all__ = [
    "MEDIA_TYPES",
    "BodyTooLargeError",
    "DecodedSweep",
    "DetectionEngine",
    "EngineState",
    "UnsupportedMediaTypeError",
    "media_kind",
    "outcome_of",
]

log = logging.getLogger("lasernet.engine")

#: Request body encodings of a sweep.
MEDIA_TYPES = ("application/octet-stream", "application/x-npy", "application/json")


class _SettingsLimit:
    """The default of :meth:`DetectionEngine.decode`'s ``max_bytes``: the settings' ``max_body_bytes``."""


_SETTINGS_LIMIT = _SettingsLimit()

_NO_POINTS = "the sweep has no points"


def media_kind(content_type: str) -> str:
    """A Content-Type without its parameters, lower case; ``application/octet-stream`` when empty."""
    return content_type.split(";", 1)[0].strip().lower() or "application/octet-stream"


class UnsupportedMediaTypeError(InvalidSweepError):
    """The body's media type is none of :data:`MEDIA_TYPES` (HTTP 415)."""


class BodyTooLargeError(InvalidSweepError):
    """The body is larger than ``max_body_bytes`` (HTTP 413)."""


class EngineState(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    DRAINING = "draining"
    FAILED = "failed"


@dataclass(frozen=True)
class DecodedSweep:
    """A request's sweep with what the body said about it (JSON bodies may carry frame id and time)."""

    sweep: Sweep
    decode_ms: float
    frame_id: str | None = None
    timestamp_ns: int | None = None


def outcome_of(exc: BaseException) -> str:
    """The metrics outcome label of an error (module docstring table)."""
    if isinstance(exc, InvalidSweepError):
        return "invalid_argument"
    if isinstance(exc, UnauthenticatedError):
        return "unauthenticated"
    if isinstance(exc, OverloadedError):
        return "overloaded"
    if isinstance(exc, NotReadyError):
        return "unavailable"
    if isinstance(exc, ClientTimeoutError):
        return "client_timeout"
    if isinstance(exc, ClientGoneError):
        return "cancelled"
    if isinstance(exc, DeadlineExceededError):
        return "deadline_exceeded"
    return "internal"


@dataclass
class _Slots:
    """A non-blocking count of held slots (guarded by the engine's lock): what they hold and the setting
    that limits them (both for the refusal's message), its value, and the gauge that shows the count."""

    what: str
    setting: str
    limit: int
    gauge: Gauge
    held: int = 0


#: The settings ``lasernet_limit{name}`` publishes: what saturation and memory alerts divide by.
PUBLISHED_LIMITS = (
    "max_in_flight",
    "max_uploads",
    "max_points",
    "max_body_bytes",
    "http_max_head_bytes",
    "http_head_timeout_s",
    "grpc_max_message_bytes",
    "grpc_max_concurrent_rpcs",
    "stream_queue_size",
    "request_timeout_s",
    "stuck_detection_s",
)


class DetectionEngine:
    """One Detector behind admission control, shared by every transport of a process (thread-safe).

    settings: the service settings (limits, model, keys). detector: an already built Detector (tests and
    embedders); None builds one from ``settings.model`` in :meth:`load`.
    """

    def __init__(self, settings: ServiceSettings, *, detector: Detector | None = None) -> None:
        self.settings = settings
        self.metrics = ServiceMetrics(summary_every_s=settings.request_summary_s or None)
        #: The limits a client stays within, by setting name (:data:`PUBLISHED_LIMITS`): published as
        #: ``lasernet_limit{name}`` and in the model metadata.
        self.limits: dict[str, int | float] = {name: getattr(settings, name) for name in PUBLISHED_LIMITS}
        self.metrics.set_limits(self.limits)
        self._detector = detector
        self._state = EngineState.STARTING
        self._failure: str | None = None
        self._lock = threading.Condition()
        self._detections = _Slots(
            "detections in flight", "max_in_flight", settings.max_in_flight, self.metrics.in_flight
        )
        self._uploads = _Slots(
            "request bodies being received", "max_uploads", settings.max_uploads, self.metrics.receiving
        )
        self._keys = tuple(key.encode() for key in settings.accepted_keys())
        #: Start times (time.monotonic) of the detections running now, by a token per call: counted where
        #: they run, not by the slots, which a REST request's cancel gives back while its thread runs on.
        self._running: dict[int, float] = {}
        self._running_tokens = itertools.count()
        self.metrics.oldest_detection.set_function(self.oldest_detection_s)
        self._listeners: list[Callable[[EngineState], None]] = []
        self._telling = threading.RLock()  # one state change told at a time (add_state_listener)
        #: Refused credentials are logged within this budget, both transports together (a scanner
        #: would otherwise fill the log); the lines held back are counted in the next one.
        self.refusal_log = LogBudget(lines=20, interval_s=60.0)

    # ------------------------------------------------------------------ lifecycle
    @property
    def state(self) -> EngineState:
        return self._state

    def add_state_listener(self, callback: Callable[[EngineState], None]) -> None:
        """Call ``callback(new_state)`` on every state change (e.g. to flip gRPC health), and once now.

        Calls come one at a time, each with the state current when it is made, so the last call a
        listener gets is always the engine's state (a READY told late cannot follow the DRAINING of a
        SIGTERM that came as the model finished loading: health would say SERVING through the drain)."""
        with self._lock:
            self._listeners.append(callback)
        self._tell([callback])

    def _tell(self, listeners: list[Callable[[EngineState], None]]) -> None:
        # Outside self._lock (a listener may take its own locks); under a lock of its own, so calls from
        # two changes never interleave, and the state read under it is never older than a change told.
        with self._telling:
            state = self._state
            for callback in listeners:
                callback(state)

    def _set_state(self, state: EngineState, *, only_from: tuple[EngineState, ...] | None = None) -> bool:
        """Turn ``state`` (and tell the listeners); with ``only_from``, only from one of those states, tested
        under the same lock, so a drain that begins while the model loads is never overwritten by READY.
        Returns whether the state changed."""
        with self._lock:
            if self._state is state or (only_from is not None and self._state not in only_from):
                return False
            self._state = state
            self.metrics.ready.set(1 if state is EngineState.READY else 0)
            listeners = list(self._listeners)
            self._lock.notify_all()
        self._tell(listeners)
        return True

    @property
    def ready(self) -> bool:
        return self._state is EngineState.READY

    @property
    def failure(self) -> str | None:
        """Why :meth:`load` failed (None unless FAILED)."""
        return self._failure

    def load(self) -> Detector:
        """Build (or adopt) the Detector, warm it up and turn READY. Blocking: seconds for a big model.

        Raises:
            ModelError: the model file is missing, corrupt or does not match this runtime (state FAILED).
        """
        try:
            if self._detector is None:
                path = self.settings.model if self.settings.model is not None else default_model_path()
                log.info("loading model %s", path)
                # threads=None: the Detector uses the CPUs this process may use (its cgroup limit included).
                self._detector = Detector(
                    path,
                    settings=DetectorSettings(
                        intra_op_threads=self.settings.threads,
                        warmup=True,
                        flip_average=self.settings.flip_average,
                        postprocess_overrides=self.settings.postprocess_overrides(),
                        surround=self.settings.surround,
                    ),
                )
        except LaserNetError as exc:
            self._failure = str(exc)
            self._set_state(EngineState.FAILED)
            raise
        except Exception as exc:  # anything else must not leave readiness "still loading" forever
            self._failure = f"unexpected {type(exc).__name__}: {exc}"
            self._set_state(EngineState.FAILED)
            raise
        m = self._detector.metadata
        self.metrics.model_info.labels(m.model_name, m.model_version, m.precision).set(1)
        if not self._set_state(EngineState.READY, only_from=(EngineState.STARTING,)):
            return self._detector  # a drain began while it loaded: loaded, not ready (the server says so)
        d = self._detector
        log.info(
            "ready: model %s %s (%s, %s)%s",
            m.model_name, m.model_version, m.precision, d.model_path, _running_with(d),
        )  # fmt: skip
        return self._detector

    def begin_drain(self) -> None:
        """Stop admitting work (readiness turns false); running detections finish."""
        self._set_state(EngineState.DRAINING, only_from=(EngineState.STARTING, EngineState.READY))

    def wait_idle(self, timeout: float | None, *, uploads: bool = False) -> bool:
        """Wait until no detection is in flight (and, with ``uploads``, no REST body is arriving); False if
        ``timeout`` seconds passed first."""
        with self._lock:
            return self._lock.wait_for(
                lambda: self._detections.held == 0 and not (uploads and self._uploads.held),
                timeout=timeout,
            )

    @property
    def in_flight(self) -> int:
        return self._detections.held

    @property
    def uploading(self) -> int:
        """REST request bodies arriving now (each holds one of ``max_uploads``)."""
        return self._uploads.held

    @property
    def model_loaded(self) -> bool:
        """Whether the model is loaded and warm: READY, or DRAINING after it loaded (a stop that came while
        it loaded leaves it not loaded until the load ends)."""
        return self._detector is not None and self._state in (EngineState.READY, EngineState.DRAINING)

    @property
    def detector(self) -> Detector:
        """The loaded Detector. Raises NotReadyError while STARTING or FAILED."""
        if self._detector is None or self._state in (EngineState.STARTING, EngineState.FAILED):
            raise self.not_ready_error()
        return self._detector

    def not_ready_error(self) -> NotReadyError:
        """The error of a request refused because the engine is not READY (ModelFailedError when FAILED)."""
        reason = self.not_ready_reason()
        return ModelFailedError(reason) if self._state is EngineState.FAILED else NotReadyError(reason)

    def not_ready_reason(self) -> str:
        """Why the engine does not admit work now (for 503 / UNAVAILABLE messages and readiness)."""
        if self._state is EngineState.DRAINING:
            return "the server is shutting down; retry on another replica"
        if self._state is EngineState.FAILED:
            return f"the model failed to load: {self._failure}"
        if self._state is EngineState.READY:
            return ""
        return "the model is still loading; retry shortly"

    # ------------------------------------------------------------------ requests
    def oldest_detection_s(self) -> float:
        """How long the longest-running detection has run, seconds (0 when none runs)."""
        with self._lock:
            started = min(self._running.values(), default=None)
        return 0.0 if started is None else time.monotonic() - started

    def stuck_reason(self) -> str | None:
        """Why the process should be restarted: a detection running past ``stuck_detection_s``; None
        when none is (or the setting is 0)."""
        limit = self.settings.stuck_detection_s
        oldest = self.oldest_detection_s()
        if not limit or oldest <= limit:
            return None
        return (
            f"a detection has run {oldest:.2f} s, longer than stuck_detection_s={limit:g}: it cannot be "
            "interrupted, so restart the process"
        )

    @property
    def auth_enabled(self) -> bool:
        return bool(self._keys)

    @property
    def api_key_count(self) -> int:
        """How many API keys are accepted (0: authentication off)."""
        return len(self._keys)

    def authenticate(self, authorization: str | None) -> None:
        """Check an ``Authorization`` header / metadata value (``Bearer KEY``) when API keys are set.

        Compares in constant time against every key. Raises UnauthenticatedError; its message never
        contains what the client sent.
        """
        if not self._keys:
            return
        if not authorization:
            raise UnauthenticatedError("missing API key: send the header 'Authorization: Bearer <key>'")
        scheme, _, token = authorization.strip().partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise UnauthenticatedError("malformed Authorization: expected 'Bearer <key>'")
        sent = token.strip().encode()
        # Check every key (no early exit), so timing does not tell which key prefix matched.
        matched = False
        for key in self._keys:
            matched |= hmac.compare_digest(sent, key)
        if not matched:
            raise UnauthenticatedError("invalid API key")

    @contextmanager
    def admit(self, *, during_drain: bool = False) -> Iterator[None]:
        """Hold one in-flight slot for the duration of the block.

        during_drain: also admit while DRAINING, for work the server took in before the drain began (a
        gRPC stream's frames already read, a REST body whose upload began), which a drain finishes as it
        finishes the detections running.

        Raises (at entry, never blocking): NotReadyError (loading, failed, draining unless
        ``during_drain``); OverloadedError (``max_in_flight`` reached).
        """
        with self._hold(self._detections, during_drain=during_drain):
            yield

    @contextmanager
    def receiving(self) -> Iterator[None]:
        """Hold one of REST's ``max_uploads`` body slots while a request body arrives (apart from the
        in-flight slots, which :meth:`admit` takes once the body is whole). An upload that began is work
        the server took in: a drain waits for it (:meth:`wait_idle` with ``uploads``), and its detection
        is admitted with ``during_drain`` (taken before this slot is released, so the drain sees no gap).

        Raises (at entry, never blocking): NotReadyError (loading, failed, draining): no body is read for
        work that cannot be admitted; OverloadedError (``max_uploads`` reached).
        """
        with self._hold(self._uploads):
            yield

    @contextmanager
    def _hold(self, slots: _Slots, *, during_drain: bool = False) -> Iterator[None]:
        """One of ``slots.limit`` slots for the block, its gauge kept in step; released with a notify, so
        :meth:`wait_idle` wakes."""
        with self._lock:
            admitted = (EngineState.READY, EngineState.DRAINING) if during_drain else (EngineState.READY,)
            if self._state not in admitted:
                raise self.not_ready_error()
            if slots.held >= slots.limit:
                raise OverloadedError(
                    f"{slots.held} {slots.what}, the limit ({slots.setting}={slots.limit}); "
                    "retry later or add replicas"
                )
            slots.held += 1
            slots.gauge.set(slots.held)
        try:
            yield
        finally:
            with self._lock:
                slots.held -= 1
                slots.gauge.set(slots.held)
                self._lock.notify_all()

    def decode(
        self,
        data: bytes | memoryview,
        *,
        media_type: str = "application/octet-stream",
        fields: Sequence[str] | None = None,
        intensity_scale: float = 1.0,
        max_bytes: int | _SettingsLimit | None = _SETTINGS_LIMIT,
    ) -> DecodedSweep:
        """Decode a request body into a validated, non-empty sweep.

        media_type: one of :data:`MEDIA_TYPES` (parameters such as ``; charset=utf-8`` are ignored).
        fields: the row layout of packed float32 bodies (default x,y,z,intensity); not allowed with the
        self-describing npy and JSON bodies. JSON bodies are ``{"points": [[x, y, z, i(, ring)], ...],
        "frame_id": str?, "timestamp_ns": int?}``. max_bytes: the largest body accepted; by default the
        settings' ``max_body_bytes`` (REST's limit); None for none, as gRPC passes: its messages are bounded
        by ``grpc_max_message_bytes`` before they are read.

        Raises:
            BodyTooLargeError, UnsupportedMediaTypeError, InvalidSweepError (empty, malformed, too many
            points, NaN, ... with a message that says what is wrong).
        """
        start = time.perf_counter()
        kind = self._check_envelope(data, media_type, fields, max_bytes)
        limit = self.settings.max_points
        frame_id = timestamp_ns = None
        if kind == "application/octet-stream":
            sweep = sweep_from_bytes(
                data, DEFAULT_FIELDS if fields is None else fields,
                intensity_scale=intensity_scale, max_points=limit,
            )  # fmt: skip
        elif kind == "application/x-npy":
            sweep = sweep_from_npy_bytes(data, intensity_scale=intensity_scale, max_points=limit)
        else:
            body = _parse_json(data, limit)
            sweep = sweep_from_json_points(body["points"], intensity_scale=intensity_scale, max_points=limit)
            frame_id, timestamp_ns = _json_frame(body)
        if sweep.num_points == 0:
            raise InvalidSweepError(_NO_POINTS)
        self.metrics.points.observe(sweep.num_points)
        return DecodedSweep(sweep, 1e3 * (time.perf_counter() - start), frame_id, timestamp_ns)

    def check_body(
        self,
        data: bytes | memoryview,
        *,
        media_type: str = "application/octet-stream",
        fields: Sequence[str] | None = None,
        max_bytes: int | _SettingsLimit | None = _SETTINGS_LIMIT,
        ring_method: str | None = None,
    ) -> str:
        """The checks of :meth:`decode` that read no point: the size, the media type, ``fields``, and what
        the length (packed float32) or the header (npy) says; and, when ``ring_method`` (None: the
        settings' default) is ``field``, that the layout has a ring column (what :meth:`detect` would
        refuse; a JSON body's rows are not looked at). Constant time for packed bodies; an npy
        header is parsed, microseconds for what numpy.save writes and up to tens of milliseconds for
        the longest header accepted (10 kB), whatever the body's size.

        The adapters run it before they take a detection slot, so that a body malformed in these ways is
        a 4xx / INVALID_ARGUMENT even while every detection slot is busy, which a client does not retry
        (a 503 it would). What only decoding finds (a NaN, a JSON body's structure) is still found in
        the slot: decoding JSON takes hundreds of milliseconds, which the slots bound. Arguments as for
        :meth:`decode`; returns the body's media type without parameters.

        Raises:
            BodyTooLargeError, UnsupportedMediaTypeError, InvalidSweepError.
        """
        kind = self._check_envelope(data, media_type, fields, max_bytes)
        limit = self.settings.max_points
        layout: Sequence[str] | None = None
        if kind == "application/octet-stream":
            layout = DEFAULT_FIELDS if fields is None else fields
            check_packed_size(memoryview(data).nbytes, layout, max_points=limit)
        elif kind == "application/x-npy":
            header = check_npy_header(data, max_points=limit)
            if header.rows == 0:
                raise InvalidSweepError(_NO_POINTS)
            layout = header.fields
        if (
            layout is not None
            and "ring" not in layout
            and (ring_method or self.settings.ring_method) == "field"
            and self._uses_rings()
        ):
            raise InvalidSweepError(FIELD_WITHOUT_RING)
        return kind

    def _uses_rings(self) -> bool:
        """Whether the model's image rows are lasers (so a ring method applies); a uniform-row model's
        detect ignores the ring method, and refusing ``field`` before it would refuse what it answers."""
        detector = self._detector
        return detector is None or detector.metadata.image.row_mode is RowMode.LASER

    def _check_envelope(
        self,
        data: bytes | memoryview,
        media_type: str,
        fields: Sequence[str] | None,
        max_bytes: int | _SettingsLimit | None,
    ) -> str:
        """What :meth:`check_body` and :meth:`decode` check before the format's own reader (which checks
        the length or header again as it decodes): the size, the media type and ``fields``."""
        size = memoryview(data).nbytes
        limit_bytes = self.settings.max_body_bytes if isinstance(max_bytes, _SettingsLimit) else max_bytes
        if limit_bytes is not None and size > limit_bytes:
            raise BodyTooLargeError(f"the body has {size} bytes, more than max_body_bytes={limit_bytes}")
        kind = media_kind(media_type)
        if kind not in MEDIA_TYPES:
            raise UnsupportedMediaTypeError(
                f"unsupported media type {quoted(kind)}; send one of {', '.join(MEDIA_TYPES)}"
            )
        if size == 0:
            raise InvalidSweepError(
                "empty body: send the sweep's points (float32 x,y,z,intensity rows, an .npy array, or JSON)"
            )
        if fields is not None and kind != "application/octet-stream":
            raise InvalidSweepError(
                f"'fields' describes packed float32 bodies only; {kind} bodies describe themselves"
            )
        return kind

    def detect(
        self,
        sweep: Sweep,
        *,
        ring_method: str | None = None,
        decode_ms: float = 0.0,
        deadline: float | None = None,
        queue_ms: float = 0.0,
        min_scores: Mapping[str, float] | None = None,
    ) -> DetectionResult:
        """Run the Detector on a decoded sweep (call inside :meth:`admit`).

        ring_method: None = the settings' default. deadline: ``time.monotonic()`` value after which the
        work is not started (DeadlineExceededError); a detection that has started runs to the end.
        queue_ms: time the request waited before this call (recorded as the ``queue`` stage).
        min_scores: the request's per-class score floors (:meth:`service.detector.Detector.detect`).

        Raises:
            DeadlineExceededError, NotReadyError, InvalidSweepError (the sweep does not fit the sensor,
            e.g. ring_method='field' without a ring field), ModelError (non-finite network outputs).
        """
        detector = self.detector
        now = time.monotonic()
        if deadline is not None and now > deadline:
            # the decoding counts: the message said "waited 712 ms, past its deadline" of 1 s for a
            # JSON body whose decoding had taken the rest
            raise DeadlineExceededError(
                f"the request was {1e3 * (now - deadline):.0f} ms past its deadline before its detection "
                f"could start (it waited {queue_ms:.0f} ms; its sweep took {decode_ms:.0f} ms to decode)"
            )
        token = next(self._running_tokens)
        with self._lock:
            self._running[token] = time.monotonic()
        try:
            result = detector.detect(
                sweep,
                ring_method=ring_method or self.settings.ring_method,
                decode_ms=decode_ms,
                min_scores=min_scores,
            )
        except SensorModelError as exc:
            # The sweep does not fit the model's sensor (e.g. ring ids beyond its lasers): client input.
            raise InvalidSweepError(f"the sweep does not fit the model's sensor: {exc}") from None
        finally:
            with self._lock:
                del self._running[token]
        # the answer's detections are counted by the transport once it is the client's (observe_answer)
        self.metrics.observe_timings(result.timings, queue_ms)
        return result

    def model_info(self) -> dict[str, Any]:
        """The model's description in the KServe / Open Inference Protocol v2 model-metadata shape
        (name, versions, platform, inputs, outputs) plus LaserNet's own fields."""
        d = self.detector
        m = d.metadata
        c, k, h, w = len(m.class_names), m.max_components, m.height, -1
        return {
            "name": "lasernet",
            "versions": [m.model_version],
            "platform": "onnxruntime_onnx",
            "inputs": [{"name": "range_image", "datatype": "FP32", "shape": [-1, 5, h, w]}],
            "outputs": [
                {"name": "class_probs", "datatype": "FP32", "shape": [-1, c + 1, h, w]},
                {"name": "corners", "datatype": "FP32", "shape": [-1, c, k, 8, h, w]},
                {"name": "log_sigma", "datatype": "FP32", "shape": [-1, c, k, h, w]},
                {"name": "mixture_weights", "datatype": "FP32", "shape": [-1, c, k, h, w]},
            ],
            "model_name": m.model_name,
            "classes": list(m.class_names),
            "components_per_class": list(m.components_per_class),
            "image": {"height": m.height, "width": m.width, "fov": m.image.fov},
            "sensor": m.sensor.name,
            "precision": m.precision,
            "training_digest": m.training_digest,
            "exported_at": m.exported_at,
            "file": d.model_path.name,
            "providers": list(d.providers),
            "flip_average": d.settings.flip_average,
            "surround": d.settings.surround,
            "view": d.view,  # where it finds objects: "front", or "full" (all around)
            "postprocess": _postprocess_info(d.postprocess_config),
            # the operator's overrides as given (GetModel's model carries them too; "postprocess" is what
            # they leave in effect)
            "postprocess_overrides": list(d.settings.postprocess_overrides),
            "heading_period_rad": m.heading_periods,
            # What a client must stay within (gRPC's GetModel answers them too): the published limits, as
            # lasernet_limit{name} exposes them, and what a stream does beyond its queue.
            "limits": dict(self.limits),
            "stream_policy": self.settings.stream_policy,
        }


def _running_with(detector: Detector) -> str:
    """What the ready line adds when the operator changed how the model runs (empty otherwise): flip
    averaging, post-processing overrides and the score floors they leave in effect, so the log says what
    the answers are made with."""
    parts = []
    if detector.settings.flip_average:
        parts.append("flip averaging on")
    if detector.settings.surround:
        parts.append("surround on")
    if detector.settings.postprocess_overrides:
        parts.append("post-processing overrides " + " ".join(detector.settings.postprocess_overrides))
    floors = detector.postprocess_config.score_floors
    if floors:
        parts.append("score floors " + ", ".join(f"{name} {value:g}" for name, value in floors.items()))
    return "".join(f"; {part}" for part in parts)


def _postprocess_info(pp: PostprocessConfig) -> dict[str, Any]:
    """What a user needs to read the detections: what ``score`` is, and the settings in effect per class."""
    return {
        "score": pp.score_formula,
        "thresholds": dict(zip(pp.class_names, pp.thresholds, strict=True)),
        "bin_sizes_m": dict(zip(pp.class_names, pp.bin_sizes, strict=True)),
        "mean_widths_m": dict(zip(pp.class_names, pp.mean_widths, strict=True)),
        "mean_shift": pp.mean_shift,
        "nms": pp.nms.value,
        "max_candidates": pp.max_candidates,
        "max_detections": pp.max_detections,
        "min_score": pp.min_score,
        "min_scores": dict(zip(pp.class_names, pp.min_scores, strict=True)),
    }


def _check_json_counts(data: bytes, max_points: int) -> None:
    """Refuse a JSON body that would decode into more arrays or numbers than ``max_points`` rows hold.

    json.loads builds a Python object for every array and number before the point count can be checked:
    a body of empty arrays takes 22× its size in memory, numbers 9× (measured, BENCHMARKS.md "Service").
    Counting brackets and commas first (with braces and colons, 14 ms for a 9 MB KITTI sweep: a tenth of
    json.loads's time) bounds what it builds by ``max_points`` instead of by the body size. A frame id's
    own brackets, braces, commas and colons are allowed for. The body is one object of three keys: more
    braces or colons than that and a frame id's are refused too (objects ``{"":{}}`` in place of rows
    passed the other counts, and a 27 MB body of them took 960 MB; 1.5 million unknown keys took 234 MB).
    """
    objects = data.count(b"{")
    if objects > 1 + MAX_FRAME_ID:
        raise InvalidSweepError(
            f"the JSON body opens {objects} objects; it is one object of 'points' (rows of numbers), "
            "'frame_id' and 'timestamp_ns'"
        )
    arrays = data.count(b"[")
    if arrays > max_points + 1 + MAX_FRAME_ID:
        raise InvalidSweepError(
            f"the JSON body opens {arrays} arrays, more than max_points={max_points} rows need"
        )
    # rows of at most 5 numbers: 4 commas inside a row and 1 after it; 2 between the body's 3 keys
    commas = data.count(b",")
    if commas > 5 * max_points + 2 + MAX_FRAME_ID:
        raise InvalidSweepError(
            f"the JSON body holds {commas} commas, more than max_points={max_points} rows of at most 5 "
            "numbers need"
        )
    # Keys are not bounded by the commas (a comma a key fits within 5 a row): 1.5 million short unknown
    # keys passed the counts above and took 16× their body's size in the dict before they were refused.
    keys = data.count(b":")
    if keys > 3 + MAX_FRAME_ID:
        raise InvalidSweepError(
            f"the JSON body holds {keys} colons (keys); it is one object of 'points', 'frame_id' and "
            "'timestamp_ns'"
        )


def _parse_json(data: bytes | memoryview, max_points: int) -> dict[str, Any]:
    raw = bytes(data)
    _check_json_counts(raw, max_points)
    try:
        # Decoded as UTF-8 explicitly: json.loads(bytes) would guess UTF-16/32 from the first bytes.
        body = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise InvalidSweepError("the JSON body is not valid UTF-8") from None
    except json.JSONDecodeError as exc:
        raise InvalidSweepError(
            f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    except RecursionError:
        raise InvalidSweepError("the JSON body is nested too deeply") from None
    except ValueError:
        # Not a JSONDecodeError (caught above): json.loads hands an integer literal to int(), which refuses
        # more than sys.get_int_max_str_digits() digits (a guard against quadratic-time conversion).
        raise InvalidSweepError(
            f"the JSON body holds an integer with more than {sys.get_int_max_str_digits()} digits; "
            "coordinates are metres and intensities [0, 1]"
        ) from None
    if not isinstance(body, dict):
        raise InvalidSweepError(
            'the JSON body must be an object {"points": [[x, y, z, intensity], ...]}, '
            f"got {type(body).__name__}"
        )
    if "points" not in body:
        raise InvalidSweepError(
            'the JSON body has no "points" key: send {"points": [[x, y, z, intensity], ...]}'
        )
    unknown = sorted(set(body) - {"points", "frame_id", "timestamp_ns"})
    if unknown:
        # Quoted short and at most a few: the keys are the client's, of any length and number.
        shown = ", ".join(map(quoted, unknown[:5])) + (
            f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        )
        raise InvalidSweepError(
            f"unknown keys in the JSON body: {shown}; allowed: 'points', 'frame_id', 'timestamp_ns'"
        )
    return body


def _json_frame(body: dict[str, Any]) -> tuple[str | None, int | None]:
    frame_id = body.get("frame_id")
    if frame_id is not None and not isinstance(frame_id, str):
        raise InvalidSweepError(f"'frame_id' must be a string, got {type(frame_id).__name__}")
    if frame_id is not None:
        check_frame_id(frame_id)
    timestamp = body.get("timestamp_ns")
    if timestamp is not None and (isinstance(timestamp, bool) or not isinstance(timestamp, int)):
        raise InvalidSweepError(f"'timestamp_ns' must be an integer (nanoseconds), got {timestamp!r}"[:200])
    if timestamp is not None and not -(2**63) <= timestamp < 2**63:
        raise InvalidSweepError("'timestamp_ns' does not fit a signed 64-bit integer")
    return frame_id, timestamp
