"""The REST service against a real uvicorn server on a loopback port, with httpx and curl as clients.

One Detector (the tiny random model) is shared by the module; each server gets its own
DetectionEngine (settings, admission counter, metrics) over it, because the limits under test differ.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import secrets
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import anyio
import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from starlette.requests import Request

from service.detector import Detector
from service.engine import MEDIA_TYPES, BodyTooLargeError, DetectionEngine
from service.errors import InvalidSweepError
from service.rest import ModelMetadataOut, _mend_validation_answer, _read_body, create_app, get_engine
from service.rings import recover_rings
from service.settings import ServiceSettings
from service.sweep import Sweep, read_sweep
from tests.service.rest_helpers import assert_documented_answer, running_server

MiB = 1 << 20
SMALL_ROWS = 30_000  # enough points for a few detections, fast enough for the many small requests


@pytest.fixture(scope="module")
def detector(tiny_model_path: Path) -> Detector:
    return Detector(tiny_model_path)


@pytest.fixture(scope="module")
def kitti_bytes(kitti_bins: list[Path]) -> bytes:
    """A real KITTI sweep as its .bin file holds it (packed float32 x, y, z, intensity)."""
    return kitti_bins[0].read_bytes()


@pytest.fixture(scope="module")
def small_bytes(simulated_sweep: Sweep) -> bytes:
    """The first rows of a simulated sweep: a valid, quick request body (no real frames needed)."""
    return simulated_sweep.points[:SMALL_ROWS].astype("<f4").tobytes()


def make_engine(detector: Detector, cls: type[DetectionEngine] = DetectionEngine, **settings: Any):
    engine = cls(ServiceSettings(**settings), detector=detector)
    engine.load()
    return engine


@pytest.fixture(scope="module")
def server(detector: Detector) -> Iterator[str]:
    """A server with the default limits."""
    with running_server(create_app(engine=make_engine(detector))) as url:
        yield url


@pytest.fixture(scope="module")
def limited(detector: Detector) -> Iterator[str]:
    """A server with small limits: 4 MiB bodies, 150,000 points."""
    with running_server(
        create_app(engine=make_engine(detector, max_body_bytes=4 * MiB, max_points=150_000))
    ) as url:
        yield url


def post(url: str, content: Any = b"", *, media_type: str | None = None, **kwargs: Any) -> httpx.Response:
    headers = kwargs.pop("headers", {})
    if media_type is not None:
        headers["Content-Type"] = media_type
    return httpx.post(f"{url}/v1/detect", content=content, headers=headers, timeout=60, **kwargs)


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def error_of(response: httpx.Response) -> dict[str, Any]:
    assert response.headers["content-type"] == "application/json", response.text
    error = response.json()["error"]
    assert error["code"] == response.status_code
    return error


def assert_serves(url: str, body: bytes) -> None:
    response = post(url, body)
    assert response.status_code == 200, response.text
    assert response.json()["num_points"] == len(body) // 16


def metric_samples(url: str, headers: dict[str, str] | None = None) -> dict[tuple[str, frozenset], float]:
    response = httpx.get(f"{url}/metrics", headers=headers or {})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain")
    return {
        (sample.name, frozenset(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
    }


def requests_count(samples: dict, outcome: str) -> float:
    labels = frozenset({"transport": "rest", "method": "detect", "outcome": outcome}.items())
    return samples.get(("lasernet_requests_total", labels), 0.0)


# ------------------------------------------------------------------------------------ detections
@pytest.mark.kitti
def test_a_kitti_sweep_gives_the_library_detections_in_all_three_encodings(
    server: str, kitti_bins: list[Path], kitti_bytes: bytes, detector: Detector
) -> None:
    sweep = read_sweep(kitti_bins[0])
    expected = detector.detect(sweep)
    assert expected.detections, "the tiny model should find something in a real sweep, or this test is moot"
    bodies = {
        "application/octet-stream": kitti_bytes,
        "application/x-npy": npy_bytes(sweep.points),
        "application/json": json.dumps({"points": sweep.points.tolist()}).encode(),
    }
    for media_type, body in bodies.items():
        response = post(server, body, media_type=media_type)
        assert response.status_code == 200, (media_type, response.text)
        answer = response.json()
        assert_documented_answer(answer)  # the documented schema is what is answered
        assert answer["detections"] == [d.to_dict() for d in expected.detections], media_type
        assert answer["num_points"] == sweep.num_points
        assert answer["ring_method"] == expected.ring_method
        assert answer["truncated"] is expected.truncated
        assert answer["model"] == {
            "name": detector.metadata.model_name,
            "version": detector.metadata.model_version,
            "classes": list(detector.metadata.class_names),  # as gRPC's ModelInfo carries them
            "score": "alpha / (2 sigma)",  # the tiny model keeps the paper's score
            "flip_average": False,
            "surround": False,
            "min_scores": {},
            "heading_period_rad": {},  # exported from a LaserNet, not a checkpoint: not recorded
            "precision": "fp32",
            "training_digest": detector.metadata.training_digest,
            "postprocess_overrides": [],
        }
        timings = answer["timings"]
        assert timings["total_ms"] >= timings["network_ms"] > 0
        assert timings["decode_ms"] > 0 and timings["queue_ms"] >= 0


def test_every_answer_carries_a_request_id_the_client_may_choose(
    server: str, small_bytes: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    """X-Request-ID: the client's when sound (echoed), else one the server makes; on answers, errors (in the
    body too) and the health routes alike; at debug level the answer's log line names it."""
    caplog.set_level(logging.DEBUG, logger="lasernet.rest")
    ok = post(server, small_bytes, headers={"X-Request-ID": "trace-7f3a"})
    assert ok.status_code == 200 and ok.headers["x-request-id"] == "trace-7f3a"
    lines = [
        r.getMessage() for r in caplog.records if r.name == "lasernet.rest" and "trace-7f3a" in r.getMessage()
    ]
    assert len(lines) == 1 and re.fullmatch(
        r"rest detect from 127\.0\.0\.1:\d+ \[request trace-7f3a\]: ok in \d+\.\d ms", lines[0]
    ), lines
    made = post(server, small_bytes)
    assert re.fullmatch(r"[0-9a-f]{32}", made.headers["x-request-id"])
    assert made.headers["x-request-id"] != post(server, small_bytes).headers["x-request-id"]
    bad = post(server, small_bytes[:-4], headers={"X-Request-ID": "two words"})  # a space: not logged as sent
    assert bad.status_code == 400 and re.fullmatch(r"[0-9a-f]{32}", bad.headers["x-request-id"])
    assert error_of(bad)["request_id"] == bad.headers["x-request-id"]
    for path, rid in (("/v2/health/ready", "probe-1"), ("/nowhere", "probe-2")):
        assert httpx.get(f"{server}{path}", headers={"X-Request-ID": rid}).headers["x-request-id"] == rid
    assert error_of(httpx.get(f"{server}/nowhere", headers={"X-Request-ID": "z"}))["request_id"] == "z"


def _pieces(body: bytes, size: int) -> Iterator[bytes]:
    """``body`` in pieces of ``size`` bytes: not a multiple of a row, so rows straddle them."""
    for start in range(0, len(body), size):
        yield body[start : start + size]


@pytest.mark.kitti
def test_a_body_sent_in_pieces_declared_or_chunked_gives_the_same_detections(
    server: str, kitti_bins: list[Path], kitti_bytes: bytes, detector: Detector
) -> None:
    expected = [d.to_dict() for d in detector.detect(read_sweep(kitti_bins[0])).detections]
    declared = post(server, _pieces(kitti_bytes, 1000), headers={"Content-Length": str(len(kitti_bytes))})
    chunked = post(server, _pieces(kitti_bytes, 1000))  # no length: Transfer-Encoding: chunked
    for response in (declared, chunked):
        assert response.status_code == 200, response.text
        assert response.json()["detections"] == expected
        assert response.json()["num_points"] == len(kitti_bytes) // 16


def _scripted_request(chunks: list[bytes], content_length: str | None) -> Request:
    """A starlette Request whose body arrives as ``chunks``: what a server that broke HTTP's framing
    would hand over, which uvicorn never does (so these paths cannot be reached over a socket)."""
    last = len(chunks) - 1
    messages = [{"type": "http.request", "body": c, "more_body": i < last} for i, c in enumerate(chunks)]
    headers = [] if content_length is None else [(b"content-length", content_length.encode())]

    async def receive() -> dict[str, Any]:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    return Request({"type": "http", "method": "POST", "path": "/v1/detect", "headers": headers}, receive)


def _read(chunks: list[bytes], content_length: str | None, limit: int = 1000) -> bytes:
    request = _scripted_request(chunks, content_length)
    return bytes(anyio.run(_read_body, request, limit, time.monotonic() + 10, 10.0))


def test_read_body_keeps_every_byte_and_refuses_a_body_its_length_does_not_describe() -> None:
    rng = np.random.default_rng(0)
    body = rng.integers(0, 256, 900, dtype=np.uint8).tobytes()
    pieces = [body[:1], body[1:300], b"", body[300:]]
    assert _read(pieces, str(len(body))) == body
    assert _read(pieces, None) == body  # chunked
    assert _read([b""], "0") == b"" and _read([b""], None) == b""  # empty: the engine's "empty body" error
    with pytest.raises(InvalidSweepError, match="longer than its Content-Length of 800 bytes"):
        _read(pieces, "800")
    with pytest.raises(InvalidSweepError, match="ended after 900 of the 950 bytes"):
        _read(pieces, "950")
    with pytest.raises(InvalidSweepError, match="Content-Length header is negative"):
        _read(pieces, "-1")
    with pytest.raises(BodyTooLargeError, match="stopped reading at 1200"):
        _read([body, body[:300]], None)


@pytest.mark.kitti
def test_frame_id_and_timestamp_are_echoed(server: str, small_bytes: bytes) -> None:
    stamp = 2**62 + 12_345  # needs all 64 bits: no float on the way
    answer = post(server, small_bytes, params={"frame_id": "drive-7/000042", "timestamp_ns": stamp}).json()
    assert (answer["frame_id"], answer["timestamp_ns"]) == ("drive-7/000042", stamp)

    answer = post(server, small_bytes).json()
    assert (answer["frame_id"], answer["timestamp_ns"]) == (None, None)

    points = np.frombuffer(small_bytes, "<f4").reshape(-1, 4)[:2000].tolist()
    body = json.dumps({"points": points, "frame_id": "from-body", "timestamp_ns": 17}).encode()
    answer = post(server, body, media_type="application/json").json()
    assert (answer["frame_id"], answer["timestamp_ns"]) == ("from-body", 17)
    answer = post(server, body, media_type="application/json", params={"frame_id": "from-query"}).json()
    assert (answer["frame_id"], answer["timestamp_ns"]) == ("from-query", 17)

    # Any Unicode id is echoed; a lone surrogate (valid JSON, no valid UTF-8) is a 400, not a 500.
    body = json.dumps({"points": points, "frame_id": "Straße/ü-7 🚗"}).encode()
    assert post(server, body, media_type="application/json").json()["frame_id"] == "Straße/ü-7 🚗"
    refused = post(
        server, b'{"points": [[1, 2, 3, 0.5]], "frame_id": "a\\ud800"}', media_type="application/json"
    )
    assert refused.status_code == 400, refused.text
    assert "'frame_id' is not valid Unicode" in refused.json()["error"]["message"]
    # in the query, UTF-8 escaped; %-escapes that are not UTF-8 were echoed as U+FFFD (gRPC refuses them)
    query = {"frame_id": "Straße/ü-7 🚗"}
    assert post(server, small_bytes, params=query).json()["frame_id"] == "Straße/ü-7 🚗"
    refused = httpx.post(f"{server}/v1/detect?frame_id=%FF%FE", content=small_bytes, timeout=60)
    assert refused.status_code == 422 and "is not UTF-8" in refused.text, refused.text


@pytest.mark.kitti
def test_format_png_answers_the_top_view_picture(server: str, small_bytes: bytes) -> None:
    from PIL import Image

    response = post(server, small_bytes, params={"format": "png"})
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(response.content))
    assert image.format == "PNG"
    # The front model's picture: the evaluation region and a margin, 100 m (y) × 80 m (x) at 10 px/m.
    assert image.size == (1000, 800)
    assert np.asarray(image).any()


@pytest.mark.kitti
def test_a_ring_column_in_any_position_reaches_the_detector(
    server: str, kitti_bins: list[Path], detector: Detector
) -> None:
    sweep = read_sweep(kitti_bins[0])
    ring, _ = recover_rings(sweep.xyz, method="order", sensor=detector.metadata.sensor)
    expected = detector.detect(Sweep(sweep.points, ring), ring_method="field")
    rows = np.column_stack([sweep.points, ring.astype(np.float32)]).astype("<f4")
    for fields, columns in (
        ("x,y,z,intensity,ring", [0, 1, 2, 3, 4]),
        ("ring,x,y,z,intensity", [4, 0, 1, 2, 3]),
    ):
        body = np.ascontiguousarray(rows[:, columns]).tobytes()
        response = post(server, body, params={"fields": fields, "ring_method": "field"})
        assert response.status_code == 200, response.text
        answer = response.json()
        assert answer["ring_method"] == "field"
        assert answer["detections"] == [d.to_dict() for d in expected.detections], fields

    lasers = detector.metadata.sensor.num_lasers
    rows[:10, 4] = lasers  # one past the last laser: not this sensor's laser ids
    params = {"fields": "x,y,z,intensity,ring"}
    response = post(server, rows.tobytes(), params={**params, "ring_method": "field"})
    assert response.status_code == 400
    assert "laser ids" in error_of(response)["message"]
    # auto leaves such a field for the order (the KITTI sweep is stored ring after ring)
    response = post(server, rows.tobytes(), params=params)
    assert response.status_code == 200, response.text
    assert response.json()["ring_method"] == "order"


# ------------------------------------------------------------------------------------- bad inputs
def _nan_rows() -> bytes:
    rows = np.ones((100, 4), "<f4")
    rows[5, 2] = np.nan
    return rows.tobytes()


def _truncated_npy() -> bytes:
    return npy_bytes(np.ones((100, 4), np.float32))[:-10]


JSON = "application/json"
NPY = "application/x-npy"
BAD_INPUTS = {
    # name: (body, media type, query, status, error type, words the message must contain)
    "wrong byte length": (b"\0" * 18, None, {}, 400, "invalid_argument", "not a multiple of 16"),
    "NaN": (_nan_rows(), None, {}, 400, "invalid_argument", "NaN"),
    "unknown field": (
        b"\0" * 20,
        None,
        {"fields": "x,y,z,intensity,colour"},
        400,
        "invalid_argument",
        "'colour'",
    ),
    "fields with npy": (
        _truncated_npy(),
        NPY,
        {"fields": "x,y,z,intensity"},
        400,
        "invalid_argument",
        "fields",
    ),
    "malformed JSON": (b'{"points": [[1, 2, 3, 0.5],', JSON, {}, 400, "invalid_argument", "malformed JSON"),
    "JSON unknown key": (
        b'{"points": [[1, 2, 3, 0.5]], "colour": 1}',
        JSON,
        {},
        400,
        "invalid_argument",
        "'colour'",
    ),
    "JSON not an object": (b"[[1, 2, 3, 0.5]]", JSON, {}, 400, "invalid_argument", "must be an object"),
    "malformed npy": (b"\x93NUMPY\x01\x00garbage", NPY, {}, 400, "invalid_argument", ".npy"),
    "truncated npy": (_truncated_npy(), NPY, {}, 400, "invalid_argument", "truncated"),
    "empty body": (b"", None, {}, 400, "invalid_argument", "empty body"),
    "wrong media type": (b"1,2,3,0.5\n", "text/csv", {}, 415, "invalid_argument", "'text/csv'"),
    # A client's value is quoted cut short, never whole (the words are the cut quote's length note).
    "huge media type": (b"1", "text/" + "x" * 5000, {}, 415, "invalid_argument", "(5007 characters)"),
    # read as UTF-8 all the same: a latin-1 frame id came back other than sent
    "json latin-1": (
        '{"points": [[1, 2, 3, 0.5]], "frame_id": "caf\u00e9"}'.encode("latin-1"),
        "application/json; charset=ISO-8859-1",
        {},
        415,
        "invalid_argument",
        "a JSON body in charset 'iso-8859-1' is not supported; send it as UTF-8",
    ),
    "too many points": (b"\0" * (150_001 * 16), None, {}, 400, "invalid_argument", "max_points=150000"),
    "no ring for field": (
        b"\0" * 1600,
        None,
        {"ring_method": "field"},
        400,
        "invalid_argument",
        "ring field",
    ),
    "bad ring_method": (
        b"\0" * 16,
        None,
        {"ring_method": "sideways"},
        422,
        "invalid_argument",
        "ring_method",
    ),
    "bad scale": (b"\0" * 16, None, {"intensity_scale": "-1"}, 422, "invalid_argument", "intensity_scale"),
    "scale NaN": (b"\0" * 16, None, {"intensity_scale": "nan"}, 422, "invalid_argument", "finite number"),
    "scale inf": (b"\0" * 16, None, {"intensity_scale": "inf"}, 422, "invalid_argument", "finite number"),
    # read by pydantic as 255 and 10 before: a typo came through as another value
    "scale 25_5": (
        b"\0" * 16,
        None,
        {"intensity_scale": "25_5"},
        422,
        "invalid_argument",
        "not a decimal number",
    ),
    "timestamp 1_0": (
        b"\0" * 16,
        None,
        {"timestamp_ns": "1_0"},
        422,
        "invalid_argument",
        "'1_0' is not an integer",
    ),
    "a parameter given twice": (
        b"\0" * 16,
        None,
        [("format", "json"), ("format", "png")],
        422,
        "invalid_argument",
        "'format': given 2 times; give it once",
    ),
    "bad format": (b"\0" * 16, None, {"format": "gif"}, 422, "invalid_argument", "'format'"),
    "min_scores not CLASS:SCORE": (
        b"\0" * 16,
        None,
        {"min_scores": "vehicle=0.4"},
        400,
        "invalid_argument",
        "min_scores: 'vehicle=0.4' is not CLASS:SCORE",
    ),
    "min_scores of no class": (
        b"\0" * 16,
        None,
        {"min_scores": "car:0.4"},
        400,
        "invalid_argument",
        "min_scores: no class 'car'; the model's classes are vehicle, pedestrian, bike",
    ),
    "min_scores negative": (
        b"\0" * 16,
        None,
        {"min_scores": "bike:-1"},
        400,
        "invalid_argument",
        "the floor of 'bike' must be a finite score ≥ 0",
    ),
    "min_scores not a number": (
        b"\0" * 16,
        None,
        {"min_scores": "bike:high"},
        400,
        "invalid_argument",
        "'bike:high': 'high' is not a number",
    ),
    "bad timestamp": (b"\0" * 16, None, {"timestamp_ns": "noon"}, 422, "invalid_argument", "timestamp_ns"),
    "unknown parameter": (
        b"\0" * 16,
        None,
        {"intensity_scal": "255"},
        422,
        "invalid_argument",
        "intensity_scal",
    ),
}


def test_what_a_refusal_echoes_of_the_request_is_bounded(server: str) -> None:
    """A 422 named every unknown query parameter with the list of known ones each time (15 000 names in
    a 60 kB request line were a 2 MB answer), and 404s echoed a path or a model name whole."""
    names = "&".join(f"p{i}" for i in range(10_000))  # 59 kB: within the head limit (64 KiB)
    answer = httpx.post(f"{server}/v1/detect?{names}", content=b"\0" * 16, timeout=30)
    assert answer.status_code == 422 and len(answer.content) < 2_000, len(answer.content)
    message = error_of(answer)["message"]
    assert "unknown parameter(s) 'p0', 'p1', 'p10', 'p100', 'p1000' and 9995 more" in message
    assert message.count("known:") == 1
    long = "x" * 30_000
    for url, status in (
        (f"{server}/v1/detect?{long}=1", 422),
        (f"{server}/{long}", 404),
        (f"{server}/v2/models/{long}/ready", 404),
    ):
        answer = (
            httpx.get(url, timeout=30) if status == 404 else httpx.post(url, content=b"\0" * 16, timeout=30)
        )
        assert answer.status_code == status and len(answer.content) < 2_000, (url[:60], len(answer.content))
        assert "characters)" in error_of(answer)["message"]  # cut, and said so


@pytest.mark.kitti
@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_a_bad_input_answers_a_clear_4xx_and_the_server_keeps_serving(
    limited: str, small_bytes: bytes, case: str
) -> None:
    body, media_type, query, status, kind, words = BAD_INPUTS[case]
    response = post(limited, body, media_type=media_type, params=query)
    assert response.status_code == status, response.text
    error = error_of(response)
    assert error["type"] == kind
    assert words in error["message"]
    assert len(error["message"]) < 1000
    assert_serves(limited, small_bytes)


@pytest.mark.kitti
def test_a_compressed_body_is_refused_as_compressed_not_for_what_its_bytes_look_like(
    limited: str, small_bytes: bytes
) -> None:
    import gzip

    response = post(limited, gzip.compress(small_bytes), headers={"Content-Encoding": "gzip"})
    assert response.status_code == 415, response.text
    assert (
        "Content-Encoding 'gzip' is not supported; send the body uncompressed"
        in error_of(response)["message"]
    )
    assert post(limited, small_bytes, headers={"Content-Encoding": "identity"}).status_code == 200
    # a compressing transfer coding too (httptools takes off the chunks, the gzip stayed: "not a multiple
    # of 16 bytes" described the compressed bytes)
    packed = gzip.compress(small_bytes[: 16 * 1000])  # small: refused unread, a long body's close is a reset
    head = (
        b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
        b"Transfer-Encoding: gzip, chunked\r\nConnection: close\r\n\r\n"
    )
    answer, _ = _answer_then_close(limited, head, b"%x\r\n%s\r\n0\r\n\r\n" % (len(packed), packed))
    assert answer.startswith(b"HTTP/1.1 415 "), answer[:300]
    assert b"Transfer-Encoding 'gzip, chunked' is not supported" in answer
    assert_serves(limited, small_bytes)


def _answer_then_close(url: str, head: bytes, body_start: bytes) -> tuple[bytes, float]:
    """Send ``head`` and the first bytes of a body it declares, never the rest: (what the server sent
    until it closed the connection, seconds until then)."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        start = time.monotonic()
        sock.sendall(head + body_start)
        answer = b"".join(iter(lambda: sock.recv(65536), b""))
        return answer, time.monotonic() - start


def test_an_answer_sent_before_its_body_was_read_closes_the_connection(server: str) -> None:
    """A route that takes no body, the router's redirect, a refusal: uvicorn would otherwise read and discard
    a declared 100 GB (or a body trickled for ever) before the connection's next request, outside every
    body limit. A request with no body, and one whose body was read whole, keep the connection."""
    huge = b"Content-Length: 100000000000\r\n\r\n"
    for head, status in (
        (b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n", b"200"),
        (b"POST /v1/detect/ HTTP/1.1\r\nHost: x\r\n", b"307"),
        (b"POST /v1/detect?bogus_flag=1 HTTP/1.1\r\nHost: x\r\n", b"422"),
    ):
        answer, seconds = _answer_then_close(server, head + huge, b"\0" * 65536)
        assert answer.startswith(b"HTTP/1.1 " + status), answer[:200]
        assert b"\r\nconnection: close\r\n" in answer.lower() and seconds < 5
    with httpx.Client(base_url=server, timeout=30) as client:
        for _ in range(2):
            assert client.get("/v2/health/live").headers.get("connection") != "close"
        rest = client.post("/v1/detect", content=np.zeros((10, 4), "<f4").tobytes())
        assert rest.status_code == 200 and rest.headers.get("connection") != "close"
        assert client.get("/v2/health/live").status_code == 200


def _counting(chunk: bytes, total: int, counter: list[int]) -> Iterator[bytes]:
    """Yields ``total`` bytes lazily, counting in ``counter[0]`` how many the client has pulled."""
    while counter[0] < total:
        counter[0] += len(chunk)
        yield chunk


@pytest.mark.kitti
def test_a_body_over_max_body_bytes_answers_413_without_being_read(limited: str, small_bytes: bytes) -> None:
    huge = 1 << 30  # 256 times the limit: reading it all would show in the pulled count and the time
    chunk = b"\0" * (64 * 1024)
    # Declared length: refused on the header alone.
    pulled = [0]
    response = post(limited, _counting(chunk, huge, pulled), headers={"Content-Length": str(huge)})
    assert response.status_code == 413
    assert "max_body_bytes=4194304" in error_of(response)["message"]
    assert response.headers["connection"] == "close"
    assert pulled[0] < 64 * MiB
    # Chunked (no declared length): refused once the bytes read pass the limit.
    pulled = [0]
    response = post(limited, _counting(chunk, huge, pulled))
    assert response.status_code == 413
    assert "max_body_bytes=4194304" in error_of(response)["message"]
    assert pulled[0] < 64 * MiB
    # Just over the limit, with a length.
    response = post(limited, b"\0" * (4 * MiB + 16))
    assert response.status_code == 413
    assert_serves(limited, small_bytes)


# ---------------------------------------------------------------------------- admission, deadlines
class GatedEngine(DetectionEngine):
    """An engine whose detections wait at a gate the test opens: a deliberately slow request."""

    def __init__(self, settings: ServiceSettings, *, detector: Detector) -> None:
        super().__init__(settings, detector=detector)
        self.entered = threading.Event()
        self.release = threading.Event()

    def wait_at_gate(self) -> None:
        self.entered.set()
        if not self.release.wait(10):
            raise AssertionError("the test never opened the gate")

    def detect(self, sweep: Sweep, **kwargs: Any) -> Any:
        self.wait_at_gate()
        return super().detect(sweep, **kwargs)


HOLD_S = 0.8  # how long the slow request is held


@pytest.mark.kitti
def test_overload_is_refused_at_once_with_retry_after(detector: Detector, small_bytes: bytes) -> None:
    engine = make_engine(detector, GatedEngine, max_in_flight=1)
    with (
        running_server(create_app(engine=engine)) as url,
        ThreadPoolExecutor(1) as pool,
        httpx.Client() as client,
    ):
        try:
            started = time.perf_counter()
            slow = pool.submit(post, url, small_bytes)
            assert engine.entered.wait(10)
            assert metric_samples(url)[("lasernet_in_flight_requests", frozenset())] == 1

            sent = time.perf_counter()
            refused = client.post(f"{url}/v1/detect", content=small_bytes)
            refused_s = time.perf_counter() - sent
            assert refused.status_code == 503
            assert refused.headers["retry-after"] == "1"
            error = error_of(refused)
            assert error["type"] == "overloaded" and "max_in_flight=1" in error["message"]

            time.sleep(max(0.0, HOLD_S - (time.perf_counter() - started)))
        finally:
            engine.release.set()
        answered = slow.result(timeout=30)
        slow_s = time.perf_counter() - started
        assert answered.status_code == 200, answered.text
        assert refused_s < HOLD_S / 2 and slow_s >= HOLD_S  # refused at once, not queued behind the slow one
        assert_serves(url, small_bytes)
        assert requests_count(metric_samples(url), "overloaded") == 1


def test_a_body_malformed_in_its_length_or_header_is_a_4xx_even_while_every_slot_is_busy(
    detector: Detector, small_bytes: bytes
) -> None:
    """The checks that read no value run before a detection slot is taken: a client told 503 would retry
    its bad body. A NaN is found only by decoding, which runs in the slot: 503 while the slot is held."""
    engine = make_engine(detector, GatedEngine, max_in_flight=1)
    with running_server(create_app(engine=engine)) as url, ThreadPoolExecutor(1) as pool:
        try:
            slow = pool.submit(post, url, small_bytes)
            assert engine.entered.wait(10)
            cut = post(url, small_bytes[:-3])
            assert cut.status_code == 400 and "not a multiple of 16" in error_of(cut)["message"]
            columns = post(url, npy_bytes(np.zeros((10, 3), np.float32)), media_type="application/x-npy")
            assert columns.status_code == 400 and "expected [N, 4]" in error_of(columns)["message"]
            rows = post(url, npy_bytes(np.zeros((0, 4), np.float32)), media_type="application/x-npy")
            assert rows.status_code == 400 and "no points" in error_of(rows)["message"]
            ringless = post(url, small_bytes, params={"ring_method": "field"})  # x,y,z,intensity rows
            assert ringless.status_code == 400 and "needs a ring field" in error_of(ringless)["message"]
            fields = post(url, small_bytes[: 3 * 16], params={"fields": "x,y,z,intensity,ring"})
            assert fields.status_code == 400 and "not a multiple of 20" in error_of(fields)["message"]
            points = np.frombuffer(small_bytes, "<f4").copy()
            points[0] = np.nan
            busy = post(url, points.tobytes())
            assert busy.status_code == 503 and error_of(busy)["type"] == "overloaded"
        finally:
            engine.release.set()
        assert slow.result(timeout=30).status_code == 200
        nan = post(url, points.tobytes())  # the slot free: decoded, and refused for what it holds
        assert nan.status_code == 400 and "NaN" in error_of(nan)["message"], nan.text
        assert requests_count(metric_samples(url), "invalid_argument") == 6


class SlowDecodeEngine(DetectionEngine):
    """Decoding takes longer than the whole request deadline."""

    def decode(self, data: Any, **kwargs: Any) -> Any:
        time.sleep(2 * self.settings.request_timeout_s)
        return super().decode(data, **kwargs)


@pytest.mark.kitti
def test_work_that_cannot_start_before_the_deadline_answers_504(
    detector: Detector, small_bytes: bytes
) -> None:
    engine = make_engine(detector, SlowDecodeEngine, request_timeout_s=0.2)
    with running_server(create_app(engine=engine)) as url:
        response = post(url, small_bytes)
        assert response.status_code == 504
        error = error_of(response)
        assert error["type"] == "deadline_exceeded" and "deadline" in error["message"]
        # by how much, as measured (the message said "waited 8 ms, past its deadline" of 200 ms)
        late, _, _ = map(int, re.findall(r"(\d+) ms", error["message"]))
        assert late >= 200, error["message"]
        assert httpx.get(f"{url}/v2/health/ready").status_code == 200
        assert requests_count(metric_samples(url), "deadline_exceeded") == 1


@pytest.mark.kitti
def test_a_body_slower_than_the_deadline_answers_408(detector: Detector, small_bytes: bytes) -> None:
    with running_server(create_app(engine=make_engine(detector, request_timeout_s=0.2))) as url:

        def trickle() -> Iterator[bytes]:
            yield small_bytes[:1600]
            time.sleep(0.5)
            yield small_bytes[1600:]

        response = post(url, trickle())
        assert response.status_code == 408
        assert "request_timeout_s=0.2" in error_of(response)["message"]
        # the client's slow upload, counted apart from the server's own deadline (504): not the load
        assert error_of(response)["type"] == "client_timeout"
        assert requests_count(metric_samples(url), "client_timeout") == 1
        assert requests_count(metric_samples(url), "deadline_exceeded") == 0
        assert_serves(url, small_bytes)


def _once_counted(url: str, outcome: str) -> dict:
    """The server's metric samples once a request has been counted ``outcome`` (10 s at most): the count
    comes after the answer, when the client has gone."""
    deadline = time.monotonic() + 10
    while requests_count(samples := metric_samples(url), outcome) == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    return samples


@pytest.mark.kitti
def test_a_client_gone_before_its_body_is_whole_counts_as_cancelled(
    detector: Detector, small_bytes: bytes
) -> None:
    """A load balancer that gives up on an upload is not a client sending bad input: counted apart, and
    the server serves on."""
    with running_server(create_app(engine=make_engine(detector))) as url:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as sock:
            head = (
                f"POST /v1/detect HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/octet-stream\r\n"
                f"Content-Length: {len(small_bytes)}\r\n\r\n"
            )
            sock.sendall(head.encode() + small_bytes[:1600])
            time.sleep(0.2)  # the server is reading the body
        samples = _once_counted(url, "cancelled")
        assert requests_count(samples, "cancelled") == 1
        assert requests_count(samples, "invalid_argument") == 0
        assert_serves(url, small_bytes)


@pytest.mark.kitti
def _released_after_the_close(url: str, engine: GatedEngine) -> dict[tuple[str, frozenset], float]:
    """Open ``engine``'s gate once the server's event loop has seen a client's close, and the metrics once
    the request is counted cancelled."""
    # requests answered after the close have run the loop past the close's event (a fixed 0.2 s alone
    # was not enough in a loaded CI run)
    time.sleep(0.2)
    for _ in range(3):
        assert httpx.get(f"{url}/v2/health/live", timeout=10).status_code == 200
    engine.release.set()
    return _once_counted(url, "cancelled")


def _detect_head(host: str, length: int) -> bytes:
    """A raw POST /v1/detect head for a packed body of ``length`` bytes."""
    return (
        f"POST /v1/detect HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/octet-stream\r\n"
        f"Content-Length: {length}\r\n\r\n"
    ).encode()


@pytest.mark.parametrize("copies", [1, 8])
def test_a_client_gone_during_its_detection_counts_as_cancelled_not_ok(
    detector: Detector, small_bytes: bytes, copies: int
) -> None:
    """Its whole body sent, it left before its answer: nobody reads the answer, as a gRPC Detect
    cancelled while it runs (counted cancelled there; here it was ok). Also when the body's end comes in
    one piece of more than 64 KiB, after which uvicorn reads the connection no further until the app asks
    (nobody did: the close went unseen and was counted ok)."""
    engine = make_engine(detector, GatedEngine)
    body = small_bytes * copies
    last = 192 * 1024 if copies > 1 else 0
    with running_server(create_app(engine=engine)) as url:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as sock:
            sock.sendall(_detect_head(host, len(body)) + body[: len(body) - last])
            if last:
                time.sleep(0.3)  # the server reads all of that and waits for the end, sent in one piece
                sock.sendall(body[len(body) - last :])
            assert engine.entered.wait(10)
        samples = _released_after_the_close(url, engine)
        assert requests_count(samples, "cancelled") == 1
        assert requests_count(samples, "ok") == 0
        # nor its detections: they reached nobody
        assert not any(name == "lasernet_detections_total" and value for (name, _), value in samples.items())
        assert_serves(url, small_bytes)  # and a client that stays is ok
        assert requests_count(metric_samples(url), "ok") == 1


class GatedDecodeEngine(GatedEngine):
    """An engine whose decoding, not its detection, waits at the gate the test opens."""

    def detect(self, sweep: Sweep, **kwargs: Any) -> Any:
        return DetectionEngine.detect(self, sweep, **kwargs)

    def decode(self, data: Any, **kwargs: Any) -> Any:
        self.wait_at_gate()
        return super().decode(data, **kwargs)


def test_a_client_gone_before_its_sweep_is_refused_counts_as_cancelled(
    detector: Detector, small_bytes: bytes
) -> None:
    """Its whole body sent, then gone while the server decoded it: the refusal of its NaN reached nobody,
    and was counted bad input (gRPC counts the same cancelled)."""
    engine = make_engine(detector, GatedDecodeEngine)
    bad = bytearray(small_bytes)
    bad[:4] = np.float32(np.nan).tobytes()
    with running_server(create_app(engine=engine)) as url:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as sock:
            sock.sendall(_detect_head(host, len(bad)) + bytes(bad))
            assert engine.entered.wait(10)
        samples = _released_after_the_close(url, engine)
        assert requests_count(samples, "cancelled") == 1
        assert requests_count(samples, "invalid_argument") == 0
        refused = post(url, bytes(bad))  # a client that stays gets its 400, counted so
        assert refused.status_code == 400 and "NaN" in error_of(refused)["message"]
        assert requests_count(metric_samples(url), "invalid_argument") == 1


@contextmanager
def stalled_upload(url: str, declared: int = 16_000) -> Iterator[socket.socket]:
    """A client that sends a detect request's headers and 16 bytes of its body, then nothing more."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(
            b"POST /v1/detect HTTP/1.1\r\nHost: test\r\nContent-Type: application/octet-stream\r\n"
            + f"Content-Length: {declared}\r\n\r\n".encode()
            + bytes(16)
        )
        yield sock


def _wait_receiving(url: str, count: int) -> None:
    deadline = time.monotonic() + 10
    while metric_samples(url)[("lasernet_receiving_bodies", frozenset())] != count:
        assert time.monotonic() < deadline, f"the server never had {count} bodies on their way in"
        time.sleep(0.02)


@pytest.mark.kitti
def test_slow_uploads_hold_body_slots_never_detection_slots(detector: Detector, small_bytes: bytes) -> None:
    # One detection slot, shared with gRPC: a client trickling its body (a weak uplink) must not take it.
    engine = make_engine(detector, max_in_flight=1, max_uploads=2, request_timeout_s=3.0)
    with running_server(create_app(engine=engine)) as url:
        with stalled_upload(url):
            _wait_receiving(url, 1)
            assert engine.in_flight == 0
            assert_serves(url, small_bytes)
            with stalled_upload(url):
                _wait_receiving(url, 2)
                refused = post(url, small_bytes)
                assert refused.status_code == 503 and refused.headers["retry-after"] == "1"
                assert "max_uploads=2" in error_of(refused)["message"]
        _wait_receiving(url, 0)
        assert_serves(url, small_bytes)


# ------------------------------------------------------------------------------ readiness, draining
def test_liveness_fails_while_a_detection_runs_past_stuck_detection_s(
    detector: Detector, small_bytes: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A hung network run keeps its slot for good; liveness asks for the restart that frees it, and says
    why. Readiness is not involved, and liveness recovers once the detection returns."""
    running, release = threading.Event(), threading.Event()
    real = detector.detect

    def hanging(*args: Any, **kwargs: Any) -> Any:
        running.set()
        assert release.wait(30), "the test never released the detection"
        return real(*args, **kwargs)

    monkeypatch.setattr(detector, "detect", hanging)
    engine = make_engine(detector, stuck_detection_s=0.5)
    with running_server(create_app(engine=engine)) as url, ThreadPoolExecutor(1) as pool:
        assert httpx.get(f"{url}/v2/health/live").json() == {"live": True, "reason": None}
        answer = pool.submit(post, url, small_bytes)
        assert running.wait(10)
        assert httpx.get(f"{url}/v2/health/live").status_code == 200  # running, not yet for long
        time.sleep(0.7)
        response = httpx.get(f"{url}/v2/health/live")
        assert response.status_code == 503 and response.json()["live"] is False
        assert "stuck_detection_s=0.5" in response.json()["reason"]
        # how long, to the tenth (a sub-second limit read "has run 0 s, longer than ...=0.5")
        ran = re.search(r"has run (\d+\.\d+) s", response.json()["reason"])
        assert ran is not None and float(ran.group(1)) > 0.5, response.json()["reason"]
        assert metric_samples(url)[("lasernet_oldest_detection_seconds", frozenset())] > 0.5
        release.set()
        assert answer.result(timeout=30).status_code == 200
        assert httpx.get(f"{url}/v2/health/live").status_code == 200
        assert metric_samples(url)[("lasernet_oldest_detection_seconds", frozenset())] == 0


@pytest.mark.kitti
def test_readiness_follows_the_engine_and_draining_lets_in_flight_work_finish(
    detector: Detector, small_bytes: bytes
) -> None:
    engine = GatedEngine(ServiceSettings(max_in_flight=2), detector=detector)
    with running_server(create_app(engine=engine)) as url, ThreadPoolExecutor(1) as pool:
        # Not loaded: alive, not ready, nothing served.
        assert httpx.get(f"{url}/v2/health/live").json() == {"live": True, "reason": None}
        response = httpx.get(f"{url}/v2/health/ready")
        assert response.status_code == 503
        assert response.json()["ready"] is False and "loading" in response.json()["reason"]
        assert httpx.get(f"{url}/v2/models/lasernet").status_code == 503
        assert httpx.get(f"{url}/v2/models/lasernet/ready").status_code == 503
        refused = post(url, small_bytes)
        assert refused.status_code == 503 and error_of(refused)["type"] == "unavailable"

        engine.load()
        assert httpx.get(f"{url}/v2/health/ready").json()["ready"] is True
        assert httpx.get(f"{url}/v2/models/lasernet/ready").json()["ready"] is True
        metadata = httpx.get(f"{url}/v2/models/lasernet").json()
        assert metadata["name"] == "lasernet" and metadata["versions"] == [detector.metadata.model_version]
        # The documented schema (ModelMetadataOut) is the answer, and filters out none of what the engine
        # describes: a field model_info gains must be documented to be answered.
        assert metadata == json.loads(json.dumps(engine.model_info()))
        assert_documented_answer(metadata, ModelMetadataOut)
        assert metadata["limits"]["max_in_flight"] == 2  # the limits a client stays within
        # counts stay integers in the JSON (as floats, 300000.0, a typed client's int field refused them)
        kinds = {name: type(value) for name, value in metadata["limits"].items()}
        assert kinds == {name: type(getattr(engine.settings, name)) for name in metadata["limits"]}
        assert kinds["max_points"] is int and kinds["request_timeout_s"] is float
        assert metadata["limits"]["max_points"] == engine.settings.max_points
        assert metadata["limits"]["max_body_bytes"] == engine.settings.max_body_bytes
        # The head limits too: a client sending long headers (tokens, tracing) stays within them.
        assert metadata["limits"]["http_max_head_bytes"] == engine.settings.http_max_head_bytes
        assert metadata["limits"]["http_head_timeout_s"] == engine.settings.http_head_timeout_s
        assert httpx.get(f"{url}/v2").json()["name"] == "lasernet"

        try:
            in_flight = pool.submit(post, url, small_bytes)
            assert engine.entered.wait(10)
            engine.begin_drain()
            response = httpx.get(f"{url}/v2/health/ready")
            assert response.status_code == 503 and response.json()["state"] == "draining"
            refused = post(url, small_bytes)
            assert refused.status_code == 503 and "shutting down" in error_of(refused)["message"]
        finally:
            engine.release.set()
        assert in_flight.result(timeout=30).status_code == 200
        assert engine.wait_idle(5)
        # draining with its model loaded: the model is ready, the server not
        assert httpx.get(f"{url}/v2/models/lasernet/ready").json()["ready"] is True
    # a stop that came before the model loaded: it is not (ready said true, state draining)
    unloaded = DetectionEngine(ServiceSettings())  # its load() never called
    with running_server(create_app(engine=unloaded)) as url:
        unloaded.begin_drain()
        response = httpx.get(f"{url}/v2/models/lasernet/ready")
        assert response.status_code == 503 and response.json()["ready"] is False, response.text


@pytest.mark.kitti
def test_an_app_without_an_engine_loads_its_model_in_the_background(
    tmp_path: Path, tiny_model_path: Path, small_bytes: bytes
) -> None:
    # A FIFO as the model file: the load blocks until the test writes the model, so the server is
    # observably up (live) and not ready while it loads.
    fifo = tmp_path / "model.onnx"
    os.mkfifo(fifo)
    written = False
    try:
        with running_server(create_app(ServiceSettings(model=fifo))) as url:
            assert httpx.get(f"{url}/v2/health/live").status_code == 200
            response = httpx.get(f"{url}/v2/health/ready")
            assert response.status_code == 503 and response.json()["state"] == "starting"
            assert post(url, small_bytes).status_code == 503

            with open(fifo, "wb") as pipe:
                pipe.write(tiny_model_path.read_bytes())
            written = True
            deadline = time.monotonic() + 20
            while httpx.get(f"{url}/v2/health/ready").status_code != 200:
                assert time.monotonic() < deadline, "the model did not load"
                time.sleep(0.02)
            assert_serves(url, small_bytes)
    finally:
        if not written:  # unblock the loader thread (it then fails on the empty file)
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass


def test_a_model_that_fails_to_load_keeps_the_server_unready_with_the_reason(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    missing = tmp_path / "missing.onnx"
    with running_server(create_app(ServiceSettings(model=missing))) as url:
        deadline = time.monotonic() + 10
        while (answer := httpx.get(f"{url}/v2/health/ready").json())["state"] != "failed":
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert answer["ready"] is False and str(missing) in answer["reason"]
        assert httpx.get(f"{url}/v2/health/live").status_code == 200
        response = httpx.get(f"{url}/v2/models/lasernet")
        assert response.status_code == 503 and "failed to load" in error_of(response)["message"]
        # failed until the process restarts: no Retry-After (gRPC's pushback says not to retry too)
        detect = httpx.post(
            f"{url}/v1/detect", content=bytes(16), headers={"content-type": "application/octet-stream"}
        )
        assert detect.status_code == 503 and "failed to load" in error_of(detect)["message"]
        ready = httpx.get(f"{url}/v2/health/ready")
        model_ready = httpx.get(f"{url}/v2/models/lasernet/ready")
        for refused in (response, detect, ready, model_ready):
            assert refused.status_code == 503 and "retry-after" not in refused.headers
    assert any(r.name == "lasernet.rest" and str(missing) in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- 500s, metrics, auth
class FailingEngine(DetectionEngine):
    def detect(self, sweep: Sweep, **kwargs: Any) -> Any:
        raise RuntimeError("internal detail 7f1c")


@pytest.mark.kitti
def test_an_unexpected_error_answers_a_generic_500_and_logs_the_traceback(
    detector: Detector, small_bytes: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    good = make_engine(detector)
    failing = make_engine(detector, FailingEngine)
    app = create_app(engine=good)
    app.dependency_overrides[get_engine] = lambda: failing
    with running_server(app) as url:
        response = post(url, small_bytes)
        assert response.status_code == 500
        error = error_of(response)
        assert error["type"] == "internal" and "7f1c" not in response.text
        logged = [r for r in caplog.records if r.name == "lasernet.rest" and r.exc_info]
        assert logged and "internal detail 7f1c" in str(logged[0].exc_info[1])
        assert requests_count(metric_samples(url), "internal") == 1  # counted in the overriding engine

        app.dependency_overrides.clear()
        assert_serves(url, small_bytes)


@pytest.mark.kitti
def test_metrics_count_the_outcomes_and_time_the_stages(detector: Detector, small_bytes: bytes) -> None:
    with running_server(create_app(engine=make_engine(detector, max_body_bytes=MiB))) as url:
        for _ in range(2):
            assert post(url, small_bytes).status_code == 200
        assert post(url, small_bytes[:-4]).status_code == 400
        assert post(url, b"x", media_type="text/plain").status_code == 415
        assert post(url, small_bytes, params={"format": "svg"}).status_code == 422
        assert post(url, b"\0" * (MiB + 16)).status_code == 413
        samples = metric_samples(url)
    assert requests_count(samples, "ok") == 2
    assert requests_count(samples, "invalid_argument") == 4
    # Timed by outcome: the refusals (answered in a millisecond) stay out of the answered ones' percentiles.
    for outcome, count in (("ok", 2), ("invalid_argument", 4)):
        labels = frozenset({"transport": "rest", "method": "detect", "outcome": outcome}.items())
        assert samples[("lasernet_request_duration_seconds_count", labels)] == count
    limit = frozenset({"name": "max_body_bytes"}.items())
    assert samples[("lasernet_limit", limit)] == MiB
    head = frozenset({"name": "http_max_head_bytes"}.items())
    assert samples[("lasernet_limit", head)] == 64 * 1024
    assert samples[("process_resident_memory_bytes", frozenset())] > 0
    for stage in ("decode", "range_image", "network", "postprocess", "queue"):
        assert samples[("lasernet_stage_duration_seconds_count", frozenset({"stage": stage}.items()))] == 2
    assert samples[("lasernet_points_per_sweep_count", frozenset())] == 2
    assert samples[("lasernet_points_per_sweep_sum", frozenset())] == 2 * SMALL_ROWS
    assert samples[("lasernet_in_flight_requests", frozenset())] == 0
    assert samples[("lasernet_ready", frozenset())] == 1


@pytest.mark.kitti
def test_refused_credentials_are_logged_within_a_budget(
    detector: Detector, small_bytes: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    """A scanner's refusals do not fill the log: a window's lines pass, and the next line that passes
    says how many were held back."""
    from service.log_budget import LogBudget

    caplog.set_level(logging.WARNING, logger="lasernet.rest")
    engine = make_engine(detector, api_keys="the-key")
    engine.refusal_log = LogBudget(lines=3, interval_s=1.0)
    with running_server(create_app(engine=engine)) as url:
        for _ in range(7):
            assert post(url, small_bytes).status_code == 401  # every refusal is still answered 401
        lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("refused")]
        assert len(lines) == 3 and all("missing API key" in line for line in lines), lines
        time.sleep(1.1)  # the next window
        assert post(url, small_bytes).status_code == 401
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("refused")]
    assert len(lines) == 4 and lines[-1].endswith("(4 more not logged since the last such line)"), lines


def test_api_keys_guard_detect_models_and_metrics_and_never_leak(
    detector: Detector, small_bytes: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    key, other, wrong = (f"{name}-{secrets.token_hex(12)}" for name in ("key", "other", "wrong"))
    engine = make_engine(detector, api_keys=f"{key},{other}")
    seen: list[str] = []
    with running_server(create_app(engine=engine)) as url:

        def get(path: str, token: str | None = None) -> httpx.Response:
            response = httpx.get(
                f"{url}{path}", headers={"Authorization": f"Bearer {token}"} if token else {}
            )
            seen.append(response.text + str(response.headers))
            return response

        for headers, words in (
            ({}, "missing API key"),
            ({"Authorization": f"Bearer {wrong}"}, "invalid API key"),
            ({"Authorization": f"Basic {key}"}, "expected 'Bearer <key>'"),
        ):
            response = post(url, small_bytes, headers=headers)
            seen.append(response.text + str(response.headers))
            assert response.status_code == 401
            assert response.headers["www-authenticate"].startswith("Bearer")
            error = error_of(response)
            assert error["type"] == "unauthenticated" and words in error["message"]
        # The key is checked before the query: a caller without one learns nothing about the API.
        response = post(url, small_bytes, params={"format": "gif", "colour": "red"})
        seen.append(response.text + str(response.headers))
        assert response.status_code == 401 and error_of(response)["type"] == "unauthenticated"
        for token in (key, other):
            response = post(url, small_bytes, headers={"Authorization": f"Bearer {token}"})
            assert response.status_code == 200, response.text

        for path in ("/v2/health/live", "/v2/health/ready", "/v2", "/v2/models/lasernet/ready"):
            assert get(path).status_code == 200, path  # probes carry no key
            assert get(path, wrong).status_code == 200, path
        for path in ("/v2/models/lasernet", "/metrics"):
            assert get(path).status_code == 401, path
            assert get(path, wrong).status_code == 401, path
            assert get(path, key).status_code == 200, path
        # A client's path reaches the log as its route's template: no terminal escape, no 60 kB line.
        assert get("/v2/models/x%1B%5B31mRED" + "y" * 60_000).status_code == 401
        assert requests_count(metric_samples(url, {"Authorization": f"Bearer {key}"}), "unauthenticated") == 4

    refusals = [r for r in caplog.records if r.name == "lasernet.rest" and "refused" in r.getMessage()]
    assert any("/v1/detect" in r.getMessage() and "127.0.0.1" in r.getMessage() for r in refusals)
    assert any("/metrics" in r.getMessage() for r in refusals)
    assert any("refused GET /v2/models/{name} from" in r.getMessage() for r in refusals)
    assert not any("\x1b" in r.getMessage() or len(r.getMessage()) > 500 for r in refusals)
    logged = caplog.text + "".join(str(r.args) for r in caplog.records)
    for secret in (key, other, wrong):
        assert secret not in logged
        assert not any(secret in text for text in seen)


def test_metrics_open_lets_a_scraper_in_without_a_key_and_nothing_else(
    detector: Detector, small_bytes: bytes
) -> None:
    engine = make_engine(detector, api_keys="k-1", metrics_open=True)
    with running_server(create_app(engine=engine)) as url:
        assert httpx.get(f"{url}/metrics").status_code == 200
        assert "lasernet_requests_total" in httpx.get(f"{url}/metrics").text
        assert httpx.get(f"{url}/v2/models/lasernet").status_code == 401  # metadata still needs the key
        assert post(url, small_bytes).status_code == 401  # and detection
        assert post(url, small_bytes, headers={"Authorization": "Bearer k-1"}).status_code == 200


def test_openapi_documents_the_three_body_encodings_and_the_answer(server: str) -> None:
    spec = httpx.get(f"{server}/openapi.json").json()
    operation = spec["paths"]["/v1/detect"]["post"]
    content = operation["requestBody"]["content"]
    assert set(content) == set(MEDIA_TYPES)
    assert content["application/octet-stream"]["schema"] == {"type": "string", "format": "binary"}
    assert content["application/x-npy"]["schema"]["format"] == "binary"
    assert "points" in content["application/json"]["schema"]["required"]
    answers = operation["responses"]["200"]["content"]
    assert answers["application/json"]["schema"]["$ref"].endswith("/DetectResponseOut")
    assert "image/png" in answers
    assert {"413", "415", "422", "503"} <= set(operation["responses"])
    detection = spec["components"]["schemas"]["DetectionOut"]["properties"]
    assert "metres" in detection["center"]["description"] and "radians" in detection["heading"]["description"]
    # Answers are open to fields a later server adds (a strict generated client would refuse them); the
    # JSON body of a request stays closed, so a misspelt field is refused.
    schemas = spec["components"]["schemas"]
    for name in ("DetectResponseOut", "DetectionOut", "ModelOut", "TimingsOut"):
        assert schemas[name].get("additionalProperties", True) is not False, name
    assert content["application/json"]["schema"]["additionalProperties"] is False
    parameters = {p["name"]: p for p in operation["parameters"]}
    assert set(parameters) == {
        "fields",
        "frame_id",
        "timestamp_ns",
        "intensity_scale",
        "ring_method",
        "format",
        "min_scores",
    }
    assert all(p["in"] == "query" and not p["required"] and p["description"] for p in parameters.values())
    assert parameters["intensity_scale"]["schema"]["exclusiveMinimum"] == 0
    assert parameters["format"]["schema"]["enum"] == ["json", "png"]
    # a fields or min_scores value that does not parse is a 400, and the description says so
    assert "min_scores" in operation["responses"]["400"]["description"]
    assert "text/plain" in operation["responses"]["431"]["content"]  # answered before the app
    # the JSON body's schema holds what the decoder holds: an id's length, int64 time, at least one row
    body = content["application/json"]["schema"]["properties"]
    assert body["frame_id"]["anyOf"][0]["maxLength"] == 256
    assert body["timestamp_ns"]["anyOf"][0]["exclusiveMaximum"] == 2**63
    assert body["points"]["minItems"] == 1
    # The model routes' answer is typed, and no route lists FastAPI's own 422 shape, which this app never
    # writes (the model routes' only parameter, a path string, cannot fail validation).
    model_route = spec["paths"]["/v2/models/{name}"]["get"]["responses"]
    assert model_route["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/ModelMetadataOut")
    assert (
        "422" not in model_route and "422" not in spec["paths"]["/v2/models/{name}/ready"]["get"]["responses"]
    )
    assert "HTTPValidationError" not in json.dumps(spec)
    # this server has no API keys: no operation needs one (the document said every detect did)
    assert all("security" not in op for ops in spec["paths"].values() for op in ops.values())
    assert httpx.get(f"{server}/docs").status_code == 200


def test_a_parameter_that_can_fail_validation_documents_the_error_shape_this_app_answers() -> None:
    """FastAPI's own 422 (HTTPValidationError) is never what this app writes: where a parameter can fail
    validation the document names ErrorOut, and where none can (a plain path string) no 422 is listed."""
    fastapi_422 = {
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/HTTPValidationError"}}}
    }
    query = {"parameters": [{"in": "query", "name": "n", "schema": {"type": "integer"}}], "responses": {}}
    query["responses"]["422"] = json.loads(json.dumps(fastapi_422))
    _mend_validation_answer(query)
    assert query["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorOut")
    path = {"parameters": [{"in": "path", "name": "name", "schema": {"type": "string", "title": "Name"}}]}
    path["responses"] = {"422": json.loads(json.dumps(fastapi_422))}
    _mend_validation_answer(path)
    assert "422" not in path["responses"]


def test_openapi_security_is_the_settings(tiny_model_path: Path) -> None:
    """The bearer key is documented where the server asks for it: with keys, on detect, the model routes
    and /metrics, and not on /metrics when metrics_open serves it to anyone."""
    for open_metrics in (False, True):
        settings = ServiceSettings(model=tiny_model_path, api_keys="k-1", metrics_open=open_metrics)
        spec = create_app(settings).openapi()
        detect = spec["paths"]["/v1/detect"]["post"]
        scheme = next(iter(detect["security"][0]))
        assert spec["components"]["securitySchemes"][scheme]["scheme"] == "bearer"
        assert "security" in spec["paths"]["/v2/models/{name}"]["get"]
        assert ("security" in spec["paths"]["/metrics"]["get"]) is not open_metrics


def test_routing_errors_answer_the_error_shape(server: str) -> None:
    response = httpx.get(f"{server}/v1/detections")
    assert response.status_code == 404 and error_of(response)["type"] == "not_found"
    response = httpx.get(f"{server}/v2/models/pointpillars")
    assert response.status_code == 404 and "'lasernet'" in error_of(response)["message"]
    response = httpx.get(f"{server}/v1/detect")
    assert response.status_code == 405 and error_of(response)["type"] == "method_not_allowed"
    assert response.headers["allow"] == "POST"


@pytest.mark.kitti
@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_posts_a_sweep_file(server: str, tmp_path: Path, small_bytes: bytes) -> None:
    path = tmp_path / "sweep.bin"
    path.write_bytes(small_bytes)

    def curl(*args: str) -> tuple[int, str]:
        done = subprocess.run(
            ["curl", "-sS", "-o", "-", "-w", "\n%{http_code}", *args],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 0, done.stderr
        body, _, status = done.stdout.rpartition("\n")
        return int(status), body

    status, body = curl(
        "--data-binary", f"@{path}", "-H", "Content-Type: application/octet-stream",
        f"{server}/v1/detect?frame_id=curl-1",
    )  # fmt: skip
    assert status == 200, body
    answer = json.loads(body)
    assert answer["frame_id"] == "curl-1"
    assert answer["detections"] == post(server, small_bytes).json()["detections"]
    # curl's default Content-Type is a form: refused with the fix in the message.
    status, body = curl("--data-binary", f"@{path}", f"{server}/v1/detect")
    assert status == 415 and "--data-binary" in json.loads(body)["error"]["message"]


def test_score_floors_of_the_server_and_of_the_request_answer_only_what_reaches_them(
    tiny_model_path: Path,
) -> None:
    """Per-class score floors, the server's (class_min_scores) or a request's (?min_scores=CLASS:SCORE,...),
    answer the plain detections of each class at or above its floor, and model.min_scores says which floors
    were in effect; a request raises the server's floors, never lowers them."""
    from model_export.data.simulator import simulate_frame
    from service.detector import DetectorSettings
    from tests.model_fixtures import median_floors

    sweep = Sweep(points=simulate_frame(3).sweep.points)
    body = np.ascontiguousarray(sweep.points, dtype="<f4").tobytes()
    plain_model = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    plain = plain_model.detect(sweep).detections
    floors = median_floors(plain)
    in_effect = {c: f for c, f in floors.items() if f}  # a floor of 0 is none
    kept = [(d.label, d.score) for d in plain if d.score >= floors[d.label]]
    assert 0 < len(kept) < len(plain)

    def assert_kept(answer: dict, expected: list) -> None:
        assert_documented_answer(answer)
        assert [d["label"] for d in answer["detections"]] == [label for label, _ in expected]
        assert [d["score"] for d in answer["detections"]] == pytest.approx(
            [s for _, s in expected], rel=1e-12
        )

    request_floors = ",".join(f"{c}:{f!r}" for c, f in floors.items())
    with running_server(create_app(engine=make_engine(plain_model))) as url:
        answer = post(url, body, params={"min_scores": request_floors}).json()
        assert answer["model"]["min_scores"] == in_effect
        assert_kept(answer, kept)
        assert post(url, body).json()["model"]["min_scores"] == {}  # the next request: no floor
    overrides = ("class_min_scores=" + json.dumps(list(floors.values())),)
    floored = Detector(
        tiny_model_path, settings=DetectorSettings(warmup=False, postprocess_overrides=overrides)
    )
    with running_server(create_app(engine=make_engine(floored))) as url:
        answer = post(url, body).json()
        assert answer["model"]["min_scores"] == in_effect
        # the overrides as given, in the answer and in the model's document (gRPC's GetModel had them,
        # REST's document did not)
        document = httpx.get(f"{url}/v2/models/lasernet").json()
        assert (
            answer["model"]["postprocess_overrides"] == document["postprocess_overrides"] == list(overrides)
        )
        assert_kept(answer, kept)
        lower = ",".join(f"{c}:0" for c in floors)  # cannot lower the server's floors
        assert_kept(post(url, body, params={"min_scores": lower}).json(), kept)
        top = max(kept, key=lambda item: item[1])
        higher = post(url, body, params={"min_scores": f"{top[0]}:{top[1]!r}"}).json()
        assert higher["model"]["min_scores"] == {**in_effect, top[0]: top[1]}
        assert_kept(higher, [k for k in kept if k[0] != top[0] or k[1] >= top[1]])


def test_answers_carry_the_heading_periods_the_model_records(tmp_path: Path) -> None:
    """A model trained with corner symmetry knows some headings modulo 90° or 180°: every answer, over both
    transports, and the model metadata say so per class, so a tracker compares headings modulo them."""
    import grpc

    from model_export.data.simulator import simulate_frame
    from service.detector import DetectorSettings
    from service.protos import detector_pb2, detector_pb2_grpc
    from tests.model_fixtures import export_tiny
    from tests.service.grpc_helpers import ready_engine, serving, target

    model = Detector(
        export_tiny(tmp_path / "turns.onnx", heading_symmetry=(1, 4, 2)),
        settings=DetectorSettings(warmup=False),
    )
    periods = {"vehicle": 2 * math.pi, "pedestrian": math.pi / 2, "bike": math.pi}
    assert model.metadata.heading_periods == pytest.approx(periods)
    data = np.ascontiguousarray(simulate_frame(3).sweep.points, dtype="<f4").tobytes()
    with running_server(create_app(engine=make_engine(model))) as url:
        answer = post(url, data).json()
        assert answer["model"]["heading_period_rad"] == pytest.approx(periods)
        assert httpx.get(f"{url}/v2/models/lasernet").json()["heading_period_rad"] == pytest.approx(periods)
    with serving(ready_engine(model)) as server, grpc.insecure_channel(target(server)) as channel:
        response = detector_pb2_grpc.DetectorStub(channel).Detect(
            detector_pb2.DetectRequest(points=data), timeout=30
        )
    assert dict(response.model.heading_period_rad) == pytest.approx(periods)


def test_a_surround_server_says_so_and_answers_boxes_all_around(tiny_model_path: Path) -> None:
    """A server whose Detector detects all around (LASERNET_SURROUND) answers model.surround = true with
    that Detector's detections, behind the sensor too; its model metadata says so."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame
    from service.detector import DetectorSettings

    model = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    sweep = Sweep(points=simulate_frame(11, fov="full", stats=builtin_stats()).sweep.points)
    with running_server(create_app(engine=make_engine(model))) as url:
        response = post(url, np.ascontiguousarray(sweep.points, dtype="<f4").tobytes())
        metadata = httpx.get(f"{url}/v2/models/lasernet").json()
    assert response.status_code == 200, response.text
    answer = response.json()
    assert_documented_answer(answer)
    assert answer["model"]["surround"] is True and metadata["surround"] is True
    assert metadata["view"] == "full" and metadata["image"]["fov"] == "front"  # a front model all around
    expected = model.detect(sweep).detections
    assert any(d.center[0] < -5 for d in expected), "surround should find boxes behind, or this test is void"
    assert [d["center"] for d in answer["detections"]] == [list(d.center) for d in expected]


def test_a_flip_averaging_server_says_so_and_detects_with_it(
    flip_tiny_model_path: Path, builtin_sweep
) -> None:
    """A server whose Detector flip-averages answers model.flip_average = true, with that Detector's
    detections."""
    from service.detector import DetectorSettings

    model = Detector(flip_tiny_model_path, settings=DetectorSettings(warmup=False, flip_average=True))
    sweep = Sweep(points=builtin_sweep.points)  # the flip tiny model finds tens of boxes in it
    with running_server(create_app(engine=make_engine(model))) as url:
        response = post(url, np.ascontiguousarray(sweep.points, dtype="<f4").tobytes())
    assert response.status_code == 200, response.text
    answer = response.json()
    assert_documented_answer(answer)
    assert answer["model"]["flip_average"] is True and answer["model"]["min_scores"] == {}
    expected = model.detect(sweep).detections
    assert expected, "the tiny model should find something in this sweep, or this test is void"
    assert [d["score"] for d in answer["detections"]] == pytest.approx([d.score for d in expected], rel=1e-6)
