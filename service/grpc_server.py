"""The gRPC transport of ``lasernet serve``: the Detector service with health and reflection.

A thin adapter over the shared :class:`~service.engine.DetectionEngine`: it turns ``DetectRequest``
messages into :meth:`~service.engine.DetectionEngine.decode` / :meth:`~service.engine.DetectionEngine.detect`
calls inside :meth:`~service.engine.DetectionEngine.admit`, and the engine's domain errors into status
codes with the engine's table (:func:`status_code_of`). It never loads the model: the runner loads the
engine, and until the engine is READY every Detect / StreamDetect answers UNAVAILABLE and the health
service says NOT_SERVING. GetModel answers the model and the request limits (REST's
``GET /v2/models/lasernet``) whenever the model is loaded.

Limits: ``grpc_max_concurrent_rpcs`` open Detector calls (Detect and StreamDetect; a stream holds one for
its life; beyond it the call is answered RESOURCE_EXHAUSTED at once, there is no queue of calls), plus
``grpc_control_calls`` more for health checks and reflection, so a probe still answers while every
Detector call is taken; gRPC itself refuses calls beyond the sum, and a thread pool of the sum serves them
(gRPC's limit counts every call a thread serves: a Detector call while this code refuses it too; a health
Watch, which grpcio's health servicer answers without holding a thread, takes none: 12 open Watches left
Detect, GetModel and Check answering with 4 calls in all); a Detect call is counted from its start,
before its message, which must arrive within ``request_timeout_s`` (DEADLINE_EXCEEDED otherwise, as
REST's 408 for a slow body);
``grpc_max_message_bytes`` both directions (larger messages are refused by gRPC with RESOURCE_EXHAUSTED
before any of this code sees them; a unary Detect, served from the call's start, then ends as a call
cancelled before its message: :mod:`service.metrics` counts it so); ``max_in_flight`` detections across
REST and gRPC (the engine's admission).

StreamDetect semantics (one response per request, in request order, ``frame_id``/``timestamp_ns`` echoed):

- A reader thread per stream pulls requests off the call into a bounded per-stream queue of
  ``stream_queue_size`` frames; the call's own thread takes frames from the queue one at a time, detects
  and yields the response. A stream therefore runs at most one detection at a time.
- ``stream_policy="queue"``: when the queue is full the reader stops reading, so the frames back up in
  gRPC's HTTP/2 flow-control windows and the client's sends block: nothing is lost, latency grows.
- ``stream_policy="drop-oldest"``: when the queue is full the OLDEST waiting frame becomes a tombstone (its
  points are released at once) and the new frame is queued. Tombstones keep their place in the queue, so a
  dropped frame is still answered in order, with FRAME_STATUS_DROPPED; they do not count toward
  ``stream_queue_size``. ``dropped_frames`` in every response is the stream's drops so far.
- Per-frame errors do not end the stream: a malformed sweep (or bytes that are not a DetectRequest at all)
  is answered FRAME_STATUS_INVALID_ARGUMENT, a frame that could not start within ``request_timeout_s`` of
  its arrival FRAME_STATUS_DEADLINE_EXCEEDED, a server fault FRAME_STATUS_INTERNAL.
- Overload: when other requests hold all ``max_in_flight`` slots, a stream frame waits for a slot (polling
  the engine's non-blocking admission with a short back-off) until its deadline, instead of failing at
  once as a unary Detect does: the stream already bounds its own work to one frame, so waiting cannot
  build a hidden queue beyond ``stream_queue_size`` frames per stream, and a 10 Hz logger wants its frame
  late rather than lost. A frame still without a slot at its deadline is answered DEADLINE_EXCEEDED.
- Ending: a client half-close ends the stream OK after the waiting frames are answered. A client cancel
  or disconnect closes the queue at once (the waiting frames are discarded, the running detection, if
  any, finishes and its slot is released, the reader thread ends with the call). When the engine leaves
  READY (drain) or the server stops, each stream is sealed: it takes no more frames (one read after the
  seal is discarded), and the frames it has queued (the one it is detecting, those waiting and the one
  a blocked reader held, at most ``stream_queue_size`` + 2; tombstones answered DROPPED in their turn)
  are detected and answered, as a drain finishes the detections in flight; then the stream ends with
  UNAVAILABLE, so the client reconnects elsewhere. Queued frames start only during the first half of the
  stop's grace (``shutdown_grace_s`` for a drain), so that the second half is left for them to finish
  and be answered; the rest stay undetected. A frame left unanswered was therefore not detected, and
  resending it elsewhere is safe, unless its detection or its answer's send outlasted the whole grace.
  A failure in the reader thread itself (a bug) ends the stream INTERNAL after the frames it queued.
- A client that stops reading: the call's thread blocks in gRPC's send of the next response (gRPC sends
  one message at a time and waits for the HTTP/2 window), so it takes no more frames; the queue fills
  and the reader stops reading ("queue"), or turns waiting frames into tombstones until at most
  :data:`MAX_TOMBSTONES` of them (each keeping at most ``MAX_FRAME_ID`` characters of its id) wait and
  then stops reading too ("drop-oldest"). Either way a stream holds at most ``stream_queue_size`` frames
  waiting, one its reader holds (under "queue"), one being detected and a bounded number of tombstones,
  and the rest stays in the client.
- Memory: beyond those frames gRPC holds the message it is reading and the copies it passes through. With
  gRPC's BDP probing on it would also grow each stream's receive window with the link and buffer a fast
  sender's frames ahead of the reader, so the server turns it off (``grpc_bdp_probe``) and fixes the window
  at ``grpc_lookahead_bytes`` (4 MiB: a sweep crosses a long link in one round trip, as with BDP). Measured
  at the defaults: 16 streams of 8 MiB frames sent faster than they are detected took 1893 MiB resident
  (``benchmarks/grpc_memory.py``, BENCHMARKS.md "gRPC stream memory"), about 100 MiB a stream.

Access control: with API keys set, Detect, StreamDetect and GetModel need the metadata ``authorization: Bearer
KEY`` (health and reflection stay open, so probes need no secret); refusals are logged with the peer and the
method, never with what the client sent. TLS when ``tls_cert_file``/``tls_key_file`` are set; with
``grpc_client_ca_file`` also mutual TLS (clients must present a certificate signed by that CA).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent import futures
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any, NoReturn

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection, reflection_pb2_grpc

from service.detection import Detection, DetectionResult
from service.detector import Detector
from service.engine import MAX_FRAME_ID, DetectionEngine, EngineState, check_frame_id, outcome_of
from service.errors import (
    ERROR_TYPE_KEY,
    RETRY_PUSHBACK_KEY,
    ClientGoneError,
    ClientTimeoutError,
    DeadlineExceededError,
    InvalidSweepError,
    LaserNetError,
    ModelFailedError,
    NotReadyError,
    OverloadedError,
    UnauthenticatedError,
)
from service.listen import listen_problem
from service.protos import detector_pb2 as pb
from service.protos import detector_pb2_grpc as pb_grpc
from service.request_ids import REQUEST_ID_KEY, request_id
from service.settings import ServiceSettings, bracketed_host
from service.sweep import KNOWN_FIELDS, check_intensity_scale

__all__ = [
    "DETECTOR_SERVICE",
    "MAX_TOMBSTONES",
    "GrpcServer",
    "create_grpc_server",
    "status_code_of",
]

log = logging.getLogger("lasernet.grpc")

#: The Detector's full service name, as health checks and reflection name it.
DETECTOR_SERVICE: str = pb.DESCRIPTOR.services_by_name["Detector"].full_name

#: Tombstones (dropped frames not yet answered) one drop-oldest stream may hold before its reader stops
#: reading. They only pile up while the stream cannot send (its client does not read) or one detection
#: takes longer than this many frame intervals (6.4 s at 10 Hz).
MAX_TOMBSTONES = 64


_RING_METHODS: dict[int, str] = {
    pb.RING_METHOD_AUTO: "auto",
    pb.RING_METHOD_FIELD: "field",
    pb.RING_METHOD_ORDER: "order",
    pb.RING_METHOD_GEOMETRY: "geometry",
}


def _ring_method(request: pb.DetectRequest) -> str | None:
    """The request's ring method; None when it does not say (the server's default, settings.ring_method).
    The field is proto3 ``optional``: AUTO set is auto whatever that default, as REST's ?ring_method=auto;
    a client whose stubs predate ``optional`` sends AUTO as not set."""
    return _RING_METHODS[request.ring_method] if request.HasField("ring_method") else None


_INTERNAL_MESSAGE = "internal error while detecting; the server's log has the details"
#: π as float32 (3.1415927, above π): a heading just above -π would round to -_F32_PI on the wire, outside
#: the proto's (-π, π] as float32 holds it; the same angle is sent as +_F32_PI.
_F32_PI = float(np.float32(math.pi))


def _minus_pi_edge() -> float:
    """The largest float64 that float32 rounds to -_F32_PI: a plain comparison with it (20 ns) in place of
    a float32 conversion per detection (380 ns)."""
    inward = float(np.nextafter(np.float32(-_F32_PI), np.float32(0)))
    middle = (-_F32_PI + inward) / 2  # exact in float64; float32 breaks the tie to the even neighbour
    return middle if float(np.float32(middle)) == -_F32_PI else float(np.nextafter(middle, -math.inf))


_MINUS_PI_EDGE = _minus_pi_edge()
# Back-off of a stream frame polling for an admission slot: short enough that a freed slot is taken
# within a few milliseconds (a detection takes tens), long enough that waiting costs no CPU to speak of.
_SLOT_POLL_FIRST_S = 0.001
_SLOT_POLL_MAX_S = 0.01


def status_code_of(exc: BaseException) -> grpc.StatusCode:
    """The gRPC status of an error (the table in :mod:`service.engine`)."""
    if isinstance(exc, InvalidSweepError):
        return grpc.StatusCode.INVALID_ARGUMENT
    if isinstance(exc, UnauthenticatedError):
        return grpc.StatusCode.UNAUTHENTICATED
    if isinstance(exc, OverloadedError):
        return grpc.StatusCode.RESOURCE_EXHAUSTED
    if isinstance(exc, NotReadyError):
        return grpc.StatusCode.UNAVAILABLE
    if isinstance(exc, ClientGoneError):
        return grpc.StatusCode.CANCELLED
    if isinstance(exc, DeadlineExceededError):
        return grpc.StatusCode.DEADLINE_EXCEEDED
    return grpc.StatusCode.INTERNAL


def _frame_status_of(exc: LaserNetError) -> int:
    """The FrameStatus of a frame's error (auth and readiness end the whole stream; overload waits)."""
    if isinstance(exc, InvalidSweepError):
        return pb.FRAME_STATUS_INVALID_ARGUMENT
    if isinstance(exc, DeadlineExceededError):
        return pb.FRAME_STATUS_DEADLINE_EXCEEDED
    return pb.FRAME_STATUS_INTERNAL


#: how long a connection may be quiet before the server pings the client (keepalive), milliseconds
SERVER_KEEPALIVE_MS = 30_000
#: the shortest interval between a client's pings that the server takes without a strike, milliseconds
MIN_CLIENT_PING_INTERVAL_MS = 1_000


def _one_request(
    requests: Iterator[pb.DetectRequest | _MalformedRequest], timeout_s: float
) -> pb.DetectRequest | _MalformedRequest | None:
    """The one message of a unary Detect call; None when the call ended (cancelled, its deadline passed,
    the server stopped, or gRPC refused the message: over ``grpc_max_message_bytes``) before it arrived.

    The message is read on a thread of its own, waited for ``timeout_s`` seconds: gRPC's request iterator
    has no timeout, and a call whose message never came held the call's thread (and a call of gRPC's
    limit) for as long as the client kept it open. Once the call ends (this call's refusal included) the
    iterator returns and the thread with it.

    Raises:
        InvalidSweepError: the client half-closed without a message (a unary stub cannot; a hand-made
            streaming call to the Detect path can).
        ClientTimeoutError: no message within ``timeout_s``.

    Messages after the first are not read, as gRPC's own unary handling reads none (waiting for a
    half-close would hold the call's thread)."""
    read: list[pb.DetectRequest | _MalformedRequest | BaseException | None] = []
    arrived = threading.Event()

    def take() -> None:
        try:
            read.append(next(requests, None))
        except grpc.RpcError:
            read.append(_CALL_ENDED)
        except BaseException as exc:  # given to the call's thread, which raises it
            read.append(exc)
        finally:
            arrived.set()

    threading.Thread(target=take, name="lasernet-grpc-detect-reader", daemon=True).start()
    if not arrived.wait(timeout_s):
        raise ClientTimeoutError(
            f"the DetectRequest did not arrive within request_timeout_s={timeout_s:g} s of the call's start"
        )
    (first,) = read
    if isinstance(first, BaseException):
        raise first
    if first is _CALL_ENDED:
        return None
    if first is None:
        raise InvalidSweepError("Detect takes one DetectRequest and the call sent none")
    return first


#: what the message reader of :func:`_one_request` found when the call ended before a message
_CALL_ENDED: Any = object()


class _BoundedReflection(reflection.ReflectionServicer):
    """Server reflection with at most ``limit`` calls open at once (``grpc_control_calls`` − 1, leaving a
    call for a health check); beyond them RESOURCE_EXHAUSTED at once. Reflection needs no key and each of
    its streams holds one of gRPC's calls for as long as its client keeps it: 21 idle ones took every call
    of gRPC's limit, the Detector's and the probes' included ("Concurrent RPC limit exceeded!")."""

    def __init__(self, service_names: Sequence[str], *, limit: int) -> None:
        super().__init__(service_names)
        self._limit = limit
        self._open = 0
        self._lock = threading.Lock()

    def ServerReflectionInfo(self, request_iterator: Any, context: grpc.ServicerContext) -> Iterator[Any]:
        with self._lock:
            taken = self._open < self._limit
            self._open += taken
        if not taken:
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"{self._limit} reflection calls are open, the most this server keeps (grpc_control_calls "
                "− 1, so that a health check always has a call); close one and retry"
                if self._limit
                else "this server keeps its one control call for health checks (grpc_control_calls=1): "
                "raise grpc_control_calls for reflection",
            )
        try:
            yield from super().ServerReflectionInfo(request_iterator, context)
        finally:
            with self._lock:
                self._open -= 1


def _not_ready_error(engine: DetectionEngine, stopping: bool) -> NotReadyError:
    state = engine.state
    if stopping or state is EngineState.DRAINING:
        return NotReadyError("the server is shutting down; retry on another replica")
    if state is EngineState.FAILED:
        return ModelFailedError(f"the model failed to load: {engine.failure}")
    return NotReadyError("the model is still loading; retry shortly")


def _add_detections(response: pb.DetectResponse, detections: Sequence[Detection]) -> None:
    """Append each Detection to ``response.detections`` (DESIGN.md fields; corners flattened x0, y0, ...)."""
    # add(**fields) in place: 40 % less time than building each pb.Detection and copying it into the
    # repeated field (0.45 vs 0.75 ms for 100 detections, timed in process on the 2-vCPU VM).
    add = response.detections.add
    for d in detections:
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = d.corners
        length, width, height = d.size
        add(
            label=d.label,
            score=d.score,
            probability=d.probability,
            center_x=d.center[0],
            center_y=d.center[1],
            z=d.z,
            length=length,
            width=width,
            height=height,
            heading=_F32_PI if d.heading <= _MINUS_PI_EDGE else d.heading,
            corners=(x0, y0, x1, y1, x2, y2, x3, y3),
            sigma=d.sigma,
            variance=d.variance,
            component=d.component,
            num_points=d.num_points,
        )


@dataclass(frozen=True)
class _MalformedRequest:
    """A request whose bytes are not a DetectRequest: answered INVALID_ARGUMENT (in a stream, that frame
    FRAME_STATUS_INVALID_ARGUMENT) like any other bad input. With the generated deserializer gRPC itself
    would answer INTERNAL "Exception deserializing request!" and end the stream."""

    problem: str
    frame_id: str = ""  # unknown: the message could not be read
    timestamp_ns: int = 0


def _parse_request(data: bytes) -> pb.DetectRequest | _MalformedRequest:
    """The request deserializer of Detect and StreamDetect: never raises on bad bytes."""
    return _parse(pb.DetectRequest, data)


def _parse_get_model(data: bytes) -> pb.GetModelRequest | _MalformedRequest:
    """The request deserializer of GetModel: never raises on bad bytes."""
    return _parse(pb.GetModelRequest, data)


def _parse(message: Any, data: bytes) -> Any:
    try:
        return message.FromString(data)
    except DecodeError as exc:
        return _MalformedRequest(
            f"the request is not a valid {message.DESCRIPTOR.full_name} message ({exc}); build it "
            "with stubs generated from lasernet/v1/detector.proto"
        )


@dataclass(frozen=True)
class _Frame:
    """One stream request waiting in its stream's queue; ``request`` None marks a tombstone (dropped)."""

    request: pb.DetectRequest | _MalformedRequest | None
    frame_id: str
    timestamp_ns: int
    arrival: float  # time.monotonic() when the reader took it off the call


class _StreamClosed(Exception):
    """The stream's queue was closed while a frame waited for an admission slot."""


class _StreamQueue:
    """The frames of one stream between its reader thread (:meth:`put`) and the call's thread (:meth:`get`).

    ``size`` bounds the frames waiting to be detected; tombstones are bounded separately
    (:data:`MAX_TOMBSTONES`). All tombstones precede all waiting frames (a drop turns the oldest waiting
    frame into one and :meth:`get` takes from the front), so the oldest waiting frame sits right after them.
    """

    def __init__(
        self,
        policy: str,
        size: int,
        on_drop: Callable[[str], None],
        on_waiting: Callable[[int], None] = lambda change: None,
        on_discard: Callable[[int], None] = lambda count: None,
    ) -> None:
        self._drop_oldest = policy == "drop-oldest"
        self._size = size
        self._on_drop = on_drop
        # Told every change (+1, −1, −n) in the frames waiting to be detected, tombstones excluded.
        self._on_waiting = on_waiting
        # Told how many waiting frames a close discards, unanswered (tombstones excluded).
        self._on_discard = on_discard
        self._cond = threading.Condition()
        self._entries: collections.deque[_Frame] = collections.deque()
        self._tombstones = 0
        self._eof = False
        self._closed = False
        self._sealed = False
        self.read_failed = False  # the reader thread failed (not the client's half-close)
        # after a seal, until when (time.monotonic()) a queued frame may still start detecting
        self.admit_until = math.inf
        self.dropped = 0

    def _must_wait(self) -> bool:
        if len(self._entries) - self._tombstones < self._size:
            return False
        if not self._drop_oldest:
            return True
        # each keeps at most MAX_FRAME_ID characters of its id to echo: 64 hold at most 64 KiB of ids
        return self._tombstones >= MAX_TOMBSTONES

    def put(self, request: pb.DetectRequest | _MalformedRequest) -> bool:
        """Queue a request (blocking while the policy says wait); returns whether to read on: False once
        the queue is closed or sealed. A request put after the seal is discarded (the drain began before
        it came: it is left unanswered and undetected); one whose put was waiting for room when the seal
        came is still queued, beyond ``size`` by one, as the last."""
        # Its arrival is now, when the reader took it off the call: a frame held below for room has waited
        # as a queued one does, and its queue_ms and request_timeout_s count that wait too.
        arrival = time.monotonic()
        with self._cond:
            if self._sealed:
                return False
            # A frame held here while the queue is full was received and waits as a queued one does: the
            # waiting gauge counts it, and a close (the client gone) counts it discarded with the queue's.
            held = not self._closed and self._must_wait()
            if held:
                self._on_waiting(1)
            while not self._closed and not self._sealed and self._must_wait():
                self._cond.wait()
            if self._closed:
                if held:
                    self._on_waiting(-1)
                    self._on_discard(1)
                return False
            # drop-oldest with room for a tombstone; a sealed queue takes its last frame without a drop
            dropped = not self._sealed and len(self._entries) - self._tombstones >= self._size
            old = None
            if dropped:
                old = self._entries[self._tombstones]
                self._entries[self._tombstones] = _Frame(None, old.frame_id, old.timestamp_ns, old.arrival)
                self._tombstones += 1
                self.dropped += 1
                if held:  # the old frame waits no more: a tombstone
                    self._on_waiting(-1)
            elif not held:
                self._on_waiting(1)  # a drop turns a waiting frame into a tombstone: no change
            # The id as answers echo it: at most MAX_FRAME_ID characters (a longer one is refused, and echoed
            # whole its answer could pass the message limit and end the stream)
            answerable = request.frame_id[:MAX_FRAME_ID]
            self._entries.append(_Frame(request, answerable, request.timestamp_ns, arrival))
            self._cond.notify_all()
            read_on = not self._sealed
        if old is not None:  # metrics and a debug line: outside the lock the call's thread waits on
            self._on_drop(old.frame_id)
        return read_on

    def get(self) -> _Frame | None:
        """The next frame in request order; None when all were taken and the client half-closed or the
        queue was sealed, or once it is closed."""
        with self._cond:
            while not self._entries and not self._eof and not self._closed and not self._sealed:
                self._cond.wait()
            if self._closed or not self._entries:
                return None
            frame = self._entries.popleft()
            if frame.request is None:
                self._tombstones -= 1
            else:
                self._on_waiting(-1)
            self._cond.notify_all()
            return frame

    def finish(self) -> None:
        """The client sent its last request."""
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def seal(self, until: float = math.inf) -> None:
        """Take no more frames (a drain or the server's stop): :meth:`put` refuses from now on, and
        :meth:`get` hands out the frames already queued, then None (idempotent). until: the
        ``time.monotonic()`` after which a queued frame may no longer start (the earliest given wins)."""
        with self._cond:
            self._sealed = True
            self.admit_until = min(self.admit_until, until)
            self._cond.notify_all()

    @property
    def sealed(self) -> bool:
        with self._cond:
            return self._sealed

    def fail_reading(self) -> None:
        """The reader thread failed: seal, so the frames queued are answered and the stream then ends
        with an error, not OK as after the client's half-close."""
        with self._cond:
            self.read_failed = True
            self._sealed = True
            self._cond.notify_all()

    def close(self) -> None:
        """Discard the waiting frames and wake both sides for good (idempotent)."""
        with self._cond:
            self._closed = True
            discarded = len(self._entries) - self._tombstones
            if discarded > 0:
                self._on_waiting(-discarded)
                self._on_discard(discarded)
            self._entries.clear()
            self._tombstones = 0
            self._cond.notify_all()

    @property
    def exhausted(self) -> bool:
        """The client half-closed and every frame was taken (a normal end)."""
        with self._cond:
            return self._eof and not self._entries and not self._closed

    def wait_closed(self, timeout: float) -> bool:
        """Sleep up to ``timeout`` seconds, waking early when the queue is closed; True if closed."""
        with self._cond:
            return self._cond.wait_for(lambda: self._closed, timeout=timeout)


def _read_requests(requests: Iterator[pb.DetectRequest | _MalformedRequest], queue: _StreamQueue) -> None:
    """The reader thread of one stream: requests off the call into the queue until either side ends."""
    try:
        for request in requests:
            if not queue.put(request):
                # Closed or sealed: not a half-close, so no finish(), which would end a sealed stream OK
                # as though the client had sent its last frame; what the client sends next stays unread.
                return
    except grpc.RpcError:
        pass  # the call was cancelled or ended: the client disconnected, the call's thread cleans up
    except Exception:  # the thread's last line of defence: log, never die silently
        log.exception("reading a StreamDetect request failed")
        queue.fail_reading()
        return
    queue.finish()


class _DetectorServicer(pb_grpc.DetectorServicer):
    def __init__(self, engine: DetectionEngine, settings: ServiceSettings) -> None:
        self._engine = engine
        self._settings = settings
        self._metrics = engine.metrics
        self._lock = threading.Lock()
        self._streams: set[_StreamQueue] = set()
        self._stopping = False
        self._calls = 0  # open Detect and StreamDetect calls, guarded by _lock
        # Detector RPCs not yet terminated (their answer or status sent), for stop: a count of its own,
        # since _calls is given back before a Detect's answer goes out.
        self._rpcs = 0
        self._rpcs_changed = threading.Condition()

    # ------------------------------------------------------------------ shared
    def _track_rpc(self, context: grpc.ServicerContext) -> None:
        """Count a Detector RPC until gRPC has terminated it (answered, aborted or cancelled)."""
        with self._rpcs_changed:
            self._rpcs += 1
        if not context.add_callback(self._rpc_ended):  # it already ended
            self._rpc_ended()

    def _rpc_ended(self) -> None:
        with self._rpcs_changed:
            self._rpcs -= 1
            self._rpcs_changed.notify_all()

    def wait_rpcs_ended(self, timeout: float) -> bool:
        """Block until no Detector RPC is open (True) or ``timeout`` seconds passed (False)."""
        with self._rpcs_changed:
            return self._rpcs_changed.wait_for(lambda: self._rpcs == 0, timeout)

    def _take_call(self) -> None:
        """Count one more open Detector call, or raise OverloadedError at ``grpc_max_concurrent_rpcs``.

        gRPC's own limit is higher by ``grpc_control_calls``; counting here, not there, is what keeps
        health checks and reflection answering while every Detector call is taken."""
        limit = self._settings.grpc_max_concurrent_rpcs
        with self._lock:
            if self._calls >= limit:
                raise OverloadedError(
                    f"{self._calls} gRPC Detector calls are open, the limit (grpc_max_concurrent_rpcs="
                    f"{limit}); retry later, close idle streams or add replicas"
                )
            self._calls += 1

    def _give_call(self) -> None:
        with self._lock:
            self._calls -= 1

    def _authenticate(self, context: grpc.ServicerContext, method: str, who: str) -> None:
        authorization = None
        for key, value in context.invocation_metadata():
            if key == "authorization":
                authorization = value
        try:
            self._engine.authenticate(authorization)
        except UnauthenticatedError as exc:
            # The engine's message never contains what the client sent, so it is safe to log.
            self._engine.refusal_log.warning(log, "refused %s from %s: %s", method, who, exc)
            raise

    def _refuse(
        self,
        context: grpc.ServicerContext,
        outcome: str,
        code: grpc.StatusCode,
        message: str,
        *,
        rid: str | None = None,
    ) -> NoReturn:
        """End the call with ``code`` and ``message``, its trailing metadata a refusal's (the outcome and
        the retry pushback, :func:`_error_metadata`) and, for the calls that answer their id there (Detect,
        GetModel; a stream sent it up front), ``rid``."""
        ids = () if rid is None else ((REQUEST_ID_KEY, rid),)
        context.set_trailing_metadata((*ids, *_error_metadata(outcome, self._engine.state)))
        context.abort(code, message)
        raise AssertionError("context.abort returned")  # abort always raises

    @staticmethod
    def _identify(context: grpc.ServicerContext) -> tuple[str, str]:
        """The call's id (the client's ``x-request-id`` metadata when sound, :func:`request_id`), and who
        it is in log lines: the peer and that id."""
        sent = next((v for k, v in context.invocation_metadata() if k == REQUEST_ID_KEY), None)
        rid = request_id(sent if isinstance(sent, str) else None)
        return rid, f"{context.peer()} [request {rid}]"

    def _model_info(self, score_floors: Mapping[str, float]) -> pb.ModelInfo:
        d = self._engine.detector
        return pb.ModelInfo(**d.answer_model(score_floors))

    def _check(self, request: pb.DetectRequest | _MalformedRequest) -> pb.DetectRequest:
        """What can be checked of a request without decoding a point (its fields, and the length of
        ``points``, not its values), before a detection slot is taken: a malformed request is
        INVALID_ARGUMENT even while every detection slot is busy, where RESOURCE_EXHAUSTED would have a
        client retry it. Returns the request, a DetectRequest."""
        if isinstance(request, _MalformedRequest):
            raise InvalidSweepError(request.problem)
        check_frame_id(request.frame_id)  # REST's rule, so an id works over either
        if request.ring_method not in _RING_METHODS:
            raise InvalidSweepError(
                f"unknown ring_method {request.ring_method}; use one of "
                + ", ".join(pb.RingMethod.Name(value) for value in _RING_METHODS)
            )
        floors = dict(request.min_scores)
        if floors:
            self._engine.detector.postprocess_config_for(floors)  # refused before the points are decoded
        check_intensity_scale(request.intensity_scale or 1.0)  # 0: not set (proto3)
        if not request.points:
            # the request's own fields are not echoed: unchecked here, they could make the message any size
            raise InvalidSweepError(
                "DetectRequest.points is empty: send the sweep's points as packed little-endian float32 rows "
                "in the order of DetectRequest.fields (x,y,z,intensity by default)"
            )
        if len(request.fields) > len(KNOWN_FIELDS):
            # Before the names are listed: a message of millions of them would take a handler thread for
            # seconds. So many must repeat one or name an unknown one.
            raise InvalidSweepError(
                f"DetectRequest.fields has {len(request.fields)} names; at most {len(KNOWN_FIELDS)} "
                f"({','.join(KNOWN_FIELDS)}), each once"
            )
        # grpc_max_message_bytes bounds a message before it is read (not max_body_bytes)
        self._engine.check_body(
            request.points,
            fields=list(request.fields) or None,
            max_bytes=None,
            ring_method=_ring_method(request),
        )
        return request

    def _run(
        self, request: pb.DetectRequest, *, deadline: float, arrival: float
    ) -> tuple[DetectionResult, float]:
        """Decode and detect one request that :meth:`_check` passed (inside an admission slot); returns the
        result and queue_ms."""
        floors = dict(request.min_scores)
        decoded = self._engine.decode(
            request.points,
            fields=list(request.fields) or None,
            intensity_scale=request.intensity_scale or 1.0,
            max_bytes=None,
        )
        queue_ms = max(0.0, 1e3 * (time.monotonic() - arrival) - decoded.decode_ms)
        result = self._engine.detect(
            decoded.sweep,
            ring_method=_ring_method(request),
            decode_ms=decoded.decode_ms,
            deadline=deadline,
            queue_ms=queue_ms,
            min_scores=floors,
        )
        return result, queue_ms

    def _response(
        self, request: pb.DetectRequest, result: DetectionResult, queue_ms: float, dropped: int = 0
    ) -> pb.DetectResponse:
        t = result.timings
        response = pb.DetectResponse(
            frame_id=request.frame_id,
            timestamp_ns=request.timestamp_ns,
            status=pb.FRAME_STATUS_OK,
            timings=pb.Timings(
                decode_ms=t.decode,
                range_image_ms=t.range_image,
                network_ms=t.network,
                postprocess_ms=t.postprocess,
                total_ms=t.total,
                queue_ms=queue_ms,
            ),
            model=self._model_info(result.score_floors),
            num_points=result.num_points,
            ring_method=result.ring_method,
            dropped_frames=dropped,
            truncated=result.truncated,
        )
        _add_detections(response, result.detections)
        return response

    # ------------------------------------------------------------------ Detect
    def Detect(
        self, requests: Iterator[pb.DetectRequest | _MalformedRequest], context: grpc.ServicerContext
    ) -> pb.DetectResponse:
        """A unary call, served by a request-streaming handler (the wire is the same) so that it starts when
        the call does, not once its message is whole: a call that began before a drain is work taken in,
        and its detection is admitted when its message arrives during the drain, as a REST body whose upload
        began is (it was UNAVAILABLE after the upload). The drain's gRPC stop waits for it (it is counted
        from here) within the grace."""
        arrival = time.monotonic()  # the call's start, until its message is whole
        self._track_rpc(context)
        rid, who = self._identify(context)
        # Sent with the answer or the error alike (abort keeps the trailing metadata set before it).
        context.set_trailing_metadata(((REQUEST_ID_KEY, rid),))
        request: pb.DetectRequest | _MalformedRequest | None = None
        try:
            self._authenticate(context, "Detect", who)
            if not self._engine.ready or self._stopping:  # UNAVAILABLE comes first, as for StreamDetect
                raise _not_ready_error(self._engine, self._stopping)
            # Counted from before its message: 20 calls whose messages never came took every call of
            # gRPC's limit, health checks' included, as uncounted calls.
            self._take_call()
            try:
                request = _one_request(requests, self._settings.request_timeout_s)
                if request is None:  # the call ended first: gRPC sends nothing for it
                    self._answered("Detect", who, self._unseen_outcome(context) or "cancelled", arrival)
                    return pb.DetectResponse()
                arrival = time.monotonic()  # timed from the whole message, as a unary handler saw it
                # The client's own deadline wins when it is sooner (time_remaining() is huge without one).
                deadline = min(arrival + self._settings.request_timeout_s, arrival + context.time_remaining())
                checked = self._check(request)
                with self._engine.admit(during_drain=True):  # taken in before any drain (checked above)
                    result, queue_ms = self._run(checked, deadline=deadline, arrival=arrival)
            finally:
                self._give_call()
            response = self._response(checked, result, queue_ms)
        except LaserNetError as exc:
            outcome, code, message = outcome_of(exc), status_code_of(exc), str(exc)
            if code is grpc.StatusCode.INTERNAL:
                log.error("Detect from %s failed: %s", who, exc)
        except Exception:
            log.exception("Detect from %s failed", who)
            outcome, code, message = "internal", grpc.StatusCode.INTERNAL, _INTERNAL_MESSAGE
        else:
            # Detection runs to its end once started; a client that went away meanwhile (its deadline
            # passed, or it cancelled) never sees this answer and is counted as what it saw.
            outcome = self._unseen_outcome(context) or "ok"
            self._answered("Detect", who, outcome, arrival, request.frame_id[:MAX_FRAME_ID])
            if outcome == "ok":
                self._observe_answer(response)
            return response
        seen = self._unseen_outcome(context) or outcome
        # cut as StreamDetect's: the id may be what was refused (7 MB of it was one debug line)
        self._answered("Detect", who, seen, arrival, getattr(request, "frame_id", "")[:MAX_FRAME_ID])
        self._refuse(context, outcome, code, message, rid=rid)

    def _unseen_outcome(self, context: grpc.ServicerContext) -> str | None:
        """None while the call is active; once it is not, why its answer reaches nobody, as the client
        saw it: its deadline passed (gRPC answered DEADLINE_EXCEEDED itself), the server stopped, or the
        client cancelled."""
        if context.is_active():
            return None
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0:
            return "deadline_exceeded"
        return "unavailable" if self._stopping else "cancelled"

    # ------------------------------------------------------------------ GetModel
    def GetModel(
        self, request: pb.GetModelRequest | _MalformedRequest, context: grpc.ServicerContext
    ) -> pb.GetModelResponse:
        """The model and the limits (REST's ``GET /v2/models/lasernet``): answered while the model is
        loaded, a drain included, as REST answers it; not a detection, so neither counted nor admitted."""
        rid, who = self._identify(context)
        context.set_trailing_metadata(((REQUEST_ID_KEY, rid),))
        try:
            self._authenticate(context, "GetModel", who)
            if isinstance(request, _MalformedRequest):  # gRPC's own answer would be INTERNAL
                raise InvalidSweepError(request.problem)
            detector = self._engine.detector  # NotReadyError while loading or failed
            response = self._get_model_response(detector)
        except LaserNetError as exc:
            outcome, code, message = outcome_of(exc), status_code_of(exc), str(exc)
        except Exception:
            log.exception("GetModel from %s failed", who)
            message = "internal error while answering GetModel; the server's log has the details"
            outcome, code = "internal", grpc.StatusCode.INTERNAL
        else:
            log.debug("grpc GetModel from %s: ok", who)
            return response
        log.debug("grpc GetModel from %s: %s", who, outcome)
        self._refuse(context, outcome, code, message, rid=rid)

    def _get_model_response(self, detector: Detector) -> pb.GetModelResponse:
        m = detector.metadata
        s = self._settings
        return pb.GetModelResponse(
            model=pb.ModelInfo(**detector.answer_model(detector.postprocess_config.score_floors)),
            components_per_class=list(m.components_per_class),
            image_height=m.height,
            image_width=m.width,
            image_fov=m.image.fov,
            sensor=m.sensor.name,
            exported_at=m.exported_at,
            providers=list(detector.providers),
            max_detections=detector.postprocess_config.max_detections or 0,  # None: no bound
            max_points=self._engine.settings.max_points,  # the engine's, as _check enforces
            max_message_bytes=s.grpc_max_message_bytes,
            stream_policy=s.stream_policy,
            stream_queue_size=s.stream_queue_size,
            request_timeout_s=s.request_timeout_s,
            view=detector.view,
        )

    # ------------------------------------------------------------------ StreamDetect
    def StreamDetect(
        self, request_iterator: Iterator[pb.DetectRequest | _MalformedRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.DetectResponse]:
        start = time.monotonic()
        self._track_rpc(context)
        rid, peer = self._identify(context)  # "peer" in the stream's log lines: the peer and the call's id
        context.send_initial_metadata(((REQUEST_ID_KEY, rid),))
        # The call's own deadline bounds every frame's, as Detect's does (time_remaining(): huge without one).
        remaining = context.time_remaining()
        call_deadline = math.inf if remaining is None else start + remaining
        queue = _StreamQueue(
            self._settings.stream_policy,
            self._settings.stream_queue_size,
            lambda frame_id: self._on_drop(peer, frame_id),
            self._metrics.waiting_frames.inc,
            lambda count: self._on_discard(context, peer, count),
        )
        released = threading.Event()

        def release() -> None:  # on the generator's every way out (its finally)
            with self._lock:
                if released.is_set():
                    return
                released.set()
                self._streams.discard(queue)
                self._calls -= 1
            queue.close()
            self._metrics.open_streams.dec()

        try:
            self._authenticate(context, "StreamDetect", peer)
            if not self._engine.ready or self._stopping:
                raise _not_ready_error(self._engine, self._stopping)
            self._take_call()  # given back by release(), on every way out from here: the finally below
        except LaserNetError as exc:
            self._answered("StreamDetect", peer, outcome_of(exc), start)
            self._refuse(context, outcome_of(exc), status_code_of(exc), str(exc))

        try:
            with self._lock:
                self._streams.add(queue)
                self._metrics.open_streams.inc()
            if not self._engine.ready or self._stopping:  # a drain between the check above and the add
                queue.close()
            # The call's end (a cancel) only closes the queue: the call is given back when this generator
            # stops, as gRPC counts it until then; a frame still detecting holds gRPC's slot, and a reconnect
            # let in on a count given back early took a control call's (health answered "Concurrent RPC
            # limit exceeded!").
            if not context.add_callback(queue.close):  # the call already ended
                queue.close()
            threading.Thread(
                target=_read_requests,
                args=(request_iterator, queue),
                name="lasernet-grpc-stream-reader",
                daemon=True,
            ).start()
            while True:
                frame = queue.get()
                if frame is None:
                    if queue.exhausted or not context.is_active():
                        return  # the client half-closed (all answered) or went away
                    if queue.read_failed:
                        self._refuse(
                            context, "internal", grpc.StatusCode.INTERNAL,
                            "reading the stream's requests failed on the server (its log says why); the "
                            "frames it had read were answered",
                        )  # fmt: skip
                    error = _not_ready_error(self._engine, self._stopping)  # a drain or the server's stop
                    self._refuse(context, "unavailable", status_code_of(error), str(error))
                try:
                    response, outcome = self._answer(frame, queue, peer, call_deadline)
                except _StreamClosed:
                    # closed while the frame waited for a slot: off the queue, so the discard of the
                    # frames still in it does not count it (it went uncounted)
                    self._on_discard(context, peer, 1)
                    continue  # the next get() sees why
                except NotReadyError as exc:
                    self._answered("StreamDetect", peer, "unavailable", None)
                    self._refuse(context, "unavailable", status_code_of(exc), str(exc))
                gone = self._unseen_outcome(context)
                if outcome is not None:  # None: a dropped frame's tombstone, counted when it was dropped
                    self._answered("StreamDetect", peer, gone or outcome, frame.arrival, frame.frame_id)
                if outcome == "ok" and not gone:
                    self._observe_answer(response)
                if gone:
                    return  # cancelled while the frame ran: nobody to answer, the call given back now
                yield response
        finally:
            release()

    def _observe_answer(self, response: pb.DetectResponse) -> None:
        self._metrics.observe_answer((d.label for d in response.detections), response.truncated)

    def _on_drop(self, who: str, frame_id: str) -> None:
        self._metrics.dropped.inc()
        self._answered("StreamDetect", who, "dropped", None, frame_id)

    def _on_discard(self, context: grpc.ServicerContext, who: str, count: int) -> None:
        """Count the frames a stream's end left waiting, never answered (not timed, as a dropped frame): the
        server's drain or stop, or the client gone."""
        if self._stopping or not self._engine.ready:
            outcome = "unavailable"
        else:
            outcome = self._unseen_outcome(context) or "cancelled"
        for _ in range(count):
            self._answered("StreamDetect", who, outcome, None)

    def _answered(
        self, method: str, who: str, outcome: str, arrival: float | None, frame_id: str = ""
    ) -> None:
        """Count one answered request or stream frame (timed from ``arrival``; None: not timed, as a dropped
        frame) and log it at debug level, gRPC's counterpart of uvicorn's access lines, with the frame id."""
        seconds = None if arrival is None else time.monotonic() - arrival
        self._metrics.observe_request("grpc", method, outcome, seconds)
        if log.isEnabledFor(logging.DEBUG):
            took = "" if seconds is None else f" in {1e3 * seconds:.1f} ms"
            frame = f" frame {frame_id!r}" if frame_id else ""
            log.debug("grpc %s%s from %s: %s%s", method, frame, who, outcome, took)

    def _answer(
        self, frame: _Frame, queue: _StreamQueue, peer: str, call_deadline: float
    ) -> tuple[pb.DetectResponse, str | None]:
        """The response to one stream frame, not started after its deadline: ``request_timeout_s`` after
        its arrival or the call's own deadline, the sooner, and its outcome (None for a dropped frame's
        tombstone). Raises NotReadyError (the stream ends) and _StreamClosed."""
        if frame.request is None:
            return pb.DetectResponse(
                frame_id=frame.frame_id,
                timestamp_ns=frame.timestamp_ns,
                status=pb.FRAME_STATUS_DROPPED,
                message="dropped: frames arrived faster than the server detects them, and the stream "
                f"policy drop-oldest keeps only the newest {self._settings.stream_queue_size} waiting",
                dropped_frames=queue.dropped,
            ), None
        request = frame.request
        deadline = min(frame.arrival + self._settings.request_timeout_s, call_deadline)
        try:
            checked = self._check(request)  # a malformed frame waits for no slot
            with ExitStack() as slot:
                self._wait_for_slot(slot, frame, deadline, queue)
                result, queue_ms = self._run(checked, deadline=deadline, arrival=frame.arrival)
            response = self._response(checked, result, queue_ms, queue.dropped)
        except (NotReadyError, _StreamClosed):
            raise
        except LaserNetError as exc:
            outcome, status, message = outcome_of(exc), _frame_status_of(exc), str(exc)
            if status == pb.FRAME_STATUS_INTERNAL:
                log.error("a StreamDetect frame (%r) from %s failed: %s", request.frame_id, peer, exc)
        except Exception:
            log.exception("a StreamDetect frame (%r) from %s failed", request.frame_id, peer)
            outcome, status, message = "internal", pb.FRAME_STATUS_INTERNAL, _INTERNAL_MESSAGE
        else:
            return response, "ok"
        return pb.DetectResponse(
            frame_id=frame.frame_id,  # cut to MAX_FRAME_ID characters: the id may be what was refused
            timestamp_ns=request.timestamp_ns,
            status=status,
            message=message,
            dropped_frames=queue.dropped,
        ), outcome

    def _wait_for_slot(self, slot: ExitStack, frame: _Frame, deadline: float, queue: _StreamQueue) -> None:
        """Enter an admission slot into ``slot``, waiting while other requests hold them all (module doc)."""
        timeout = self._settings.request_timeout_s
        delay = _SLOT_POLL_FIRST_S
        while True:
            now = time.monotonic()
            if now > queue.admit_until:
                # the stop's grace is half gone: what was not started stays undetected, so the client can
                # resend it, instead of being cancelled mid-detection when the grace runs out
                raise _not_ready_error(self._engine, self._stopping)
            if now > deadline:
                bound = (
                    f"request_timeout_s={timeout:g}"
                    if deadline >= frame.arrival + timeout
                    else "the call's own deadline allows"
                )
                raise DeadlineExceededError(
                    f"the frame waited {1e3 * (now - frame.arrival):.0f} ms (in the stream's queue and for a "
                    f"free detection slot; max_in_flight={self._engine.settings.max_in_flight}), longer than "
                    f"{bound}, before it could start"
                )
            try:
                # during_drain: the frame was read before the stream was sealed; a drain finishes it
                slot.enter_context(self._engine.admit(during_drain=True))
                return
            except OverloadedError:
                if queue.wait_closed(min(delay, max(0.0, deadline - now))):
                    raise _StreamClosed from None
                delay = min(2 * delay, _SLOT_POLL_MAX_S)

    # ------------------------------------------------------------------ lifecycle
    def end_streams(self, grace: float | None = None) -> None:
        """Seal every open stream (drain or stop): it reads no more frames, answers those it has queued
        and then ends with UNAVAILABLE. Queued frames start detecting during the first half of ``grace``
        seconds (None: ``shutdown_grace_s``), so the second half is left for them to finish and their
        answers to go out; later ones are left undetected."""
        grace = self._settings.shutdown_grace_s if grace is None else grace
        # per stream, from this seal: a server made long before its drain still finishes its frames
        until = time.monotonic() + grace / 2
        with self._lock:
            streams = list(self._streams)
        for queue in streams:
            queue.seal(until)

    def stop(self, grace: float | None = None) -> None:
        """The server's stop, with its grace (None or 0: no frame starts any more)."""
        self._stopping = True
        self.end_streams(grace or 0.0)


#: Outcomes worth retrying (elsewhere or later), and the pushback they carry (REST's Retry-After: 1 s).
_RETRYABLE = {"overloaded": "1000", "unavailable": "1000"}


#: The pushback that tells a retry policy not to retry (gRFC A6: a negative value): a model that failed to
#: load stays failed until the process restarts.
NO_RETRY_PUSHBACK = "-1"


def _error_metadata(outcome: str, state: EngineState) -> tuple[tuple[str, str], ...]:
    """The trailing metadata of a refusal: its outcome, and a retry pushback when retrying can help, or
    the one that says it cannot (``state`` FAILED: the model failed to load)."""
    pushback = _RETRYABLE.get(outcome)
    if outcome == "unavailable" and state is EngineState.FAILED:
        pushback = NO_RETRY_PUSHBACK
    return ((ERROR_TYPE_KEY, outcome), *(((RETRY_PUSHBACK_KEY, pushback),) if pushback else ()))


class GrpcServer:
    """A built, bound gRPC server (:func:`create_grpc_server`); :meth:`start` it, :meth:`stop` it.

    Also a context manager: ``with create_grpc_server(engine) as server:`` starts it and stops it
    (grace 0) on the way out.
    """

    def __init__(
        self,
        server: grpc.Server,
        port: int,
        servicer: _DetectorServicer,
        health_servicer: health.HealthServicer,
        executor: futures.ThreadPoolExecutor,
    ) -> None:
        self._server = server
        self._port = port
        self._servicer = servicer
        self._health = health_servicer
        self._executor = executor

    @property
    def port(self) -> int:
        """The bound port (the real one when the address asked for port 0)."""
        return self._port

    def start(self) -> None:
        self._server.start()

    def stop(self, grace: float | None = None) -> threading.Event:
        """Stop accepting calls; calls in flight get ``grace`` seconds (None: cancelled now).

        Health turns NOT_SERVING for good and open streams are sealed: each answers the frames it has
        queued (those that can start within the first half of ``grace``) and then ends with UNAVAILABLE
        (a stream never ends on its own; it would otherwise hold the whole grace period).
        Once no Detector call is left, the control calls that are still open (health Watch streams,
        which Envoy and Linkerd keep open, and reflection streams) are cancelled instead of holding the
        rest of the grace period too. Returns an Event set once the server has terminated.
        """
        self._health.enter_graceful_shutdown()
        self._servicer.stop(grace)
        done = self._server.stop(grace)
        if grace:
            threading.Thread(
                target=self._stop_after_detector_calls, args=(grace,), name="lasernet-grpc-drain", daemon=True
            ).start()
        threading.Thread(
            target=self._release_pool, args=(done,), name="lasernet-grpc-stop", daemon=True
        ).start()
        return done

    def _stop_after_detector_calls(self, grace: float) -> None:
        if self._servicer.wait_rpcs_ended(grace):
            self._server.stop(0)  # a shorter grace than the first call's takes effect

    def _release_pool(self, done: threading.Event) -> None:
        done.wait()
        self._executor.shutdown(wait=False)

    def wait_for_termination(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped (True) or ``timeout`` seconds passed (False)."""
        return not self._server.wait_for_termination(timeout)

    def __enter__(self) -> GrpcServer:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop(0).wait()


def _credentials(settings: ServiceSettings) -> grpc.ServerCredentials | None:
    if settings.tls_cert_file is None or settings.tls_key_file is None:
        return None
    pair = (settings.tls_key_file.read_bytes(), settings.tls_cert_file.read_bytes())
    if settings.grpc_client_ca_file is None:
        return grpc.ssl_server_credentials([pair])
    return grpc.ssl_server_credentials(
        [pair], root_certificates=settings.grpc_client_ca_file.read_bytes(), require_client_auth=True
    )


def _add_detector_service(servicer: _DetectorServicer, server: grpc.Server) -> None:
    """Register the Detector service as the generated ``add_DetectorServicer_to_server`` does, but with
    :func:`_parse_request` as the request deserializer."""
    serialize = pb.DetectResponse.SerializeToString
    handlers = {
        # Unary on the wire (the .proto's rpc Detect): a request-streaming handler sees the call start
        # before its message has arrived (_DetectorServicer.Detect).
        "Detect": grpc.stream_unary_rpc_method_handler(
            servicer.Detect, request_deserializer=_parse_request, response_serializer=serialize
        ),
        "StreamDetect": grpc.stream_stream_rpc_method_handler(
            servicer.StreamDetect, request_deserializer=_parse_request, response_serializer=serialize
        ),
        "GetModel": grpc.unary_unary_rpc_method_handler(
            servicer.GetModel,
            request_deserializer=_parse_get_model,
            response_serializer=pb.GetModelResponse.SerializeToString,
        ),
    }
    methods = set(pb.DESCRIPTOR.services_by_name["Detector"].methods_by_name)
    if set(handlers) != methods:  # the .proto gained or lost an RPC: this table must follow
        raise AssertionError(
            f"the Detector service has methods {sorted(methods)}, handlers {sorted(handlers)}"
        )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(DETECTOR_SERVICE, handlers),))
    server.add_registered_method_handlers(DETECTOR_SERVICE, handlers)


def create_grpc_server(
    engine: DetectionEngine, settings: ServiceSettings | None = None, *, address: str | None = None
) -> GrpcServer:
    """Build and bind (not start) the gRPC server over ``engine``.

    settings: the transport's settings (address, message size, concurrent calls, stream policy and queue,
    request_timeout_s, TLS); default ``engine.settings``. Admission (max_in_flight), API keys and
    max_points are always the engine's own. address: ``host:port`` to listen on; default
    ``f"{settings.host}:{settings.grpc_port}"`` (port 0: any free port, see :attr:`GrpcServer.port`).

    Raises:
        LaserNetError: the address cannot be bound, or the TLS files cannot be read or used.
    """
    settings = engine.settings if settings is None else settings
    if address is None:
        address = f"{bracketed_host(settings.host)}:{settings.grpc_port}"
    # The Detector's own calls are counted by the servicer; gRPC's limit leaves room for control calls.
    limit = settings.grpc_max_concurrent_rpcs + settings.grpc_control_calls
    executor = futures.ThreadPoolExecutor(max_workers=limit, thread_name_prefix="lasernet-grpc")
    server = grpc.server(
        executor,
        maximum_concurrent_rpcs=limit,
        options=[
            ("grpc.max_receive_message_length", settings.grpc_max_message_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_message_bytes),
            # gRPC enables SO_REUSEPORT by default: a second server on a taken port would silently share
            # it (and half the calls) instead of failing to start.
            ("grpc.so_reuseport", 0),
            # BDP probing grows each stream's HTTP/2 receive window with the link's bandwidth, so on a
            # fast link gRPC itself buffers a fast sender's frames beyond stream_queue_size (measured:
            # BENCHMARKS.md "gRPC stream memory"). Off, the window is the fixed lookahead: bounded, and
            # large enough that a sweep crosses a long link in one round trip (gRPC's 64 KiB takes three).
            ("grpc.http2.bdp_probe", int(settings.grpc_bdp_probe)),
            ("grpc.http2.lookahead_bytes", settings.grpc_lookahead_bytes),
            # Keepalive: a client whose link died without a reset (a vehicle out of coverage) would hold
            # its call, one of grpc_max_concurrent_rpcs, for good. Pinged after 30 s without a frame, it
            # is dropped unless it answers within 10 s. And clients' own pings (service.client sends
            # one after 10 s of silence to notice a frozen server) are welcome every second, with or
            # without data: at gRPC's defaults (5 min, 2 strikes) a quiet stream would get GOAWAY
            # "too_many_pings" after 30 s. (A misspelt key is ignored without a word: this one is
            # GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS.)
            ("grpc.keepalive_time_ms", SERVER_KEEPALIVE_MS),
            ("grpc.keepalive_timeout_ms", 10_000),
            ("grpc.http2.ping_timeout_ms", 10_000),  # what gRPC core times every ping by (default 60 s)
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.http2.min_ping_interval_without_data_ms", MIN_CLIENT_PING_INTERVAL_MS),
        ],
    )
    servicer = _DetectorServicer(engine, settings)
    _add_detector_service(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(
        _BoundedReflection(
            (DETECTOR_SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME),
            limit=settings.grpc_control_calls - 1,  # 0 with one control call: the health check's
        ),
        server,
    )

    def on_state(state: EngineState) -> None:
        serving = health_pb2.HealthCheckResponse.SERVING
        status = serving if state is EngineState.READY else health_pb2.HealthCheckResponse.NOT_SERVING
        for service in ("", DETECTOR_SERVICE):
            health_servicer.set(service, status)
        if state is not EngineState.READY:
            servicer.end_streams()

    try:
        credentials = _credentials(settings)
        if credentials is None:
            port = server.add_insecure_port(address)
        else:
            port = server.add_secure_port(address, credentials)
    except (OSError, RuntimeError) as exc:
        executor.shutdown(wait=False)
        host, _, port_text = address.rpartition(":")
        reason = listen_problem(host, int(port_text)) if port_text.isdigit() else None
        raise LaserNetError(f"the gRPC server cannot listen on {address}: {reason or exc}") from None
    engine.add_state_listener(on_state)
    log.info("gRPC listening on %s (port %d, %s)", address, port, "TLS" if credentials else "plaintext")
    return GrpcServer(server, port, servicer, health_servicer, executor)
