"""The gRPC client of ``lasernet serve``: what a vehicle logger (or any program) calls to get detections.

Needs grpcio, the committed stubs (:mod:`service.protos`) and numpy; never torch or onnxruntime.

::

    import os
    import time
    from pathlib import Path

    from service.client import DetectorClient, stream_sweeps
    from service.sweep import read_sweep

    velodyne = Path("kitti/training/velodyne")  # or a live sensor's sweeps
    with DetectorClient("127.0.0.1:50051", api_key=os.environ.get("LASERNET_API_KEY")) as client:
        client.wait_ready(10.0)
        answer = client.detect(read_sweep(velodyne / "000000.bin"), frame_id="000000")  # one sweep
        frames = ((p.stem, time.time_ns(), read_sweep(p)) for p in sorted(velodyne.glob("*.bin")))
        for result in stream_sweeps(client, frames, rate_hz=10.0):  # one open stream
            print(result.frame_id, result.status, result.latency_ms, len(result.response.detections))

Errors are :class:`ClientError` (a :class:`~service.errors.LaserNetError`) carrying the gRPC status code,
the server's message and the target; a stream that breaks raises :class:`StreamBrokenError`, which also
says which frames were sent but never answered, so a caller can reconnect and carry on
(``lasernet replay`` does: :mod:`service.replay`).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import math
import numbers
import random
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service import __version__
from service.detection import Detection
from service.errors import ERROR_TYPE_KEY, RETRY_PUSHBACK_KEY, LaserNetError
from service.protos import detector_pb2, detector_pb2_grpc
from service.request_ids import REQUEST_ID_KEY, is_sound_request_id
from service.sweep import DEFAULT_FIELDS, Sweep, check_frame_id, validate_fields

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "ClientError",
    "DetectorClient",
    "SentFrame",
    "StreamBrokenError",
    "StreamResult",
    "api_key_fits",
    "corners_of",
    "detections_of",
    "frame_status_name",
    "request_from_sweep",
    "response_to_dict",
    "stream_sweeps",
]


def api_key_fits(api_key: str) -> bool:
    """Whether ``api_key`` can travel as gRPC metadata (``authorization: Bearer KEY``): non-empty printable
    ASCII. gRPC refuses other values on every call ("Invalid metadata"), which ``wait_ready`` would retry
    for its whole timeout and report as an unreachable server."""
    return bool(api_key) and api_key.isascii() and api_key.isprintable()


#: The message size limit of both directions; the server's default (LASERNET_GRPC_MAX_MESSAGE_BYTES) too.
#: gRPC's own default of 4 MiB would refuse a 360° sweep with a ring column at ~2.5 MB only by luck.
DEFAULT_MAX_MESSAGE_BYTES = 8 << 20

_FIELDS_WITH_RING = (*DEFAULT_FIELDS, "ring")
#: A retry's back-off when the server asks no particular wait: from the first, doubling to the last.
_FIRST_BACKOFF_S = 0.1
_MAX_BACKOFF_S = 2.0
#: The least time a retry must have left before the call's deadline to be sent.
_MIN_ATTEMPT_S = 0.1
_log = logging.getLogger("lasernet.client")
_RING_METHODS = {
    "auto": detector_pb2.RING_METHOD_AUTO,
    "field": detector_pb2.RING_METHOD_FIELD,
    "order": detector_pb2.RING_METHOD_ORDER,
    "geometry": detector_pb2.RING_METHOD_GEOMETRY,
}


def _restore_error(cls: type[ClientError], args: tuple[Any, ...], state: dict[str, Any]) -> ClientError:
    """A :class:`ClientError` (or subclass) from its ``args`` and attributes, its ``__init__`` not run."""
    error = Exception.__new__(cls)
    error.args = args
    error.__dict__.update(state)
    return error


class ClientError(LaserNetError):
    """A call to the detection server failed.

    code: the ``grpc.StatusCode`` (the server's, or gRPC's own for transport failures). details: the
    server's (or gRPC's) message as received. target: the server address the client was built with.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        details: str,
        target: str,
        message: str | None = None,
        *,
        error_type: str = "",
        retry_after_s: float | None = None,
        retry_refused: bool = False,
    ) -> None:
        self.code = code
        self.details = details
        self.target = target
        #: the server's outcome for a refusal it made (``lasernet-error-type``: "overloaded", "unavailable",
        #: "invalid_argument", ...); empty when gRPC itself failed the call (unreachable, a message over a
        #: size limit) or the server is older than the key
        self.error_type = error_type
        #: how long the server asks a retry to wait (its ``grpc-retry-pushback-ms``), seconds; None when it
        #: sent none
        self.retry_after_s = retry_after_s
        #: the server said a retry cannot help (a negative pushback, gRFC A6: e.g. its model failed to load)
        self.retry_refused = retry_refused
        super().__init__(message or f"{code.name} from {target}: {details}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled as its attributes: a client in a process pool's worker raised errors that could not
        # be unpickled (its __init__ takes more than the message), and the pool died "terminated
        # abruptly". A stream's ``late`` Future belongs to the stream's process: unpickled, it is None.
        state = dict(self.__dict__)
        if state.get("late") is not None:
            state["late"] = None
        return (_restore_error, (type(self), self.args, state))

    def __copy__(self) -> ClientError:
        return _restore_error(type(self), self.args, dict(self.__dict__))

    @property
    def retryable(self) -> bool:
        """Whether the same request may succeed later or on another replica: UNAVAILABLE (unreachable, not
        ready, draining), or RESOURCE_EXHAUSTED for overload (the server's own, or gRPC core's at the
        server's concurrent-call limit). Not a message over a size limit, which gRPC refuses with
        RESOURCE_EXHAUSTED too, nor bad input, nor a refusal whose pushback says not to retry
        (:attr:`retry_refused`)."""
        if self.retry_refused:
            return False
        if self.code is grpc.StatusCode.UNAVAILABLE:
            return True
        if self.code is not grpc.StatusCode.RESOURCE_EXHAUSTED:
            return False
        # gRPC core's own refusal at the server's concurrent-call limit (a burst of calls the server was
        # still refusing itself) is overload too, though it carries no lasernet-error-type
        return self.error_type == "overloaded" or self.details == GRPC_CALL_LIMIT_DETAILS


#: The details of gRPC core's RESOURCE_EXHAUSTED for a call over a server's ``maximum_concurrent_rpcs``.
GRPC_CALL_LIMIT_DETAILS = "Concurrent RPC limit exceeded!"


def _refused_undetected(code: grpc.StatusCode | None, details: str, error_type: str) -> bool:
    """A stream's end that the server chose and at which it had detected none of the frames it left
    unanswered: its overload or unavailability (lasernet-error-type), or gRPC core's refusal of the call at
    the server's concurrent-call limit. A LaserNet server answers every frame it has read before it ends a
    stream so (service.grpc_server); a break of the connection, a deadline or INTERNAL say nothing of the
    frames' fate."""
    if code is grpc.StatusCode.RESOURCE_EXHAUSTED and details == GRPC_CALL_LIMIT_DETAILS:
        return True
    return code in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE) and error_type in (
        "overloaded",
        "unavailable",
    )


@dataclass(frozen=True)
class SentFrame:
    """A frame handed to a stream. seq: 0-based position in the stream; sent_at: ``time.monotonic()``."""

    seq: int
    frame_id: str
    timestamp_ns: int
    sent_at: float


class StreamBrokenError(ClientError):
    """A stream ended before every sent frame was answered (server restart, network loss, ...).

    answered: responses received before the break. unanswered: the frames sent but never answered, in
    order (their fate is unknown: count them lost); empty when the server ended the stream by its own
    refusal (overloaded, draining, not ready), which leaves no frame it read unanswered: the frames it
    did not answer were never detected, and are in ``unsent`` instead (``returned`` says how many).
    refused: the results of frames this client refused to send (``local``) that sat behind unanswered
    ones, so were not yielded; each has its ``seq``, so a caller can report them among the unanswered in
    stream order. unsent: frames already taken from the caller's iterable but not sent (or returned), in
    order, as the caller gave them; a caller that reconnects sends these first (after ``retry_after_s``,
    the server's pushback with its refusal, when it sent one). late: when the break came while the
    stream's sender was still inside the caller's iterable (a slow read), a Future of the frame it is
    taking (None: the iterable ended; its exception, if it raised): the caller must not draw from the
    iterable again before it is done, and sends its frame after ``unsent``. request_id: the stream's
    ``x-request-id``, which the server's log lines about it name. undetected: the sent frames the server
    refused undetected (``returned`` of them, now among ``unsent``), for a caller that will not send them
    again (it stops) and must say so; undetected_refused: the results of the frames this client refused
    that sat among them (returned to ``unsent`` too, to be answered in their turn on the next stream), for
    such a caller to write in their turn.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        details: str,
        target: str,
        *,
        answered: int,
        unanswered: tuple[SentFrame, ...],
        unsent: tuple[tuple[str, int, Any], ...],
        refused: tuple[StreamResult, ...] = (),
        late: concurrent.futures.Future[tuple[str, int, Any] | None] | None = None,
        error_type: str = "",
        request_id: str = "",
        returned: int = 0,
        retry_after_s: float | None = None,
        retry_refused: bool = False,
        undetected: tuple[SentFrame, ...] = (),
        undetected_refused: tuple[StreamResult, ...] = (),
    ) -> None:
        self.answered = answered
        self.undetected_refused = undetected_refused
        self.unanswered = unanswered
        self.unsent = unsent
        self.refused = refused
        self.late = late
        self.request_id = request_id
        self.returned = returned
        self.undetected = undetected
        fate = (
            f"{returned} sent frame(s) refused undetected, to be sent again"
            if returned
            else f"{len(unanswered)} sent frame(s) unanswered"
        )
        super().__init__(
            code,
            details,
            target,
            f"the stream to {target} broke ({code.name}: {_one_line(details)}) after {answered} answers; "
            + fate,
            error_type=error_type,
            retry_after_s=retry_after_s,
            retry_refused=retry_refused,
        )


@dataclass(frozen=True)
class StreamResult:
    """One answered frame of :func:`stream_sweeps`.

    latency_ms: round trip on the client's monotonic clock, from handing the request to gRPC to
    receiving its response (transfer both ways, queueing and detection included).
    """

    seq: int
    frame_id: str
    timestamp_ns: int
    sent_at: float
    latency_ms: float
    response: detector_pb2.DetectResponse
    #: answered by this client, not the server: a sweep it could not send (INVALID_ARGUMENT, latency 0)
    local: bool = False
    #: the stream's ``x-request-id``, which the server's log lines about it name (one per stream call)
    request_id: str = ""

    @property
    def status(self) -> str:
        """``"OK"``, ``"DROPPED"``, ``"INVALID_ARGUMENT"``, ``"DEADLINE_EXCEEDED"`` or ``"INTERNAL"``."""
        return frame_status_name(self.response.status)

    @property
    def ok(self) -> bool:
        return self.response.status == detector_pb2.FRAME_STATUS_OK


def frame_status_name(status: int) -> str:
    """A ``FrameStatus`` value without its prefix: ``FRAME_STATUS_OK`` → ``"OK"``."""
    try:
        name = detector_pb2.FrameStatus.Name(status)
    except ValueError:
        return f"UNKNOWN_{status}"
    return name.removeprefix("FRAME_STATUS_")


# ----------------------------------------------------------------------------------------- messages


def request_from_sweep(
    sweep: Sweep | np.ndarray | bytes | bytearray | memoryview,
    frame_id: str = "",
    timestamp_ns: int = 0,
    *,
    fields: Sequence[str] | None = None,
    intensity_scale: float = 1.0,
    ring_method: str | None = None,
    min_scores: Mapping[str, float] | None = None,
) -> detector_pb2.DetectRequest:
    """Build the ``DetectRequest`` of one sweep (points packed as float32 little-endian rows).

    sweep: a validated :class:`Sweep` (its ring, when it has one, travels as a 5th ``ring`` column; its
    intensities are already in [0, 1], so ``intensity_scale`` must stay 1); an array [N, len(fields)]
    of numbers (fields default to x,y,z,intensity, or x,y,z,intensity,ring for 5 columns); or bytes
    already packed in the ``fields`` layout (a KITTI ``.bin`` file's content as is).
    ring_method: "auto", "field", "order" or "geometry" (see the proto's ``RingMethod``); None (the
    default): the server's default (its ``LASERNET_RING_METHOD``, auto unless its operator changed it).
    min_scores: class name → score floor (1/m) for this request (the proto's ``min_scores``): only the
    detections scoring at least their class's floor come back; the server checks the names and values.

    The server validates the points; this only checks what it must to pack them.

    Raises:
        ValueError: an array whose shape does not fit ``fields`` or of complex numbers, a Sweep with
            ``intensity_scale`` != 1, a bad ring method, a ``timestamp_ns`` that is not an int64 (inf,
            NaN, beyond ±2^63); InvalidSweepError: a malformed ``fields`` layout, a ``frame_id`` the
            server refuses (over ``MAX_FRAME_ID`` = 256 characters, or a lone surrogate).
    """
    if not isinstance(frame_id, str):
        raise TypeError(f"frame_id must be a str, got {type(frame_id).__name__}")
    # The server's rule (its answers echo the id): refused here, one frame's problem, as the server would
    # refuse it; a stream sent it and met the server's cut echo as an answer out of order, and ended.
    check_frame_id(frame_id)
    stamp = _int64(timestamp_ns)
    if stamp is None:  # inf, NaN, beyond int64: one sweep's problem, not the stream's
        raise ValueError(
            f"timestamp_ns must be whole nanoseconds within int64 (the proto's field): {timestamp_ns!r}"
        )
    _check_scale(intensity_scale)
    if isinstance(sweep, Sweep):
        if intensity_scale != 1.0:
            raise ValueError(
                "a Sweep's intensities are already in [0, 1]; intensity_scale applies to raw arrays and bytes"
            )
        if fields is not None:
            raise ValueError("a Sweep describes its own columns; fields applies to raw arrays and bytes")
        layout = _FIELDS_WITH_RING if sweep.ring is not None else DEFAULT_FIELDS
        columns = sweep.points if sweep.ring is None else np.column_stack([sweep.points, sweep.ring])
        points = np.ascontiguousarray(columns, dtype="<f4").tobytes()
    elif isinstance(sweep, np.ndarray):
        if sweep.dtype.kind == "c":  # numpy would drop the imaginary part with only a warning
            raise ValueError(f"points must be real numbers, got dtype {sweep.dtype}")
        if sweep.ndim != 2:
            raise ValueError(f"expected points of shape [N, columns], got shape {sweep.shape}")
        if fields is None:
            layout = _FIELDS_WITH_RING if sweep.shape[1] == 5 else DEFAULT_FIELDS
        else:
            layout = validate_fields(fields)
        if sweep.shape[1] != len(layout):
            raise ValueError(
                f"points have {sweep.shape[1]} columns but fields {','.join(layout)} name {len(layout)}"
            )
        points = np.ascontiguousarray(sweep, dtype="<f4").tobytes()
    elif isinstance(sweep, (bytes, bytearray, memoryview)):
        layout = DEFAULT_FIELDS if fields is None else validate_fields(fields)
        points = bytes(sweep)
    else:
        raise TypeError(f"sweep must be a Sweep, a numpy array or bytes, got {type(sweep).__name__}")
    floors = _check_options(ring_method, min_scores)
    return detector_pb2.DetectRequest(
        frame_id=frame_id,
        timestamp_ns=stamp,
        points=points,
        # The default layout travels as the empty list (the proto's default): 4 bytes less per frame.
        fields=[] if tuple(layout) == DEFAULT_FIELDS else list(layout),
        intensity_scale=0.0 if intensity_scale == 1.0 else float(intensity_scale),
        # not set (None): the server's default; "auto" set is auto whatever that default
        ring_method=None if ring_method is None else _RING_METHODS[ring_method],
        min_scores=floors,
    )


def _check_scale(intensity_scale: float) -> None:
    """ValueError for an ``intensity_scale`` a DetectRequest cannot carry (not a finite number > 0, or one
    its float32 makes 0 or infinite)."""
    if not math.isfinite(intensity_scale) or intensity_scale <= 0:
        raise ValueError(f"intensity_scale must be a finite number > 0, got {intensity_scale}")
    with np.errstate(over="ignore"):  # the proto's float: 1e-46 became 0, "not set", so 1
        carried = float(np.float32(intensity_scale))
    if carried == 0.0 or not math.isfinite(carried):
        raise ValueError(f"intensity_scale {intensity_scale} is beyond what DetectRequest's float carries")


def _check_options(ring_method: str | None, min_scores: Mapping[str, float] | None) -> dict[str, float]:
    """The per-request options as a DetectRequest holds them (``min_scores`` as a dict of floats);
    ValueError / TypeError naming the option (:func:`stream_sweeps` checks them before its stream: per
    frame, a typo failed every frame of a drive as "not sent")."""
    if ring_method is not None and ring_method not in _RING_METHODS:
        raise ValueError(f"ring_method must be one of {', '.join(_RING_METHODS)}, got {ring_method!r}")
    if min_scores is None:
        return {}
    if not isinstance(min_scores, Mapping):
        raise TypeError(
            f"min_scores must be a mapping of class name to score floor, got {type(min_scores).__name__}"
        )
    floors = {}
    for name, value in min_scores.items():
        if not isinstance(name, str):
            raise TypeError(f"min_scores' class names must be str, got {type(name).__name__}")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise TypeError(f"min_scores[{name[:40]!r}] must be a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise ValueError(f"min_scores[{name[:40]!r}] must be a finite number, got {value}")
        floors[name] = float(value)
    return floors


def _f32(value: float) -> float:
    # Proto floats are float32; their shortest float32 spelling (0.3, not 0.30000001192092896) is the
    # same number and keeps JSON lines short.
    return float(str(np.float32(value)))


def _detection_to_dict(d: detector_pb2.Detection) -> dict[str, Any]:
    c = [_f32(v) for v in d.corners]
    return {
        "label": d.label,
        "score": _f32(d.score),
        "probability": _f32(d.probability),
        "center": [_f32(d.center_x), _f32(d.center_y)],
        "z": _f32(d.z),
        "size": [_f32(d.length), _f32(d.width), _f32(d.height)],
        "heading": _f32(d.heading),
        "corners": [c[i : i + 2] for i in range(0, len(c), 2)],
        "sigma": _f32(d.sigma),
        "variance": _f32(d.variance),
        "component": int(d.component),
        "num_points": int(d.num_points),
    }


def detections_of(response: detector_pb2.DetectResponse) -> tuple[Detection, ...]:
    """The answer's detections as the library's own :class:`service.detection.Detection` objects (the
    type ``Detector.detect`` returns, so code written against the library takes a server's answer
    unchanged), best first; the values are the wire's float32 numbers. ``()`` for an answer without any
    (a DROPPED or refused stream frame too)."""
    out = []
    for d in response.detections:
        c = [float(v) for v in d.corners]
        out.append(
            Detection(
                label=d.label,
                score=float(d.score),
                probability=float(d.probability),
                center=(float(d.center_x), float(d.center_y)),
                z=float(d.z),
                size=(float(d.length), float(d.width), float(d.height)),
                heading=float(d.heading),
                corners=tuple((c[i], c[i + 1]) for i in range(0, len(c), 2)),
                sigma=float(d.sigma),
                variance=float(d.variance),
                component=int(d.component),
                num_points=int(d.num_points),
            )
        )
    return tuple(out)


def corners_of(response: detector_pb2.DetectResponse) -> np.ndarray:
    """float32[N, 4, 2]: the answer's BEV corners (metres, LiDAR frame, :mod:`service.boxes` order), one
    box per detection in the answer's order; shape (0, 4, 2) when there is none."""
    flat = [v for d in response.detections for v in d.corners]
    return np.asarray(flat, dtype=np.float32).reshape(len(response.detections), 4, 2)


def response_to_dict(response: detector_pb2.DetectResponse) -> dict[str, Any]:
    """A ``DetectResponse`` as JSON-ready Python values.

    Detections use the REST answer's field names (``service.detection.Detection.to_dict``: label, score,
    probability, center [x, y], z, size [l, w, h], heading, corners [[x, y] × 4], sigma, variance,
    component, num_points); ``status`` is the FrameStatus name without its prefix ("OK", "DROPPED", ...).
    """
    t = response.timings
    return {
        "frame_id": response.frame_id,
        "timestamp_ns": int(response.timestamp_ns),
        "status": frame_status_name(response.status),
        "message": response.message,
        "detections": [_detection_to_dict(d) for d in response.detections],
        "timings": {
            "decode_ms": _f32(t.decode_ms),
            "range_image_ms": _f32(t.range_image_ms),
            "network_ms": _f32(t.network_ms),
            "postprocess_ms": _f32(t.postprocess_ms),
            "total_ms": _f32(t.total_ms),
            "queue_ms": _f32(t.queue_ms),
        },
        "model": {
            "name": response.model.name,
            "version": response.model.version,
            "classes": list(response.model.classes),
            # a server older than the field leaves it empty: its score is always the paper's. A frame
            # answered without a model (DROPPED, an error) says nothing about the score.
            "score": response.model.score or ("alpha / (2 sigma)" if response.HasField("model") else ""),
            "flip_average": bool(response.model.flip_average),
            "surround": bool(response.model.surround),
            "min_scores": dict(response.model.min_scores),
            "heading_period_rad": dict(response.model.heading_period_rad),
            "precision": response.model.precision,
            "training_digest": response.model.training_digest,
            "postprocess_overrides": list(response.model.postprocess_overrides),
        },
        "num_points": int(response.num_points),
        "ring_method": response.ring_method,
        "dropped_frames": int(response.dropped_frames),
        "truncated": bool(response.truncated),
    }


# ------------------------------------------------------------------------------------------- client


def _after_attempts(error: ClientError, attempts: int) -> ClientError:
    """``error`` as the last of ``attempts`` tries says so (one try: unchanged)."""
    if attempts == 1:
        return error
    return ClientError(
        error.code,
        error.details,
        error.target,
        f"{error} (the last of {attempts} attempts)",
        error_type=error.error_type,
        retry_after_s=error.retry_after_s,
        retry_refused=error.retry_refused,
    )


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def is_positive_number(value: object) -> bool:
    """A finite real number > 0, numpy's scalars included, booleans not: what a timeout, a rate or an
    interval in seconds must be (the client's and :class:`service.replay.ReplayConfig`'s checks)."""
    return (
        isinstance(value, numbers.Real)
        and not isinstance(value, bool)  # numpy booleans are not numbers.Real
        and math.isfinite(value)
        and value > 0
    )


#: The range of max_message_bytes: gRPC's channel arguments are C ints.
MIN_MESSAGE_BYTES, MAX_MESSAGE_BYTES = 1024, 2**31 - 1
#: The longest timeout_s: gRPC counts a deadline in int64 nanoseconds from the epoch, so one of ~7.4e9 s
#: overflows and every call fails at once (and wait_ready would wait for good); 1e9 s is 31 years.
MAX_TIMEOUT_S = 1e9
#: The longest keepalive_s: gRPC's keepalive time is a C int of milliseconds (24.8 days).
MAX_KEEPALIVE_S = (2**31 - 1) / 1000


def _check_timeout(timeout_s: float) -> None:
    if not (is_positive_number(timeout_s) and timeout_s <= MAX_TIMEOUT_S):
        raise ValueError(f"timeout_s must be a number of seconds in (0, {MAX_TIMEOUT_S:g}]: {timeout_s!r}")


class DetectorClient:
    """A channel to one ``lasernet serve`` gRPC endpoint (thread-safe; use one per process and target).

    target: ``host:port``. api_key: sent as ``authorization: Bearer KEY`` metadata on every call.
    TLS is on when any of root_certificates (PEM CA bundle; None with a client certificate: the system's
    roots), client_certificate and client_key (PEM, mutual TLS; both or neither) is given, or ``tls``
    is true. max_message_bytes: the send and receive limit (a 360° sweep is ~2 MB). timeout_s: the
    deadline of each unary call (streams have none: they live as long as the logger). keepalive_s:
    after this long without a byte from the server it is pinged, and a ping unanswered for as long
    again (at most 20 s) ends the connection, so a frozen server or a dead link breaks a stream as
    UNAVAILABLE instead of leaving it waiting (the server takes a ping a second without complaint).
    retries: how many times a unary call (:meth:`detect`, :meth:`detect_request`, :meth:`model`) is sent
    again after a retryable error (:attr:`ClientError.retryable`: unreachable, not ready, draining,
    overloaded; never bad input), waiting what the server asks (``grpc-retry-pushback-ms``, plus up to 20 %)
    or backing off exponentially from 0.1 s to 2 s, every attempt within the call's one ``timeout_s`` (one
    with less than 0.1 s left is not sent: the last error is raised); 0 (the default):
    each error is the caller's. Streams are not retried (:func:`stream_sweeps` says what to resend).
    """

    def __init__(
        self,
        target: str,
        *,
        api_key: str | None = None,
        root_certificates: bytes | None = None,
        client_certificate: bytes | None = None,
        client_key: bytes | None = None,
        tls: bool | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        timeout_s: float = 10.0,
        keepalive_s: float = 10.0,
        retries: int = 0,
    ) -> None:
        if not target or not isinstance(target, str):
            raise ValueError(f"target must be 'host:port', got {target!r}")
        if (client_certificate is None) != (client_key is None):
            raise ValueError(
                "client_certificate and client_key go together (mutual TLS): give both or neither"
            )
        if not MIN_MESSAGE_BYTES <= max_message_bytes <= MAX_MESSAGE_BYTES:
            raise ValueError(
                f"max_message_bytes must be in [{MIN_MESSAGE_BYTES}, 2**31 - 1], got {max_message_bytes}"
            )
        _check_timeout(timeout_s)
        if not (is_positive_number(keepalive_s) and 1 <= keepalive_s <= MAX_KEEPALIVE_S):
            # gRPC takes it in milliseconds, as a C int (3e6 s was an OverflowError)
            raise ValueError(
                f"keepalive_s must be a number of seconds in [1, {MAX_KEEPALIVE_S:g}], got {keepalive_s!r}"
            )
        if api_key is not None and not isinstance(api_key, str):  # a key file read in binary mode: bytes
            raise TypeError(f"api_key must be a str, got {type(api_key).__name__}")
        if api_key is not None and not api_key_fits(api_key):
            raise ValueError("api_key must be a non-empty string of printable ASCII characters")
        if isinstance(retries, bool) or not isinstance(retries, numbers.Integral) or not 0 <= retries <= 100:
            raise ValueError(f"retries must be a whole number in [0, 100], got {retries!r}")
        self.target = target
        self.retries = int(retries)
        self.timeout_s = float(timeout_s)
        self._closed = False
        # set by close(): a unary call waiting out a retry's back-off (or the server's pushback, seconds)
        # wakes on it, as one inside gRPC does on the channel's close
        self._closing = threading.Event()
        self.max_message_bytes = int(max_message_bytes)
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key is not None else ()
        options = [
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.primary_user_agent", f"lasernet-client/{__version__}"),
            # A private subchannel pool: a new client (a reconnect) starts connecting at once instead of
            # inheriting another channel's back-off to the same address.
            ("grpc.use_local_subchannel_pool", 1),
            # gRPC's reconnect back-off starts at 1 s and grows to 120 s; a logger wants its server back
            # within a second of it returning.
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.min_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 2000),
            # A server that froze, or a link that died without a reset, sends nothing and closes nothing:
            # without pings a stream would wait for it forever. After keepalive_s without a byte from the
            # server it is pinged, and the connection is given up (UNAVAILABLE, which a logger
            # reconnects on) when the ping is not answered within keepalive_s more (at most 20 s).
            ("grpc.keepalive_time_ms", int(1000 * keepalive_s)),
            ("grpc.keepalive_timeout_ms", int(1000 * min(keepalive_s, 20.0))),
            # what gRPC core times every ping by, the keepalive ping too (default 60 s)
            ("grpc.http2.ping_timeout_ms", int(1000 * min(keepalive_s, 20.0))),
            ("grpc.keepalive_permit_without_calls", 0),
            ("grpc.http2.max_pings_without_data", 0),
        ]
        secure = tls or any(v is not None for v in (root_certificates, client_certificate, client_key))
        if secure:
            credentials = grpc.ssl_channel_credentials(
                root_certificates=root_certificates,
                private_key=client_key,
                certificate_chain=client_certificate,
            )
            self._channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = detector_pb2_grpc.DetectorStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    # -------------------------------------------------------------- lifecycle
    def close(self) -> None:
        """Close the channel (open streams end with CANCELLED); a call after it (or one retrying when it
        comes) raises ClientError CANCELLED."""
        self._closed = True
        self._closing.set()
        self._channel.close()

    def _closed_error(self) -> ClientError:
        return ClientError(
            grpc.StatusCode.CANCELLED, "the client was closed", self.target,
            f"the client of {self.target} was closed; make a new DetectorClient to call again",
        )  # fmt: skip

    def _invoke(self, call: Callable[[], Any]) -> Any:
        """``call()``, a stub call, with a closed channel (gRPC's ValueError) told as ClientError."""
        if self._closed:
            raise self._closed_error()
        try:
            return call()
        except ValueError:
            if self._closed:  # closed by another thread meanwhile
                raise self._closed_error() from None
            raise

    def __enter__(self) -> DetectorClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DetectorClient({self.target!r})"

    # -------------------------------------------------------------- errors
    def _timeout(self, timeout_s: float | None) -> float:
        """A call's deadline in seconds: its own (checked as the client's is) or the client's."""
        if timeout_s is None:
            return self.timeout_s
        _check_timeout(timeout_s)
        return float(timeout_s)

    def _error(self, exc: grpc.RpcError, *, timeout_s: float | None = None) -> ClientError:
        code = exc.code() if callable(getattr(exc, "code", None)) else grpc.StatusCode.UNKNOWN
        # A status without details (NOT_FOUND from a health check, say) is named by its code: str(exc)
        # is gRPC's multi-line debug dump.
        details = (exc.details() if callable(getattr(exc, "details", None)) else None) or code.name
        trailing = exc.trailing_metadata() if callable(getattr(exc, "trailing_metadata", None)) else None
        error_type = next((str(v) for k, v in trailing or () if k == ERROR_TYPE_KEY), "")
        message = None
        if code is grpc.StatusCode.UNAVAILABLE:
            message = (
                f"the LaserNet server at {self.target} is unavailable (unreachable, not ready or shutting "
                f"down): {_one_line(details)}"
            )
        elif code is grpc.StatusCode.DEADLINE_EXCEEDED and timeout_s is not None and not error_type:
            # gRPC's own: the call's deadline passed. The server's DEADLINE_EXCEEDED (its request_timeout_s,
            # a lasernet-error-type with it) came well within timeout_s, and its details say what ran out.
            message = f"no answer from {self.target} within {timeout_s:g} s: {_one_line(details)}"
        elif code is grpc.StatusCode.UNAUTHENTICATED:
            message = f"{self.target} refused the call (UNAUTHENTICATED): {_one_line(details)}"
        pushback = next((str(v) for k, v in trailing or () if k == RETRY_PUSHBACK_KEY), "")
        # gRFC A6: a pushback that is not a non-negative integer of milliseconds means "do not retry"
        well_formed = pushback.isascii() and pushback.isdigit()
        return ClientError(
            code,
            details,
            self.target,
            message,
            error_type=error_type,
            retry_after_s=int(pushback) / 1e3 if well_formed else None,
            retry_refused=bool(pushback) and not well_formed,
        )

    def _call_metadata(self, request_id: str | None) -> tuple[tuple[str, str], ...]:
        """The metadata of one call: the API key, and ``request_id`` as ``x-request-id``; with retries and
        no id of the caller's, one of the client's own, so that the server's lines about every attempt name
        the same id (without, the server makes one)."""
        if request_id is None and self.retries:
            request_id = uuid.uuid4().hex
        return self._metadata if request_id is None else (*self._metadata, (REQUEST_ID_KEY, request_id))

    def _unary(self, call: Callable[[float], Any], *, timeout_s: float | None, what: str) -> Any:
        """Run ``call(seconds_left)``, a unary gRPC call, once and then up to ``retries`` more times after
        a retryable error (:attr:`ClientError.retryable`), all within one deadline of ``timeout_s``. A retry
        waits the server's pushback, else an exponential back-off with jitter; when the wait would pass the
        deadline the last error is raised at once."""
        timeout = self._timeout(timeout_s)
        deadline = time.monotonic() + timeout
        backoff = _FIRST_BACKOFF_S
        for attempt in range(self.retries + 1):
            try:
                return self._invoke(lambda: call(max(0.0, deadline - time.monotonic())))
            except grpc.RpcError as exc:
                error = self._error(exc, timeout_s=timeout)
            if not error.retryable or attempt == self.retries:
                raise _after_attempts(error, attempt + 1)
            if error.retry_after_s is not None:
                # a little later than asked: the clients one overloaded server refused together do not
                # all come back in the same millisecond
                wait = error.retry_after_s * random.uniform(1.0, 1.2)
            else:
                wait = backoff * random.uniform(0.5, 1.0)
                backoff = min(2 * backoff, _MAX_BACKOFF_S)
            # an attempt left with next to no time would fail as DEADLINE_EXCEEDED and hide why
            if time.monotonic() + wait + _MIN_ATTEMPT_S >= deadline:
                raise _after_attempts(error, attempt + 1)
            _log.info(
                "%s to %s: %s; retry %d of %d in %.2f s",
                what, self.target, error.error_type or error.code.name, attempt + 1, self.retries, wait,
            )  # fmt: skip
            if self._closing.wait(wait):
                raise self._closed_error()
        raise AssertionError("unreachable: the last attempt raises or returns")

    def _check_size(self, request: detector_pb2.DetectRequest) -> None:
        # gRPC would refuse it too, but as RESOURCE_EXHAUSTED, the same code as an overloaded server.
        size = request.ByteSize()
        if size > self.max_message_bytes:
            raise ClientError(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"request of {size} bytes exceeds max_message_bytes={self.max_message_bytes}",
                self.target,
                f"the request for frame {request.frame_id!r} is {size} bytes, more than this client's "
                f"max_message_bytes={self.max_message_bytes}; send fewer points, or raise the server's "
                "LASERNET_GRPC_MAX_MESSAGE_BYTES and this client's max_message_bytes (lasernet replay takes "
                "the server's)",
            )

    # -------------------------------------------------------------- calls
    def detect(
        self,
        sweep: Sweep | np.ndarray | bytes,
        *,
        frame_id: str = "",
        timestamp_ns: int = 0,
        fields: Sequence[str] | None = None,
        intensity_scale: float = 1.0,
        ring_method: str | None = None,
        timeout_s: float | None = None,
        min_scores: Mapping[str, float] | None = None,
    ) -> detector_pb2.DetectResponse:
        """Detect objects in one sweep (unary ``Detect``); see :func:`request_from_sweep` for the inputs.

        Raises:
            ClientError: INVALID_ARGUMENT (the server's message says what is wrong with the sweep),
                RESOURCE_EXHAUSTED (server overloaded, or the request exceeds max_message_bytes),
                UNAVAILABLE (unreachable, not ready, shutting down), DEADLINE_EXCEEDED, UNAUTHENTICATED.
        """
        request = request_from_sweep(
            sweep,
            frame_id,
            timestamp_ns,
            fields=fields,
            intensity_scale=intensity_scale,
            ring_method=ring_method,
            min_scores=min_scores,
        )
        return self.detect_request(request, timeout_s=timeout_s)

    def detect_request(
        self,
        request: detector_pb2.DetectRequest,
        *,
        timeout_s: float | None = None,
        request_id: str | None = None,
    ) -> detector_pb2.DetectResponse:
        """Send a ready-made ``DetectRequest`` (unary); errors as :meth:`detect`. request_id: sent as
        ``x-request-id``, the id the server's log lines about the call name (1-128 of letters, digits and
        ``-_.:/+=@``; the server makes one when none or another is sent)."""
        if request_id is not None and not is_sound_request_id(request_id):
            raise ValueError(
                "request_id must be 1 to 128 letters, digits or -_.:/+=@ (the server's rule), "
                f"got {request_id!r}"
            )
        self._check_size(request)
        metadata = self._call_metadata(request_id)
        return self._unary(
            lambda seconds: self._stub.Detect(request, timeout=seconds, metadata=metadata),
            timeout_s=timeout_s,
            what=f"Detect of frame {request.frame_id!r}",
        )

    def stream(
        self, requests: Iterable[detector_pb2.DetectRequest], *, timeout_s: float | None = None
    ) -> Iterator[detector_pb2.DetectResponse]:
        """One ``StreamDetect`` call: responses in request order, one per request, as they come.

        The requests are consumed by a gRPC thread (pacing them is the caller's business; see
        :func:`stream_sweeps`). timeout_s: a deadline for the whole stream (default none). Closing the
        returned iterator early cancels the call.

        Raises:
            ClientError: the stream failed (its code and the server's message).
            Any exception of ``requests`` itself, after the answers to the requests it gave (gRPC would
            cancel the call on it: the answers lost and the error "Exception iterating requests!",
            UNKNOWN, as if from the server).
        """
        if timeout_s is not None:
            _check_timeout(timeout_s)
        failed: list[BaseException] = []

        def guarded() -> Iterator[detector_pb2.DetectRequest]:
            try:
                yield from requests
            except Exception as exc:  # the caller's: end the requests, raise it after the answers
                failed.append(exc)

        call = self._invoke(
            lambda: self._stub.StreamDetect(guarded(), timeout=timeout_s, metadata=self._metadata)
        )
        try:
            yield from call
        except grpc.RpcError as exc:
            raise self._error(exc, timeout_s=timeout_s) from None
        finally:
            call.cancel()
        if failed:
            raise failed[0]

    def model(self, *, timeout_s: float | None = None) -> detector_pb2.GetModelResponse:
        """The server's model and request limits (``GetModel``): its classes, version and score floors
        (``.model``, as every answer's), the range image, ``max_points``, ``max_message_bytes`` and the
        stream policy, to check before streaming.

        Raises:
            ClientError: UNAVAILABLE (unreachable, or the model still loading or failed to load; the
                message says which), UNAUTHENTICATED, DEADLINE_EXCEEDED; UNIMPLEMENTED from a server older
                than GetModel.
        """
        request = detector_pb2.GetModelRequest()
        metadata = self._call_metadata(None)
        return self._unary(
            lambda seconds: self._stub.GetModel(request, timeout=seconds, metadata=metadata),
            timeout_s=timeout_s,
            what="GetModel",
        )

    def health(self, service: str = "", *, timeout_s: float | None = None) -> str:
        """The server's ``grpc.health.v1`` status for ``service`` ("" = the whole server):
        ``"SERVING"``, ``"NOT_SERVING"`` or ``"UNKNOWN"``. Raises ClientError, NOT_FOUND for a service
        the server does not know (``Check`` answers that with a status, not ``SERVICE_UNKNOWN``)."""
        timeout = self._timeout(timeout_s)
        try:
            answer = self._invoke(
                lambda: self._health.Check(
                    health_pb2.HealthCheckRequest(service=service), timeout=timeout, metadata=self._metadata
                )
            )
        except grpc.RpcError as exc:
            raise self._error(exc, timeout_s=timeout) from None
        return health_pb2.HealthCheckResponse.ServingStatus.Name(answer.status)

    def _connect_failure(self) -> str:
        """Why the channel does not connect, by gRPC's own account: a call that waits for the connection
        only says its deadline passed, one that does not wait fails with the last connection error (a
        refused port, a TLS handshake that failed on the certificate, an HTTP/1 server at the port)."""
        try:
            self._health.Check(health_pb2.HealthCheckRequest(), timeout=0.5, metadata=self._metadata)
        except grpc.RpcError as exc:
            if exc.code() is grpc.StatusCode.UNAVAILABLE and exc.details():
                return f"could not connect: {_one_line(exc.details())}"
        return "could not connect"

    def wait_ready(
        self, timeout_s: float = 10.0, *, service: str = "", stop: threading.Event | None = None
    ) -> None:
        """Block until the server's health service answers SERVING (the model is loaded and warm).

        Connection attempts and NOT_SERVING answers are retried until ``timeout_s`` has passed, or until
        ``stop`` is set (looked at every quarter second).

        Raises:
            ClientError: UNAVAILABLE when the server could not be reached, or did not turn SERVING, in
                time (the message names the target and the last thing seen); CANCELLED when ``stop`` was
                set first; at once, NOT_FOUND for a ``service`` the server has no status for,
                UNIMPLEMENTED when it runs no health service, UNAUTHENTICATED or PERMISSION_DENIED.
        """
        _check_timeout(timeout_s)
        deadline = time.monotonic() + timeout_s
        last = "no answer"
        pause = 0.02
        while True:
            if stop is not None and stop.is_set():
                raise ClientError(
                    grpc.StatusCode.CANCELLED, "stopped", self.target, f"stopped waiting for {self.target}"
                )
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                # wait_for_ready: the call waits for the channel to connect (within its deadline) instead
                # of failing at the first refused connection.
                seconds = remaining if stop is None else min(remaining, 0.25)
                answer = self._invoke(
                    lambda seconds=seconds: self._health.Check(
                        health_pb2.HealthCheckRequest(service=service),
                        timeout=seconds,
                        metadata=self._metadata,
                        wait_for_ready=True,
                    )
                )
            except grpc.RpcError as exc:
                code = exc.code()
                if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                    raise self._error(exc) from None
                if code is grpc.StatusCode.UNIMPLEMENTED:
                    raise ClientError(
                        code,
                        exc.details() or "",
                        self.target,
                        f"{self.target} does not run the grpc.health.v1 service: is it a LaserNet server?",
                    ) from None
                if code is grpc.StatusCode.NOT_FOUND:
                    # a LaserNet server names its services before it listens: one it does not know now it
                    # never will, and waiting out the timeout would only hide the typo
                    raise ClientError(
                        code,
                        exc.details() or "",
                        self.target,
                        f"{self.target} has no health status for the service {service!r} (a LaserNet "
                        f"server reports '' and {_DETECTOR_SERVICE!r})",
                    ) from None
                last = f"{code.name}: {_one_line(exc.details() or '')}"
                if code is grpc.StatusCode.DEADLINE_EXCEEDED:
                    last = "could not connect"  # why, once the time is up (_connect_failure)
            else:
                status = health_pb2.HealthCheckResponse.ServingStatus.Name(answer.status)
                if answer.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = f"health status {status}"
            # a stop wakes the pause (which grows to 0.5 s): it was seen up to 0.65 s late
            (time.sleep if stop is None else stop.wait)(min(pause, max(0.0, deadline - time.monotonic())))
            pause = min(2 * pause, 0.5)
        if last == "could not connect":
            last = self._connect_failure()
        raise ClientError(
            grpc.StatusCode.UNAVAILABLE,
            last,
            self.target,
            f"cannot reach a ready LaserNet server at {self.target} within {timeout_s:g} s ({last})",
        )


# ----------------------------------------------------------------------------------------- streaming

_END = object()
#: the health service name of the Detector (as service.grpc_server.DETECTOR_SERVICE, without its imports)
_DETECTOR_SERVICE = detector_pb2.DESCRIPTOR.services_by_name["Detector"].full_name
#: how long a stream's end waits for its threads: the sender may be inside the caller's iterable
_JOIN_S = 1.0
#: :func:`stream_sweeps`' default bound on frames sent and not yet yielded to its caller
MAX_PENDING = 32


def _int64(value: object) -> int | None:
    """``int(value)`` when it fits the proto's int64, None when it does not or cannot be one (inf, NaN);
    a value of another type raises TypeError, as ``int`` does."""
    try:
        stamp = int(value)  # type: ignore[call-overload]
    except (ValueError, OverflowError):
        return None
    return stamp if -(2**63) <= stamp < 2**63 else None


def _as_timestamp(value: object) -> int:
    """A frame's timestamp as the int64 a DetectResponse holds, for an answer this client gives; 0 when the
    caller's value is none (the sweep is refused anyway)."""
    try:
        stamp = _int64(value)
    except TypeError:
        return 0
    return 0 if stamp is None else stamp


@dataclass(frozen=True)
class _Waiting:
    """A frame of a stream's ``pending`` queue: sent and awaiting its answer, or (``refused``) refused
    by this client and answered in its turn; ``item`` is the caller's tuple, resent after a break."""

    frame: SentFrame
    item: tuple[str, int, Any]
    refused: detector_pb2.DetectResponse | None = None

    def refused_result(self, request_id: str) -> StreamResult:
        """The result of a frame this client refused: its answer in its turn, latency 0."""
        assert self.refused is not None
        f = self.frame
        return StreamResult(
            f.seq, f.frame_id, f.timestamp_ns, f.sent_at, 0.0, self.refused, local=True, request_id=request_id
        )


def stream_sweeps(
    client: DetectorClient,
    frames: Iterable[tuple[str, int, Any]],
    *,
    rate_hz: float | None = 10.0,
    ring_method: str | None = None,
    min_scores: Mapping[str, float] | None = None,
    stop: threading.Event | None = None,
    max_pending: int = MAX_PENDING,
    fields: Sequence[str] | None = None,
    intensity_scale: float = 1.0,
) -> Iterator[StreamResult]:
    """Send sweeps over one ``StreamDetect`` stream at the sensor's rate; yield the answers in order.

    frames: ``(frame_id, timestamp_ns, sweep)`` tuples (sweep as for :func:`request_from_sweep`), pulled
    lazily: a generator reading files or a sensor works. rate_hz: sends per second; frame k goes out at
    ``start + k / rate_hz`` on the monotonic clock (no drift from sleeping in between); a frame whose time has
    passed (the server's flow control held the stream back) goes out at once. None sends as fast as the stream
    accepts. min_scores, fields, intensity_scale: sent with every frame, as :func:`request_from_sweep` (and
    :meth:`DetectorClient.detect`) take them: a raw array's or bytes' column layout, and its intensities'
    scale (255 for a 0-255 sensor). stop: once set, no further frame is taken from ``frames`` (one already
    taken is sent at once), the frames sent are answered, and the stream ends normally (a graceful stop, e.g.
    on Ctrl-C). It is seen between frames: a sender blocked inside ``frames`` (a sensor with no sweep yet)
    keeps the stream open until that frame comes, which is then sent as one taken. max_pending: at most this
    many frames are sent and not yet yielded (their sweeps kept for a resend); beyond it the sender waits for
    the caller, so a caller slower than ``rate_hz`` holds the stream back (its frames go out late) instead of
    every sweep of a drive in memory. It bounds what the server may hold of the stream too: set it above the
    server's ``stream_queue_size`` + 2.

    Leaving the loop early (a ``break``, an exception in it, the generator closed) cancels the stream:
    what was sent and not yielded is not reported, and a frame the sender is taking from ``frames`` at
    that moment (a sensor with no sweep yet) is dropped when it comes. The sender is waited for a second
    at most: ``frames`` must not be drawn from again until it is out of it (a generator raises "already
    executing"). A caller that means to go on with the same frames stops with ``stop`` instead.

    A sender thread takes the next frame and packs it ahead of its time, then hands it to gRPC; a
    receiver thread takes the answers; the calling thread yields them. Each response is matched to its
    request by order (the server's contract, checked against the echoed frame id) for the round-trip
    ``latency_ms``. A sweep this client cannot send (points of the wrong shape, a request over
    ``max_message_bytes``) is not sent: its result, in its turn, is ``FRAME_STATUS_INVALID_ARGUMENT``
    with the reason and latency 0, and the stream goes on, as for a frame the server refuses.

    Raises:
        StreamBrokenError: the stream ended with frames unanswered (its ``unanswered``, ``refused`` and
            ``unsent`` say which, for a caller that reconnects). It is raised within a second of the
            break even while ``frames`` has no next frame yet; the frame ``frames`` gives after that
            comes in its ``late`` future, and ``frames`` must not be drawn from before that is done.
            A server that ends the stream with an error after answering every frame of a finished
            ``frames`` (a drain that came before it read the client's end) is a normal end.
        ClientError: the server answered a frame it was not sent (a broken contract).
        Any exception of ``frames`` itself, after every frame sent before it has been answered.
    """
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a finite number > 0 or None, got {rate_hz}")
    if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
        raise ValueError(f"max_pending must be an integer ≥ 1, got {max_pending!r}")
    _check_options(ring_method, min_scores)  # here, not as every frame's "not sent"
    _check_scale(intensity_scale)
    layout = None if fields is None else validate_fields(fields)
    period = None if rate_hz is None else 1.0 / rate_hz
    source = iter(frames)
    cond = threading.Condition()
    # Frames on their way to gRPC, in the order taken: (request, item) to send, or a _Waiting refused by
    # this client, which joins ``pending`` in its turn without being sent.
    outbox: collections.deque[tuple[detector_pb2.DetectRequest, tuple[str, int, Any]] | _Waiting | object] = (
        collections.deque()
    )
    pending: collections.deque[_Waiting] = collections.deque()
    # The server's answers with the time each arrived (the round trip ends there, not when yielded).
    responses: collections.deque[tuple[detector_pb2.DetectResponse, float]] = collections.deque()
    # taking: the sender is inside next(source); late: the Future a break leaves for what it takes then;
    # half_closed: every frame taken went to gRPC, then the end of the requests; pushback: the server's
    # retry pushback with its error (seconds or None, and whether it said not to retry)
    state: dict[str, Any] = {
        "stopped": False, "held": None, "error": None, "seq": 0, "ended": None,
        "taking": False, "late": None, "half_closed": False, "pushback": (None, False),
    }  # fmt: skip
    # How often a waiting sender looks at ``stop``, which nothing notifies.
    poll_s = None if stop is None else 0.05

    def stop_asked() -> bool:
        return stop is not None and stop.is_set()

    def sender() -> None:
        start = time.monotonic()
        k = 0
        try:
            while True:
                with cond:
                    if state["stopped"] or stop_asked():
                        break
                    state["taking"] = True
                try:
                    item = next(source)
                except StopIteration:
                    with cond:
                        state["taking"] = False
                        if state["late"] is not None:  # the stream broke meanwhile: the caller waits
                            state["late"].set_result(None)
                            return
                    break
                except BaseException as exc:
                    with cond:
                        state["taking"] = False
                        if state["late"] is not None:
                            state["late"].set_exception(exc)
                            return
                    raise
                with cond:
                    state["taking"] = False
                    if state["late"] is not None:  # taken after the break: the caller sends it next
                        state["late"].set_result(item)
                        return
                    state["held"] = item
                frame_id, timestamp_ns, sweep = item
                try:
                    entry: Any = (
                        request_from_sweep(
                            sweep,
                            frame_id,
                            timestamp_ns,
                            fields=layout,
                            intensity_scale=intensity_scale,
                            ring_method=ring_method,
                            min_scores=min_scores,
                        ),
                        item,
                    )
                    client._check_size(entry[0])
                except (ValueError, TypeError, ClientError) as exc:  # this sweep cannot be sent; the next may
                    stamp = _as_timestamp(timestamp_ns)
                    entry = _Waiting(
                        SentFrame(-1, str(frame_id), stamp, 0.0),  # its seq and time when it joins pending
                        item,
                        detector_pb2.DetectResponse(
                            # an id that is no UTF-8 (a file name's stray byte as a surrogate) is why it
                            # was refused; the answer's copy must be one protobuf can hold
                            frame_id=str(frame_id).encode("utf-8", "replace").decode("utf-8"),
                            timestamp_ns=stamp,
                            status=detector_pb2.FRAME_STATUS_INVALID_ARGUMENT,
                            message=f"not sent: {_one_line(str(exc))}",
                        ),
                    )
                due = start + k * period if period is not None and isinstance(entry, tuple) else 0.0
                with cond:
                    # Wait for the frame's time (not once a stop is asked: a frame taken is sent), for
                    # gRPC to have taken the previous one (at most one frame waits in the outbox, so flow
                    # control reaches the pacing) and for the caller to be within max_pending (a slow
                    # caller held every sweep sent: 776 MiB after 40 answers at 100 Hz).
                    while not state["stopped"] and (
                        outbox or len(pending) >= max_pending or (time.monotonic() < due and not stop_asked())
                    ):
                        held_back = bool(outbox) or len(pending) >= max_pending
                        timeout = None if held_back else max(0.0, due - time.monotonic())
                        cond.wait(
                            timeout if poll_s is None else poll_s if timeout is None else min(poll_s, timeout)
                        )
                    if state["stopped"]:
                        break
                    outbox.append(entry)
                    state["held"] = None
                    cond.notify_all()
                k += 1
        except BaseException as exc:  # the caller's frames failed: end the stream, raise it after the answers
            with cond:
                state["error"] = exc
        with cond:
            outbox.append(_END)
            cond.notify_all()

    def requests() -> Iterator[detector_pb2.DetectRequest]:
        while True:
            with cond:
                while not outbox and not state["stopped"]:
                    cond.wait()
                if state["stopped"]:
                    return
                entry = outbox.popleft()
                if entry is _END:
                    state["half_closed"] = True
                    return
                now = time.monotonic()
                if isinstance(entry, _Waiting):  # refused: answered in its turn, nothing to send
                    frame = dataclasses.replace(entry.frame, seq=state["seq"], sent_at=now)
                    pending.append(dataclasses.replace(entry, frame=frame))
                    state["seq"] += 1
                    cond.notify_all()
                    continue
                request, item = entry
                pending.append(_Waiting(SentFrame(state["seq"], item[0], item[1], now), item))
                state["seq"] += 1
                cond.notify_all()
            yield request

    # One id for the call (a reconnect is a new call, a new id): the server's log lines about the stream
    # and its frames name it, and so does every StreamResult; the server's echo wins (a proxy may rewrite it).
    state["request_id"] = uuid.uuid4().hex
    call = client._invoke(
        lambda: client._stub.StreamDetect(requests(), metadata=client._call_metadata(state["request_id"]))
    )

    def receiver() -> None:
        try:
            echoed = next((v for k, v in call.initial_metadata() or () if k == REQUEST_ID_KEY), None)
            if isinstance(echoed, str) and echoed:
                with cond:
                    state["request_id"] = echoed
            for response in call:
                received = time.monotonic()
                with cond:
                    responses.append((response, received))
                    cond.notify_all()
            ended: tuple[grpc.StatusCode | None, str, str] = (None, "", "")
        except grpc.RpcError as exc:
            error = client._error(exc)
            ended = (error.code, error.details, error.error_type)
            state["pushback"] = (error.retry_after_s, error.retry_refused)
        except Exception as exc:  # not gRPC's: still the stream's end, which the caller waits for
            ended = (grpc.StatusCode.INTERNAL, f"the stream's receiver failed: {exc!r}", "")
        with cond:
            state["ended"] = ended
            cond.notify_all()

    def stop_threads() -> None:
        with cond:
            state["stopped"] = True
            cond.notify_all()

    threads = [
        threading.Thread(target=sender, name="lasernet-stream-sender", daemon=True),
        threading.Thread(target=receiver, name="lasernet-stream-receiver", daemon=True),
    ]
    for thread in threads:
        thread.start()
    answered = 0
    joined = False
    try:
        while True:
            with cond:
                while True:
                    if pending and pending[0].refused is not None:
                        waiting, answer = pending.popleft(), None
                        break
                    if responses:
                        answer = responses.popleft()
                        waiting = pending.popleft() if pending and pending[0].refused is None else None
                        break
                    if state["ended"] is not None:
                        waiting = answer = None
                        break
                    cond.wait()
                cond.notify_all()  # a sender held back by max_pending may go on
            if waiting is None and answer is None:
                break
            if answer is None:
                assert waiting is not None
                yield waiting.refused_result(state["request_id"])
                continue
            response, received = answer
            if waiting is None or response.frame_id != waiting.frame.frame_id:
                expected = "no frame" if waiting is None else f"frame {waiting.frame.frame_id!r}"
                raise ClientError(
                    grpc.StatusCode.INTERNAL,
                    "response out of order",
                    client.target,
                    f"{client.target} answered frame {response.frame_id!r} when {expected} was due "
                    "(the stream's responses must come in request order)",
                )
            answered += 1
            f = waiting.frame
            yield StreamResult(
                f.seq, f.frame_id, f.timestamp_ns, f.sent_at, 1e3 * (received - f.sent_at), response,
                request_id=state["request_id"],
            )  # fmt: skip
        code, details, error_type = state["ended"]
        stop_threads()
        # Not joined for long: a sender inside the caller's iterable (a sensor with no sweep yet) would
        # hold the break's report until the next sweep; what it takes after this is not sent.
        for thread in threads:
            thread.join(timeout=_JOIN_S)
        joined = True
        with cond:
            # Sent frames never answered, and the refused ones among them (answered in their turn, by
            # seq); the frames taken but not sent, in the order taken; the one being taken, if any.
            unanswered = tuple(w.frame for w in pending if w.refused is None)
            refused = tuple(w.refused_result(state["request_id"]) for w in pending if w.refused is not None)
            unsent = [e.item if isinstance(e, _Waiting) else e[1] for e in outbox if e is not _END]  # type: ignore[index]
            if state["held"] is not None:
                unsent.append(state["held"])
            returned = 0
            undetected: tuple[SentFrame, ...] = ()
            undetected_refused: tuple[StreamResult, ...] = ()
            if unanswered and _refused_undetected(code, details, error_type):
                # The server's own refusal (overload, a drain, not ready): it detected none of the frames
                # it left unanswered (it answers every frame it read before it ends a stream), so they are
                # sent again, first, with the refused ones among them in their turn: not lost.
                returned, undetected, undetected_refused = len(unanswered), unanswered, refused
                unsent = [w.item for w in pending] + unsent
                unanswered, refused = (), ()
            # The server may end a stream with an error after answering all of it (a drain that came
            # while its reader waited, before it read the client's end): nothing is lost then.
            complete = state["half_closed"] and state["seq"] > 0 and not unanswered and not unsent
            # Ended OK before the client's end (another server, a proxy) with frames still to send: lost
            # as surely as by an error, not the stream's normal end.
            early = code is None and not state["half_closed"] and (bool(unsent) or state["taking"])
            broken = (code is not None and not complete) or bool(unanswered) or early
            late = None
            if broken and state["taking"]:
                late = state["late"] = concurrent.futures.Future()
            elif broken and state["error"] is not None:
                # The iterable raised before the break: its exception where a reconnecting caller draws
                # next (it was dropped, and the caller saw an iterable that had simply ended).
                late = concurrent.futures.Future()
                late.set_exception(state["error"])
        if broken:
            if early and not unanswered:
                code = grpc.StatusCode.UNAVAILABLE
                details = f"the server ended the stream (OK) before this client's end; {len(unsent)} not sent"
            raise StreamBrokenError(
                code or grpc.StatusCode.INTERNAL,
                details or f"the server ended the stream with {len(unanswered)} frame(s) unanswered",
                client.target,
                answered=answered,
                unanswered=unanswered,
                unsent=tuple(unsent),
                refused=refused,
                late=late,
                error_type=error_type,
                request_id=state["request_id"],
                returned=returned,
                undetected=undetected,
                undetected_refused=undetected_refused,
                retry_after_s=state["pushback"][0],
                retry_refused=state["pushback"][1],
            )
        if state["error"] is not None:
            raise state["error"]
    finally:
        stop_threads()
        call.cancel()
        for thread in threads:  # once: a second wait for a sender inside the iterable made the break 2 s late
            thread.join(timeout=0 if joined else _JOIN_S)
