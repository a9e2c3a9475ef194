"""The REST transport of ``lasernet serve``: a FastAPI app over one :class:`~service.engine.DetectionEngine`.

Routes (details in :func:`create_app` and the OpenAPI document at ``/docs``, ``/openapi.json``):

- ``POST /v1/detect``: one sweep in, its detections (JSON) or a top-view PNG out.
- ``GET /v2``, ``/v2/health/live``, ``/v2/health/ready``, ``/v2/models/lasernet``,
  ``/v2/models/lasernet/ready``: the KServe / Open Inference Protocol v2 server, health and model
  metadata shapes, so Kubernetes probes and v2 tooling work unchanged.
- ``GET /metrics``: Prometheus text format.

Every error answers ``{"error": {"code": <HTTP status>, "type": <outcome>, "message": <what is wrong>}}``
with ``type`` the metrics outcome of the engine's error table (``invalid_argument``, ``unauthenticated``,
``overloaded``, ``unavailable``, ``deadline_exceeded``, ``client_timeout``, ``cancelled``, ``internal``; plus
``not_found`` and ``method_not_allowed`` for routing). A client's input never answers 500.

The order of checks on ``/v1/detect`` is chosen so that refusing costs as little as possible: the API
key, then the query and the media type (no body needed), then an upload slot (``max_uploads`` bodies
being received: a 503 before a byte of the body is read, as is a server loading or draining), then the
declared ``Content-Length``, then the body itself is read as a stream and abandoned as soon as it
passes ``max_body_bytes`` (chunked uploads declare no length). The detection's own slot
(``max_in_flight``) is taken once the body is whole, so a slow upload never holds one; when they are
all busy that 503 comes after the body was read. Any response sent before its request's body was read
whole (an error, or a route that takes no body) closes the connection, so the server never drains an
unbounded upload (:class:`_CloseWithBodyUnread`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import threading
import time
import urllib.parse
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import aclosing, asynccontextmanager
from typing import Annotated, Any, Literal

import anyio
import anyio.to_thread
import numpy as np
import orjson
from fastapi import Depends, FastAPI, Request, Security
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute, APIRouter
from fastapi.security import HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from service import __version__
from service.engine import (
    MAX_FRAME_ID,
    MEDIA_TYPES,
    BodyTooLargeError,
    DetectionEngine,
    EngineState,
    UnsupportedMediaTypeError,
    media_kind,
    outcome_of,
)
from service.errors import (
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
from service.metrics import CONTENT_TYPE_LATEST
from service.postprocess import parse_score_floors
from service.request_ids import REQUEST_ID_KEY, request_id
from service.settings import ServiceSettings, load_settings
from service.sweep import DECIMAL_INTEGER, DECIMAL_NUMBER, parse_fields, quoted

__all__ = [
    "MODEL_NAME",
    "DetectParams",
    "DetectResponseOut",
    "DetectionOut",
    "ErrorOut",
    "PointsBody",
    "RequestBodyTimeoutError",
    "create_app",
    "get_engine",
]

log = logging.getLogger("lasernet.rest")

#: The model name of the v2 routes (``/v2/models/lasernet``); one model per server.
MODEL_NAME = "lasernet"
#: Seconds a client is told to wait after a 503 (overloaded, loading or draining).
RETRY_AFTER_S = 1


class RequestBodyTimeoutError(ClientTimeoutError):
    """The request body did not arrive within ``request_timeout_s`` (HTTP 408: the client's upload was
    too slow, as opposed to 504 when the server could not start the work in time)."""


# An ordered table (first match wins: the engine's subclasses come before their bases); the engine's
# docstring lists the same statuses, 408 is REST's refinement of the deadline for slow uploads.
_HTTP_STATUS: tuple[tuple[type[LaserNetError], int], ...] = (
    (UnsupportedMediaTypeError, 415),
    (BodyTooLargeError, 413),
    (InvalidSweepError, 400),
    (UnauthenticatedError, 401),
    (OverloadedError, 503),
    (NotReadyError, 503),
    (ClientTimeoutError, 408),  # RequestBodyTimeoutError
    (ClientGoneError, 499),  # nobody reads it: for the access log
    (DeadlineExceededError, 504),
)


def _http_status(exc: LaserNetError) -> int:
    for kind, status in _HTTP_STATUS:
        if isinstance(exc, kind):
            return status
    return 500


# ---------------------------------------------------------------------------------------------- models
class PointsBody(BaseModel):
    """The ``application/json`` body of ``POST /v1/detect`` (documentation only: the engine parses it)."""

    model_config = ConfigDict(extra="forbid")

    points: list[Annotated[list[float], Field(min_length=4, max_length=5)]] = Field(
        min_length=1,
        description="the sweep, one row per point (at least one, every row as wide as the first): "
        "[x, y, z, intensity] or [x, y, z, intensity, ring]; x, y, z in metres in the LiDAR frame "
        "(x forward, y left, z up), intensity in [0, 1] (or 0-255 with ?intensity_scale=255), ring the "
        "laser id (an integer, 0-255)",
    )
    frame_id: str | None = Field(
        default=None, max_length=MAX_FRAME_ID, description="echoed in the answer (the query wins)"
    )
    timestamp_ns: int | None = Field(
        default=None,
        ge=-(2**63),
        lt=2**63,
        description="the sweep's time, nanoseconds (int64); echoed in the answer (the query wins)",
    )


#: The answers' schemas are open (no ``additionalProperties: false``): a later server adds fields to an answer
#: (``score``, ``flip_average`` and ``min_scores`` came so), and a client generated from this OpenAPI document
#: must ignore what it does not know rather than refuse the answer. Requests stay closed: a misspelt field is
#: an error, not a silent default.
_ANSWER_CONFIG = ConfigDict(extra="ignore")


class DetectionOut(BaseModel):
    """One detected object (LiDAR frame: x forward, y left, z up; metres, radians)."""

    model_config = _ANSWER_CONFIG

    label: str = Field(description="class name, e.g. 'vehicle', 'pedestrian', 'bike'")
    score: float = Field(
        description="ranking key α/(2σ), 1/m: higher is more likely; times probability when the model's "
        "post-processing sets probability_score (the answer's model.score says which)"
    )
    probability: float = Field(description="mean class probability of the member points, [0, 1]")
    center: tuple[float, float] = Field(description="box centre (x, y), metres")
    z: float = Field(description="vertical centre of the box, metres")
    size: tuple[float, float, float] = Field(description="(length, width, height), metres")
    heading: float = Field(
        description=(
            "yaw, radians counter-clockwise from +x, in (−π, π]; the shipped model knows pedestrian headings "
            "modulo 90° and bike headings modulo 180° only (model.heading_period_rad, models/README.md)"
        )
    )
    corners: list[tuple[float, float]] = Field(
        description="the four bird's-eye-view corners (x, y), metres, front-left, front-right, rear-right, "
        "rear-left (clockwise from above): the fused corners, the detection itself, a quadrilateral close to "
        "a rectangle; center, size and heading are the rectangle read from them (service.boxes."
        "corners_to_boxes), within centimetres"
    )
    sigma: float = Field(
        description="the paper's σ of a corner's position, metres: the scale of the Laplace distribution "
        "the network predicts per corner coordinate (its standard deviation is √2·σ)"
    )
    variance: float = Field(description="sigma², square metres (the Laplace distribution's variance is 2σ²)")
    component: int = Field(description="the mixture component the box came from")
    num_points: int = Field(description="LiDAR points (range-image pixels) in the object's cluster")


class ModelOut(BaseModel):
    model_config = _ANSWER_CONFIG

    name: str = Field(description="the model's name (from the .onnx metadata)")
    version: str = Field(description="the model's version")
    classes: list[str] = Field(
        default_factory=list,
        description="the model's classes, in the order of its outputs (each detection's label is one); "
        "absent from a server older than this field",
    )
    score: str = Field(
        default="alpha / (2 sigma)",
        description="what each detection's score is: \"alpha / (2 sigma)\" (the paper's likelihood), "
        '"probability * alpha / (2 sigma)" (a model whose post-processing sets probability_score) or '
        '"probability" (a model trained without sigma, the mean-only ablation: unitless, and its sigma says '
        "nothing about the box); absent from a server older than this field, whose score is always "
        '"alpha / (2 sigma)"',
    )
    flip_average: bool = Field(
        default=False,
        description="true when the server runs flip averaging (LASERNET_FLIP_AVERAGE): the network on the "
        "range image and on its mirror image (y → −y), the class probabilities and the boxes of "
        "single-component classes averaged; false (and absent from a server older than this field): the "
        "network once",
    )
    surround: bool = Field(
        default=False,
        description="true when the server detects all around (LASERNET_SURROUND): the sweep turned to face "
        "each of its four quarters for a model of the front 90°, each quarter's boxes turned back; false "
        "(and absent from a server older than this field): the model's own view (the shipped models: the "
        "front 90°, azimuth [-45°, +45°))",
    )
    min_scores: dict[str, float] = Field(
        default_factory=dict,
        description="per class name, the score floor this answer was kept at (1/m): the server's (its "
        "post-processing's class_min_scores or min_score, e.g. LASERNET_POSTPROCESS="
        '"class_min_scores=[0.4,1,0.9]"), raised by the request\'s ?min_scores=; no detection of that class '
        "scoring below it is answered; a class absent has no floor (as every class from a server older than "
        "this field)",
    )
    heading_period_rad: dict[str, float] = Field(
        default_factory=dict,
        description="per class name, the period (radians) modulo which the model knows a box's heading: 2π "
        "(the paper), π or π/2 (a model trained with loss.corner_symmetry; the shipped model's pedestrians "
        "π/2, bikes π); a box turned by it (length and width swapped for a quarter turn) has the same "
        "corners. Empty when the model file does not record it, and from a server older than this field",
    )
    precision: str = Field(
        default="", description="the model file's precision: fp32, int8-qdq or int8-qdq-w7 (7-bit weights)"
    )
    training_digest: str = Field(
        default="",
        description="sha256 (hex) of the model's trained weights and network config: which file answered",
    )
    postprocess_overrides: list[str] = Field(
        default_factory=list,
        description="the operator's post-processing overrides of the model's defaults "
        "(LASERNET_POSTPROCESS), NAME=VALUE items in the order given; empty: the model's own post-processing",
    )


class TimingsOut(BaseModel):
    """Where the server's time went for this sweep, milliseconds (wall clock)."""

    model_config = _ANSWER_CONFIG

    decode_ms: float = Field(description="parsing the body into a sweep")
    range_image_ms: float = Field(description="projecting the sweep into the range image")
    network_ms: float = Field(description="the ONNX network run")
    postprocess_ms: float = Field(description="mean shift, box fusion and NMS")
    total_ms: float = Field(description="decode through postprocess")
    queue_ms: float = Field(
        description="from the request's arrival to the start of decoding: the body upload and any wait "
        "for a worker thread"
    )


class DetectResponseOut(BaseModel):
    """The JSON answer of ``POST /v1/detect``."""

    model_config = _ANSWER_CONFIG

    frame_id: str | None = Field(description="the request's frame id, echoed (null when none was given)")
    timestamp_ns: int | None = Field(description="the request's timestamp, nanoseconds, echoed")
    model: ModelOut
    detections: list[DetectionOut] = Field(description="sorted by score, best first")
    timings: TimingsOut
    num_points: int = Field(description="points in the decoded sweep")
    ring_method: str = Field(description="how laser ids were found: 'field', 'order' or 'geometry'")
    truncated: bool = Field(
        default=False,
        description="post-processing stopped at the model's max_detections (GET /v2/models/lasernet): the "
        "list is full, and a box beyond it might have passed too (?min_scores= floors leave fewer boxes to "
        "compete for it); with model.surround, some quarter's list was (each keeps up to max_detections of "
        "its own). Absent from a server older than this field",
    )


class ErrorBody(BaseModel):
    code: int = Field(description="the HTTP status")
    type: str = Field(
        description="the error's family: invalid_argument, unauthenticated, overloaded, unavailable, "
        "deadline_exceeded, client_timeout (408), cancelled (499, the client gone), internal, not_found, "
        "method_not_allowed"
    )
    message: str = Field(description="what is wrong and, where possible, how to fix it")
    request_id: str = Field(
        default="",
        description="the request's id, as in the X-Request-ID header of the answer and in the server's log "
        "lines about it (the client's X-Request-ID when it sent a sound one); absent from a server older "
        "than this field",
    )


class ErrorOut(BaseModel):
    error: ErrorBody


class ServerMetadataOut(BaseModel):
    name: str
    version: str
    extensions: list[str]


class LiveOut(BaseModel):
    live: bool
    reason: str | None = Field(default=None, description="why not: the detection that has run too long")


class ReadyOut(BaseModel):
    ready: bool
    state: str = Field(description="starting, ready, draining or failed")
    reason: str | None = Field(default=None, description="why the server is not ready")


class ModelReadyOut(ReadyOut):
    name: str


class TensorOut(BaseModel):
    """One network input or output, as the Open Inference Protocol v2 describes tensors."""

    model_config = _ANSWER_CONFIG

    name: str
    datatype: str = Field(description="the element type, e.g. FP32")
    shape: list[int] = Field(description="the dimensions; -1 where any size is taken (batch, image width)")


class ImageOut(BaseModel):
    model_config = _ANSWER_CONFIG

    height: int = Field(description="range-image rows (lasers)")
    width: int = Field(description="range-image columns the model was trained on")
    fov: str = Field(description="the azimuth span the image covers: front (the front 90°) or full (360°)")


class PostprocessOut(BaseModel):
    """The post-processing in effect (the model's defaults with the operator's LASERNET_POSTPROCESS)."""

    model_config = _ANSWER_CONFIG

    score: str = Field(description="what a detection's score is (as the detect answer's model.score)")
    thresholds: dict[str, float] = Field(description="per class, the class probability a pixel needs")
    bin_sizes_m: dict[str, float] = Field(description="per class, mean shift's bin size, metres")
    mean_widths_m: dict[str, float] = Field(description="per class, the mean box width NMS adapts to, metres")
    mean_shift: bool = Field(
        description="false: every pixel's box is a candidate (the no-mean-shift ablation)"
    )
    nms: str = Field(description="the suppression: adaptive_soft, adaptive_hard, fixed or soft")
    max_candidates: int | None = Field(description="per class, clusters kept for NMS (null: no bound)")
    max_detections: int | None = Field(description="detections answered per sweep (null: no bound)")
    min_score: float | None = Field(description="the score floor of every class, 1/m (null: none)")
    min_scores: dict[str, float | None] = Field(description="per class, the score floor, 1/m (null: none)")


class ModelMetadataOut(BaseModel):
    """``GET /v2/models/lasernet``: the v2 model-metadata shape plus LaserNet's own fields."""

    model_config = _ANSWER_CONFIG

    name: str = Field(description="the v2 model name, always lasernet")
    versions: list[str] = Field(description="the model's version")
    platform: str = Field(description="onnxruntime_onnx")
    inputs: list[TensorOut]
    outputs: list[TensorOut]
    model_name: str = Field(description="the model's own name (from the .onnx metadata)")
    classes: list[str] = Field(description="class names, in the order of the network's outputs")
    components_per_class: list[int] = Field(description="mixture components K per class")
    image: ImageOut
    sensor: str = Field(description="the sensor model the range image is built for")
    precision: str = Field(description="fp32, int8-qdq or int8-qdq-w7 (7-bit weights)")
    training_digest: str = Field(description="sha256 (hex) of the trained weights and network config")
    exported_at: str = Field(description="when the .onnx was exported, ISO 8601")
    file: str = Field(description="the model file's name")
    providers: list[str] = Field(description="the onnxruntime execution providers in use")
    flip_average: bool = Field(description="the server runs flip averaging (as the detect answer's model)")
    surround: bool = Field(description="the server detects all around (as the detect answer's model)")
    view: str = Field(description="where it finds objects: front (the front 90°) or full (all around)")
    postprocess: PostprocessOut
    postprocess_overrides: list[str] = Field(
        default_factory=list,
        description="the operator's post-processing overrides as given (LASERNET_POSTPROCESS, serve "
        "--postprocess), as the detect answer's model carries them; postprocess is what they leave in effect",
    )
    heading_period_rad: dict[str, float] = Field(
        description="per class, the period (radians) modulo which the model knows a box's heading"
    )
    # int | float: the counts (max_points, max_in_flight, ...) stay integers in the JSON, which a typed
    # client (Go's int) decodes; as float they came as 300000.0
    limits: dict[str, int | float] = Field(
        description="what a client stays within, by setting name (as lasernet_limit{name} publishes them): "
        "counts and sizes in bytes are integers, times in seconds are numbers"
    )
    stream_policy: str = Field(description="what a gRPC stream does beyond its queue: drop-oldest or queue")


# ------------------------------------------------------------------------------------------- errors
def _error_response(
    request: Request, status: int, kind: str, message: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    headers = dict(headers or {})
    body = {"code": status, "type": kind, "message": message, "request_id": _request_id(request)}
    return JSONResponse({"error": body}, status_code=status, headers=headers)


def _logged_path(request: Request) -> str:
    """The request's path as a log line takes it: its route's template (``/v2/models/{name}``), since a
    client's own path could carry terminal escapes or be 60 kB long; quoted short without a route."""
    return getattr(request.scope.get("route"), "path", None) or quoted(request.url.path)


def _request_id(request: Request) -> str:
    """The request's id (:class:`_RequestIds` sets it; an app without the middleware, e.g. mounted
    elsewhere, gets one made here)."""
    rid = getattr(request.state, "request_id", None)
    if rid is None:
        rid = request.state.request_id = request_id(request.headers.get(REQUEST_ID_KEY))
    return rid


class _HttpMiddleware:
    """An ASGI middleware for HTTP requests: :meth:`http` gets each one; other scopes (lifespan) pass."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self.http(scope, receive, send)

    async def http(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        raise NotImplementedError


class _RequestIds(_HttpMiddleware):
    """ASGI middleware: every HTTP request gets an id (the client's ``X-Request-ID`` when it is a sound
    one, :func:`service.request_ids.request_id`), kept on ``request.state.request_id``, written in the log
    lines about the request and in its error body, and echoed in the ``X-Request-ID`` header of every answer,
    so a client's complaint and the server's log meet on it."""

    async def http(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        sent = next((v for k, v in scope["headers"] if k == _REQUEST_ID_HEADER), None)
        rid = request_id(sent.decode("latin-1") if sent is not None else None)
        scope.setdefault("state", {})["request_id"] = rid

        async def send_with_id(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), (_REQUEST_ID_HEADER, rid.encode())]
            await send(message)

        await self.app(scope, receive, send_with_id)


_REQUEST_ID_HEADER = REQUEST_ID_KEY.encode()


class _CloseWithBodyUnread(_HttpMiddleware):
    """ASGI middleware: an answer sent before its request's body was read to its end closes the connection
    (``connection: close``), whatever sent it: otherwise uvicorn reads and discards the rest of the body
    before the connection's next request, however long it is and however slowly it comes (a refused
    upload; a GET /v2/health/live declaring 100 GB; the router's 307 for a trailing slash), outside
    every body limit. A request that declares no body keeps its connection, and so does one whose body the
    route read whole."""

    async def http(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        declared = any(
            name == b"transfer-encoding" or (name == b"content-length" and value.strip() != b"0")
            for name, value in scope["headers"]
        )
        read_whole = not declared

        async def receive_watched() -> dict[str, Any]:
            nonlocal read_whole
            message = await receive()
            if message["type"] == "http.request" and not message.get("more_body", False):
                read_whole = True
            return message

        async def send_closing(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start" and not read_whole:
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"connection"]
                message = {**message, "headers": [*headers, (b"connection", b"close")]}
            await send(message)

        await self.app(scope, receive_watched, send_closing)


async def _lasernet_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, LaserNetError)
    status = _http_status(exc)
    headers = {}
    if status == 401:
        headers["WWW-Authenticate"] = 'Bearer realm="lasernet"'
    elif status == 503 and not isinstance(exc, ModelFailedError):  # failed: retrying this server cannot help
        headers["Retry-After"] = str(RETRY_AFTER_S)
    if status == 500:
        # The server's own fault (e.g. non-finite network outputs): the message is ours, not a secret.
        log.error(
            "%s %s [request %s] failed: %s", request.method, _logged_path(request), _request_id(request), exc
        )
    return _error_response(request, status, outcome_of(exc), str(exc), headers)


#: the problems a 422 names (the rest counted): one per query parameter, and a client picks their number
_MAX_PROBLEMS = 5


def _describe_validation(exc: RequestValidationError) -> str:
    """The 422's message: at most :data:`_MAX_PROBLEMS` problems, each name cut (``quoted``): 15 000
    unknown parameter names in a 60 kB request line were a 2 MB answer."""
    problems = []
    errors = exc.errors()
    for error in errors[:_MAX_PROBLEMS]:
        loc = [str(part) for part in error.get("loc", ())]
        where = (
            f"{loc[0]} parameter {quoted('.'.join(loc[1:]))}" if len(loc) > 1 else ".".join(loc) or "request"
        )
        problems.append(f"{where}: {error.get('msg', 'invalid')}")
    more = len(errors) - _MAX_PROBLEMS
    return "invalid request: " + "; ".join(problems) + (f"; and {more} more" if more > 0 else "")


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return _error_response(request, 422, "invalid_argument", _describe_validation(exc))


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    kind = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "invalid_argument")
    if exc.status_code >= 500:
        kind = "internal"
    message = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
    if exc.status_code == 404 and message == "Not Found":
        message = f"no route {request.method} {quoted(request.url.path)}; see /docs for the API"
    return _error_response(request, exc.status_code, kind, message, dict(exc.headers or {}))


_EXPECTED = (LaserNetError, RequestValidationError, StarletteHTTPException)


class _Route(APIRoute):
    """Turns an unexpected exception into a logged traceback and a generic 500 (never the details:
    they may quote the request), so the exception handlers see only the errors they know."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route_handler(request: Request) -> Response:
            try:
                return await handler(request)
            except _EXPECTED:
                raise
            except Exception:
                log.exception(
                    "unexpected error in %s %s [request %s]",
                    request.method,
                    _logged_path(request),
                    _request_id(request),
                )
                return _error_response(request, 500, "internal", "internal server error (logged)")

        return route_handler


class _CountedRoute(_Route):
    """Counts every answer of the route in the engine's metrics, whichever layer produced it (auth and
    query validation happen before the endpoint runs), and stamps the request's arrival time."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        method = self.name

        async def counted_handler(request: Request) -> Response:
            arrival = time.monotonic()
            request.state.arrival = arrival
            outcome = "internal"
            try:
                response = await handler(request)
                if await request.is_disconnected():
                    # gone after its body, before its answer: nobody reads it (it was counted ok, where
                    # gRPC counts the same cancelled)
                    outcome = "cancelled"
                else:
                    outcome = "ok" if response.status_code < 400 else _outcome_of_status(response.status_code)
                return response
            except LaserNetError as exc:
                outcome = outcome_of(exc)
                if getattr(request.state, "body_read", False) and await request.is_disconnected():
                    # gone after its body, before its answer: nobody reads the refusal either (an invalid
                    # sweep counted bad input, where gRPC counts the same cancelled)
                    outcome = "cancelled"
                raise
            except RequestValidationError:
                outcome = "invalid_argument"
                raise
            except StarletteHTTPException as exc:
                outcome = _outcome_of_status(exc.status_code)
                raise
            except asyncio.CancelledError:
                if _engine_of(request).state is not EngineState.DRAINING:
                    raise  # not the shutdown's: not ours to end
                # uvicorn cancels what outlives its graceful shutdown, and would answer 500 with a traceback
                # for a request the drain did not wait for: the client is owed the drain's 503, which it
                # retries elsewhere. The cancel is taken back so that the answer can be sent.
                asyncio.current_task().uncancel()
                outcome = "unavailable"
                return _error_response(
                    request, 503, outcome,
                    "the server stopped before this request was answered (its body still arriving or its "
                    "detection running when shutdown_grace_s ran out, or a second stop signal); retry on "
                    "another replica", {"Retry-After": "1"},
                )  # fmt: skip
            finally:
                seconds = time.monotonic() - arrival
                metrics = _engine_of(request).metrics
                metrics.observe_request("rest", method, outcome, seconds)
                answered = getattr(request.state, "result", None)
                if outcome == "ok" and answered is not None:  # its detections, once they are the client's
                    metrics.observe_answer((d.label for d in answered.detections), answered.truncated)
                if log.isEnabledFor(logging.DEBUG):
                    # uvicorn's access line has no request id: this line is the one that joins an answer
                    # to the client's X-Request-ID
                    client = f"{request.client.host}:{request.client.port}" if request.client else "unknown"
                    log.debug(
                        "rest %s from %s [request %s]: %s in %.1f ms",
                        method, client, _request_id(request), outcome, 1e3 * seconds,
                    )  # fmt: skip

        return counted_handler


def _engine_of(request: Request) -> DetectionEngine:
    """The engine that served ``request``: the one its dependencies resolved (an override's, in tests),
    else the app's."""
    return getattr(request.state, "engine", None) or request.app.state.engine


def _outcome_of_status(status: int) -> str:
    if status == 401:
        return "unauthenticated"
    if status < 500:
        return "invalid_argument"
    return "internal"


# ------------------------------------------------------------------------------------- dependencies
# The dependencies are coroutines although they never await: FastAPI runs a plain ``def`` dependency on the
# thread pool, three thread hops per request (routing to the endpoint took 1.4 ms instead of 0.5 ms,
# timed in process on 2 cores).
async def get_engine(request: Request) -> DetectionEngine:
    """The app's engine (override with ``app.dependency_overrides[get_engine]``)."""
    return request.app.state.engine


async def _request_engine(
    request: Request, engine: Annotated[DetectionEngine, Depends(get_engine)]
) -> DetectionEngine:
    # Kept on the request so that the metrics and error paths use the same (possibly overridden) engine.
    request.state.engine = engine
    return engine


# Documents the scheme in OpenAPI (/docs' "Authorize"); the check itself is the engine's, on the raw header.
_bearer = HTTPBearer(
    auto_error=False,
    description="API key as 'Authorization: Bearer KEY'; required only when the server has API keys",
)


def _authenticate(request: Request, engine: DetectionEngine) -> None:
    try:
        engine.authenticate(request.headers.get("authorization"))
    except UnauthenticatedError as exc:
        client = f"{request.client.host}:{request.client.port}" if request.client else "unknown"
        # The engine's message never contains what the client sent, so it is safe to log.
        path = _logged_path(request)
        engine.refusal_log.warning(
            log,
            "refused %s %s from %s [request %s]: %s",
            request.method,
            path,
            client,
            _request_id(request),
            exc,
        )
        raise


async def _authorized_engine(
    request: Request,
    engine: Annotated[DetectionEngine, Depends(_request_engine)],
    _credentials: Annotated[object, Security(_bearer)] = None,
) -> DetectionEngine:
    _authenticate(request, engine)
    return engine


async def _metrics_engine(
    request: Request,
    engine: Annotated[DetectionEngine, Depends(_request_engine)],
    _credentials: Annotated[object, Security(_bearer)] = None,
) -> DetectionEngine:
    if not engine.settings.metrics_open:  # LASERNET_METRICS_OPEN: a scraper without a detection key
        _authenticate(request, engine)
    return engine


Engine = Annotated[DetectionEngine, Depends(_request_engine)]
AuthorizedEngine = Annotated[DetectionEngine, Depends(_authorized_engine)]
MetricsEngine = Annotated[DetectionEngine, Depends(_metrics_engine)]


# ------------------------------------------------------------------------------------------ /v1/detect
class DetectParams(BaseModel):
    """The query parameters of ``POST /v1/detect``: validated by the route and documented in its OpenAPI
    operation, both from this one definition."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fields: str | None = Field(
        None,
        max_length=200,
        description="the column order of an application/octet-stream body, comma-separated: x, y, z, "
        "intensity and optionally ring (default x,y,z,intensity); not allowed with npy or JSON",
        examples=["x,y,z,intensity,ring"],
    )
    frame_id: str | None = Field(
        None, max_length=MAX_FRAME_ID, description="echoed in the answer (overrides the JSON body's)"
    )
    timestamp_ns: int | None = Field(
        None, ge=-(2**63), lt=2**63, description="the sweep's time, nanoseconds; echoed in the answer"
    )
    intensity_scale: float = Field(
        1.0,
        gt=0,
        allow_inf_nan=False,
        description="divides the intensities: 1 for [0, 1] sensors, 255 for 0-255 ones",
    )
    ring_method: Literal["auto", "field", "order", "geometry"] | None = Field(
        None,
        description="how laser ids are found: the ring field, the order of the points, or their "
        "elevation; auto picks the first that works (default: the server's setting)",
    )
    output: Literal["json", "png"] = Field(
        "json", alias="format", description="json: the detections; png: a top-view picture of them"
    )
    min_scores: str | None = Field(
        None,
        max_length=400,
        description="per-class score floors for this request, CLASS:SCORE comma-separated (1/m, the unit of "
        "score): only the detections of each class scoring at least its floor are answered; they raise the "
        "server's own floors (the answer's model.min_scores has those in effect), never lower them",
        examples=["vehicle:0.4,pedestrian:1,bike:0.9"],
    )

    @field_validator("intensity_scale", "timestamp_ns", mode="before")
    @classmethod
    def _as_written(cls, value: object, info: ValidationInfo) -> object:
        # a query's text as a person writes a number: pydantic read "25_5" as 255 and "1_0" as 10
        syntax = DECIMAL_NUMBER if info.field_name == "intensity_scale" else DECIMAL_INTEGER
        if isinstance(value, str) and not syntax.fullmatch(value.strip()):
            kind = "a decimal number" if syntax is DECIMAL_NUMBER else "an integer"
            raise ValueError(f"{value[:40]!r} is not {kind}")
        return value


_DETECT_QUERY = frozenset(field.alias or name for name, field in DetectParams.model_fields.items())


def _score_floors(text: str | None) -> dict[str, float] | None:
    """The ``min_scores`` query value as floors (InvalidSweepError, a 400, when malformed)."""
    if text is None:
        return None
    try:
        return parse_score_floors(text)
    except ValueError as exc:
        raise InvalidSweepError(f"min_scores: {exc}") from None


def _detect_params(request: Request) -> DetectParams:
    """The request's query as :class:`DetectParams`; a bad or unknown parameter raises
    ``RequestValidationError`` (422), as a FastAPI query parameter would."""
    try:
        # Starlette decodes %-escapes that are not UTF-8 into U+FFFD: a frame id echoed changed, which a
        # client matching answers by their ids would never find (gRPC refuses such an id)
        urllib.parse.parse_qsl(request.scope.get("query_string", b"").decode("latin-1"), errors="strict")
    except UnicodeDecodeError as exc:
        raise RequestValidationError(
            [{"loc": ("query",), "msg": f"a %-escape in the query is not UTF-8 ({exc.reason})"}]
        ) from None
    query = request.query_params
    unknown = sorted(set(query) - _DETECT_QUERY)
    if unknown:
        # one problem for them all: the known names once, not once per unknown one
        names = ", ".join(quoted(name) for name in unknown[:_MAX_PROBLEMS])
        more = f" and {len(unknown) - _MAX_PROBLEMS} more" if len(unknown) > _MAX_PROBLEMS else ""
        raise RequestValidationError(
            [
                {
                    "loc": ("query",),
                    "msg": f"unknown parameter(s) {names}{more}; known: {', '.join(sorted(_DETECT_QUERY))}",
                }
            ]
        )
    # ?format=json&format=png would otherwise answer with the last one silently; which was meant is unknown.
    repeated = sorted(name for name in set(query) if len(query.getlist(name)) > 1)
    if repeated:
        raise RequestValidationError(
            [
                {"loc": ("query", name), "msg": f"given {len(query.getlist(name))} times; give it once"}
                for name in repeated
            ]
        )
    try:
        return DetectParams.model_validate(dict(query))
    except ValidationError as exc:
        errors = [{**error, "loc": ("query", *error["loc"])} for error in exc.errors(include_url=False)]
        raise RequestValidationError(errors) from None


def _query_parameters(model: type[BaseModel]) -> list[dict[str, Any]]:
    """OpenAPI parameter objects (``in: query``) for the fields of ``model``, named by their aliases: what
    FastAPI writes for the same fields declared as ``Query`` parameters."""
    schema = model.model_json_schema(by_alias=True)
    required = set(schema.get("required", ()))
    parameters = []
    for name, field_schema in schema["properties"].items():
        parameter = {"name": name, "in": "query", "required": name in required, "schema": field_schema}
        if "description" in field_schema:
            parameter["description"] = field_schema["description"]
        parameters.append(parameter)
    return parameters


_BINARY = {"type": "string", "format": "binary"}
_DETECT_OPENAPI: dict[str, Any] = {
    "parameters": _query_parameters(DetectParams),
    # The same scheme as the routes that take the key as a dependency (``_bearer``).
    "security": [{_bearer.scheme_name: []}],
    "requestBody": {
        "required": True,
        "description": "One LiDAR sweep, in one of three encodings (the Content-Type says which): "
        "application/octet-stream: packed float32 little-endian rows, the columns named by ?fields "
        "(default x,y,z,intensity; a KITTI .bin file as is); application/x-npy: an .npy file of shape "
        "[N, 4] or [N, 5] (ring last) or a structured array with fields x, y, z, intensity(, ring); "
        'application/json: {"points": [[x, y, z, intensity], ...]}. Coordinates in metres in the '
        "LiDAR frame (x forward, y left, z up).",
        "content": {
            "application/octet-stream": {"schema": _BINARY},
            "application/x-npy": {"schema": _BINARY},
            "application/json": {"schema": PointsBody.model_json_schema()},
        },
    },
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {
        "model": ErrorOut,
        "description": "a malformed sweep, or a fields or min_scores value that does not parse (their "
        "values are the sweep's layout and floors): the message says what is wrong",
    },
    401: {"model": ErrorOut, "description": "missing or invalid API key (when the server has keys)"},
    408: {
        "model": ErrorOut,
        "description": "the body did not arrive within request_timeout_s; or, before the app, the request "
        "line and headers did not within http_head_timeout_s (that one in text/plain, the connection closed)",
    },
    413: {"model": ErrorOut, "description": "the body is larger than max_body_bytes"},
    415: {"model": ErrorOut, "description": "the Content-Type is none of the three encodings"},
    431: {
        "content": {"text/plain": {"schema": {"type": "string"}}},
        "description": "the request line and headers, or a chunked body's trailer fields, exceed "
        "http_max_head_bytes (answered by the HTTP layer in text/plain, the connection closed)",
    },
    422: {"model": ErrorOut, "description": "a bad query parameter"},
    503: {"model": ErrorOut, "description": "overloaded, loading or shutting down (see Retry-After)"},
    504: {"model": ErrorOut, "description": "the work could not start within request_timeout_s"},
}

detect_router = APIRouter(route_class=_CountedRoute)


# The API key and the query (DetectParams) are checked in the endpoint, not as FastAPI dependencies and
# Query parameters: FastAPI's solver for six parameters and four dependencies made the dispatch 1.7× as
# long (`benchmarks/bench_rest_dispatch.py`), and the REST overhead is dominated by such per-request Python
# work running cache-cold after a detection (BENCHMARKS.md "Service"). One dependency stays so that
# ``app.dependency_overrides[get_engine]`` still applies; the OpenAPI operation is the same as FastAPI
# wrote for the parameters (``_query_parameters``, ``security``).
@detect_router.post(
    "/v1/detect",
    name="detect",
    summary="Detect the objects of one LiDAR sweep",
    response_model=DetectResponseOut,
    responses={
        200: {"content": {"image/png": {}}, "description": "the detections (or ?format=png)"},
        **_ERRORS,
    },
    openapi_extra=_DETECT_OPENAPI,
)
async def detect(request: Request, engine: Engine) -> Response:
    """Detects the objects in one sweep. The body is read in full before detection starts; the detection
    runs on a worker thread so the server keeps answering health checks and other requests."""
    _authenticate(request, engine)
    params = _detect_params(request)
    layout = parse_fields(params.fields) if params.fields is not None else None
    floors = _score_floors(params.min_scores)
    if floors:
        engine.detector.postprocess_config_for(floors)  # a class the model lacks: refused before the body
    media_type = _media_type(request)
    arrival: float = request.state.arrival
    settings = engine.settings
    deadline = arrival + settings.request_timeout_s
    # The body first, under a slot of its own: a slow upload must not hold a detection slot, which
    # REST and gRPC share. An upload that began before a drain is finished as a running detection is:
    # the detection slot is taken during_drain, before the upload slot goes (the drain waits for both).
    admission = contextlib.ExitStack()
    with engine.receiving():
        body = await _read_body(request, settings.max_body_bytes, deadline, settings.request_timeout_s)
        # What the length or an npy header shows wrong is a 4xx before a detection slot is taken, even
        # with every one busy (a 503 the client would retry); the values are checked as they are decoded,
        # in the slot. Still in the upload slot, so that max_uploads bounds these checks too; an npy
        # header is parsed off the event loop (a hostile 10 kB one takes tens of ms).
        check = functools.partial(
            engine.check_body, body, media_type=media_type, fields=layout, ring_method=params.ring_method
        )
        if media_kind(media_type) == "application/x-npy":
            await anyio.to_thread.run_sync(check)
        else:
            check()
        admission.enter_context(engine.admit(during_drain=True))
    with admission:
        limiter: anyio.CapacityLimiter = request.app.state.limiter

        def work() -> tuple[bytes, str]:
            started = time.monotonic()
            decoded = engine.decode(
                body, media_type=media_type, fields=layout, intensity_scale=params.intensity_scale
            )
            queue_ms = 1e3 * (started - arrival)
            result = engine.detect(
                decoded.sweep, ring_method=params.ring_method, decode_ms=decoded.decode_ms,
                deadline=deadline, queue_ms=queue_ms, min_scores=floors,
            )  # fmt: skip
            request.state.result = result  # counted by _CountedRoute once the answer is ok
            if params.output == "png":
                return _topview(engine, decoded.sweep.points, result.detections), "image/png"
            frame_id = decoded.frame_id if params.frame_id is None else params.frame_id
            timestamp_ns = decoded.timestamp_ns if params.timestamp_ns is None else params.timestamp_ns
            document = {
                "frame_id": frame_id,
                "timestamp_ns": timestamp_ns,
                "model": engine.detector.answer_model(result.score_floors),
                # orjson writes a dataclass field by field in declaration order: Detection.to_dict's JSON
                # without building 200 dicts first (0.5 ms on 2 cores).
                "detections": result.detections,
                "timings": {**result.timings.to_dict(), "queue_ms": queue_ms},
                "num_points": result.num_points,
                "ring_method": result.ring_method,
                "truncated": result.truncated,
            }
            # orjson: 0.1 ms instead of the standard library's 1.8 ms for 100 detections (measured, see
            # BENCHMARKS.md "Service"), a third of what the REST adapter adds to a detection. Every value is
            # finite here (post-processing refuses non-finite outputs), so orjson's NaN → null never applies.
            return orjson.dumps(document), "application/json"

        # CPU-bound (numpy, onnxruntime): off the event loop, on threads of this app's own limiter so
        # that detections never wait behind other blocking work sharing anyio's default pool.
        content, content_type = await anyio.to_thread.run_sync(work, limiter=limiter)
    return Response(content, media_type=content_type)


def _media_type(request: Request) -> str:
    # Checked before the body is read (the engine checks again), so a wrong type costs no upload.
    encoding = request.headers.get("content-encoding", "").strip().lower()
    if encoding not in ("", "identity"):
        # the body would be read as it came, compressed, and refused for what its bytes look like
        raise UnsupportedMediaTypeError(
            f"Content-Encoding {quoted(encoding[:40])} is not supported; send the body uncompressed"
        )
    coding = request.headers.get("transfer-encoding", "")
    if any(c.strip().lower() not in ("", "chunked", "identity") for c in coding.split(",")):
        # "gzip, chunked": httptools takes it off the chunks only, and the bytes were read as points
        raise UnsupportedMediaTypeError(
            f"Transfer-Encoding {quoted(coding[:40])} is not supported; send the body uncompressed, with a "
            "Content-Length or chunked"
        )
    content_type = request.headers.get("content-type", "")
    kind = media_kind(content_type)
    if kind not in MEDIA_TYPES:
        raise UnsupportedMediaTypeError(
            f"unsupported media type {quoted(kind)}; send one of {', '.join(MEDIA_TYPES)} "
            "(curl: -H 'Content-Type: application/octet-stream' --data-binary @sweep.bin)"
        )
    if kind == "application/json":
        # JSON is read as UTF-8 (RFC 8259): a body declared latin-1 was read as UTF-8 all the same, and its
        # frame id came back other than sent
        for parameter in content_type.split(";")[1:]:
            name, _, value = parameter.partition("=")
            charset = value.strip().strip('"').lower()
            if name.strip().lower() == "charset" and charset not in ("utf-8", "utf8"):
                raise UnsupportedMediaTypeError(
                    f"a JSON body in charset {quoted(charset[:40])} is not supported; send it as UTF-8"
                )
    return content_type


async def _read_body(request: Request, limit: int, deadline: float, timeout_s: float) -> memoryview:
    """The whole body, refused (413) before reading when its declared length is over ``limit`` and as
    soon as the bytes read pass it; refused (408) when it has not arrived by ``deadline``."""
    declared = request.headers.get("content-length")
    length: int | None = None
    if declared is not None:
        try:
            length = int(declared)
        except ValueError:
            raise InvalidSweepError("the Content-Length header is not a number") from None
        if length < 0:
            raise InvalidSweepError(f"the Content-Length header is negative ({length})")
        if length > limit:
            raise BodyTooLargeError(
                f"the body is {length} bytes (Content-Length), more than max_body_bytes={limit}"
            )
    # A declared body goes into one buffer of its size, filled in place. A growing bytearray is
    # re-allocated as it grows, and below glibc's mmap threshold (32 MiB, service.allocator) each step
    # copies it beside the old one: at max_uploads bodies of max_body_bytes that held 1.6 times their
    # bytes (BENCHMARKS.md, "gRPC stream memory"). np.empty leaves the pages untouched, so a slow upload
    # still costs memory only as its bytes arrive.
    filled = memoryview(np.empty(length, np.uint8)) if length is not None else None
    grown = bytearray()  # a chunked body, whose length is known only at its end
    received = 0
    try:
        with anyio.fail_after(max(0.0, deadline - time.monotonic())):
            async with aclosing(request.stream()) as stream:
                async for chunk in stream:
                    end = received + len(chunk)
                    if end > limit:
                        raise BodyTooLargeError(
                            f"the body is more than max_body_bytes={limit} bytes (stopped reading at {end})"
                        )
                    if filled is None:
                        grown += chunk
                    elif end > len(filled):
                        raise InvalidSweepError(
                            f"the body is longer than its Content-Length of {len(filled)} bytes"
                        )
                    else:
                        filled[received:end] = chunk
                    received = end
    except TimeoutError:
        raise RequestBodyTimeoutError(
            f"the body did not arrive within request_timeout_s={timeout_s} s ({received} bytes received)"
        ) from None
    except ClientDisconnect:
        raise ClientGoneError(
            f"the client disconnected before the body was complete ({received} bytes received)"
        ) from None
    if filled is not None and received < len(filled):
        raise InvalidSweepError(
            f"the body ended after {received} of the {len(filled)} bytes its Content-Length declares"
        )
    # uvicorn stops reading a connection whose body runs ahead of the app (past 64 KiB) until the app
    # asks for more; after the last chunk nobody asks, and a client closing during the detection went
    # unseen (counted ok, not cancelled). A receive() resumes reading (cancelled here: it never waits).
    await request.is_disconnected()
    request.state.body_read = True
    return filled if filled is not None else memoryview(grown)


def _topview(engine: DetectionEngine, points: Any, detections: Any) -> bytes:
    from service.topview import render_topview, view_region

    x_range, y_range = view_region(engine.detector.view)
    return render_topview(points, detections, x_range=x_range, y_range=y_range)


# ------------------------------------------------------------------------------- v2 health, metadata
v2_router = APIRouter(route_class=_Route, tags=["Open Inference Protocol v2"])
_MODEL_ROUTE_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _ERRORS[401],
    404: {"model": ErrorOut, "description": "no model of that name"},
    503: {"model": ErrorOut, "description": "the model is not loaded (yet)"},
}


@v2_router.get("/v2", response_model=ServerMetadataOut, summary="Server metadata")
async def server_metadata() -> dict[str, Any]:
    return {"name": "lasernet", "version": __version__, "extensions": []}


@v2_router.get(
    "/v2/health/live",
    response_model=LiveOut,
    summary="Liveness: 200 while the process serves; 503 when a detection has run past stuck_detection_s",
    responses={503: {"model": LiveOut}},
)
async def live(engine: Engine) -> Response:
    # A hung detection cannot be interrupted and keeps its slot: only a restart frees it, and liveness is
    # how an orchestrator is asked for one. Loading, draining and overload are readiness's business.
    reason = engine.stuck_reason()
    if reason is None:
        return JSONResponse({"live": True, "reason": None})
    return JSONResponse({"live": False, "reason": reason}, status_code=503)


@v2_router.get(
    "/v2/health/ready",
    response_model=ReadyOut,
    summary="Readiness: 200 once the model is loaded and warmed up; 503 while loading, failed or draining",
    responses={503: {"model": ReadyOut}},
)
async def ready(engine: Engine) -> Response:
    if engine.ready:
        return JSONResponse({"ready": True, "state": engine.state.value, "reason": None})
    reason = engine.not_ready_reason()
    failed = engine.state is EngineState.FAILED  # until the process restarts: no time to retry after
    return JSONResponse(
        {"ready": False, "state": engine.state.value, "reason": reason},
        status_code=503,
        headers={} if failed else {"Retry-After": str(RETRY_AFTER_S)},
    )


def _check_model_name(name: str) -> None:
    if name != MODEL_NAME:
        raise StarletteHTTPException(404, f"no model {quoted(name)}; this server serves {MODEL_NAME!r}")


@v2_router.get(
    "/v2/models/{name}",
    response_model=ModelMetadataOut,
    summary="Model metadata (v2 shape plus LaserNet's fields)",
    responses=_MODEL_ROUTE_ERRORS,
)
async def model_metadata(name: str, engine: AuthorizedEngine) -> dict[str, Any]:
    _check_model_name(name)
    return engine.model_info()


@v2_router.get(
    "/v2/models/{name}/ready",
    response_model=ModelReadyOut,
    summary="Model readiness: 200 once loaded (open, as the other health routes: probes carry no key)",
    responses={404: _MODEL_ROUTE_ERRORS[404], 503: {"model": ModelReadyOut}},
)
async def model_ready(name: str, engine: Engine) -> Response:
    # A health route in the v2 protocol, so it needs no key: it tells no more than /v2/health/ready
    # and /v2 do (the one model's name and the engine's state).
    _check_model_name(name)
    # The model stays loaded while the server drains: that is the server's readiness, not the model's;
    # a stop that came while it loaded leaves it not loaded (ready said true for a model never loaded).
    if engine.model_loaded:
        return JSONResponse({"name": MODEL_NAME, "ready": True, "state": engine.state.value, "reason": None})
    return JSONResponse(
        {
            "name": MODEL_NAME,
            "ready": False,
            "state": engine.state.value,
            "reason": engine.not_ready_reason(),
        },
        status_code=503,
        # after a failed load a retry cannot help until the process restarts (as /v2/health/ready)
        headers={} if engine.state is EngineState.FAILED else {"Retry-After": str(RETRY_AFTER_S)},
    )


@v2_router.get(
    "/metrics",
    summary="Prometheus metrics",
    tags=["metrics"],
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}, 401: _ERRORS[401]},
)
async def metrics(engine: MetricsEngine) -> Response:
    return Response(engine.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)


# ------------------------------------------------------------------------------------------- the app
def _load_in_background(engine: DetectionEngine) -> None:
    try:
        engine.load()
    except LaserNetError as exc:
        log.error("the model failed to load; the server stays not ready: %s", exc)
    except Exception:
        log.exception("the model failed to load; the server stays not ready")


def create_app(settings: ServiceSettings | None = None, *, engine: DetectionEngine | None = None) -> FastAPI:
    """The REST app.

    settings: the service settings; None: the engine's when one is given, else read from the
    environment (``LASERNET_*``, so ``uvicorn --factory service.rest:create_app`` works).
    engine: a shared engine whose loading the caller owns (``lasernet serve`` gives REST and gRPC one);
    None: the app builds one and loads its model on a background thread at start-up, so
    ``/v2/health/live`` answers at once and ``/v2/health/ready`` turns 200 once the model is warm (a
    load failure is logged and readiness stays 503 with the reason). An app-built engine starts
    draining at shutdown.

    Raises:
        ValueError: both given and ``settings`` is not the engine's.
        LaserNetError: the environment's settings are invalid (``settings`` None, no engine).
    """
    if engine is not None:
        if settings is not None and settings != engine.settings:
            raise ValueError("give the settings or an engine built with them, not different ones")
        settings = engine.settings
    elif settings is None:
        settings = load_settings()
    owns_engine = engine is None
    app_engine = DetectionEngine(settings) if engine is None else engine

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if owns_engine:
            # Daemon: a load stuck on a slow disk must not keep a stopping process alive.
            threading.Thread(
                target=_load_in_background, args=(app_engine,), name="lasernet-model-load", daemon=True
            ).start()
        try:
            yield
        finally:
            if owns_engine:
                app_engine.begin_drain()

    app = FastAPI(
        title="LaserNet",
        version=__version__,
        summary="Probabilistic 3D object detection in LiDAR sweeps (Meyer et al., CVPR 2019)",
        lifespan=lifespan,
    )
    app.state.engine = app_engine
    app.state.settings = settings
    app.state.limiter = anyio.CapacityLimiter(settings.max_in_flight)
    app.add_middleware(_CloseWithBodyUnread)
    app.add_middleware(_RequestIds)
    app.add_exception_handler(LaserNetError, _lasernet_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.include_router(detect_router)
    app.include_router(v2_router)
    _document_security(app, keys=app_engine.auth_enabled, metrics_open=settings.metrics_open)
    return app


def _document_security(app: FastAPI, *, keys: bool, metrics_open: bool) -> None:
    """The OpenAPI document as this server answers.

    Security as the settings make it: the routes name the bearer key whatever the settings, so without
    keys (the default) no operation needs one, and with ``metrics_open`` /metrics does not (a client
    generated from the document sent a key, or refused to call without one).

    FastAPI lists its own 422 shape (HTTPValidationError) on every route with a parameter. This app never
    writes it (its validation errors are ErrorOut), and a route whose only parameters are plain path
    strings (the model routes' ``name``) cannot fail validation at all: there the 422 goes.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            for path, operations in schema.get("paths", {}).items():
                for operation in operations.values():
                    if not keys or (metrics_open and path == "/metrics"):
                        operation.pop("security", None)
                    _mend_validation_answer(operation)
            schemas = schema.get("components", {}).get("schemas", {})
            if "#/components/schemas/HTTPValidationError" not in json.dumps(schema.get("paths", {})):
                schemas.pop("HTTPValidationError", None)
                schemas.pop("ValidationError", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _mend_validation_answer(operation: dict[str, Any]) -> None:
    """FastAPI's default 422 in one operation: dropped where no parameter can fail validation, the
    ErrorOut shape this app answers elsewhere."""
    answer = operation.get("responses", {}).get("422")
    if answer is None or "HTTPValidationError" not in json.dumps(answer):
        return
    plain = "requestBody" not in operation and all(
        p.get("in") == "path"
        and set(p.get("schema", {})) <= {"type", "title"}
        and p["schema"].get("type") == "string"
        for p in operation.get("parameters", [])
    )
    if plain:
        del operation["responses"]["422"]
    else:
        answer["content"] = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}
