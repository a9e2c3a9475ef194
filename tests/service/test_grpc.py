"""The gRPC server (service/grpc_server.py) over a real engine and the tiny model, on loopback with real
channels and the generated stubs: Detect, StreamDetect order and policies, errors, limits, health,
reflection, API keys, TLS / mTLS, graceful stop."""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import re
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from google.protobuf import descriptor_pool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from service.client import ClientError, DetectorClient
from service.detection import Detection
from service.detector import Detector, DetectorSettings
from service.engine import DetectionEngine
from service.errors import LaserNetError
from service.grpc_server import DETECTOR_SERVICE, _add_detections
from service.protos import detector_pb2 as pb
from service.protos import detector_pb2_grpc as pb_grpc
from service.settings import ServiceSettings
from service.sweep import Sweep, read_sweep
from tests.service.grpc_helpers import (
    WAIT_S,
    Feeder,
    GatedEngine,
    make_certificates,
    reader_waiting_for_room,
    ready_engine,
    rpc_code,
    service_settings,
    serving,
    sweep_bytes,
    target,
    wait_until,
)

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING
READER_THREAD = "lasernet-grpc-stream-reader"


@pytest.fixture(scope="module")
def detector(tiny_model_path: Path) -> Detector:
    return Detector(tiny_model_path, settings=DetectorSettings(warmup=False))


@pytest.fixture(scope="module")
def points() -> bytes:
    return sweep_bytes(np.random.default_rng(7))


def sample(engine: DetectionEngine, name: str, **labels: str) -> float:
    return engine.metrics.registry.get_sample_value(name, labels) or 0.0


def requests_total(engine: DetectionEngine, method: str, outcome: str) -> float:
    return sample(engine, "lasernet_requests_total", transport="grpc", method=method, outcome=outcome)


def frame(points: bytes, i: int, **fields: object) -> pb.DetectRequest:
    return pb.DetectRequest(
        frame_id=f"frame-{i}", timestamp_ns=1_700_000_000_000_000_000 + i, points=points, **fields
    )


def health_status(channel: grpc.Channel, service: str = "") -> int:
    return (
        health_pb2_grpc.HealthStub(channel)
        .Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        .status
    )


def readers_alive() -> int:
    return sum(thread.name == READER_THREAD and thread.is_alive() for thread in threading.enumerate())


# --------------------------------------------------------------------------- Detect
def test_a_model_with_the_weighted_score_says_so_and_scores_with_it(
    tiny_model_path: Path, detector: Detector, simulated_sweep: Sweep
) -> None:
    """With probability_score the answer's ModelInfo.score names the formula, and the detections carry
    the weighted scores (tests/service/test_postprocess.py checks the formula against a reference)."""
    weighted = dataclasses.replace(detector.postprocess_config, probability_score=True)
    model = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, postprocess=weighted))
    with serving(ready_engine(model)) as server, grpc.insecure_channel(target(server)) as channel:
        request = pb.DetectRequest(frame_id="w", points=simulated_sweep.points.astype("<f4").tobytes())
        response = pb_grpc.DetectorStub(channel).Detect(request, timeout=30)
    assert response.model.score == "probability * alpha / (2 sigma)"
    assert response.detections, "the tiny model should find something in the sweep, or this test is void"
    expected = model.detect(simulated_sweep).detections
    assert [d.score for d in response.detections] == pytest.approx([d.score for d in expected], rel=1e-6)
    plain = detector.detect(simulated_sweep).detections
    assert [d.score for d in expected] != pytest.approx([d.score for d in plain], rel=1e-6)


def test_a_surround_server_says_so_and_detects_with_it(tiny_model_path: Path) -> None:
    """A server whose Detector detects all around answers ModelInfo.surround = true with that Detector's
    detections (every field, as for the plain one) on a 360° sweep."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame

    model = Detector(tiny_model_path, settings=DetectorSettings(warmup=False, surround=True))
    sweep = Sweep(simulate_frame(11, fov="full", stats=builtin_stats()).sweep.points)
    response = _assert_detect_equals_the_detector(model, "surround", sweep)
    assert response.model.surround and any(d.center_x < -5 for d in response.detections)
    with serving(ready_engine(model)) as server, grpc.insecure_channel(target(server)) as channel:
        answer = pb_grpc.DetectorStub(channel).GetModel(pb.GetModelRequest(), timeout=WAIT_S)
    assert (answer.view, answer.image_fov, answer.model.surround) == ("full", "front", True)


def test_a_flip_averaging_server_says_so_and_detects_with_it(
    flip_tiny_model_path: Path, builtin_sweep
) -> None:
    """A server whose Detector flip-averages answers ModelInfo.flip_average = true with that Detector's
    detections (every field, as for the plain one; a simulated sweep, where the tiny model finds some)."""
    model = Detector(flip_tiny_model_path, settings=DetectorSettings(warmup=False, flip_average=True))
    _assert_detect_equals_the_detector(model, "flip", Sweep(builtin_sweep.points))


def test_a_server_with_score_floors_says_so_and_answers_only_what_reaches_them(tiny_model_path: Path) -> None:
    """Per-class score floors (class_min_scores, as LASERNET_POSTPROCESS sets them) are in
    ModelInfo.min_scores, and the answer is that Detector's: the plain detections of each class at or above
    its floor."""
    from model_export.data.simulator import simulate_frame
    from tests.model_fixtures import median_floors

    sweep = Sweep(simulate_frame(3).sweep.points)
    plain = Detector(tiny_model_path, settings=DetectorSettings(warmup=False)).detect(sweep).detections
    floors = median_floors(plain)
    overrides = ("class_min_scores=" + json.dumps(list(floors.values())),)
    floored = Detector(
        tiny_model_path, settings=DetectorSettings(warmup=False, postprocess_overrides=overrides)
    )
    assert floored.postprocess_config.score_floors == {c: f for c, f in floors.items() if f}  # 0: no floor
    kept = [(d.label, d.score) for d in plain if d.score >= floors[d.label]]
    assert 0 < len(kept) < len(plain)
    assert [(d.label, d.score) for d in floored.detect(sweep).detections] == kept
    _assert_detect_equals_the_detector(floored, "floored", sweep)
    # the same floors asked for by the request, of a server without floors of its own
    plain_model = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    asked = plain_model.detect(sweep, min_scores=floors)
    assert [(d.label, d.score) for d in asked.detections] == kept
    assert asked.score_floors == floored.postprocess_config.score_floors
    _assert_detect_equals_the_detector(plain_model, "asked", sweep, min_scores=floors)


def _assert_detect_equals_the_detector(
    detector: Detector, frame_id: str, sweep: Sweep, min_scores: dict[str, float] | None = None
) -> pb.DetectResponse:
    """Every field of a Detect answer is the Detector's own value for the same sweep (float32 on the wire),
    the request's score floors (``min_scores``) applied on both sides."""
    expected = detector.detect(sweep, min_scores=min_scores)
    assert expected.detections, "the tiny model should find something in this sweep, or this test is void"
    data = np.ascontiguousarray(sweep.points, dtype="<f4").tobytes()
    engine = ready_engine(detector)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        request = pb.DetectRequest(frame_id=frame_id, timestamp_ns=-5, points=data, min_scores=min_scores)
        response = pb_grpc.DetectorStub(channel).Detect(request, timeout=30)

    assert (response.frame_id, response.timestamp_ns, response.status) == (frame_id, -5, pb.FRAME_STATUS_OK)
    assert response.num_points == expected.num_points == sweep.num_points
    assert response.ring_method == expected.ring_method
    m = detector.metadata
    assert (response.model.name, response.model.version) == (m.model_name, m.model_version)
    assert tuple(response.model.classes) == m.class_names
    assert response.model.score == "alpha / (2 sigma)"  # the tiny model keeps the paper's score
    assert response.model.flip_average is detector.settings.flip_average
    assert response.model.surround is detector.settings.surround
    assert dict(response.model.min_scores) == expected.score_floors
    assert response.truncated is expected.truncated
    assert (response.model.precision, response.model.training_digest) == (m.precision, m.training_digest)
    assert list(response.model.postprocess_overrides) == list(detector.settings.postprocess_overrides)
    assert len(response.detections) == len(expected.detections)
    approx = lambda value: pytest.approx(value, rel=1e-6, abs=1e-6)  # noqa: E731 (float32 on the wire)
    for got, want in zip(response.detections, expected.detections, strict=True):
        assert (got.label, got.component, got.num_points) == (want.label, want.component, want.num_points)
        assert (got.score, got.probability, got.sigma, got.variance) == (
            approx(want.score), approx(want.probability), approx(want.sigma), approx(want.variance)
        )  # fmt: skip
        assert (got.center_x, got.center_y, got.z, got.heading) == (
            approx(want.center[0]), approx(want.center[1]), approx(want.z), approx(want.heading)
        )  # fmt: skip
        assert (got.length, got.width, got.height) == approx(want.size)
        assert list(got.corners) == approx([v for corner in want.corners for v in corner])
    t = response.timings
    assert t.network_ms > 0 and t.decode_ms > 0 and t.total_ms >= t.network_ms and t.queue_ms >= 0
    assert requests_total(engine, "Detect", "ok") == 1
    return response


def test_an_answer_cut_at_max_detections_says_so(tiny_model_path: Path) -> None:
    from model_export.data.simulator import simulate_frame

    sweep = Sweep(simulate_frame(3).sweep.points)
    found = len(Detector(tiny_model_path, settings=DetectorSettings(warmup=False)).detect(sweep).detections)
    assert found > 2, "the tiny model should find several boxes in this sweep, or this test is void"
    capped = Detector(
        tiny_model_path, settings=DetectorSettings(warmup=False, postprocess_overrides=("max_detections=2",))
    )
    result = capped.detect(sweep)
    assert result.truncated and len(result.detections) == 2
    _assert_detect_equals_the_detector(capped, "capped", sweep)
    engine = ready_engine(capped)  # counted once the answer is the client's, by the transport
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        request = pb.DetectRequest(points=sweep.points.astype("<f4").tobytes())
        assert pb_grpc.DetectorStub(channel).Detect(request, timeout=WAIT_S).truncated
    assert "lasernet_truncated_answers_total 1.0" in engine.metrics.exposition().decode()


@pytest.mark.kitti
def test_detect_kitti_sweep_equals_the_detectors_own_detections(
    detector: Detector, kitti_bins: list[Path]
) -> None:
    _assert_detect_equals_the_detector(detector, kitti_bins[0].stem, read_sweep(kitti_bins[0]))


def test_detect_simulated_sweep_equals_the_detectors_own_detections(detector: Detector) -> None:
    """The same without the KITTI data, so that a CI without it still checks every field on the wire."""
    from model_export.data.simulator import simulate_frame

    simulated = simulate_frame(7).sweep
    # sent as 4-column rows, so the server recovers the rings from the order as the Detector does here
    _assert_detect_equals_the_detector(detector, "sim-7", Sweep(simulated.points))


BAD_INPUTS = {
    "wrong byte length": (dict(points=b"\0" * 17), "17 bytes, not a multiple of 16"),
    "NaN": (dict(points=np.array([[1, 2, 0, 0.5], [np.nan, 2, 0, 0.5]], "<f4").tobytes()), "non-finite"),
    "unknown field": (
        dict(points=b"\0" * 20, fields=["x", "y", "z", "intensity", "colour"]),
        "unknown field 'colour'",
    ),
    "empty points": (dict(points=b""), "DetectRequest.points is empty"),
    # the message must not echo the unchecked field names: a huge one would exceed gRPC's metadata limit
    "empty, a huge field name": (dict(points=b"", fields=["x" * 20_000]), "DetectRequest.points is empty"),
    "frame_id too long": (
        dict(points=b"\0" * 16, frame_id="f" * 257),
        "'frame_id' has 257 characters, more than 256",
    ),
    "too many points": (dict(points=b"\0" * 16 * 1001), "more than the limit max_points=1000"),
    "bad intensity scale": (dict(points=b"\0" * 16, intensity_scale=-1), "intensity_scale"),
    "unknown ring method": (dict(points=b"\0" * 16, ring_method=9), "unknown ring_method 9"),
    "min_scores of no class": (
        dict(points=b"\0" * 16, min_scores={"car": 1.0}),
        "min_scores: no class 'car'; the model's classes are vehicle, pedestrian, bike",
    ),
    # a client's names are any size: the message quotes a few, cut (a 20 000-character one passed gRPC's
    # metadata limit: RESOURCE_EXHAUSTED without lasernet-error-type)
    "min_scores of a huge unknown name": (
        dict(points=b"\0" * 16, min_scores={"c" * 20_000: 1.0}),
        "(20002 characters); the model's classes are vehicle",
    ),
    "min_scores of many unknown names": (
        dict(points=b"\0" * 16, min_scores={f"class{i}": 1.0 for i in range(3)}),
        "no class 'class0', 'class1', 'class2'; the model's",
    ),
    "min_scores of more names than classes": (
        dict(points=b"\0" * 16, min_scores={f"class{i}": 1.0 for i in range(100_000)}),
        "100000 floors for a model of 3 classes",
    ),
    "min_scores not finite": (
        dict(points=b"\0" * 16, min_scores={"bike": float("nan")}),
        "the floor of 'bike' must be a finite score ≥ 0",
    ),
    "field ring method without a ring field": (
        dict(points=np.array([[5, 0, 0, 0.5]], "<f4").tobytes(), ring_method=pb.RING_METHOD_FIELD),
        "needs a ring field",
    ),
}


@pytest.fixture(scope="module")
def limited_server(detector: Detector):
    engine = ready_engine(detector, max_points=1000)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        yield engine, pb_grpc.DetectorStub(channel)


@pytest.mark.parametrize("case", BAD_INPUTS, ids=list(BAD_INPUTS))
def test_bad_input_is_invalid_argument_naming_the_problem_and_the_server_keeps_serving(
    limited_server, points: bytes, case: str
) -> None:
    engine, stub = limited_server
    fields, problem = BAD_INPUTS[case]
    before = requests_total(engine, "Detect", "invalid_argument")
    code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(**fields), timeout=10))
    assert code is grpc.StatusCode.INVALID_ARGUMENT
    assert problem in details
    assert requests_total(engine, "Detect", "invalid_argument") == before + 1
    small = np.frombuffer(points, "<f4").reshape(-1, 4)[:500].tobytes()
    assert stub.Detect(pb.DetectRequest(points=small), timeout=10).status == pb.FRAME_STATUS_OK
    assert engine.in_flight == 0


def test_a_stream_frame_refused_for_its_huge_id_is_answered_and_the_stream_goes_on(
    detector: Detector, points: bytes
) -> None:
    # Echoed whole, the refused id made an answer over the 8 MiB send limit, and gRPC ended the stream.
    engine = ready_engine(detector)
    small = np.frombuffer(points, "<f4").reshape(-1, 4)[:500].tobytes()
    huge = pb.DetectRequest(frame_id="x" * (engine.settings.grpc_max_message_bytes - 64), points=b"\0" * 16)
    big_channel = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
    with serving(engine) as server, grpc.insecure_channel(target(server), options=big_channel) as channel:
        requests = [
            pb.DetectRequest(frame_id="a", points=small),
            huge,
            pb.DetectRequest(frame_id="c", points=small),
        ]
        answers = list(pb_grpc.DetectorStub(channel).StreamDetect(iter(requests), timeout=WAIT_S))
    assert [a.status for a in answers] == [
        pb.FRAME_STATUS_OK,
        pb.FRAME_STATUS_INVALID_ARGUMENT,
        pb.FRAME_STATUS_OK,
    ]
    assert answers[1].frame_id == "x" * 256 and "more than 256" in answers[1].message
    assert answers[2].frame_id == "c"


def test_bdp_probing_is_off_unless_asked_for_and_the_window_is_fixed(
    detector: Detector, monkeypatch: pytest.MonkeyPatch
) -> None:
    # With BDP probing gRPC grows a stream's receive window with the link, and buffers a fast sender's
    # frames beyond stream_queue_size (benchmarks/grpc_memory.py); the service turns it off by default and
    # fixes the window instead, large enough for a sweep to cross a long link in one round trip.
    assert ServiceSettings().grpc_bdp_probe is False
    assert ServiceSettings().grpc_lookahead_bytes == 4 << 20
    options: list[dict[str, object]] = []
    real_server = grpc.server

    def recording(*args: object, **kwargs: object) -> grpc.Server:
        options.append(dict(kwargs["options"]))  # type: ignore[arg-type]
        return real_server(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(grpc, "server", recording)
    small = sweep_bytes(np.random.default_rng(2), 500)
    for probe in (False, True):
        with serving(ready_engine(detector, grpc_bdp_probe=probe, grpc_lookahead_bytes=1 << 20)) as server:
            with grpc.insecure_channel(target(server)) as channel:
                answer = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=small), timeout=10)
                assert answer.status == pb.FRAME_STATUS_OK
    assert [o["grpc.http2.bdp_probe"] for o in options] == [0, 1]
    assert [o["grpc.http2.lookahead_bytes"] for o in options] == [1 << 20, 1 << 20]


def test_message_over_the_size_limit_is_refused_and_the_server_keeps_serving(detector: Detector) -> None:
    engine = ready_engine(detector, grpc_max_message_bytes=64 * 1024)
    big = sweep_bytes(np.random.default_rng(1), 5000)  # 80 kB of points
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        with pytest.raises(grpc.RpcError) as refused:
            stub.Detect(pb.DetectRequest(points=big), timeout=10)
        code, details = refused.value.code(), refused.value.details()
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in details
        # gRPC's own refusal: no lasernet-error-type, so a client does not take it for an overload to retry
        assert "lasernet-error-type" not in dict(refused.value.trailing_metadata() or ())
        assert stub.Detect(pb.DetectRequest(points=big[: 16 * 1000]), timeout=10).status == pb.FRAME_STATUS_OK


def test_max_body_bytes_is_rests_limit_and_never_refuses_a_grpc_message(
    detector: Detector, points: bytes
) -> None:
    # A server that keeps REST bodies small still takes a whole sweep over gRPC, whose own limit is
    # grpc_max_message_bytes.
    engine = ready_engine(detector, max_body_bytes=16 * 1024, grpc_max_message_bytes=8 << 20)
    assert len(points) > 16 * 1024
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        assert stub.Detect(pb.DetectRequest(points=points), timeout=30).status == pb.FRAME_STATUS_OK
        answers = list(stub.StreamDetect(iter([frame(points, 0)]), timeout=30))
        assert [a.status for a in answers] == [pb.FRAME_STATUS_OK]


def detections_counted(engine: DetectionEngine) -> collections.Counter[str]:
    """lasernet_detections_total by class."""
    sample = engine.metrics.registry.get_sample_value
    return (
        collections.Counter(
            {
                n: int(sample("lasernet_detections_total", {"class_name": n}) or 0)
                for n in engine.detector.metadata.class_names
            }
        )
        + collections.Counter()
    )


def test_a_detect_whose_client_deadline_passed_while_it_ran_counts_as_deadline_exceeded(
    detector: Detector, points: bytes
) -> None:
    """The client saw DEADLINE_EXCEEDED; the success-rate metric must not count the call ok."""
    engine = ready_engine(detector, GatedEngine)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        late = stub.Detect.future(pb.DetectRequest(points=points), timeout=2.0)
        engine.wait_entered()  # started in time (2 s, room on a loaded machine), then held past it
        time.sleep(2.3)
        engine.gate.set()
        with pytest.raises(grpc.RpcError) as info:
            late.result(timeout=WAIT_S)
        assert info.value.code() is grpc.StatusCode.DEADLINE_EXCEEDED
        ok = stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S)
        assert ok.status == pb.FRAME_STATUS_OK and ok.detections
        answered = collections.Counter(d.label for d in ok.detections)
        deadline = time.monotonic() + WAIT_S
        while requests_total(engine, "Detect", "deadline_exceeded") == 0 and time.monotonic() < deadline:
            time.sleep(0.01)  # the held call counts once its detection returns, after the client gave up
    assert requests_total(engine, "Detect", "deadline_exceeded") == 1
    assert requests_total(engine, "Detect", "ok") == 1
    assert detections_counted(engine) == answered  # the OK answer's alone: the late one reached nobody


def test_a_detect_whose_client_cancelled_while_it_ran_counts_as_cancelled_not_ok(
    detector: Detector, points: bytes
) -> None:
    """Nobody received the answer: a success-rate metric counting it ok would hide a client giving up."""
    engine = ready_engine(detector, GatedEngine)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        abandoned = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        abandoned.cancel()
        # the server has seen the cancel (gRPC has terminated the call) before the detection returns
        wait_until(lambda: server._servicer._rpcs == 0, "the server to see the cancel")
        engine.gate.set()
        wait_until(lambda: requests_total(engine, "Detect", "cancelled") == 1, "the cancelled call counted")
        assert stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S).status == pb.FRAME_STATUS_OK
    assert requests_total(engine, "Detect", "ok") == 1
    assert requests_total(engine, "Detect", "cancelled") == 1


def test_detect_beyond_max_in_flight_is_resource_exhausted_at_once(detector: Detector, points: bytes) -> None:
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        running = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        start = time.monotonic()
        with pytest.raises(grpc.RpcError) as refused:
            stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S)
        code, details = refused.value.code(), refused.value.details()
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "max_in_flight=1" in details
        assert time.monotonic() - start < WAIT_S / 2  # refused, not queued behind the held slot
        # the server's refusal says what it is and when to retry (gRPC's retry pushback), with the call's id
        trailing = dict(refused.value.trailing_metadata())
        assert (
            trailing["lasernet-error-type"] == "overloaded" and trailing["grpc-retry-pushback-ms"] == "1000"
        )
        assert re.fullmatch(r"[0-9a-f]{32}", trailing["x-request-id"])
        engine.gate.set()
        assert running.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
    assert requests_total(engine, "Detect", "overloaded") == 1
    assert engine.in_flight == 0


def test_auto_set_is_auto_whatever_the_servers_default_ring_method(detector: Detector, points: bytes) -> None:
    """A server whose operator set LASERNET_RING_METHOD=field: a request that does not say gets that
    default; one that sets AUTO gets auto (what a server left at auto picks), as REST's ?ring_method=auto.
    AUTO read as "not set" before (proto3 without presence), so a client could not ask for it."""
    with serving(ready_engine(detector)) as server, DetectorClient(target(server)) as client:
        auto = client.detect(points, timeout_s=WAIT_S).ring_method  # what a server left at auto picks
    assert auto in ("order", "geometry")
    engine = ready_engine(detector, ring_method="field")
    with serving(engine) as server, DetectorClient(target(server)) as client:
        with pytest.raises(ClientError, match="needs a ring field") as info:
            client.detect(points, timeout_s=WAIT_S)
        assert info.value.code is grpc.StatusCode.INVALID_ARGUMENT
        assert client.detect(points, ring_method="auto", timeout_s=WAIT_S).ring_method == auto
        assert client.detect(points, ring_method="geometry", timeout_s=WAIT_S).ring_method == "geometry"
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        answer = stub.Detect(pb.DetectRequest(points=points, ring_method=pb.RING_METHOD_AUTO), timeout=WAIT_S)
        assert answer.status == pb.FRAME_STATUS_OK and answer.ring_method == auto
        code, _ = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S))
        assert code is grpc.StatusCode.INVALID_ARGUMENT


def test_a_request_malformed_in_its_length_or_fields_is_invalid_argument_even_while_every_slot_is_busy(
    detector: Detector, points: bytes
) -> None:
    """What needs no decoding is checked before a slot is taken: RESOURCE_EXHAUSTED would have a client
    retry a request that can never succeed. A NaN is found only by decoding, in the slot."""
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    nan = np.frombuffer(points, "<f4").copy()
    nan[0] = np.nan
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        running = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        for request, said in (
            (pb.DetectRequest(points=points[:-3]), "not a multiple of 16"),
            (pb.DetectRequest(points=points, fields=["x", "y", "z", "speed"]), "speed"),
            (pb.DetectRequest(points=points, ring_method=99), "unknown ring_method"),
            # refused by its count, before a list of the names is built
            (pb.DetectRequest(points=points, fields=["x"] * 100_000), "100000 names; at most 5"),
            # laser ids from a field the layout does not have
            (pb.DetectRequest(points=points, ring_method=pb.RING_METHOD_FIELD), "needs a ring field"),
            # REST's 422 at once; over gRPC it waited for the slot, refused as overloaded (retryable)
            (
                pb.DetectRequest(points=points, intensity_scale=-1.0),
                "intensity_scale must be a finite number",
            ),
            (
                pb.DetectRequest(points=points, intensity_scale=math.nan),
                "intensity_scale must be a finite number",
            ),
        ):
            code, details = rpc_code(lambda r=request: stub.Detect(r, timeout=WAIT_S))
            assert code is grpc.StatusCode.INVALID_ARGUMENT and said in details, details
        code, _ = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=nan.tobytes()), timeout=WAIT_S))
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED
        # a stream's malformed frame is answered at once, not after waiting for the held slot
        start = time.monotonic()
        (answer,) = stub.StreamDetect(iter([frame(points[:-3], 0)]), timeout=WAIT_S)
        assert answer.status == pb.FRAME_STATUS_INVALID_ARGUMENT and "not a multiple of 16" in answer.message
        assert time.monotonic() - start < WAIT_S / 2 and not running.done()
        engine.gate.set()
        assert running.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=nan.tobytes()), timeout=WAIT_S))
        assert code is grpc.StatusCode.INVALID_ARGUMENT and "NaN" in details
    assert requests_total(engine, "Detect", "invalid_argument") == 8
    assert engine.in_flight == 0


def test_detector_calls_beyond_the_limit_are_refused_while_health_and_reflection_still_answer(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, grpc_max_concurrent_rpcs=1, grpc_control_calls=2)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        feeder = Feeder()
        responses = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        assert next(responses).status == pb.FRAME_STATUS_OK  # the stream holds the one Detector call
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S))
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "grpc_max_concurrent_rpcs=1" in details
        code, _ = rpc_code(lambda: next(stub.StreamDetect(iter([frame(points, 1)]), timeout=WAIT_S)))
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert requests_total(engine, "Detect", "overloaded") == 1
        assert requests_total(engine, "StreamDetect", "overloaded") == 1
        # a probe (as Kubernetes' gRPC probe sends) and reflection are not starved by the taken calls
        assert health_status(channel) == health_status(channel, DETECTOR_SERVICE) == SERVING
        assert DETECTOR_SERVICE in ProtoReflectionDescriptorDatabase(channel).get_services()
        feeder.send(frame(points, 2))
        assert next(responses).frame_id == "frame-2"  # the open stream is unaffected by the refusals
        feeder.close()
        assert list(responses) == []
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0, "the stream to end")

        def detect_ok() -> bool:
            try:
                return (
                    stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S).status == pb.FRAME_STATUS_OK
                )
            except grpc.RpcError as exc:
                assert (
                    exc.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
                )  # the slot frees as the call completes
                return False

        wait_until(detect_ok, "a Detect once the stream's call is gone")
        # each finished call gives its count back: at a limit of 1 a leak would refuse the next one
        for _ in range(3):
            assert stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S).status == pb.FRAME_STATUS_OK


def test_a_cancelled_stream_holds_its_call_until_its_frame_ends_and_probes_still_answer(
    detector: Detector, points: bytes
) -> None:
    # gRPC counts a call until its handler returns, and a cancelled stream's handler runs until its frame's
    # detection ends. Given back at the cancel, the count let a reconnect in on a control call's slot:
    # health checks and Detect got gRPC's own "Concurrent RPC limit exceeded!", with no lasernet-error-type.
    engine = ready_engine(detector, GatedEngine, grpc_max_concurrent_rpcs=1, grpc_control_calls=1)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        first = Feeder()
        cancelled = stub.StreamDetect(iter(first), timeout=WAIT_S)
        first.send(frame(points, 0))
        engine.wait_entered()  # its frame is detecting
        cancelled.cancel()
        code, details = rpc_code(lambda: next(stub.StreamDetect(iter([frame(points, 1)]), timeout=WAIT_S)))
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "grpc_max_concurrent_rpcs=1" in details
        assert health_status(channel) == SERVING  # the control call's slot is free
        engine.gate.set()
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0, "the cancelled stream to end")
        assert engine.in_flight == 0
        reconnect = stub.StreamDetect(iter([frame(points, 2)]), timeout=WAIT_S)
        assert [r.frame_id for r in reconnect] == ["frame-2"]
        assert health_status(channel) == SERVING


#: The Detect method's path: a hand-made streaming call to it sends its message when the test says.
DETECT_PATH = f"/{pb.DESCRIPTOR.services_by_name['Detector'].full_name}/Detect"


def _detect_as_stream(channel: grpc.Channel):
    return channel.stream_unary(
        DETECT_PATH,
        request_serializer=pb.DetectRequest.SerializeToString,
        response_deserializer=pb.DetectResponse.FromString,
    )


def test_a_detect_call_without_a_message_is_invalid_argument_and_one_cancelled_before_it_holds_nothing(
    detector: Detector, points: bytes
) -> None:
    """Detect starts with the call, before its message (so that a drain can take it in): a call that
    half-closes without a message is told what is wrong, and one cancelled while its message has not come
    is let go, the server's count of open calls back to zero and the next call answered."""
    engine = ready_engine(detector)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        code, details = rpc_code(lambda: _detect_as_stream(channel)(iter([]), timeout=WAIT_S))
        assert code is grpc.StatusCode.INVALID_ARGUMENT and "sent none" in details
        waiting = Feeder()
        call = _detect_as_stream(channel).future(iter(waiting), timeout=WAIT_S)
        wait_until(lambda: server._servicer._rpcs == 1, "the call to reach the servicer")
        call.cancel()
        wait_until(lambda: server._servicer._rpcs == 0, "the cancelled call to be let go")
        waiting.close()
        wait_until(lambda: requests_total(engine, "Detect", "cancelled") == 1, "the cancelled call counted")
        assert requests_total(engine, "Detect", "invalid_argument") == 1  # the call that sent none
        small = np.frombuffer(points, "<f4").reshape(-1, 4)[:500].tobytes()
        answer = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=small), timeout=WAIT_S)
        assert answer.status == pb.FRAME_STATUS_OK
        assert engine.in_flight == 0


def test_detect_calls_waiting_for_their_messages_hold_detector_calls_and_time_out(
    detector: Detector, points: bytes
) -> None:
    """A Detect call counts against grpc_max_concurrent_rpcs from its start: calls whose messages never
    came were uncounted, and as many as gRPC's whole limit answered every call, health checks included,
    "Concurrent RPC limit exceeded!", for as long as they stayed open. Now a probe still answers, the
    next Detector call is refused naming the setting, and the waiting calls end after request_timeout_s
    (DEADLINE_EXCEEDED, counted client_timeout), their reader threads with them."""
    engine = ready_engine(detector, grpc_max_concurrent_rpcs=2, grpc_control_calls=1, request_timeout_s=1.0)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        feeders = [Feeder(), Feeder()]
        try:
            waiting = [_detect_as_stream(channel).future(iter(f), timeout=WAIT_S) for f in feeders]
            wait_until(lambda: server._servicer._calls == 2, "both calls to be counted")
            small = np.frombuffer(points, "<f4").reshape(-1, 4)[:500].tobytes()
            stub = pb_grpc.DetectorStub(channel)
            code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=small), timeout=WAIT_S))
            assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "grpc_max_concurrent_rpcs=2" in details
            assert health_status(channel) == SERVING
            for call in waiting:
                code, details = rpc_code(lambda call=call: call.result(timeout=WAIT_S))
                assert code is grpc.StatusCode.DEADLINE_EXCEEDED, details
                assert "did not arrive within request_timeout_s=1 s" in details
            assert requests_total(engine, "Detect", "client_timeout") == 2
            wait_until(
                lambda: not any(t.name == "lasernet-grpc-detect-reader" for t in threading.enumerate()),
                "the message readers to end with their calls",
            )
        finally:
            for feeder in feeders:
                feeder.close()
        assert stub.Detect(pb.DetectRequest(points=small), timeout=WAIT_S).status == pb.FRAME_STATUS_OK
        assert server._servicer._calls == 0


# --------------------------------------------------------------------------- GetModel
def test_get_model_answers_the_model_as_detect_names_it_and_the_limits_the_server_keeps(
    tiny_model_path: Path, points: bytes
) -> None:
    """GetModel's ModelInfo is the one every answer carries (at the server's own floors), its range image
    and limits are the ones the server applies, and it says what REST's GET /v2/models/lasernet says."""
    model = Detector(
        tiny_model_path,
        settings=DetectorSettings(warmup=False, postprocess_overrides=("class_min_scores=[0.5,0,0.25]",)),
    )
    engine = ready_engine(
        model,
        max_points=54_321,
        grpc_max_message_bytes=3_000_000,
        stream_policy="queue",
        stream_queue_size=3,
        request_timeout_s=2.5,
    )
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        answer = stub.GetModel(pb.GetModelRequest(), timeout=WAIT_S)
        detected = stub.Detect(pb.DetectRequest(points=points), timeout=WAIT_S)
    assert answer.model == detected.model  # a request without floors of its own: the server's
    assert dict(answer.model.min_scores) == {"vehicle": 0.5, "bike": 0.25}
    m = model.metadata
    assert list(answer.model.classes) == list(m.class_names)
    assert list(answer.components_per_class) == list(m.components_per_class)
    assert (answer.image_height, answer.image_width, answer.image_fov) == (m.height, m.width, m.image.fov)
    assert len(detected.detections) <= answer.max_detections == model.postprocess_config.max_detections
    assert (answer.max_points, answer.max_message_bytes) == (54_321, 3_000_000)
    assert (answer.stream_policy, answer.stream_queue_size, answer.request_timeout_s) == ("queue", 3, 2.5)
    rest = engine.model_info()  # what GET /v2/models/lasernet answers
    assert answer.model.name == rest["model_name"] and [answer.model.version] == rest["versions"]
    assert (answer.sensor, answer.exported_at) == (rest["sensor"], rest["exported_at"])
    assert list(answer.providers) == rest["providers"] and answer.model.precision == rest["precision"]
    assert dict(answer.model.heading_period_rad) == pytest.approx(rest["heading_period_rad"])
    limits = rest["limits"]
    assert answer.max_points == limits["max_points"]
    assert answer.max_message_bytes == limits["grpc_max_message_bytes"]
    assert answer.stream_queue_size == limits["stream_queue_size"]
    assert answer.request_timeout_s == limits["request_timeout_s"]
    assert answer.stream_policy == rest["stream_policy"]
    assert answer.view == rest["view"] == "front"  # the tiny model's own view, no surround


def test_get_model_is_unavailable_until_the_model_is_loaded_and_answers_while_draining(
    detector: Detector, tmp_path: Path
) -> None:
    engine = DetectionEngine(service_settings(), detector=detector)  # STARTING
    failed = DetectionEngine(service_settings(model=tmp_path / "gone.onnx"))
    with pytest.raises(LaserNetError):
        failed.load()
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            stub.GetModel(pb.GetModelRequest(), timeout=WAIT_S)
        assert info.value.code() is grpc.StatusCode.UNAVAILABLE and "loading" in info.value.details()
        trailing = dict(info.value.trailing_metadata())
        assert trailing["lasernet-error-type"] == "unavailable" and trailing["x-request-id"]
        engine.load()
        assert stub.GetModel(pb.GetModelRequest(), timeout=WAIT_S).model.version
        engine.begin_drain()  # the model stays loaded while the server drains, as REST's metadata says
        assert stub.GetModel(pb.GetModelRequest(), timeout=WAIT_S).model.version
    with serving(failed) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        code, details = rpc_code(lambda: stub.GetModel(pb.GetModelRequest(), timeout=WAIT_S))
        with pytest.raises(grpc.RpcError) as info:
            stub.Detect(pb.DetectRequest(points=b"\0" * 16), timeout=WAIT_S)
    assert code is grpc.StatusCode.UNAVAILABLE and "failed to load" in details and "gone.onnx" in details
    # a model that failed to load stays failed: the pushback says not to retry (gRFC A6, negative)
    trailing = dict(info.value.trailing_metadata())
    assert (trailing["lasernet-error-type"], trailing["grpc-retry-pushback-ms"]) == ("unavailable", "-1")
    # not a detection: the request metrics count Detect and StreamDetect only
    assert not any(
        s.labels.get("method") == "GetModel"
        for family in engine.metrics.registry.collect()
        for s in family.samples
    )


# --------------------------------------------------------------------------- lifecycle, health, reflection
def test_unavailable_until_ready_and_after_drain_with_health_following(
    detector: Detector, points: bytes
) -> None:
    engine = DetectionEngine(service_settings(), detector=detector)  # not loaded: STARTING
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        assert health_status(channel) == health_status(channel, DETECTOR_SERVICE) == NOT_SERVING
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points), timeout=5))
        assert code is grpc.StatusCode.UNAVAILABLE and "loading" in details
        # not ready comes before what is wrong with the request, as for a stream
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points[:-3]), timeout=5))
        assert code is grpc.StatusCode.UNAVAILABLE and "loading" in details
        code, _ = rpc_code(lambda: next(stub.StreamDetect(iter([frame(points, 0)]), timeout=5)))
        assert code is grpc.StatusCode.UNAVAILABLE

        engine.load()
        assert health_status(channel) == health_status(channel, DETECTOR_SERVICE) == SERVING
        assert stub.Detect(pb.DetectRequest(points=points), timeout=10).status == pb.FRAME_STATUS_OK
        feeder = Feeder()
        stream = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        assert next(stream).status == pb.FRAME_STATUS_OK

        engine.begin_drain()
        assert health_status(channel) == health_status(channel, DETECTOR_SERVICE) == NOT_SERVING
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points), timeout=5))
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=b"\0"), timeout=5))
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
        code, _ = rpc_code(lambda: next(stream))  # the open stream ends, so its client reconnects elsewhere
        assert code is grpc.StatusCode.UNAVAILABLE
    wait_until(lambda: readers_alive() == 0, "the stream's reader thread to end")
    assert requests_total(engine, "Detect", "unavailable") == 4


def test_reflection_lists_the_detector_and_health_services(detector: Detector) -> None:
    engine = ready_engine(detector)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        assert {DETECTOR_SERVICE, "grpc.health.v1.Health"} <= set(database.get_services())
        service = descriptor_pool.DescriptorPool(database).FindServiceByName(DETECTOR_SERVICE)
        assert {method.name for method in service.methods} == {"Detect", "StreamDetect", "GetModel"}


def test_a_refused_detects_frame_id_is_logged_cut_at_debug_level(
    detector: Detector, points: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    """The id may be what was refused: a 7 MB id was one 7 MB debug line (StreamDetect's were cut)."""
    engine = ready_engine(detector)
    small = np.frombuffer(points, "<f4").reshape(-1, 4)[:100].tobytes()
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        with caplog.at_level(logging.DEBUG, logger="lasernet.grpc"):
            code, _ = rpc_code(
                lambda: stub.Detect(pb.DetectRequest(points=small, frame_id="Z" * 100_000), timeout=WAIT_S)
            )
            assert code is grpc.StatusCode.INVALID_ARGUMENT
            assert stub.Detect(pb.DetectRequest(points=small, frame_id="ok"), timeout=WAIT_S).frame_id == "ok"
    lines = [
        r.getMessage()
        for r in caplog.records
        if r.name == "lasernet.grpc" and "grpc Detect" in r.getMessage()
    ]
    assert len(lines) == 2 and all(len(line) < 1000 for line in lines), [len(line) for line in lines]


def test_idle_reflection_streams_cannot_take_the_detectors_or_the_probes_calls(
    detector: Detector, points: bytes
) -> None:
    """Reflection needs no key and each stream holds one of gRPC's calls: as many idle ones as gRPC's
    limit answered every call, health checks and keyed Detects included, "Concurrent RPC limit
    exceeded!". Reflection now keeps to grpc_control_calls − 1 calls."""
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    from tests.service.grpc_helpers import Feeder

    engine = ready_engine(detector, grpc_max_concurrent_rpcs=2, grpc_control_calls=2)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        reflect = reflection_pb2_grpc.ServerReflectionStub(channel)
        feeders = [Feeder() for _ in range(4)]  # gRPC's whole limit: 2 + 2
        try:
            streams = [reflect.ServerReflectionInfo(iter(f), timeout=WAIT_S) for f in feeders]
            for feeder in feeders:
                feeder.send(reflection_pb2.ServerReflectionRequest(list_services=""))
            held, refused = [], []
            for stream in streams:
                try:
                    next(stream)
                    held.append(stream)
                except grpc.RpcError as exc:
                    refused.append((exc.code(), exc.details()))
            assert len(held) == 1  # the rest refused at once, naming why
            assert all(code is grpc.StatusCode.RESOURCE_EXHAUSTED for code, _ in refused), refused
            assert "reflection calls are open" in refused[0][1]
            assert health_status(channel) == SERVING
            small = np.frombuffer(points, "<f4").reshape(-1, 4)[:500].tobytes()
            answer = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=small), timeout=WAIT_S)
            assert answer.status == pb.FRAME_STATUS_OK
        finally:
            for feeder in feeders:
                feeder.close()


def test_with_one_control_call_reflection_leaves_it_to_the_health_check(detector: Detector) -> None:
    """grpc_control_calls=1: a reflection stream could take the one call a probe has left."""
    engine = ready_engine(detector, grpc_control_calls=1)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        code, details = rpc_code(lambda: ProtoReflectionDescriptorDatabase(channel).get_services())
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED and "grpc_control_calls=1" in details
        assert health_status(channel) == SERVING


# --------------------------------------------------------------------------- StreamDetect
def test_stream_answers_30_frames_in_order_with_ids_and_timestamps_echoed(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, stream_policy="queue")
    requests = [frame(points, i) for i in range(30)]
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        responses = list(pb_grpc.DetectorStub(channel).StreamDetect(iter(requests), timeout=60))
    assert [(r.frame_id, r.timestamp_ns) for r in responses] == [
        (q.frame_id, q.timestamp_ns) for q in requests
    ]
    assert {r.status for r in responses} == {pb.FRAME_STATUS_OK}
    assert all(r.num_points == 2000 and r.model.name and r.timings.network_ms > 0 for r in responses)
    assert {r.dropped_frames for r in responses} == {0}
    assert requests_total(engine, "StreamDetect", "ok") == 30
    assert sample(engine, "lasernet_open_streams") == 0 and engine.in_flight == 0


def burst(engine: GatedEngine, stub: pb_grpc.DetectorStub, points: bytes, count: int, *, opened) -> list:
    """Frame 0, then (while it is detecting) frames 1..count-1 at once; ``opened()`` decides when the gate
    opens; returns all responses."""
    feeder = Feeder()
    responses = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
    feeder.send(frame(points, 0))
    engine.wait_entered()
    feeder.send(*(frame(points, i) for i in range(1, count)))
    feeder.close()
    opened()
    engine.gate.set()
    return list(responses)


def test_a_frame_held_for_room_in_a_full_queue_counts_the_hold_in_its_queue_ms(
    detector: Detector, points: bytes
) -> None:
    """Under the queue policy the reader holds a frame that finds the queue full: it was received, and
    its queue_ms (and its request_timeout_s) count from then, not from when room came."""
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=1)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)

        def opened() -> None:  # frame 1 queued, frame 2 held for room: both waiting, for 0.4 s
            wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 2, "2 waiting frames")
            time.sleep(0.4)

        responses = burst(engine, stub, points, 3, opened=opened)
    assert [r.status for r in responses] == [pb.FRAME_STATUS_OK] * 3
    assert [r.timings.queue_ms >= 300 for r in responses[1:]] == [True, True], [
        r.timings.queue_ms for r in responses
    ]


def test_calls_answer_under_the_clients_request_id_or_one_of_their_own(
    detector: Detector, points: bytes
) -> None:
    """Detect sends x-request-id in its trailing metadata (also with an error), StreamDetect in its initial
    metadata: the client's own when sound, else a new one (a client's id goes into log lines)."""
    with serving(ready_engine(detector)) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        _, call = stub.Detect.with_call(
            pb.DetectRequest(points=points), metadata=(("x-request-id", "trace-7f3a"),), timeout=30
        )
        assert dict(call.trailing_metadata())["x-request-id"] == "trace-7f3a"
        _, call = stub.Detect.with_call(pb.DetectRequest(points=points), timeout=30)
        assert re.fullmatch(r"[0-9a-f]{32}", dict(call.trailing_metadata())["x-request-id"])
        with pytest.raises(grpc.RpcError) as refused:
            stub.Detect(
                pb.DetectRequest(points=points[:-4]),
                metadata=(("x-request-id", "two words; " + "x" * 200),),
                timeout=30,
            )
        assert refused.value.code() is grpc.StatusCode.INVALID_ARGUMENT
        given = dict(refused.value.trailing_metadata())["x-request-id"]
        assert re.fullmatch(r"[0-9a-f]{32}", given)  # replaced, not echoed into the log
        stream = stub.StreamDetect(
            iter([pb.DetectRequest(frame_id="a", points=points)]), metadata=(("x-request-id", "logger-1"),)
        )
        assert dict(stream.initial_metadata())["x-request-id"] == "logger-1"
        assert [r.frame_id for r in stream] == ["a"]


def test_drop_oldest_answers_dropped_frames_in_order_and_counts_them(
    detector: Detector, points: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="lasernet.grpc")
    engine = ready_engine(detector, GatedEngine, stream_policy="drop-oldest", stream_queue_size=2)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        dropped = lambda: sample(engine, "lasernet_stream_dropped_frames_total")  # noqa: E731
        # 8 frames: 0 runs, 6 and 7 are the newest two waiting, 1..5 were dropped for them.
        responses = burst(
            engine, stub, points, 8, opened=lambda: wait_until(lambda: dropped() == 5, "5 drops")
        )
    assert [r.frame_id for r in responses] == [f"frame-{i}" for i in range(8)]
    assert [r.timestamp_ns % 1000 for r in responses] == list(range(8))
    ok, gone = pb.FRAME_STATUS_OK, pb.FRAME_STATUS_DROPPED
    assert [r.status for r in responses] == [ok, gone, gone, gone, gone, gone, ok, ok]
    assert all("drop-oldest" in r.message and not r.detections for r in responses[1:6])
    counts = [r.dropped_frames for r in responses]
    assert counts == sorted(counts) and counts[-1] == 5 and all(c >= 1 for c in counts[1:6])
    assert requests_total(engine, "StreamDetect", "dropped") == 5
    assert requests_total(engine, "StreamDetect", "ok") == 3
    # each drop is a debug line too, untimed: the frame was never detected
    lines = [r.getMessage() for r in caplog.records if r.name == "lasernet.grpc"]
    drops = [line for line in lines if "dropped" in line]
    assert len(drops) == 5
    # each names the frame dropped and the stream's call, by its id
    pattern = r"grpc StreamDetect frame 'frame-(\d)' from ipv4:\S+ \[request ([0-9a-f]{32})\]: dropped"
    matches = [re.fullmatch(pattern, line) for line in drops]
    assert all(matches), drops
    assert [int(m.group(1)) for m in matches] == [1, 2, 3, 4, 5] and len({m.group(2) for m in matches}) == 1


def test_queue_policy_drops_nothing(detector: Detector, points: bytes) -> None:
    """Frames sent faster than detected: the queue fills to its size and holds there (the reader stops
    reading, with one more frame in its hand, which waits too), and every frame is answered OK in order.
    The gate opens only once the queue is full with frames still unread, so the test cannot pass because
    the burst never overflowed it."""
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=2)
    waiting = lambda: sample(engine, "lasernet_stream_waiting_frames")  # noqa: E731

    def full_and_held() -> None:
        wait_until(lambda: waiting() == 3, "the queue to fill and the reader to hold a frame")
        time.sleep(0.3)  # the reader's chance to take a fourth frame, which this policy must refuse
        assert waiting() == 3

    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        responses = burst(engine, pb_grpc.DetectorStub(channel), points, 8, opened=full_and_held)
        wait_until(lambda: waiting() == 0, "the queue to empty")
    assert [r.frame_id for r in responses] == [f"frame-{i}" for i in range(8)]
    assert {r.status for r in responses} == {pb.FRAME_STATUS_OK}
    assert {r.dropped_frames for r in responses} == {0}
    assert sample(engine, "lasernet_stream_dropped_frames_total") == 0


def test_bad_frames_mid_stream_are_answered_and_later_frames_succeed(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, stream_policy="queue")  # a fast sender must not see drops here
    nan = np.frombuffer(points, "<f4").copy()
    nan[5] = np.nan
    requests = [
        frame(points, 0),
        frame(points[:-3], 1),
        frame(points, 2),
        frame(nan.tobytes(), 3),
        frame(points, 4, fields=["x", "y", "z", "reflectivity"]),
        frame(points, 5),
        frame(points, 6, min_scores={"car": 1.0}),
        frame(points, 7),
    ]
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        responses = list(pb_grpc.DetectorStub(channel).StreamDetect(iter(requests), timeout=30))
    ok, bad = pb.FRAME_STATUS_OK, pb.FRAME_STATUS_INVALID_ARGUMENT
    assert [r.frame_id for r in responses] == [q.frame_id for q in requests]
    assert [r.status for r in responses] == [ok, bad, ok, bad, bad, ok, bad, ok]
    assert "not a multiple of 16" in responses[1].message
    assert "non-finite" in responses[3].message
    assert "unknown field 'reflectivity'" in responses[4].message
    assert "min_scores: no class 'car'" in responses[6].message
    assert responses[5].detections == responses[7].detections == responses[0].detections  # same sweep
    assert requests_total(engine, "StreamDetect", "invalid_argument") == 4


def test_frame_that_waits_past_the_timeout_is_deadline_exceeded(detector: Detector, points: bytes) -> None:
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", request_timeout_s=0.5)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        feeder = Feeder()
        responses = pb_grpc.DetectorStub(channel).StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        engine.wait_entered()
        feeder.send(frame(points, 1), frame(points, 2))
        time.sleep(0.9)  # frames 1 and 2 wait in the queue past request_timeout_s
        engine.gate.set()
        got = [next(responses) for _ in range(3)]
        feeder.send(frame(points, 3))  # a frame sent now starts in time
        got.append(next(responses))
        feeder.close()
        assert list(responses) == []
    late = pb.FRAME_STATUS_DEADLINE_EXCEEDED
    assert [r.status for r in got] == [pb.FRAME_STATUS_OK, late, late, pb.FRAME_STATUS_OK]
    assert "request_timeout_s=0.5" in got[1].message and not got[1].detections
    assert requests_total(engine, "StreamDetect", "deadline_exceeded") == 2


def test_stream_frame_waits_for_a_slot_while_others_hold_max_in_flight(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, GatedEngine, max_in_flight=1, request_timeout_s=5)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        unary = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()  # the unary call holds the only slot
        responses = stub.StreamDetect(iter([frame(points, 0)]), timeout=WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while sample(engine, "lasernet_open_streams") < 1:  # the stream is open, its frame on its way
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.3)  # the frame waits while the slot is held (how long exactly depends on the reader)
        engine.gate.set()
        (response,) = list(responses)
        assert unary.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
    # It came while the only slot was held, and was answered OK instead of RESOURCE_EXHAUSTED: it waited.
    assert response.status == pb.FRAME_STATUS_OK
    # It waited while the slot was held (most of the 0.3 s), not a frame that ran beside the unary call.
    assert response.timings.queue_ms >= 100
    assert requests_total(engine, "StreamDetect", "overloaded") == 0


def test_a_stream_frame_waiting_for_a_slot_when_its_stream_is_cancelled_counts_cancelled(
    detector: Detector, points: bytes
) -> None:
    """The frame has left the stream's queue to wait for a detection slot: the cancel's count of the
    frames left waiting did not see it, and it was counted nowhere."""
    engine = ready_engine(detector, GatedEngine, max_in_flight=1)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        unary = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()  # the unary call holds the only slot
        feeder = Feeder()
        stream = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
        try:
            feeder.send(frame(points, 0))
            wait_until(lambda: sample(engine, "lasernet_open_streams") == 1, "the stream to open")
            time.sleep(0.3)  # the frame is read, off the queue, waiting for the slot
            assert sample(engine, "lasernet_stream_waiting_frames") == 0
            stream.cancel()
            wait_until(lambda: requests_total(engine, "StreamDetect", "cancelled") == 1, "the frame counted")
        finally:
            feeder.close()
            engine.gate.set()
        assert unary.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0, "the stream to end")
    assert requests_total(engine, "StreamDetect", "ok") == 0


def test_stream_frame_without_a_slot_by_its_deadline_is_deadline_exceeded(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, GatedEngine, max_in_flight=1, request_timeout_s=0.2)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        unary = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        (response,) = list(stub.StreamDetect(iter([frame(points, 0)]), timeout=WAIT_S))
        engine.gate.set()
        assert unary.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
    assert response.status == pb.FRAME_STATUS_DEADLINE_EXCEEDED
    assert "max_in_flight=1" in response.message


@pytest.mark.parametrize("how", ["cancel while detecting", "cancel while idle", "close the channel"])
def test_client_that_goes_away_mid_stream_leaves_nothing_behind(
    detector: Detector, points: bytes, how: str
) -> None:
    engine = ready_engine(detector, GatedEngine)
    with serving(engine) as server:
        channel = grpc.insecure_channel(target(server))
        feeder = Feeder()
        responses = pb_grpc.DetectorStub(channel).StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0), frame(points, 1))
        engine.wait_entered()
        if how == "cancel while idle":
            engine.gate.set()
            assert [next(responses).status for _ in range(2)] == [pb.FRAME_STATUS_OK] * 2
        else:  # frame 1 read and waiting behind frame 0
            wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 1, "frame 1 to wait")
        assert sample(engine, "lasernet_open_streams") == 1
        if how == "close the channel":
            channel.close()
        else:
            responses.cancel()
        wait_until(lambda: server._servicer._rpcs == 0, "the server to see the call end")
        engine.gate.set()
        wait_until(lambda: engine.in_flight == 0, "in-flight detections to end")
        # what nobody received is counted so: frame 0 detected after the client went, frame 1 never
        answered = 2 if how == "cancel while idle" else 0
        wait_until(
            lambda: requests_total(engine, "StreamDetect", "cancelled") == 2 - answered, "frames counted"
        )
        assert requests_total(engine, "StreamDetect", "ok") == answered
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0, "open_streams back to 0")
        wait_until(lambda: readers_alive() == 0, "the reader thread to end")
        channel.close()
        with grpc.insecure_channel(target(server)) as fresh:  # and the server still serves
            assert pb_grpc.DetectorStub(fresh).Detect(pb.DetectRequest(points=points), timeout=10).status == 1


def test_a_frame_the_reader_holds_for_room_is_waiting_and_counted_when_the_client_goes(
    detector: Detector, points: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under "queue", the frame read while the queue is full waits in the reader's hand: the gauge left it
    out (2 of 3 received frames waiting), and a cancel counted the queued two cancelled, not it."""
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=2)
    holding = reader_waiting_for_room(monkeypatch)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        feeder = Feeder()
        responses = pb_grpc.DetectorStub(channel).StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        engine.wait_entered()  # frame 0 detecting
        feeder.send(frame(points, 1), frame(points, 2), frame(points, 3))
        assert holding.wait(WAIT_S), "the reader never held frame 3"
        wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 3, "three frames waiting")
        responses.cancel()
        wait_until(lambda: server._servicer._rpcs == 0, "the server to see the cancel")
        engine.gate.set()
        wait_until(lambda: requests_total(engine, "StreamDetect", "cancelled") == 4, "every frame counted")
        wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 0, "the gauge back to 0")
    assert requests_total(engine, "StreamDetect", "ok") == 0


def test_queue_policy_slows_the_sender_through_flow_control(detector: Detector, rng) -> None:
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=2)
    payload, total, sent = sweep_bytes(rng, 4000), 2000, [0]  # 64 kB frames, 128 MB if all were taken

    def requests():
        for i in range(total):
            sent[0] = i + 1
            yield frame(payload, i)

    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        responses = pb_grpc.DetectorStub(channel).StreamDetect(requests(), timeout=60)
        engine.wait_entered()  # frame 0 is stuck in a slow detection
        last = -1
        while last != sent[0]:  # until the sender blocks
            last = sent[0]
            time.sleep(0.3)
        assert sent[0] < total / 4
        assert sample(engine, "lasernet_stream_dropped_frames_total") == 0
        responses.cancel()
        engine.gate.set()
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0 and engine.in_flight == 0, "cleanup")
        wait_until(lambda: readers_alive() == 0, "the reader thread to end")


def test_client_that_stops_reading_makes_the_server_stop_reading(detector: Detector, rng) -> None:
    """Responses back up, so the server stops taking frames (drop-oldest included: its tombstones are
    bounded too) and gRPC flow control blocks the sender: the server's memory for the stream stays
    bounded however much the client tries to send."""
    engine = ready_engine(detector, stream_policy="drop-oldest", stream_queue_size=2)
    # Frame ids too long to be valid: each frame is refused at once, its answer echoing 256 characters of
    # the id; a client window of 16 KiB holds some 40 of those answers before gRPC blocks the server's send.
    payload, tag = sweep_bytes(rng, 1000), "x" * 16_000
    total, sent = 3000, [0]
    small_window = [("grpc.http2.bdp_probe", 0), ("grpc.http2.lookahead_bytes", 16 << 10)]

    def requests():
        for i in range(total):
            sent[0] = i + 1
            yield pb.DetectRequest(frame_id=f"{tag}{i}", points=payload)

    with serving(engine) as server, grpc.insecure_channel(target(server), options=small_window) as channel:
        responses = pb_grpc.DetectorStub(channel).StreamDetect(requests(), timeout=60)  # never read
        taken = lambda: sum(  # noqa: E731 (frames the server has answered or dropped)
            requests_total(engine, "StreamDetect", outcome) for outcome in ("invalid_argument", "dropped")
        )
        wait_until(lambda: taken() > 0, "the first frame")
        last = (-1.0, -1)
        while last != (taken(), sent[0]):  # until the server stops taking frames and the sender blocks
            last = (taken(), sent[0])
            time.sleep(0.3)
        assert sent[0] < total / 2
        responses.cancel()
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0 and engine.in_flight == 0, "cleanup")
        wait_until(lambda: readers_alive() == 0, "the reader thread to end")


# --------------------------------------------------------------------------- access control, TLS, shutdown
def test_api_keys_guard_every_detector_call_but_not_health_and_never_appear_in_logs(
    detector: Detector, points: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    key, wrong = "s3cret-key-in-settings", "guessed-key-from-client"
    engine = ready_engine(detector, api_keys=(key,))
    caplog.set_level(logging.DEBUG)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        request = pb.DetectRequest(points=points)
        for metadata in ((), (("authorization", f"Bearer {wrong}"),), (("authorization", key),)):
            code, details = rpc_code(lambda m=metadata: stub.Detect(request, metadata=m, timeout=5))
            assert code is grpc.StatusCode.UNAUTHENTICATED and key not in details and wrong not in details
        code, _ = rpc_code(lambda: next(stub.StreamDetect(iter([frame(points, 0)]), timeout=5)))
        assert code is grpc.StatusCode.UNAUTHENTICATED
        code, _ = rpc_code(lambda: stub.GetModel(pb.GetModelRequest(), timeout=5))
        assert code is grpc.StatusCode.UNAUTHENTICATED
        good = (("authorization", f"Bearer {key}"),)
        assert stub.GetModel(pb.GetModelRequest(), metadata=good, timeout=10).model.classes
        assert stub.Detect(request, metadata=good, timeout=10).status == pb.FRAME_STATUS_OK
        streamed = list(stub.StreamDetect(iter([frame(points, 0)]), metadata=good, timeout=10))
        assert [r.status for r in streamed] == [pb.FRAME_STATUS_OK]
        assert health_status(channel) == SERVING  # probes need no key
    refusals = [
        r.getMessage() for r in caplog.records if r.name == "lasernet.grpc" and "refused" in r.message
    ]
    assert len(refusals) == 5
    assert all("127.0.0.1" in line for line in refusals)
    assert sum("refused Detect" in line for line in refusals) == 3
    assert sum("refused StreamDetect" in line for line in refusals) == 1
    assert sum("refused GetModel" in line for line in refusals) == 1
    assert key not in caplog.text and wrong not in caplog.text
    assert requests_total(engine, "Detect", "unauthenticated") == 3


def test_every_answer_is_one_debug_line_with_method_peer_outcome_and_time(
    detector: Detector, points: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    """gRPC's counterpart of uvicorn's access lines: at debug level one line per Detect call and per stream
    frame, none at info."""
    engine = ready_engine(detector)

    def lines() -> list[str]:
        ours = (r for r in caplog.records if r.name == "lasernet.grpc")
        return [r.getMessage() for r in ours if r.levelno == logging.DEBUG]

    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        caplog.set_level(logging.INFO)
        assert stub.Detect(pb.DetectRequest(points=points), timeout=10).status == pb.FRAME_STATUS_OK
        assert lines() == []
        caplog.set_level(logging.DEBUG)
        assert stub.Detect(pb.DetectRequest(points=points), timeout=10).status == pb.FRAME_STATUS_OK
        assert rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points[:-3]), timeout=10))[0] is (
            grpc.StatusCode.INVALID_ARGUMENT
        )
        streamed = list(stub.StreamDetect(iter([frame(points, 0), frame(points[:-3], 1)]), timeout=10))
        assert [r.status for r in streamed] == [pb.FRAME_STATUS_OK, pb.FRAME_STATUS_INVALID_ARGUMENT]
    got = lines()
    assert len(got) == 4, got
    pattern = (
        r"grpc (Detect|StreamDetect)(?: frame '(frame-\d)')? from ipv4:127\.0\.0\.1:\d+ "
        r"\[request [0-9a-f]{32}\]: (ok|invalid_argument) in \d+\.\d ms"
    )
    matches = [re.fullmatch(pattern, line) for line in got]
    assert all(matches), got
    assert [m.group(1) for m in matches] == ["Detect", "Detect", "StreamDetect", "StreamDetect"]
    assert [m.group(2) for m in matches] == [
        None,
        None,
        "frame-0",
        "frame-1",
    ]  # a stream's lines name the frame
    assert [m.group(3) for m in matches] == ["ok", "invalid_argument", "ok", "invalid_argument"]


@pytest.fixture(scope="module")
def certificates(tmp_path_factory: pytest.TempPathFactory):
    return make_certificates(tmp_path_factory.mktemp("certs"))


def test_tls(detector: Detector, points: bytes, certificates) -> None:
    c = certificates
    engine = ready_engine(detector, tls_cert_file=c.server_cert, tls_key_file=c.server_key)
    with serving(engine) as server:
        credentials = grpc.ssl_channel_credentials(root_certificates=c.ca.read_bytes())
        with grpc.secure_channel(target(server), credentials) as channel:
            response = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=points), timeout=10)
            assert response.status == pb.FRAME_STATUS_OK
        with grpc.insecure_channel(target(server)) as plain:
            code, _ = rpc_code(
                lambda: pb_grpc.DetectorStub(plain).Detect(pb.DetectRequest(points=points), timeout=5)
            )
            assert code is grpc.StatusCode.UNAVAILABLE


def test_mutual_tls_refuses_a_client_without_a_certificate(
    detector: Detector, points: bytes, certificates
) -> None:
    c = certificates
    engine = ready_engine(
        detector, tls_cert_file=c.server_cert, tls_key_file=c.server_key, grpc_client_ca_file=c.ca
    )
    ca = c.ca.read_bytes()
    with serving(engine) as server:
        anonymous = grpc.ssl_channel_credentials(root_certificates=ca)
        with grpc.secure_channel(target(server), anonymous) as channel:
            code, _ = rpc_code(lambda: health_status(channel))
            assert code is grpc.StatusCode.UNAVAILABLE
        identified = grpc.ssl_channel_credentials(
            root_certificates=ca,
            private_key=c.client_key.read_bytes(),
            certificate_chain=c.client_cert.read_bytes(),
        )
        with grpc.secure_channel(target(server), identified) as channel:
            response = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=points), timeout=10)
            assert response.status == pb.FRAME_STATUS_OK


def test_graceful_stop_finishes_in_flight_work_refuses_new_calls_and_ends_streams(
    detector: Detector, points: bytes
) -> None:
    engine = ready_engine(detector, GatedEngine, stream_policy="queue")
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        stub = pb_grpc.DetectorStub(channel)
        running = stub.Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        feeder = Feeder()
        stream = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0), frame(points, 1))
        engine.wait_entered()  # frame 0 detecting, frame 1 waiting
        done = server.stop(grace=WAIT_S)
        with grpc.insecure_channel(target(server)) as late:
            code, _ = rpc_code(
                lambda: pb_grpc.DetectorStub(late).Detect(pb.DetectRequest(points=points), timeout=5)
            )
            # refused: UNAVAILABLE, or CANCELLED where gRPC core had taken the call in just as the stop came
            # and cancels it itself, before any handler (seen once in CI on a loaded 2-core machine)
            assert code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)
        assert not done.is_set()
        engine.gate.set()
        assert running.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK
        # the frame being detected and the one waiting are answered (read before the stop: a stop detects
        # them as it finishes the detections in flight) ...
        answered = [(r.frame_id, r.status) for r in (next(stream) for _ in range(2))]
        assert answered == [("frame-0", pb.FRAME_STATUS_OK), ("frame-1", pb.FRAME_STATUS_OK)]
        code, details = rpc_code(lambda: next(stream))  # ... then the stream ends, so the client reconnects
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
        assert done.wait(WAIT_S)
    assert engine.in_flight == 0 and sample(engine, "lasernet_open_streams") == 0


@pytest.mark.parametrize("policy", ["queue", "drop-oldest"])
def test_a_draining_stream_answers_every_frame_it_has_read_then_ends_unavailable(
    detector: Detector, points: bytes, policy: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A drain (SIGTERM's first step) seals each stream: frames already read are detected, or answered
    DROPPED in their turn, and the stream then ends UNAVAILABLE, so a frame left unanswered (what a
    client resends elsewhere) was never detected. Under "queue" that includes the frame the reader held
    while it waited for room; new work is refused meanwhile. The server is built before the model loads
    and drains later than half its grace after that, as `lasernet serve` does."""
    engine = GatedEngine(
        service_settings(stream_policy=policy, stream_queue_size=1, shutdown_grace_s=1.0), detector=detector
    )
    holding = reader_waiting_for_room(monkeypatch)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        engine.load()
        time.sleep(0.6)  # past half the grace since the server was built (and its state first told)
        stub = pb_grpc.DetectorStub(channel)
        feeder = Feeder()
        stream = stub.StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        engine.wait_entered()  # frame 0 detecting
        feeder.send(frame(points, 1), frame(points, 2))
        if policy == "queue":  # frame 1 waits, the reader holds frame 2 until there is room
            assert holding.wait(WAIT_S), "the reader never waited for room with frame 2"
            # both received and waiting: the held one too (the gauge said 1)
            wait_until(
                lambda: sample(engine, "lasernet_stream_waiting_frames") == 2, "the held frame counted"
            )
        else:  # frame 2 arrived: frame 1 became a tombstone
            wait_until(lambda: sample(engine, "lasernet_stream_dropped_frames_total") == 1, "a drop")
        engine.begin_drain()
        code, details = rpc_code(lambda: stub.Detect(pb.DetectRequest(points=points), timeout=5))
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
        if policy == "queue":  # sealed, the queue takes the frame in the reader's hand beyond its size
            wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 2, "the held frame")
        engine.gate.set()
        answered = [(r.frame_id, r.status) for r in (next(stream) for _ in range(3))]
        second = pb.FRAME_STATUS_OK if policy == "queue" else pb.FRAME_STATUS_DROPPED
        assert answered == [
            ("frame-0", pb.FRAME_STATUS_OK), ("frame-1", second), ("frame-2", pb.FRAME_STATUS_OK)
        ]  # fmt: skip
        code, details = rpc_code(lambda: next(stream))
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
        wait_until(lambda: sample(engine, "lasernet_open_streams") == 0, "the stream's call to end")
    assert engine.in_flight == 0 and sample(engine, "lasernet_stream_waiting_frames") == 0
    assert requests_total(engine, "StreamDetect", "ok") == (3 if policy == "queue" else 2)


def test_a_draining_stream_starts_no_frame_after_half_the_grace_and_leaves_it_undetected(
    detector: Detector, points: bytes
) -> None:
    """Frames waiting in a sealed stream start only in the first half of shutdown_grace_s; the second
    half is for them to finish and be answered. A frame that could not start is left unanswered and
    undetected (so resending it elsewhere is safe), not cancelled mid-detection as the grace runs out."""
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", shutdown_grace_s=0.4)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        feeder = Feeder()
        stream = pb_grpc.DetectorStub(channel).StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(frame(points, 0))
        engine.wait_entered()  # frame 0 detecting
        feeder.send(frame(points, 1))
        wait_until(lambda: sample(engine, "lasernet_stream_waiting_frames") == 1, "frame 1 to wait")
        engine.begin_drain()
        time.sleep(0.3)  # past half the grace while frame 0 still runs
        engine.gate.set()
        first = next(stream)
        assert (first.frame_id, first.status) == ("frame-0", pb.FRAME_STATUS_OK)
        code, details = rpc_code(lambda: next(stream))
        assert code is grpc.StatusCode.UNAVAILABLE and "shutting down" in details
    assert engine.entered.acquire(timeout=0.2) is False, "frame 1 was detected after all"
    assert requests_total(engine, "StreamDetect", "ok") == 1


def test_graceful_stop_ends_open_health_watches_once_no_detector_call_is_left(
    detector: Detector, points: bytes
) -> None:
    """A health Watch stream (Envoy, Linkerd and grpc-health clients keep one open) would hold the stop for
    the whole grace period; it is cancelled once the last Detector call has been answered."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    engine = ready_engine(detector, GatedEngine)
    with serving(engine) as server, grpc.insecure_channel(target(server)) as channel:
        watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(), timeout=120)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        running = pb_grpc.DetectorStub(channel).Detect.future(pb.DetectRequest(points=points), timeout=WAIT_S)
        engine.wait_entered()
        start = time.monotonic()
        done = server.stop(grace=60)
        assert not done.wait(0.5)  # the detection in flight holds it ...
        engine.gate.set()
        assert running.result(timeout=WAIT_S).status == pb.FRAME_STATUS_OK  # ... and is answered
        assert done.wait(WAIT_S), "the open Watch held the stop towards its 60 s grace"
        assert time.monotonic() - start < WAIT_S
        with pytest.raises(grpc.RpcError):  # the Watch ended (after NOT_SERVING), so the client reconnects
            for update in watch:
                assert update.status != health_pb2.HealthCheckResponse.SERVING


def _ipv6_loopback() -> bool:
    import socket

    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.skipif(not _ipv6_loopback(), reason="this machine has no IPv6 loopback (::1)")
def test_an_ipv6_host_setting_binds_and_serves(detector: Detector, points: bytes) -> None:
    # LASERNET_HOST=:: (or ::1) is what uvicorn takes for IPv6; the gRPC address needs it in brackets.
    from service.grpc_server import create_grpc_server

    engine = ready_engine(detector, host="::1")
    server = create_grpc_server(engine)
    server.start()
    try:
        with grpc.insecure_channel(f"[::1]:{server.port}") as channel:
            answer = pb_grpc.DetectorStub(channel).Detect(pb.DetectRequest(points=points), timeout=WAIT_S)
            assert answer.status == pb.FRAME_STATUS_OK
    finally:
        server.stop(0).wait(WAIT_S)


def test_dropped_frames_keep_bounded_ids_and_the_reader_stops_at_max_tombstones() -> None:
    """drop-oldest keeps a dropped frame's id to answer it: at most MAX_FRAME_ID characters of it (the
    rest could be megabytes a frame), and at most MAX_TOMBSTONES of them before the reader stops."""
    from service.engine import MAX_FRAME_ID
    from service.grpc_server import MAX_TOMBSTONES, _StreamQueue

    queue = _StreamQueue("drop-oldest", 1, lambda frame_id: None)
    for i in range(
        MAX_TOMBSTONES + 1
    ):  # the first waits; each next one turns the one before into a tombstone
        assert queue.put(pb.DetectRequest(frame_id=f"{i}" + "€" * 100_000))
    assert queue.dropped == MAX_TOMBSTONES
    blocked = threading.Thread(target=queue.put, args=(pb.DetectRequest(frame_id="next"),), daemon=True)
    blocked.start()
    blocked.join(0.3)
    assert blocked.is_alive(), "the reader went on past MAX_TOMBSTONES dropped frames"
    tombstone = queue.get()
    assert tombstone.request is None and len(tombstone.frame_id) == MAX_FRAME_ID
    assert tombstone.frame_id.startswith("0€")
    blocked.join(WAIT_S)  # the client took a tombstone's answer: room again
    assert not blocked.is_alive()


@pytest.mark.parametrize("policy", ["queue", "drop-oldest"])
def test_a_sealed_queue_hands_out_what_it_holds_then_none_and_takes_no_new_frame(policy: str) -> None:
    """seal() (a drain) is not a half-close: the frames queued still come out in order, then None with
    the stream not exhausted (so it ends UNAVAILABLE, not OK); a frame put after the seal came after the
    drain began and is discarded (neither answered nor detected), and put says stop reading."""
    from service.grpc_server import _StreamQueue

    changes: list[int] = []
    queue = _StreamQueue(policy, 2, lambda frame_id: None, changes.append)
    assert queue.put(pb.DetectRequest(frame_id="a"))
    queue.seal()
    assert queue.sealed and not queue.put(pb.DetectRequest(frame_id="b"))
    assert queue.dropped == 0 and sum(changes) == 1
    assert queue.get().frame_id == "a" and queue.get() is None and not queue.exhausted
    queue.finish()  # the client half-closes after all: every frame was answered, a normal end
    assert queue.exhausted
    queue.close()
    assert not queue.put(pb.DetectRequest(frame_id="c")) and queue.get() is None and sum(changes) == 0


def test_a_failing_reader_seals_its_stream_so_it_does_not_end_ok() -> None:
    """An unexpected error in the reader thread must not pass for the client's half-close (an OK end
    while the client is still sending): the frames read before it are handed out, then the queue says
    the reading failed."""
    from service.grpc_server import _read_requests, _StreamQueue

    def requests():
        yield pb.DetectRequest(frame_id="a")
        raise ValueError("a bug in the reader's path")

    queue = _StreamQueue("queue", 2, lambda frame_id: None)
    _read_requests(requests(), queue)
    assert queue.get().frame_id == "a" and queue.get() is None
    assert queue.read_failed and not queue.exhausted


def test_a_reader_blocked_on_a_full_queue_wakes_at_the_seal_and_queues_its_frame() -> None:
    from service.grpc_server import _StreamQueue

    queue = _StreamQueue("queue", 1, lambda frame_id: None)
    assert queue.put(pb.DetectRequest(frame_id="a"))
    results: list[bool] = []
    blocked = threading.Thread(target=lambda: results.append(queue.put(pb.DetectRequest(frame_id="b"))))
    blocked.start()
    blocked.join(0.3)
    assert blocked.is_alive(), "put did not wait for room under the queue policy"
    queue.seal()
    blocked.join(WAIT_S)
    assert results == [False]
    assert [queue.get().frame_id, queue.get().frame_id] == ["a", "b"] and queue.get() is None


@pytest.mark.parametrize("policy", ["queue", "drop-oldest"])
def test_waiting_frames_are_counted_through_puts_drops_gets_and_close(policy: str) -> None:
    """The waiting-frames gauge's changes add up, after every step of a random run, to the frames a plain
    list model of the queue holds (tombstones not counted), and to 0 once the queue is closed."""
    from service.grpc_server import _StreamQueue

    rng = np.random.default_rng(7)
    changes: list[int] = []
    for run in range(20):
        changes.clear()
        queue = _StreamQueue(policy, 3, lambda frame_id: None, changes.append)
        model: list[bool] = []  # True: a waiting frame, False: a tombstone
        for step in range(60):
            waiting = sum(model)
            if rng.random() < 0.6 and (policy == "drop-oldest" or waiting < 3):
                assert queue.put(pb.DetectRequest(frame_id=f"{run}-{step}"))
                if waiting == 3:  # drop-oldest: the oldest waiting frame becomes a tombstone
                    model[model.index(True)] = False
                model.append(True)
            elif model:
                got = queue.get()
                assert (got.request is not None) == model.pop(0)
            assert sum(changes) == sum(model), (run, step)
        queue.close()
        assert sum(changes) == 0


def test_headings_on_the_wire_stay_in_the_protos_interval_as_float32_holds_it() -> None:
    # A heading just above -π rounds to -float32(π) in the float32 field, outside (-π, π]; it goes out as
    # +float32(π), the same angle. Every other heading goes out as the nearest float32.
    f32_pi = float(np.float32(math.pi))
    from service.grpc_server import _MINUS_PI_EDGE

    # the edge float32 rounds to -float32(π) and its neighbours, as well as ordinary headings
    edge = [_MINUS_PI_EDGE, float(np.nextafter(_MINUS_PI_EDGE, 0)), float(np.nextafter(_MINUS_PI_EDGE, -4))]
    headings = [-math.pi + 1e-9, -math.pi + 1e-7, *edge, -3.0, 0.0, 1e-12, 3.0, math.pi - 1e-9, math.pi]
    box = dict(
        label="vehicle", score=1.0, probability=0.9, center=(1.0, 2.0), z=0.5, size=(4.0, 2.0, 1.5),
        corners=((0.0, 0.0),) * 4, sigma=0.1, variance=0.01, component=0, num_points=10,
    )  # fmt: skip
    response = pb.DetectResponse()
    _add_detections(response, [Detection(heading=h, **box) for h in headings])
    sent = [d.heading for d in pb.DetectResponse.FromString(response.SerializeToString()).detections]
    assert all(-f32_pi < h <= f32_pi for h in sent)
    for h, got in zip(headings, sent, strict=True):
        want = f32_pi if float(np.float32(h)) == -f32_pi else float(np.float32(h))
        assert got == want
    assert sent[0] == f32_pi and sent[1] == float(np.float32(-math.pi + 1e-7)) > -f32_pi
