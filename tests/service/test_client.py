"""The client library (service/client.py) against real gRPC servers on loopback over the tiny model:
unary detect from every input kind, stream order and pacing, API keys, message-size limits, TLS, the
error codes a caller handles, readiness, and the bookkeeping of a stream that breaks."""

from __future__ import annotations

import logging
import math
import queue
import re
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import pytest

from service.client import (
    ClientError,
    DetectorClient,
    StreamBrokenError,
    corners_of,
    detections_of,
    request_from_sweep,
    response_to_dict,
    stream_sweeps,
)
from service.detection import Detection
from service.detector import Detector, DetectorSettings
from service.engine import DetectionEngine
from service.errors import LaserNetError
from service.protos import detector_pb2 as pb
from service.sweep import Sweep, read_sweep
from tests.service.grpc_helpers import (
    WAIT_S,
    FreezingProxy,
    GatedEngine,
    make_certificates,
    ready_engine,
    service_settings,
    serving,
    sweep_bytes,
    target,
    unused_port,
    wait_until,
)


@pytest.fixture(scope="module")
def detector(tiny_model_path: Path) -> Detector:
    return Detector(tiny_model_path, settings=DetectorSettings(warmup=False))


@pytest.fixture(scope="module")
def kitti_sweep(kitti_bins: list[Path]) -> Sweep:
    return read_sweep(kitti_bins[0])


@pytest.fixture(scope="module")
def server(detector: Detector):
    with serving(ready_engine(detector, stream_policy="queue")) as running:
        yield running


@pytest.fixture
def client(server) -> DetectorClient:
    with DetectorClient(target(server), timeout_s=WAIT_S) as c:
        yield c


def close(a: list[float], b: list[float]) -> bool:
    return bool(np.allclose(a, b, rtol=1e-5, atol=1e-5))


# ------------------------------------------------------------------------------------------- requests


def test_request_packs_a_kitti_sweep_as_the_bin_file_bytes(
    kitti_bins: list[Path], kitti_sweep: Sweep
) -> None:
    request = request_from_sweep(kitti_sweep, "000000", 17)
    assert request.points == kitti_bins[0].read_bytes()
    assert list(request.fields) == []  # the proto's default layout x,y,z,intensity
    assert (request.frame_id, request.timestamp_ns) == ("000000", 17)


def test_request_carries_the_ring_as_a_fifth_column(simulated_sweep: Sweep) -> None:
    ring = (np.arange(simulated_sweep.num_points) % 64).astype(np.int16)
    request = request_from_sweep(Sweep(simulated_sweep.points, ring))
    assert list(request.fields) == ["x", "y", "z", "intensity", "ring"]
    rows = np.frombuffer(request.points, dtype="<f4").reshape(-1, 5)
    np.testing.assert_array_equal(rows[:, :4], simulated_sweep.points)
    np.testing.assert_array_equal(rows[:, 4], ring)


def test_request_refuses_what_it_cannot_pack(simulated_sweep: Sweep) -> None:
    with pytest.raises(ValueError, match="columns"):
        request_from_sweep(np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="intensity_scale"):
        request_from_sweep(simulated_sweep, intensity_scale=255.0)
    with pytest.raises(ValueError, match="ring_method"):
        request_from_sweep(simulated_sweep, ring_method="magic")
    # the proto's float: 1e-46 became 0.0, which the server reads as "not set" (1), where REST refuses it
    for scale in (1e-46, 1e39):
        with pytest.raises(ValueError, match="beyond what DetectRequest's float carries"):
            request_from_sweep(np.zeros((10, 4), np.float32), intensity_scale=scale)
    assert request_from_sweep(np.zeros((10, 4), np.float32), intensity_scale=255.0).intensity_scale == 255.0


# ------------------------------------------------------------------------------------------- detect


def test_detect_answers_what_the_detector_finds_in_every_input_kind(
    client: DetectorClient, detector: Detector, kitti_bins: list[Path], kitti_sweep: Sweep
) -> None:
    expected = [d.to_dict() for d in detector.detect(kitti_sweep).detections]
    assert expected, "the tiny model should find something in a real sweep"
    as_bytes = kitti_bins[0].read_bytes()
    as_array = np.frombuffer(as_bytes, dtype="<f4").reshape(-1, 4)
    for i, sweep in enumerate((kitti_sweep, as_bytes, as_array)):
        response = client.detect(sweep, frame_id=f"f{i}", timestamp_ns=1_000 + i)
        assert response.status == pb.FRAME_STATUS_OK
        assert (response.frame_id, response.timestamp_ns) == (f"f{i}", 1_000 + i)
        assert response.num_points == kitti_sweep.num_points
        answer = response_to_dict(response)
        assert answer["model"]["name"] == detector.metadata.model_name
        assert answer["model"]["score"] == "alpha / (2 sigma)"
        got = answer["detections"]
        assert len(got) == len(expected)
        for g, e in zip(got, expected, strict=True):
            # The REST answer's field names, with the same values (float32 on the wire).
            assert g.keys() == e.keys()
            assert g["label"] == e["label"] and g["component"] == e["component"]
            assert g["num_points"] == e["num_points"]
            for key in ("score", "probability", "z", "heading", "sigma", "variance"):
                assert close([g[key]], [e[key]]), key
            assert close(g["center"], e["center"]) and close(g["size"], e["size"])
            assert close(np.ravel(g["corners"]), np.ravel(e["corners"]))


@pytest.mark.kitti
def test_an_answer_reads_as_the_librarys_detections_and_a_corner_array(
    client: DetectorClient, detector: Detector, kitti_sweep: Sweep
) -> None:
    expected = detector.detect(kitti_sweep).detections
    response = client.detect(kitti_sweep)
    got = detections_of(response)
    assert len(got) == len(expected) > 0 and all(isinstance(d, Detection) for d in got)
    for g, e in zip(got, expected, strict=True):
        assert (g.label, g.component, g.num_points) == (e.label, e.component, e.num_points)
        for name in ("score", "probability", "z", "heading", "sigma", "variance"):
            assert close([getattr(g, name)], [getattr(e, name)]), name
        assert (
            close(g.center, e.center)
            and close(g.size, e.size)
            and close(np.ravel(g.corners), np.ravel(e.corners))
        )
    corners = corners_of(response)
    assert corners.dtype == np.float32 and corners.shape == (len(expected), 4, 2)
    np.testing.assert_array_equal(corners, np.array([d.corners for d in got], dtype=np.float32))
    empty = pb.DetectResponse(status=pb.FRAME_STATUS_DROPPED)
    assert detections_of(empty) == () and corners_of(empty).shape == (0, 4, 2)


def test_score_floors_travel_with_the_request(
    client: DetectorClient, detector: Detector, simulated_sweep: Sweep
) -> None:
    """detect(min_scores=...) sends the floors: the answer is the Detector's with them, and says so; a
    class the model lacks is the server's INVALID_ARGUMENT."""
    from tests.model_fixtures import median_floors

    floors = median_floors(detector.detect(simulated_sweep).detections)
    request = request_from_sweep(simulated_sweep, "f", min_scores=floors)
    assert dict(request.min_scores) == floors
    expected = detector.detect(simulated_sweep, min_scores=floors)
    answer = response_to_dict(client.detect(simulated_sweep, min_scores=floors))
    assert answer["model"]["min_scores"] == expected.score_floors != {}
    assert [d["label"] for d in answer["detections"]] == [d.label for d in expected.detections]
    assert close([d["score"] for d in answer["detections"]], [d.score for d in expected.detections])
    with pytest.raises(ClientError) as info:
        client.detect(simulated_sweep, min_scores={"car": 1.0})
    assert info.value.code is grpc.StatusCode.INVALID_ARGUMENT and "no class 'car'" in info.value.details


def test_invalid_sweep_is_invalid_argument_with_the_servers_message(client: DetectorClient) -> None:
    with pytest.raises(ClientError) as info:
        client.detect(b"\x00" * 18)  # not a whole number of 16-byte rows
    assert info.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert "18" in info.value.details  # the server says what is wrong with the length
    assert isinstance(info.value, LaserNetError)
    assert info.value.target == client.target


def test_deadline_exceeded_names_the_timeout(client: DetectorClient, simulated_sweep: Sweep) -> None:
    with pytest.raises(ClientError) as info:
        client.detect(simulated_sweep, timeout_s=1e-4)
    assert info.value.code is grpc.StatusCode.DEADLINE_EXCEEDED
    assert client.target in str(info.value)
    # A call's own timeout is checked as the client's is (-1 reported "no answer within -1 s").
    # 7.5e9 s overflowed gRPC's int64-nanosecond deadline: every call failed at once, wait_ready hung
    for bad in (0, -1, math.inf, math.nan, True, 7.5e9):
        with pytest.raises(ValueError, match=r"timeout_s must be a number of seconds in \(0, 1e\+09\]"):
            client.detect(simulated_sweep, timeout_s=bad)
    with pytest.raises(ValueError, match="timeout_s"):
        client.wait_ready(timeout_s=1e10)
    with pytest.raises(ValueError, match="timeout_s"):
        client.health(timeout_s=0)
    with pytest.raises(ValueError, match="timeout_s"):
        client.wait_ready(timeout_s=-1)


def test_a_caller_slower_than_the_rate_holds_the_stream_back_not_every_sweep_in_memory(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    """Frames sent and not yet yielded keep their sweeps: a caller slower than the sensor had them all
    held (776 MiB after 40 answers at 100 Hz). max_pending bounds them; the sender waits for the caller."""
    taken = 0
    small = Sweep(simulated_sweep.points[:2000])  # detected well within the caller's 0.1 s

    def frames() -> Iterator[tuple[str, int, Sweep]]:
        nonlocal taken
        for i in range(15):
            taken += 1
            yield str(i), i, small

    ahead = []
    for result in stream_sweeps(client, frames(), rate_hz=None, max_pending=3):
        ahead.append(taken - (result.seq + 1))  # taken from the caller's frames and not yet yielded
        time.sleep(0.1)
    assert len(ahead) == 15  # every frame answered, in turn
    # the pending three, one in the outbox and one being packed
    assert max(ahead) <= 3 + 2, ahead
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="max_pending must be an integer"):
            next(stream_sweeps(client, frames(), max_pending=bad))


def test_bad_request_options_are_refused_before_a_stream_opens(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    """A typo in ring_method or min_scores failed every frame of a drive as "not sent" (a list for
    min_scores: an AttributeError after the stream opened); now the call raises before a frame is taken."""
    taken = []

    def frames() -> Iterator[tuple[str, int, Sweep]]:
        taken.append(1)
        yield "a", 0, simulated_sweep

    for options, error, message in (
        ({"ring_method": "Field"}, ValueError, "ring_method must be one of auto, field, order, geometry"),
        (
            {"min_scores": {"vehicle": "high"}},
            TypeError,
            r"min_scores\['vehicle'\] must be a number, got str",
        ),
        ({"min_scores": [("vehicle", 0.3)]}, TypeError, "min_scores must be a mapping of class name"),
        ({"min_scores": {"vehicle": math.nan}}, ValueError, "must be a finite number"),
        ({"min_scores": {1: 0.3}}, TypeError, "class names must be str"),
    ):
        with pytest.raises(error, match=message):
            next(stream_sweeps(client, frames(), **options))
        with pytest.raises(error, match=message):
            request_from_sweep(simulated_sweep, "a", **options)
    assert taken == []
    assert dict(
        request_from_sweep(simulated_sweep, "a", min_scores={"vehicle": np.float32(0.5)}).min_scores
    ) == {"vehicle": 0.5}


def test_stream_sweeps_takes_the_per_request_options_detect_takes(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    """A 0-255 sensor's raw rows, and rows with the ring first: detect() took intensity_scale and fields,
    the streaming helper did not (every frame refused, pointed at an option it lacked)."""
    ring = np.zeros(simulated_sweep.num_points, np.float32)  # not its lasers: auto leaves it for the order
    raw = np.column_stack([simulated_sweep.points, ring]).astype(np.float32)
    scaled = raw * np.float32([1, 1, 1, 255, 1])
    ring_first = np.ascontiguousarray(raw[:, [4, 0, 1, 2, 3]])
    fields = ("ring", "x", "y", "z", "intensity")
    expected = response_to_dict(client.detect(raw))["detections"]
    for sweep, options in ((scaled, {"intensity_scale": 255}), (ring_first, {"fields": fields})):
        assert response_to_dict(client.detect(sweep, **options))["detections"] == expected
        (result,) = stream_sweeps(client, [("a", 0, sweep)], rate_hz=None, **options)
        assert result.status == "OK" and response_to_dict(result.response)["detections"] == expected
    for options, error in (
        ({"intensity_scale": 0}, "intensity_scale must be"),
        ({"fields": ("x", "y")}, "z"),
    ):
        with pytest.raises((ValueError, LaserNetError), match=error):
            next(stream_sweeps(client, [("a", 0, raw)], **options))


def test_client_errors_pickle_and_copy_whole() -> None:
    """A client in a process pool's worker raised errors the pool could not unpickle (their __init__
    takes more than the message): the pool died "terminated abruptly" instead of raising them."""
    import concurrent.futures
    import copy
    import pickle

    from service.client import SentFrame

    error = ClientError(
        grpc.StatusCode.RESOURCE_EXHAUSTED, "busy", "h:1", error_type="overloaded", retry_after_s=0.5
    )
    late: concurrent.futures.Future = concurrent.futures.Future()
    broken = StreamBrokenError(
        grpc.StatusCode.UNAVAILABLE,
        "gone",
        "h:1",
        answered=3,
        unanswered=(SentFrame(3, "f3", 30, 1.0),),
        unsent=(("f4", 40, None),),
        late=late,
        request_id="r",
    )
    for original in (error, broken):
        for twin in (pickle.loads(pickle.dumps(original)), copy.copy(original)):
            assert type(twin) is type(original) and str(twin) == str(original)
            assert (twin.code, twin.details, twin.target) == (
                original.code,
                original.details,
                original.target,
            )
            assert (twin.error_type, twin.retry_after_s, twin.retryable) == (
                original.error_type, original.retry_after_s, original.retryable
            )  # fmt: skip
    twin = pickle.loads(pickle.dumps(broken))
    assert (twin.answered, twin.unanswered, twin.unsent, twin.request_id) == (
        3,
        broken.unanswered,
        broken.unsent,
        "r",
    )
    assert twin.late is None and copy.copy(broken).late is late  # the Future is this process's stream's


def test_the_servers_own_deadline_exceeded_is_not_reported_as_the_clients_timeout(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    """The server gives up on a call its request_timeout_s has passed for (1 µs: before the message is
    read, or before its detection can start): the error is its DEADLINE_EXCEEDED with its reason, not
    "no answer within" the client's far longer timeout."""
    engine = ready_engine(detector, request_timeout_s=1e-6)
    with serving(engine) as server, DetectorClient(target(server), timeout_s=WAIT_S) as client:
        with pytest.raises(ClientError) as info:
            client.detect(simulated_sweep)
    error = info.value
    assert error.code is grpc.StatusCode.DEADLINE_EXCEEDED
    assert error.error_type in ("client_timeout", "deadline_exceeded")
    assert re.search(r"did not arrive within request_timeout_s|past its deadline", str(error)), str(error)
    assert "no answer" not in str(error) and f"{WAIT_S:g} s" not in str(error)


def test_a_closed_client_raises_client_error_cancelled_for_every_call(server, simulated_sweep: Sweep) -> None:
    closed = DetectorClient(target(server))
    closed.close()
    for call in (
        lambda: closed.detect(simulated_sweep),
        closed.model,
        closed.health,
        lambda: closed.wait_ready(1.0),
        lambda: list(stream_sweeps(closed, [("a", 0, simulated_sweep)])),
        lambda: list(closed.stream([request_from_sweep(simulated_sweep)])),  # gRPC's ValueError before
    ):
        with pytest.raises(ClientError) as info:
            call()
        assert info.value.code is grpc.StatusCode.CANCELLED and "was closed" in str(info.value)


def test_an_unsendable_timestamp_is_that_frames_problem_not_the_streams(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    for bad in (math.inf, -math.inf, math.nan, 2**63):
        with pytest.raises(ValueError, match="timestamp_ns"):
            request_from_sweep(simulated_sweep, "a", bad)  # type: ignore[arg-type]
    frames = [("a", 1, simulated_sweep), ("b", math.inf, simulated_sweep), ("c", 3, simulated_sweep)]
    answered = [(r.frame_id, r.status) for r in stream_sweeps(client, frames)]  # type: ignore[arg-type]
    assert answered == [("a", "OK"), ("b", "INVALID_ARGUMENT"), ("c", "OK")]
    # an id protobuf cannot hold (a file name's stray byte, as Path.stem gives it): that frame alone, where
    # building its refusal raised again and ended the stream
    frames = [("a", 1, simulated_sweep), ("b\udcff", 2, simulated_sweep), ("c", 3, simulated_sweep)]
    results = list(stream_sweeps(client, frames))
    assert [r.status for r in results] == ["OK", "INVALID_ARGUMENT", "OK"]
    assert results[1].local and "not sent" in results[1].response.message


def test_client_settings_grpc_cannot_use_are_refused_up_front() -> None:
    # gRPC refuses such metadata on every call, which wait_ready retried and reported as unreachable
    for key in ("sécret", "key\x00x", "key\t", "two\nlines", ""):
        with pytest.raises(ValueError, match="api_key must be a non-empty string of printable ASCII"):
            DetectorClient("127.0.0.1:1", api_key=key)
    # a key file read in binary mode, or a number: an AttributeError from inside the check before
    for key, kind in ((b"secret", "bytes"), (1234, "int")):
        with pytest.raises(TypeError, match=f"api_key must be a str, got {kind}"):
            DetectorClient("127.0.0.1:1", api_key=key)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"max_message_bytes must be in \[1024, 2\*\*31 - 1\]"):
        DetectorClient("127.0.0.1:1", max_message_bytes=2**31)
    # gRPC's keepalive is a C int of milliseconds: 3e6 s (pings "off") was an OverflowError
    bounds = r"keepalive_s must be a number of seconds in \[1, 2\.14748e\+06\]"
    for seconds in (3e6, 1e10, 0.5):
        with pytest.raises(ValueError, match=bounds):
            DetectorClient("127.0.0.1:1", keepalive_s=seconds)
    DetectorClient("127.0.0.1:1", keepalive_s=2_000_000).close()
    with pytest.raises(ValueError, match="points must be real numbers"):
        request_from_sweep(np.zeros((3, 4), dtype=complex))


def test_an_unknown_health_service_is_not_found_in_one_line(client: DetectorClient) -> None:
    """gRPC sends NOT_FOUND without details: the error names the code, not gRPC's debug dump."""
    with pytest.raises(ClientError) as info:
        client.health("no.such.Service")
    assert info.value.code is grpc.StatusCode.NOT_FOUND
    assert "\n" not in str(info.value) and "NOT_FOUND" in str(info.value)
    assert client.health() == "SERVING"
    # never registered later: waiting for it fails at once, naming the service, not after the timeout
    start = time.monotonic()
    with pytest.raises(ClientError, match=r"no health status for the service 'no\.such\.Service'") as info:
        client.wait_ready(WAIT_S, service="no.such.Service")
    assert info.value.code is grpc.StatusCode.NOT_FOUND and time.monotonic() - start < WAIT_S / 2
    client.wait_ready(WAIT_S, service="lasernet.v1.Detector")


# ------------------------------------------------------------------------------------------- limits


def test_client_refuses_a_request_over_its_message_limit_before_sending(server, simulated_sweep) -> None:
    size = request_from_sweep(simulated_sweep, "big").ByteSize()
    with DetectorClient(target(server), max_message_bytes=size - 1) as small:
        with pytest.raises(ClientError) as info:
            small.detect(simulated_sweep, frame_id="big")
    assert info.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "max_message_bytes" in str(info.value) and str(size) in str(info.value)
    with DetectorClient(target(server), max_message_bytes=size) as fits:
        assert fits.detect(simulated_sweep, frame_id="big").status == pb.FRAME_STATUS_OK


def test_default_limit_carries_a_360_degree_sweep_with_ring_beyond_grpcs_4_mib_default(
    client: DetectorClient, rng: np.random.Generator
) -> None:
    # 250,000 points with a ring column: 5 MB, over gRPC's own 4 MiB default, under 8 MiB.
    n = 250_000
    azimuth = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(3.0, 60.0, n)
    points = np.stack(
        [r * np.cos(azimuth), r * np.sin(azimuth), rng.uniform(-1.7, 1.0, n), rng.uniform(0, 1, n),
         rng.integers(0, 64, n)], axis=1,
    )  # fmt: skip
    assert request_from_sweep(points).ByteSize() > 4 << 20
    response = client.detect(points, ring_method="field")
    assert response.num_points == n and response.ring_method == "field"


def test_server_message_limit_is_reported_as_resource_exhausted(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    assert simulated_sweep.num_points * 16 > 256 << 10
    with serving(ready_engine(detector, grpc_max_message_bytes=256 << 10)) as small:
        with DetectorClient(target(small)) as c:
            with pytest.raises(ClientError) as info:
                c.detect(simulated_sweep)
    assert info.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert not info.value.retryable and info.value.error_type == ""  # too large: retrying cannot help


def test_errors_say_whether_a_retry_can_help(detector: Detector, simulated_sweep: Sweep) -> None:
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    with serving(engine) as server, DetectorClient(target(server)) as c:
        held = threading.Thread(target=c.detect, args=(simulated_sweep,))
        held.start()
        engine.wait_entered()
        with pytest.raises(ClientError) as overloaded:
            c.detect(simulated_sweep)
        engine.gate.set()
        held.join(WAIT_S)
        with pytest.raises(ClientError) as invalid:
            c.detect(b"\x01\x02\x03")
    assert overloaded.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert overloaded.value.error_type == "overloaded" and overloaded.value.retryable
    assert overloaded.value.retry_after_s == 1.0  # the server's pushback
    assert invalid.value.error_type == "invalid_argument" and not invalid.value.retryable
    with DetectorClient("127.0.0.1:1", timeout_s=2) as nowhere, pytest.raises(ClientError) as unreachable:
        nowhere.detect(simulated_sweep)
    assert unreachable.value.code is grpc.StatusCode.UNAVAILABLE and unreachable.value.retryable


def test_grpc_core_s_refusal_at_a_servers_call_limit_is_overload_and_retryable(
    simulated_sweep: Sweep,
) -> None:
    # A server whose every call gRPC counts is taken (a proxy's, another server's: a LaserNet server keeps
    # a call for health checks, its reflection bounded since 2026-12-25): gRPC core refuses the next call
    # itself, RESOURCE_EXHAUSTED without lasernet-error-type, as in a burst of calls a server is refusing.
    from concurrent import futures

    entered, release = threading.Event(), threading.Event()

    def hold(request: bytes, context: grpc.ServicerContext):
        entered.set()
        release.wait(WAIT_S)
        yield b""

    handlers = (
        grpc.method_handlers_generic_handler(
            "hold.Hold", {"Hold": grpc.unary_stream_rpc_method_handler(hold)}
        ),
        # the Detect path exists (gRPC looks a method up before it counts the call), never reached
        grpc.method_handlers_generic_handler(
            "lasernet.v1.Detector", {"Detect": grpc.unary_unary_rpc_method_handler(lambda r, c: b"")}
        ),
    )
    executor = futures.ThreadPoolExecutor(max_workers=2)
    server = grpc.server(executor, handlers=handlers, maximum_concurrent_rpcs=1)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            held = channel.unary_stream("/hold.Hold/Hold")(b"", timeout=WAIT_S)
            assert entered.wait(WAIT_S), "the held call did not begin"
            with DetectorClient(f"127.0.0.1:{port}") as c, pytest.raises(ClientError) as refused:
                c.detect(simulated_sweep)
            release.set()
            assert [bytes(m) for m in held] == [b""]  # the held call ends as it was to
    finally:
        release.set()
        server.stop(0).wait(WAIT_S)
        executor.shutdown(wait=False)
    assert refused.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED and refused.value.error_type == ""
    assert refused.value.details == "Concurrent RPC limit exceeded!"
    assert refused.value.retryable  # overload, unlike gRPC's other RESOURCE_EXHAUSTED (a message too large)


def test_a_client_with_retries_waits_out_an_overload_within_its_deadline_and_never_retries_bad_input(
    detector: Detector, simulated_sweep: Sweep, caplog: pytest.LogCaptureFixture
) -> None:
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    caplog.set_level(logging.INFO, logger="lasernet.client")
    caplog.set_level(logging.DEBUG, logger="lasernet.grpc")
    with (
        serving(engine) as server,
        DetectorClient(target(server)) as holder,
        DetectorClient(target(server), retries=3, timeout_s=WAIT_S) as patient,
        DetectorClient(target(server), retries=3, timeout_s=0.5) as hurried,
    ):
        held = threading.Thread(target=holder.detect, args=(simulated_sweep,))
        held.start()
        engine.wait_entered()
        start = time.monotonic()
        with pytest.raises(ClientError) as info:
            hurried.detect(simulated_sweep)  # the server asks 1 s between tries: 0.5 s leaves no room
        assert time.monotonic() - start < 0.45 and info.value.error_type == "overloaded"
        opener = threading.Timer(0.3, engine.gate.set)  # the slot frees while the patient one waits
        opener.start()
        start = time.monotonic()
        answer = patient.detect(simulated_sweep, frame_id="retried")
        took = time.monotonic() - start
        opener.join()
        held.join(WAIT_S)
        with pytest.raises(ClientError) as invalid:
            patient.detect(b"\x01\x02\x03")
    assert answer.status == pb.FRAME_STATUS_OK and answer.frame_id == "retried"
    assert took >= 0.95  # it waited the server's pushback, not its own shorter back-off
    assert invalid.value.error_type == "invalid_argument" and "attempts" not in str(invalid.value)

    def refused(outcome: str) -> float:
        labels = {"transport": "grpc", "method": "Detect", "outcome": outcome}
        return engine.metrics.registry.get_sample_value("lasernet_requests_total", labels) or 0.0

    assert (refused("overloaded"), refused("invalid_argument")) == (2, 1)  # bad input is sent once
    retries = [r.getMessage() for r in caplog.records if r.name == "lasernet.client"]
    assert len(retries) == 1 and "'retried'" in retries[0]
    assert re.search(r"overloaded; retry 1 of 3 in 1\.(0\d|1\d|20) s", retries[0]), retries[0]  # +0-20 %
    # both attempts of the one call under one request id, in the server's lines
    attempts = [
        r.getMessage() for r in caplog.records if r.name == "lasernet.grpc" and "'retried'" in r.getMessage()
    ]
    ids = {re.search(r"\[request ([^\]]+)\]", line).group(1) for line in attempts}
    assert len(attempts) == 2 and len(ids) == 1, attempts


def test_a_close_during_a_retrys_wait_ends_the_call_at_once(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    """close() from another thread: a call waiting out the server's pushback (1 s here, any the server
    asks in general) raised CANCELLED only once the wait was over."""
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    with serving(engine) as server, DetectorClient(target(server)) as holder:
        held = threading.Thread(target=holder.detect, args=(simulated_sweep,))
        held.start()
        engine.wait_entered()  # the only slot is held: the next call is refused, pushback 1 s
        patient = DetectorClient(target(server), retries=3, timeout_s=WAIT_S)
        threading.Timer(0.2, patient.close).start()
        start = time.monotonic()
        with pytest.raises(ClientError) as info:
            patient.detect(simulated_sweep)
        took = time.monotonic() - start
        engine.gate.set()
        held.join(WAIT_S)
    assert info.value.code is grpc.StatusCode.CANCELLED and "was closed" in str(info.value)
    assert took < 0.8, took


class _Refusal(grpc.RpcError):
    """A refusal as grpc raises it: a status code, details and trailing metadata."""

    def __init__(self, code: grpc.StatusCode, trailing: tuple[tuple[str, str], ...]) -> None:
        self._code, self._trailing = code, trailing

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return "refused"

    def trailing_metadata(self) -> tuple[tuple[str, str], ...]:
        return self._trailing


@pytest.mark.parametrize(
    ("pushback", "after_s", "refused"),
    [("1000", 1.0, False), ("0", 0.0, False), ("-1", None, True), ("abc", None, True), ("²", None, True),
     (None, None, False)],
)  # fmt: skip
def test_the_servers_pushback_reads_as_a_wait_or_as_do_not_retry(pushback, after_s, refused) -> None:
    """gRFC A6: a non-negative integer of milliseconds is the wait before a retry; anything else (negative,
    not a number, digits that are not ASCII) says not to retry; none leaves the client its own back-off."""
    trailing = (("lasernet-error-type", "overloaded"),) + (
        (("grpc-retry-pushback-ms", pushback),) if pushback else ()
    )
    with DetectorClient("127.0.0.1:1") as c:
        error = c._error(_Refusal(grpc.StatusCode.RESOURCE_EXHAUSTED, trailing))
    assert (error.retry_after_s, error.retry_refused) == (after_s, refused)
    assert error.retryable is not refused  # an overloaded server, unless it says not to retry


def test_a_client_with_retries_does_not_retry_a_server_whose_model_failed_to_load(tmp_path: Path) -> None:
    engine = DetectionEngine(service_settings(model=tmp_path / "gone.onnx"))
    with pytest.raises(LaserNetError):
        engine.load()
    with serving(engine) as server, DetectorClient(target(server), retries=5, timeout_s=WAIT_S) as c:
        start = time.monotonic()
        with pytest.raises(ClientError) as info:
            c.model()
        assert time.monotonic() - start < 0.5  # one attempt: no back-off
    error = info.value
    assert error.code is grpc.StatusCode.UNAVAILABLE and "failed to load" in str(error)
    assert error.retry_refused and not error.retryable and "attempts" not in str(error)


def test_a_client_with_retries_backs_off_from_an_unreachable_server_and_says_how_often_it_tried(
    simulated_sweep: Sweep,
) -> None:
    with unused_port() as port, DetectorClient(f"127.0.0.1:{port}", retries=2, timeout_s=WAIT_S) as c:
        start = time.monotonic()
        with pytest.raises(ClientError) as info:
            c.detect(simulated_sweep)
        took = time.monotonic() - start
    assert info.value.code is grpc.StatusCode.UNAVAILABLE and info.value.retryable
    assert "(the last of 3 attempts)" in str(info.value)
    assert 0.15 <= took < 3.0  # back-offs of 0.05-0.1 s and 0.1-0.2 s, no server pushback to wait


# ------------------------------------------------------------------------------------------- streams


def test_stream_answers_in_order_and_keeps_going_after_a_bad_frame(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    good = simulated_sweep.points.astype("<f4").tobytes()
    requests = [
        pb.DetectRequest(frame_id=f"s{i}", timestamp_ns=10 * i, points=good if i != 2 else b"\x01\x02")
        for i in range(5)
    ]
    responses = list(client.stream(requests))
    assert [r.frame_id for r in responses] == [f"s{i}" for i in range(5)]
    assert [r.timestamp_ns for r in responses] == [10 * i for i in range(5)]
    assert [r.status for r in responses] == [pb.FRAME_STATUS_OK] * 2 + [pb.FRAME_STATUS_INVALID_ARGUMENT] + [
        pb.FRAME_STATUS_OK
    ] * 2
    assert responses[2].message


def test_a_stream_whose_requests_raise_answers_what_they_gave_then_raises_their_error(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    """gRPC cancels a call whose request iterator raises: the answers were lost, and the caller's error
    came as "UNKNOWN: Exception iterating requests!" from the server."""
    good = simulated_sweep.points.astype("<f4").tobytes()

    def requests():
        yield pb.DetectRequest(frame_id="a", points=good)
        yield pb.DetectRequest(frame_id="b", points=good)
        raise ValueError("the sensor broke")

    answers = []
    with pytest.raises(ValueError, match="the sensor broke"):
        for response in client.stream(requests()):
            answers.append(response.frame_id)
    assert answers == ["a", "b"]


def test_stream_sweeps_paces_on_the_monotonic_clock_and_measures_round_trips(
    detector: Detector, rng: np.random.Generator
) -> None:
    # Small sweeps (32 kB): a 2 MB one needs HTTP/2 window updates from a busy server in between, and on a
    # loaded machine those, not the client's schedule, would set the pace.
    sweeps = [sweep_bytes(rng, 2000) for _ in range(3)]
    rate = 20.0
    frames = [(f"p{i}", i, sweeps[i % len(sweeps)]) for i in range(8)]
    # drop-oldest: the server takes every frame off the stream at once, so gRPC's flow control never
    # holds a send back and the timing is the client's alone.
    with serving(ready_engine(detector, stream_policy="drop-oldest")) as dropping:
        with DetectorClient(target(dropping)) as client:
            before = time.monotonic()
            results = list(stream_sweeps(client, iter(frames), rate_hz=rate))
            after = time.monotonic()
    assert [r.frame_id for r in results] == [f for f, _, _ in frames]
    assert [r.seq for r in results] == list(range(8))
    assert results[0].ok and results[-1].ok  # the first and the newest are never dropped
    assert {r.status for r in results} <= {"OK", "DROPPED"}
    sent = np.array([r.sent_at for r in results])
    # Frame k is due at start + k/rate (start: when the stream began, after `before`). It never leaves
    # early, and being late once (a loaded machine) does not shift the frames after it: no drift.
    late = sent - before - np.arange(8) / rate
    assert late.min() >= 0.0
    assert np.median(late) < 0.03 and late.max() < 0.25
    for r in results:
        assert 0 < r.latency_ms < 1e3 * (after - before)
        if r.ok:
            assert r.latency_ms >= r.response.timings.total_ms  # the round trip includes the detection


def test_stream_sweeps_unpaced_sends_everything(client: DetectorClient, simulated_sweep: Sweep) -> None:
    results = list(stream_sweeps(client, ((f"u{i}", i, simulated_sweep) for i in range(4)), rate_hz=None))
    assert [r.frame_id for r in results] == ["u0", "u1", "u2", "u3"]


def test_a_streams_results_carry_its_request_id_and_the_servers_log_names_it(
    client: DetectorClient, simulated_sweep: Sweep, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="lasernet.grpc")
    frames = [(f"r{i}", i, simulated_sweep) for i in range(2)]
    first = list(stream_sweeps(client, iter(frames), rate_hz=None))
    again = list(stream_sweeps(client, iter(frames), rate_hz=None))
    ids = {r.request_id for r in first}
    assert len(ids) == 1 and re.fullmatch(r"[0-9a-f]{32}", next(iter(ids)))
    assert {r.request_id for r in again} != ids  # a new call, a new id
    (rid,) = ids
    logged = [r.getMessage() for r in caplog.records if r.name == "lasernet.grpc" and rid in r.getMessage()]
    assert [line.split("'")[1] for line in logged] == ["r0", "r1"], logged  # one line a frame, by frame id
    response = client.detect_request(request_from_sweep(simulated_sweep, "u", 0), request_id="unary-1")
    assert response.status == pb.FRAME_STATUS_OK
    for bad in ("two words", "a\nb", "é", "x" * 129):  # the server's rule, checked before sending
        with pytest.raises(ValueError, match="request_id must be"):
            client.detect_request(request_from_sweep(simulated_sweep, "u", 0), request_id=bad)


def test_a_stream_refused_for_overload_breaks_as_retryable_with_its_id(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    engine = ready_engine(detector, grpc_max_concurrent_rpcs=1)
    with serving(engine) as server, DetectorClient(target(server)) as c:
        held = threading.Event()

        def frames() -> Iterator[tuple[str, int, Sweep]]:
            yield ("h0", 0, simulated_sweep)
            held.wait(WAIT_S)  # keeps the only call open

        holder = stream_sweeps(c, frames(), rate_hz=None)
        assert next(holder).ok
        with pytest.raises(StreamBrokenError) as refused:
            list(stream_sweeps(c, iter([("r0", 0, simulated_sweep)]), rate_hz=None))
        held.set()
        list(holder)
    assert refused.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert refused.value.error_type == "overloaded" and refused.value.retryable
    # the server's pushback comes with the stream's refusal, as with a unary call's
    assert refused.value.retry_after_s == 1.0 and not refused.value.retry_refused
    assert re.fullmatch(r"[0-9a-f]{32}", refused.value.request_id)


def test_a_sweep_the_client_cannot_send_is_answered_in_its_turn_and_the_stream_goes_on(
    server, rng: np.random.Generator
) -> None:
    """Points of the wrong shape, or a request over the client's max_message_bytes, never reach the
    server: the frame is answered INVALID_ARGUMENT by the client, in order, and the frames after it are
    sent as before (as for a frame the server refuses)."""
    small = np.frombuffer(sweep_bytes(rng, 300), "<f4").reshape(-1, 4)  # 4.8 kB
    large = np.frombuffer(sweep_bytes(rng, 3000), "<f4").reshape(-1, 4)  # 48 kB
    frames = [
        ("a", 1, small),
        ("columns", 2, small[:, :3]),
        ("b", 3, small),
        ("size", 4, large),
        ("c", 5, small),
    ]
    with DetectorClient(target(server), max_message_bytes=16_384, timeout_s=WAIT_S) as limited:
        results = list(stream_sweeps(limited, iter(frames), rate_hz=None))
    assert [r.frame_id for r in results] == ["a", "columns", "b", "size", "c"]
    assert [r.seq for r in results] == [0, 1, 2, 3, 4]
    assert [r.status for r in results] == ["OK", "INVALID_ARGUMENT", "OK", "INVALID_ARGUMENT", "OK"]
    assert "not sent" in results[1].response.message and "3 columns" in results[1].response.message
    assert "max_message_bytes=16384" in results[3].response.message
    assert results[1].latency_ms == 0.0 and results[1].response.timestamp_ns == 2
    # The first frame refused, and the last: answered all the same, in their turn.
    with DetectorClient(target(server), timeout_s=WAIT_S) as plain:
        results = list(stream_sweeps(plain, iter([frames[1], frames[0], frames[1]]), rate_hz=None))
    assert [(r.frame_id, r.status) for r in results] == [
        ("columns", "INVALID_ARGUMENT"), ("a", "OK"), ("columns", "INVALID_ARGUMENT")
    ]  # fmt: skip


class _SlowTransport:
    """A StreamDetect whose transport takes each request ``write_s`` late and answers it OK (then, with
    ``fail_after``, breaks as UNAVAILABLE): the HTTP/2 window of a slow or frozen server, which a real
    loopback server does not hold steadily enough for the timing these tests need."""

    def __init__(self, write_s: float, fail_after: int | None = None) -> None:
        self.write_s, self.fail_after = write_s, fail_after

    def StreamDetect(self, requests, metadata=()):
        answers: queue.Queue = queue.Queue()

        def consume() -> None:
            for n, request in enumerate(requests, start=1):
                time.sleep(self.write_s)
                answers.put(pb.DetectResponse(frame_id=request.frame_id, status=pb.FRAME_STATUS_OK))
                if self.fail_after is not None and n >= self.fail_after:
                    answers.put("break")
                    return
            answers.put(None)

        threading.Thread(target=consume, daemon=True).start()

        class Call:
            def __iter__(self):
                while (answer := answers.get()) is not None:
                    if answer == "break":
                        raise _Unavailable()
                    yield answer

            def initial_metadata(self):
                return ()  # a server that echoes no request id (older than the key)

            def cancel(self) -> None:
                pass

        return Call()


class _Unavailable(grpc.RpcError):
    def code(self):
        return grpc.StatusCode.UNAVAILABLE

    def details(self):
        return "gone"


def test_a_refused_sweep_keeps_its_turn_behind_a_frame_the_transport_has_not_taken() -> None:
    good, bad = np.zeros((10, 4), np.float32), np.zeros((10, 3), np.float32)
    frames = [("f0", 0, good), ("f1", 1, good), ("f2", 2, bad), ("f3", 3, good)]
    with DetectorClient("127.0.0.1:1") as client:
        client._stub = _SlowTransport(write_s=0.3)
        stop = threading.Event()
        threading.Timer(0.15, stop.set).start()  # while f1 waits for the transport, f2 refused behind it
        results = list(stream_sweeps(client, iter(frames), rate_hz=None, stop=stop))
        assert [(r.frame_id, r.status, r.local) for r in results] == [
            ("f0", "OK", False), ("f1", "OK", False), ("f2", "INVALID_ARGUMENT", True)
        ]  # fmt: skip
        assert [r.seq for r in results] == [0, 1, 2]
        client._stub = _SlowTransport(write_s=0.3, fail_after=1)
        with pytest.raises(StreamBrokenError) as info:
            list(stream_sweeps(client, iter(frames), rate_hz=None))
        assert [item[0] for item in info.value.unsent] == ["f1", "f2"]  # in the order taken


class _EndsEarly:
    """A StreamDetect that answers ``answers`` requests and then ends OK, reading no more: another server
    or a proxy; ``lasernet serve`` never ends a stream OK before the client's end."""

    def __init__(self, answers: int) -> None:
        self.answers = answers

    def StreamDetect(self, requests, metadata=()):
        taken: queue.Queue = queue.Queue()
        count = self.answers

        def consume() -> None:  # gRPC's thread: the requests come from the client's sender
            for _ in range(count):
                taken.put(next(requests))

        threading.Thread(target=consume, daemon=True).start()

        class Call:
            def __iter__(self):
                for _ in range(count):
                    request = taken.get(timeout=10)
                    yield pb.DetectResponse(frame_id=request.frame_id, status=pb.FRAME_STATUS_OK)

            def initial_metadata(self):
                return ()

            def cancel(self) -> None:
                pass

        return Call()


def test_an_iterable_that_raised_before_the_break_raises_where_a_reconnect_draws_next() -> None:
    good = np.zeros((10, 4), np.float32)

    def sensor():
        yield ("f0", 0, good)
        yield ("f1", 1, good)
        raise RuntimeError("sensor failed")

    with DetectorClient("127.0.0.1:1") as client:
        client._stub = _SlowTransport(write_s=0.2, fail_after=1)
        with pytest.raises(StreamBrokenError) as info:
            list(stream_sweeps(client, sensor(), rate_hz=None))
    late = info.value.late
    assert late is not None and isinstance(late.exception(timeout=1), RuntimeError)
    assert "sensor failed" in str(late.exception())


def test_a_break_while_the_iterable_blocks_is_raised_within_a_second() -> None:
    """As the docstring says: the sender inside the caller's iterable was waited for twice, 1 s each, and
    the break came 2 s late (a replay's reconnect with it)."""
    good = np.zeros((10, 4), np.float32)
    release = threading.Event()

    def sensor():
        yield ("f0", 0, good)
        release.wait(10)  # a sensor with no sweep yet
        yield ("f1", 1, good)

    with DetectorClient("127.0.0.1:1") as client:
        client._stub = _SlowTransport(write_s=0.05, fail_after=1)
        start = time.monotonic()
        with pytest.raises(StreamBrokenError) as info:
            list(stream_sweeps(client, sensor(), rate_hz=None))
        took = time.monotonic() - start
        release.set()
    assert took < 1.5, f"the break came {took:.2f} s after the stream's start"
    assert info.value.late is not None and info.value.late.result(timeout=5)[0] == "f1"


def test_a_stream_the_server_ends_ok_before_the_clients_end_is_broken_not_done() -> None:
    """It returned normally with 3 results of 10 frames, and the replay counted nothing lost."""
    good = np.zeros((10, 4), np.float32)
    frames = [(f"f{i}", i, good) for i in range(10)]
    with DetectorClient("127.0.0.1:1") as client:
        client._stub = _EndsEarly(3)
        results = []
        with pytest.raises(StreamBrokenError) as info:
            for result in stream_sweeps(client, iter(frames), rate_hz=200.0):
                results.append(result.frame_id)
    assert results == ["f0", "f1", "f2"]
    assert info.value.code is grpc.StatusCode.UNAVAILABLE and "before this client's end" in info.value.details
    left = [item[0] for item in info.value.unsent] + ([] if info.value.late is None else ["(being read)"])
    assert left and all(name not in results for name in left)


def test_a_frame_taken_before_a_stop_is_sent_and_a_float_timestamp_does_not_end_the_stream() -> None:
    good, bad = np.zeros((10, 4), np.float32), np.zeros((10, 3), np.float32)
    with DetectorClient("127.0.0.1:1") as client:
        client._stub = _SlowTransport(write_s=0.0)
        taken: list[str] = []

        def sensor():
            for i in range(100):
                taken.append(f"f{i}")
                yield f"f{i}", i, good

        stop = threading.Event()
        threading.Timer(0.25, stop.set).start()
        results = list(stream_sweeps(client, sensor(), rate_hz=10.0, stop=stop))
        assert [r.frame_id for r in results] == taken  # the frame held for its send time went too
        frames = [("a", 1.7e18, good), ("b", 1.7e18, bad), ("c", 1.7e18, good)]  # time.time() * 1e9
        results = list(stream_sweeps(client, iter(frames), rate_hz=None))
        assert [r.status for r in results] == ["OK", "INVALID_ARGUMENT", "OK"]


def test_a_stream_stopped_by_its_event_answers_what_it_sent_and_ends_normally(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    stop = threading.Event()
    taken: list[int] = []

    def endless():
        for i in range(10_000):
            taken.append(i)
            yield f"e{i}", i, simulated_sweep

    results = []
    start = time.monotonic()
    for result in stream_sweeps(client, endless(), rate_hz=50.0, stop=stop):
        results.append(result)
        if len(results) == 3:
            stop.set()
    assert time.monotonic() - start < WAIT_S
    assert len(results) >= 3 and all(r.ok for r in results)
    assert [r.seq for r in results] == list(range(len(results)))
    # Nothing sent was left unanswered (no StreamBrokenError); at most the frame the sender held back.
    assert len(taken) - len(results) <= 1


def test_a_quiet_stream_that_pings_the_server_is_not_cut_off(server, simulated_sweep: Sweep) -> None:
    """A sensor that pauses: the client pings every keepalive_s of silence, which the server must take
    (at gRPC's defaults, 5 min between pings and 2 strikes, it answers the third with GOAWAY
    too_many_pings and the stream breaks)."""
    feed: queue.Queue = queue.Queue()

    def frames():
        while (item := feed.get()) is not None:
            yield item

    with DetectorClient(target(server), keepalive_s=2) as client:
        stream = stream_sweeps(client, frames(), rate_hz=None)
        feed.put(("before", 1, simulated_sweep))
        assert next(stream).ok
        time.sleep(8.0)  # four pings' worth of silence
        feed.put(("after", 2, simulated_sweep))
        feed.put(None)
        assert [r.status for r in stream] == ["OK"]


def test_a_frozen_server_breaks_the_stream_as_unavailable_instead_of_leaving_it_waiting(
    server, simulated_sweep: Sweep
) -> None:
    """No reset, no close, no answer (a server stopped with SIGSTOP, a link out of coverage): the
    client's keepalive ping goes unanswered and the stream breaks, retryable, with its frames accounted."""
    feed: queue.Queue = queue.Queue()

    def frames():
        while (item := feed.get()) is not None:
            yield item

    with (
        FreezingProxy(server.port) as proxy,
        DetectorClient(f"127.0.0.1:{proxy.port}", keepalive_s=1) as client,
    ):
        stream = stream_sweeps(client, frames(), rate_hz=None)
        feed.put(("before", 1, simulated_sweep))
        assert next(stream).ok
        proxy.freeze()
        feed.put(("during", 2, simulated_sweep))
        feed.put(None)  # the source ends (a break waits for the frame the sender is reading)
        start = time.monotonic()
        with pytest.raises(StreamBrokenError) as info:
            next(stream)
        elapsed = time.monotonic() - start
    assert info.value.code is grpc.StatusCode.UNAVAILABLE
    assert [f.frame_id for f in info.value.unanswered] == ["during"]
    assert elapsed < 6.0  # a ping after 1 s of silence, unanswered for 1 s more; without keepalive: never


def test_stream_sweeps_reraises_the_callers_error_after_the_answers(
    client: DetectorClient, simulated_sweep: Sweep
) -> None:
    def frames():
        yield "a", 1, simulated_sweep
        yield "b", 2, simulated_sweep
        raise RuntimeError("sensor unplugged")

    got = []
    with pytest.raises(RuntimeError, match="sensor unplugged"):
        for result in stream_sweeps(client, frames(), rate_hz=None):
            got.append(result.frame_id)
    assert got == ["a", "b"]


def test_broken_stream_accounts_for_every_frame(detector: Detector, simulated_sweep: Sweep) -> None:
    engine = GatedEngine(service_settings(stream_policy="queue"), detector=detector)
    engine.load()
    frames = [(f"b{i}", i, simulated_sweep) for i in range(12)]
    source = iter(frames)
    with serving(engine) as gated, DetectorClient(target(gated)) as c:
        stream = stream_sweeps(c, source, rate_hz=200.0)
        engine.gate.set()
        first = next(stream)
        engine.gate.clear()  # the next detection blocks: frames pile up in flight
        engine.wait_entered(2)
        gated.stop(0)
        engine.gate.set()
        with pytest.raises(StreamBrokenError) as info:
            list(stream)
    broken = info.value
    assert broken.code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)
    unanswered = [f.frame_id for f in broken.unanswered]
    unsent = [f for f, _, _ in broken.unsent]
    rest = [f for f, _, _ in source]
    assert broken.answered >= 1 and unanswered
    # Every frame is answered, unanswered, taken but unsent, or still in the caller's iterator: once each,
    # in order.
    ids = [first.frame_id] + [f"b{i}" for i in range(1, broken.answered)] + unanswered + unsent + rest
    assert ids == [f for f, _, _ in frames]


def test_a_frame_id_the_server_would_refuse_is_refused_by_the_client_and_the_stream_goes_on(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    """The server echoes at most 256 characters of an id: a longer one sent on a stream came back cut, read
    as an answer out of order, and ended the stream with the frames after it unsent."""
    ids = ["a" * 10, "b" * 300, "c" * 10]
    with serving(ready_engine(detector)) as server, DetectorClient(target(server)) as c:
        results = list(stream_sweeps(c, [(i, 1, simulated_sweep) for i in ids], rate_hz=None))
        assert [r.frame_id for r in results] == ids
        assert [r.ok for r in results] == [True, False, True]
        assert results[1].local and "300 characters, more than 256" in results[1].response.message
        with pytest.raises(LaserNetError, match="more than 256"):  # unary: the same rule, before sending
            c.detect(simulated_sweep, frame_id="b" * 300)
        assert c.detect(simulated_sweep, frame_id="b" * 256).frame_id == "b" * 256


def test_frames_a_draining_server_left_undetected_are_returned_to_be_sent_again_not_lost(
    detector: Detector, simulated_sweep: Sweep
) -> None:
    """A drain ends a stream with the server's own UNAVAILABLE after answering every frame it detected:
    the frames it read and left undetected (queued past the grace's first half) and those still on their
    way are not lost but unsent, in order, for the caller to send again (a busy server's refusal at the
    stream's open likewise: the replay had written them LOST)."""
    engine = GatedEngine(service_settings(stream_policy="queue", stream_queue_size=4), detector=detector)
    engine.load()
    frames = [(f"d{i}", i, simulated_sweep) for i in range(4)]
    with serving(engine) as server, DetectorClient(target(server)) as c, ThreadPoolExecutor(1) as pool:
        stream = stream_sweeps(c, iter(frames), rate_hz=None)
        first = pool.submit(next, stream)
        engine.wait_entered()  # d0 is detecting, the others queue behind it on the server
        wait_until(
            lambda: engine.metrics.waiting_frames._value.get() == 3, "the other frames to reach the server"
        )
        engine.begin_drain()
        server._servicer.end_streams(0.0)  # no queued frame may start any more
        engine.gate.set()
        assert first.result(WAIT_S).frame_id == "d0"
        with pytest.raises(StreamBrokenError) as info:
            next(stream)
    broken = info.value
    assert broken.code is grpc.StatusCode.UNAVAILABLE and broken.error_type == "unavailable"
    assert broken.retry_after_s == 1.0
    assert broken.unanswered == () and broken.returned == 3
    assert [f for f, _, _ in broken.unsent] == ["d1", "d2", "d3"]
    assert "3 sent frame(s) refused undetected, to be sent again" in str(broken)


# ------------------------------------------------------------------------------------------- keys, TLS


def test_api_key_travels_as_bearer_metadata(detector: Detector, simulated_sweep: Sweep) -> None:
    with serving(ready_engine(detector, api_keys="s3cret-key")) as locked:
        with DetectorClient(target(locked)) as anonymous:
            anonymous.wait_ready(WAIT_S)  # health stays open for probes
            with pytest.raises(ClientError) as info:
                anonymous.detect(simulated_sweep)
            assert info.value.code is grpc.StatusCode.UNAUTHENTICATED
        with DetectorClient(target(locked), api_key="wrong-key") as wrong:
            with pytest.raises(ClientError) as info:
                wrong.detect(simulated_sweep)
            assert info.value.code is grpc.StatusCode.UNAUTHENTICATED
            assert "wrong-key" not in str(info.value)
            with pytest.raises(ClientError) as info:
                wrong.model()
            assert info.value.code is grpc.StatusCode.UNAUTHENTICATED and not info.value.retryable
        with DetectorClient(target(locked), api_key="s3cret-key") as right:
            assert list(right.model().model.classes) == list(detector.metadata.class_names)
            assert right.detect(simulated_sweep).status == pb.FRAME_STATUS_OK
            results = list(stream_sweeps(right, [("k", 1, simulated_sweep)], rate_hz=None))
            assert results[0].ok


def test_mutual_tls(detector: Detector, simulated_sweep: Sweep, tmp_path: Path) -> None:
    certs = make_certificates(tmp_path)
    settings = service_settings(
        tls_cert_file=certs.server_cert, tls_key_file=certs.server_key, grpc_client_ca_file=certs.ca
    )
    engine = DetectionEngine(settings, detector=detector)
    engine.load()
    with serving(engine, settings) as secure:
        pem = {
            "root_certificates": certs.ca.read_bytes(),
            "client_certificate": certs.client_cert.read_bytes(),
            "client_key": certs.client_key.read_bytes(),
        }
        with DetectorClient(target(secure), **pem) as c:
            assert c.detect(simulated_sweep).status == pb.FRAME_STATUS_OK
        with DetectorClient(
            target(secure), root_certificates=pem["root_certificates"], timeout_s=3
        ) as no_cert:
            with pytest.raises(ClientError) as info:
                no_cert.detect(simulated_sweep)
            assert info.value.code is grpc.StatusCode.UNAVAILABLE
        with DetectorClient(target(secure), timeout_s=3) as plaintext:
            with pytest.raises(ClientError):
                plaintext.detect(simulated_sweep)
        # Waiting for a server whose certificate the client does not trust says so, not just "could not
        # connect" (gRPC's own reason, from a call that does not wait for the connection).
        (tmp_path / "other").mkdir()
        other = make_certificates(tmp_path / "other")
        with DetectorClient(target(secure), root_certificates=other.ca.read_bytes()) as untrusting:
            with pytest.raises(ClientError, match=r"could not connect: .*CERTIFICATE_VERIFY_FAILED"):
                untrusting.wait_ready(1.0)


# ------------------------------------------------------------------------------------------- readiness


def test_unreachable_server_fails_fast_naming_the_target(simulated_sweep: Sweep) -> None:
    with unused_port() as port:
        where = f"127.0.0.1:{port}"
        with DetectorClient(where) as c:
            start = time.monotonic()
            with pytest.raises(ClientError) as info:
                c.detect(simulated_sweep)
            assert time.monotonic() - start < 3.0
            assert info.value.code is grpc.StatusCode.UNAVAILABLE
            assert where in str(info.value)
            start = time.monotonic()
            with pytest.raises(ClientError) as info:
                c.wait_ready(0.5)
            assert 0.4 < time.monotonic() - start < 3.0
            assert where in str(info.value) and "0.5 s" in str(info.value)


def test_wait_ready_returns_once_the_model_is_loaded(detector: Detector, simulated_sweep: Sweep) -> None:
    engine = DetectionEngine(service_settings(), detector=detector)  # not loaded yet: NOT_SERVING
    with serving(engine) as loading, DetectorClient(target(loading)) as c:
        assert c.health() == "NOT_SERVING"
        with pytest.raises(ClientError) as info:
            c.detect(simulated_sweep)
        assert info.value.code is grpc.StatusCode.UNAVAILABLE
        with pytest.raises(ClientError, match="still loading") as info:
            c.model()
        assert info.value.code is grpc.StatusCode.UNAVAILABLE and info.value.retryable
        with pytest.raises(ClientError, match="NOT_SERVING"):
            c.wait_ready(0.2)
        timer = threading.Timer(0.3, engine.load)
        timer.start()
        start = time.monotonic()
        c.wait_ready(WAIT_S)
        assert time.monotonic() - start >= 0.25
        timer.join()
        assert c.health() == "SERVING"
        assert c.model().max_points == engine.settings.max_points
        assert c.detect(simulated_sweep).status == pb.FRAME_STATUS_OK


def test_wait_ready_sees_its_stop_within_a_quarter_second(detector: Detector) -> None:
    """Its pause between NOT_SERVING answers grows to 0.5 s and did not look at ``stop``: a Ctrl-C while
    the replay waited for a loading server was seen up to 0.65 s late."""
    engine = DetectionEngine(service_settings(), detector=detector)  # never loaded: NOT_SERVING
    with serving(engine) as loading, DetectorClient(target(loading)) as c:
        stop, set_at = threading.Event(), []
        # inside a 0.5 s pause (they begin at 0.02 s and double: one runs from about 1.12 s to 1.62 s)
        timer = threading.Timer(1.2, lambda: (set_at.append(time.monotonic()), stop.set()))
        timer.start()
        with pytest.raises(ClientError) as info:
            c.wait_ready(WAIT_S, stop=stop)
        seen = time.monotonic()
        timer.join()
        assert info.value.code is grpc.StatusCode.CANCELLED
        assert seen - set_at[0] < 0.25, f"the stop was seen {seen - set_at[0]:.2f} s after it was set"


def test_numpy_numbers_are_timeouts_too() -> None:
    """np.float32 and np.int64 seconds are accepted as float seconds; the call then fails only because
    nothing listens at the target."""
    with unused_port() as port, DetectorClient(f"127.0.0.1:{port}", timeout_s=np.float32(5.0)) as client:
        for timeout in (np.float32(0.5), np.int64(1)):
            with pytest.raises(ClientError) as info:
                client.health(timeout_s=timeout)
            assert info.value.code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


def test_client_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="together"):
        DetectorClient("127.0.0.1:1", client_certificate=b"x")
    with pytest.raises(ValueError, match="max_message_bytes"):
        DetectorClient("127.0.0.1:1", max_message_bytes=10)
    with pytest.raises(ValueError, match="api_key"):
        DetectorClient("127.0.0.1:1", api_key="two\nlines")
    for retries in (-1, 101, 1.5, True, "3"):
        with pytest.raises(ValueError, match="retries"):
            DetectorClient("127.0.0.1:1", retries=retries)


def test_a_response_without_the_score_field_reads_as_the_papers_score() -> None:
    """A server older than ModelInfo.score leaves it empty; its score was always α/(2σ). A newer one
    says what its model's score is."""
    old = pb.DetectResponse(model=pb.ModelInfo(name="m", version="1", classes=["vehicle"]))
    assert response_to_dict(old)["model"]["score"] == "alpha / (2 sigma)"
    new = pb.DetectResponse(
        model=pb.ModelInfo(name="m", version="1", score="probability * alpha / (2 sigma)")
    )
    assert response_to_dict(new)["model"]["score"] == "probability * alpha / (2 sigma)"
    # a frame answered without a model (DROPPED, an error) claims no score
    dropped = pb.DetectResponse(frame_id="f", status=pb.FRAME_STATUS_DROPPED)
    assert response_to_dict(dropped)["model"]["score"] == ""


def test_a_response_carries_flip_averaging_and_the_score_floors() -> None:
    """ModelInfo.flip_average and min_scores reach the dict (replay's JSON lines); absent: no flip, no
    floor."""
    old = response_to_dict(pb.DetectResponse(model=pb.ModelInfo(name="m", version="1")))
    model = old["model"]
    assert (model["flip_average"], model["surround"], model["min_scores"]) == (False, False, {})
    info = pb.ModelInfo(
        name="m", version="1", flip_average=True, surround=True, min_scores={"vehicle": 0.3954, "bike": 0.0}
    )
    new = response_to_dict(pb.DetectResponse(model=info))
    assert new["model"]["flip_average"] is True and new["model"]["surround"] is True
    assert new["model"]["min_scores"] == {"vehicle": 0.3954, "bike": 0.0}  # doubles on the wire: exact
