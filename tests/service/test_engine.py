"""The transport-neutral service core: settings, admission, auth, decoding, deadlines, metrics, lifecycle."""

from __future__ import annotations

import io
import json
import math
import subprocess
import threading
import time
import tracemalloc

import numpy as np
import pytest

from service.engine import (
    MAX_FRAME_ID,
    BodyTooLargeError,
    DetectionEngine,
    EngineState,
    UnsupportedMediaTypeError,
    outcome_of,
)
from service.errors import (
    DeadlineExceededError,
    InvalidSweepError,
    LaserNetError,
    ModelError,
    NotReadyError,
    OverloadedError,
    UnauthenticatedError,
)
from service.settings import ServiceSettings, load_settings
from service.sweep import sweep_from_array


def _points(rng: np.random.Generator, n: int = 500) -> np.ndarray:
    xyz = rng.uniform([2, -20, -2], [40, 20, 1], (n, 3))
    return np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)


@pytest.fixture(scope="module")
def engine(tiny_model_path) -> DetectionEngine:
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path, max_in_flight=2, max_body_bytes=4 << 20))
    engine.load()
    return engine


# ---------------------------------------------------------------- settings


def test_settings_come_from_prefixed_environment_and_flags_win(monkeypatch):
    monkeypatch.setenv("LASERNET_HTTP_PORT", "9123")
    monkeypatch.setenv("LASERNET_MAX_IN_FLIGHT", "7")
    monkeypatch.setenv("LASERNET_STREAM_POLICY", "queue")
    settings = load_settings(http_port=9200, grpc_port=None)
    assert settings.http_port == 9200  # the flag
    assert settings.max_in_flight == 7 and settings.stream_policy == "queue"  # the environment
    assert settings.grpc_port == 50051  # the default (a None flag is "not given")


def test_choice_settings_take_any_case(monkeypatch):
    """LASERNET_LOG_LEVEL=INFO, as logging names its levels, stopped the server at start-up."""
    for name, text, value in (
        ("LOG_LEVEL", "INFO", "info"),
        ("LOG_FORMAT", "JSON", "json"),
        ("STREAM_POLICY", " Drop-Oldest ", "drop-oldest"),
        ("RING_METHOD", "Geometry", "geometry"),
        ("HTTP_PARSER", "H11", "h11"),
        ("EVENT_LOOP", "AsyncIO", "asyncio"),
    ):
        monkeypatch.setenv(f"LASERNET_{name}", text)
        assert getattr(load_settings(), name.lower()) == value
    monkeypatch.setenv("LASERNET_LOG_LEVEL", "LOUD")
    with pytest.raises(LaserNetError, match="LASERNET_LOG_LEVEL"):
        load_settings()


def test_api_keys_from_a_comma_list_and_a_file(tmp_path, monkeypatch):
    keys = tmp_path / "keys"
    keys.write_text("# rotated 2026-12\nfile-key-1\n\n  file-key-2  \n")
    monkeypatch.setenv("LASERNET_API_KEYS", "env-a, env-b")
    settings = load_settings(api_keys_file=keys)
    assert settings.accepted_keys() == ("env-a", "env-b", "file-key-1", "file-key-2")
    assert "env-a" not in repr(settings) and "env-a" not in str(settings)


def test_api_key_settings_that_hold_no_key_fail_closed(tmp_path, monkeypatch):
    """A secret mounted empty, or a list of commas, would turn authentication off without a word: refused,
    naming the variable. Blank (unset) stays authentication off, on purpose."""
    empty = tmp_path / "keys"
    empty.write_text("# rotated 2026-12, keys to come\n\n")
    with pytest.raises(LaserNetError, match=r"api_keys_file \(LASERNET_API_KEYS_FILE\) .* holds no key"):
        load_settings(api_keys_file=empty)
    with pytest.raises(LaserNetError, match=r"api_keys \(LASERNET_API_KEYS\).*holds no key"):
        load_settings(api_keys=" , ,")
    monkeypatch.setenv("LASERNET_API_KEYS", ",")
    with pytest.raises(LaserNetError, match="LASERNET_API_KEYS"):
        load_settings()
    with pytest.raises(LaserNetError, match=r"holds no key \(only blank lines and # comments\)$") as info:
        load_settings(api_keys="k1", api_keys_file=empty)  # refused too, but k1 would still guard
    assert "authentication would be off" not in str(info.value)
    monkeypatch.setenv("LASERNET_API_KEYS", "")
    assert load_settings().accepted_keys() == ()
    assert load_settings(api_keys="k1", api_keys_file=None).accepted_keys() == ("k1",)


def test_a_variable_set_to_nothing_is_unset_for_every_setting(monkeypatch) -> None:
    """A manifest's value left out (LASERNET_MAX_IN_FLIGHT=): the default, as the optional paths and counts
    always took it; it was "unable to parse string as an integer" for the others."""
    defaults = ServiceSettings()
    for name in ("max_in_flight", "http_port", "request_timeout_s", "log_level", "stream_policy", "model"):
        monkeypatch.setenv(f"LASERNET_{name.upper()}", "")
    settings = load_settings()
    for name in ("max_in_flight", "http_port", "request_timeout_s", "log_level", "stream_policy", "model"):
        assert getattr(settings, name) == getattr(defaults, name), name


def test_time_and_size_settings_beyond_what_the_servers_take_are_refused() -> None:
    """inf seconds overflowed uvicorn's grace and 2³¹ bytes gRPC's C ints, each a traceback after start."""
    for name, value in (
        ("shutdown_grace_s", math.inf),
        ("shutdown_grace_s", 1e400),
        ("request_timeout_s", math.inf),
        ("request_timeout_s", math.nan),
        ("grpc_max_message_bytes", 2**31),
        ("grpc_lookahead_bytes", 3_000_000_000),
        # "off" as a huge number: each large declared body was a 500 (numpy could not allocate it)
        ("max_body_bytes", 10**20),
        ("max_points", 10**12),
        # GetModel's uint32: every GetModel failed INTERNAL
        ("stream_queue_size", 2**32),
    ):
        with pytest.raises(LaserNetError, match=rf"{name} \(LASERNET_{name.upper()}\)"):
            load_settings(**{name: value})


def test_an_api_key_no_authorization_header_can_carry_is_refused_without_being_shown(tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("good-key\nschlüssel-ä\n")
    with pytest.raises(LaserNetError, match=r"API key 2 .* outside printable ASCII") as info:
        load_settings(api_keys_file=keys)
    assert "schl" not in str(info.value)
    with pytest.raises(LaserNetError, match=r"API key 1 .* a space"):
        load_settings(api_keys="two words")


def test_a_path_or_thread_variable_set_to_nothing_is_unset(monkeypatch) -> None:
    """LASERNET_MODEL= would otherwise be the path "." (the working directory: "is a directory")."""
    for name in ("MODEL", "API_KEYS_FILE", "TLS_CERT_FILE", "TLS_KEY_FILE", "GRPC_CLIENT_CA_FILE", "THREADS"):
        monkeypatch.setenv(f"LASERNET_{name}", " ")
    settings = load_settings()
    assert settings.model is None and settings.threads is None and settings.tls_cert_file is None
    assert settings.api_keys_file is None and settings.grpc_client_ca_file is None
    # and so the model serve and detect look for is the default one (serve refused "names  , which is
    # not a file")
    from service.detector import default_model_path

    monkeypatch.delenv("LASERNET_MODEL")
    default = default_model_path()
    monkeypatch.setenv("LASERNET_MODEL", " ")
    assert default_model_path() == default
    # a path is taken as it is, spaces and all, as the settings take it (serve and detect agree)
    monkeypatch.setenv("LASERNET_MODEL", f" {default}")
    with pytest.raises(ModelError, match="which is not a file"):
        default_model_path()


@pytest.mark.parametrize("host", ["", "not a host", "127.0.0.1\n"])
def test_a_host_that_no_server_can_bind_is_refused_naming_the_variable(host: str) -> None:
    with pytest.raises(LaserNetError, match=r"host \(LASERNET_HOST\): .*interface address or host name"):
        load_settings(host=host)


def test_one_port_for_both_servers_is_refused_before_either_binds() -> None:
    with pytest.raises(LaserNetError) as refused:
        load_settings(http_port=45123, grpc_port=45123)
    # one line in the service's words (it read "invalid settings: settings: Value error, ...")
    assert str(refused.value) == (
        "invalid settings: http_port (LASERNET_HTTP_PORT) and grpc_port (LASERNET_GRPC_PORT) are both 45123: "
        "the REST and gRPC servers need a port each"
    )
    assert load_settings(http_port=0, grpc_port=0).http_port == 0  # any free port, each its own


def test_a_bracketed_ipv6_host_is_the_address_inside() -> None:
    # as written in a URL: the servers take the address, and bracket it where a URL or target needs it
    assert load_settings(host="[::1]").host == "::1" and load_settings(host="::").host == "::"


def test_tls_files_that_do_not_load_are_refused_naming_the_settings(tmp_path) -> None:
    """Loaded as the servers will: gRPC would otherwise log its own lines and report the port."""
    from tests.service.grpc_helpers import make_certificates

    certs = make_certificates(tmp_path)
    load_settings(tls_cert_file=certs.server_cert, tls_key_file=certs.server_key)  # the good pair loads
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n")
    for cert, key in (
        (garbage, certs.server_key),  # not PEM
        (certs.server_key, certs.server_cert),  # swapped
        (certs.server_cert, certs.client_key),  # the key of another certificate
    ):
        with pytest.raises(
            LaserNetError, match=r"LASERNET_TLS_CERT_FILE.*LASERNET_TLS_KEY_FILE.*cannot be loaded as a TLS"
        ):
            load_settings(tls_cert_file=cert, tls_key_file=key)
    encrypted = tmp_path / "encrypted.key"  # OpenSSL would prompt for its passphrase on the terminal
    subprocess.run(
        [
            "openssl",
            "pkey",
            "-in",
            str(certs.server_key),
            "-aes256",
            "-passout",
            "pass:secret",
            "-out",
            str(encrypted),
        ],
        check=True,
        capture_output=True,
    )
    with pytest.raises(LaserNetError, match=r"LASERNET_TLS_KEY_FILE.*is encrypted"):
        load_settings(tls_cert_file=certs.server_cert, tls_key_file=encrypted)
    with pytest.raises(LaserNetError, match=r"LASERNET_GRPC_CLIENT_CA_FILE.*is not a readable PEM file"):
        load_settings(
            tls_cert_file=certs.server_cert, tls_key_file=certs.server_key, grpc_client_ca_file=garbage
        )


def test_a_bad_flag_is_named_as_the_flag_and_a_bad_variable_as_the_variable(monkeypatch) -> None:
    monkeypatch.setenv("LASERNET_MAX_IN_FLIGHT", "0")
    with pytest.raises(LaserNetError) as info:
        load_settings(threads=0, flags={"threads": "--threads", "max_in_flight": "--max-in-flight"})
    message = str(info.value)
    assert "--threads (the threads setting)" in message and "LASERNET_THREADS" not in message
    # not given as a flag: the environment's value, named by its variable
    assert "max_in_flight (LASERNET_MAX_IN_FLIGHT)" in message and "--max-in-flight" not in message


def test_bad_settings_name_the_variable_and_never_echo_secrets(monkeypatch):
    monkeypatch.setenv("LASERNET_API_KEYS", "super-secret-key")
    with pytest.raises(LaserNetError) as info:
        load_settings(http_port=70000, max_in_flight=0, http_parser="nginx", event_loop="trio")
    message = str(info.value)
    assert "http_port (LASERNET_HTTP_PORT)" in message and "max_in_flight (LASERNET_MAX_IN_FLIGHT)" in message
    assert "http_parser (LASERNET_HTTP_PARSER)" in message and "event_loop (LASERNET_EVENT_LOOP)" in message
    assert "super-secret-key" not in message


def test_tls_files_must_exist_and_come_in_pairs(tmp_path):
    cert = tmp_path / "cert.pem"
    cert.write_text("x")
    with pytest.raises(LaserNetError, match=r"tls_cert_file \(LASERNET_TLS_CERT_FILE\) and tls_key_file"):
        load_settings(tls_cert_file=cert)
    with pytest.raises(LaserNetError, match="not a file"):
        load_settings(tls_cert_file=cert, tls_key_file=tmp_path / "missing.pem")
    with pytest.raises(LaserNetError, match="mutual TLS"):
        load_settings(grpc_client_ca_file=cert)


# ---------------------------------------------------------------- lifecycle


def test_missing_model_fails_load_with_the_reason_and_stays_not_ready(tmp_path):
    engine = DetectionEngine(ServiceSettings(model=tmp_path / "nope.onnx"))
    states: list[EngineState] = []
    engine.add_state_listener(states.append)
    with pytest.raises(ModelError, match="does not exist"):
        engine.load()
    assert engine.state is EngineState.FAILED and not engine.ready
    assert states == [EngineState.STARTING, EngineState.FAILED]
    with pytest.raises(NotReadyError, match=r"failed to load.*does not exist"):
        with engine.admit():
            pass


def test_not_ready_before_load_then_ready_then_draining(tiny_model_path):
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path))
    states: list[EngineState] = []
    engine.add_state_listener(states.append)
    for during_drain in (False, True):  # work taken in before a drain is no reason to admit a loading one
        with pytest.raises(NotReadyError, match="still loading"):
            with engine.admit(during_drain=during_drain):
                pass
    engine.load()
    assert engine.ready and b"lasernet_ready 1.0" in engine.metrics.exposition()
    engine.begin_drain()
    assert not engine.ready and b"lasernet_ready 0.0" in engine.metrics.exposition()
    with pytest.raises(NotReadyError, match="shutting down"):
        with engine.admit():
            pass
    # a stream's frames read before the drain still run (and hold a slot a drain waits for)
    with engine.admit(during_drain=True):
        assert engine.in_flight == 1 and not engine.wait_idle(0.01)
    assert engine.wait_idle(0.01)
    assert states == [EngineState.STARTING, EngineState.READY, EngineState.DRAINING]


def test_listeners_hear_draining_last_when_the_drain_comes_as_the_load_ends(tiny_model_path):
    # The load's READY, told a moment late, must not follow the drain's DRAINING (gRPC health would say
    # SERVING through the whole drain while every call is refused).
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path))
    told: list[EngineState] = []

    def slow_to_hear_ready(state: EngineState) -> None:
        if state is EngineState.READY:
            time.sleep(0.3)  # the gap between the change and the call, widened
        told.append(state)

    engine.add_state_listener(slow_to_hear_ready)
    loader = threading.Thread(target=engine.load)
    loader.start()
    deadline = time.monotonic() + 30
    while engine.state is EngineState.STARTING:
        assert time.monotonic() < deadline, "the model did not load"
        time.sleep(0.001)
    drainer = threading.Thread(target=engine.begin_drain)
    drainer.start()
    loader.join(30)
    drainer.join(30)
    assert engine.state is EngineState.DRAINING
    assert told[-1] is EngineState.DRAINING, told


def test_admission_refuses_at_once_beyond_max_in_flight_and_frees_slots(engine):
    with engine.admit(), engine.admit():
        assert engine.in_flight == 2
        start = time.perf_counter()
        with pytest.raises(OverloadedError, match="max_in_flight=2"):
            with engine.admit():
                pass
        assert time.perf_counter() - start < 0.05  # refused, not queued
    assert engine.in_flight == 0
    with pytest.raises(RuntimeError):
        with engine.admit():
            raise RuntimeError("a failing request still gives its slot back")
    assert engine.in_flight == 0


def test_wait_idle_waits_for_in_flight_work(engine):
    release = threading.Event()

    def hold():
        with engine.admit():
            release.wait(5)

    worker = threading.Thread(target=hold)
    worker.start()
    while engine.in_flight == 0:
        time.sleep(0.001)
    assert not engine.wait_idle(0.05)
    release.set()
    assert engine.wait_idle(5)
    worker.join()


# ---------------------------------------------------------------- auth


def test_authentication(tiny_model_path):
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path, api_keys="k-one,k-two"))
    assert engine.auth_enabled
    engine.authenticate("Bearer k-two")
    engine.authenticate("bearer   k-one ")
    for header, match in [
        (None, "missing API key"),
        ("", "missing API key"),
        ("Basic k-one", "malformed"),
        ("Bearer", "malformed"),
        ("Bearer k-three", "invalid API key"),
        ("Bearer k-one-and-more", "invalid API key"),
    ]:
        with pytest.raises(UnauthenticatedError, match=match) as info:
            engine.authenticate(header)
        assert "k-three" not in str(info.value) and "k-one" not in str(info.value)
    DetectionEngine(ServiceSettings(model=tiny_model_path)).authenticate(None)  # keys off: anyone


# ---------------------------------------------------------------- decoding


def test_the_three_encodings_decode_to_the_same_sweep(engine, rng):
    points = _points(rng)
    buffer = io.BytesIO()
    np.save(buffer, points)
    body = json.dumps({"points": points.tolist(), "frame_id": "f7", "timestamp_ns": 123}).encode()
    decoded = [
        engine.decode(points.tobytes()),
        engine.decode(buffer.getvalue(), media_type="application/x-npy"),
        engine.decode(body, media_type="application/json; charset=utf-8"),
    ]
    for d in decoded:
        np.testing.assert_array_equal(d.sweep.points, points)
        assert d.decode_ms >= 0
    assert (decoded[2].frame_id, decoded[2].timestamp_ns) == ("f7", 123)
    with_ring = np.column_stack([points, np.arange(len(points)) % 64]).astype(np.float32)
    sweep = engine.decode(with_ring.tobytes(), fields=("x", "y", "z", "intensity", "ring")).sweep
    np.testing.assert_array_equal(sweep.ring, np.arange(len(points)) % 64)


@pytest.mark.parametrize(
    ("body", "media_type", "error", "match"),
    [
        (b"", "application/octet-stream", InvalidSweepError, "empty body"),
        (b"\0" * 20, "application/octet-stream", InvalidSweepError, "not a multiple of 16"),
        (b"\0" * 16, "text/plain", UnsupportedMediaTypeError, "unsupported media type 'text/plain'"),
        (b"\0" * (5 << 20), "application/octet-stream", BodyTooLargeError, "max_body_bytes"),
        (b"{not json", "application/json", InvalidSweepError, "malformed JSON at line 1"),
        (b"\xff\xfe", "application/json", InvalidSweepError, "not valid UTF-8"),
        (b"[1, 2]", "application/json", InvalidSweepError, "must be an object"),
        (b'{"pts": []}', "application/json", InvalidSweepError, 'no "points" key'),
        (
            b'{"points": [[1,2,3,0.5]], "extra": 1}',
            "application/json",
            InvalidSweepError,
            "unknown keys.*'extra'",
        ),
        (b'{"points": [[1,2,3,0.5]], "frame_id": 5}', "application/json", InvalidSweepError, "frame_id"),
        (b'{"points": [[1,2,3,0.5]], "timestamp_ns": 1.5}', "application/json", InvalidSweepError, "integer"),
        (
            b'{"points": [[1,2,3,0.5]], "timestamp_ns": 1e30}',
            "application/json",
            InvalidSweepError,
            "integer",
        ),
        (b'{"points": []}', "application/json", InvalidSweepError, "no points"),
        (
            b'{"points": [[1,2,"x",0.5]]}',
            "application/json",
            InvalidSweepError,
            "every value must be a number",
        ),
        (b"[" * 100_000 + b"]" * 100_000, "application/json", InvalidSweepError, "nested too deeply"),
        (b"\x93NUMPY garbage", "application/x-npy", InvalidSweepError, "npy|NPY"),
    ],
)
def test_bad_bodies_raise_invalid_sweep_errors_that_say_what_is_wrong(engine, body, media_type, error, match):
    with pytest.raises(error, match=match):
        engine.decode(body, media_type=media_type)


def test_nan_and_too_many_points_and_fields_on_self_describing_bodies(tiny_model_path, rng):
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path, max_points=100))
    points = _points(rng, 50)
    points[7, 2] = np.nan
    with pytest.raises(InvalidSweepError, match=r"non-finite.*row 7"):
        engine.decode(points.tobytes())
    with pytest.raises(InvalidSweepError, match="max_points=100"):
        engine.decode(_points(rng, 101).tobytes())
    with pytest.raises(InvalidSweepError, match=r"'speed'"):
        engine.decode(points.tobytes(), fields=("x", "y", "z", "speed"))
    with pytest.raises(InvalidSweepError, match="describe themselves"):
        engine.decode(b'{"points": []}', media_type="application/json", fields=("x", "y", "z", "intensity"))


def test_json_bodies_are_counted_against_max_points_before_they_are_parsed(tiny_model_path, rng):
    engine = DetectionEngine(ServiceSettings(model=tiny_model_path, max_points=100))
    # the largest legal body: max_points rows of 5 numbers and a frame id of 256 brackets and commas,
    # braces or colons
    rows = np.column_stack([_points(rng, 100), np.arange(100) % 64]).astype(np.float32)
    for frame_id in ("[," * (MAX_FRAME_ID // 2), "{" * MAX_FRAME_ID, ":" * MAX_FRAME_ID):
        body = json.dumps({"points": rows.tolist(), "frame_id": frame_id, "timestamp_ns": 1}).encode()
        decoded = engine.decode(body, media_type="application/json")
        assert decoded.sweep.num_points == 100 and decoded.frame_id == frame_id
    with pytest.raises(InvalidSweepError, match=r"opens 10001 arrays, more than max_points=100"):
        engine.decode(b'{"points": [' + b"[]," * 9_999 + b"[]]}", media_type="application/json")
    with pytest.raises(InvalidSweepError, match=r"holds 1000 commas, more than max_points=100 rows"):
        engine.decode(b'{"points": [[' + b"1," * 1000 + b"1]]}", media_type="application/json")
    with pytest.raises(InvalidSweepError, match=r"'frame_id' has 257 characters, more than 256"):
        engine.decode(
            json.dumps({"points": [[1, 2, 3, 0.5]], "frame_id": "f" * 257}).encode(),
            media_type="application/json",
        )


@pytest.mark.parametrize(
    ("item", "count", "refusal"),
    [
        # 2 MiB of "[]," would take ~45 MiB as Python lists
        (b"[]", 700_000, "arrays, more than max_points"),
        # objects in place of rows: no bracket, one comma each; 27 MB of them took 960 MB to build
        (b'{"":{"":{"":{}}}}', 100_000, "opens 400001 objects; it is one object"),
    ],
)
def test_a_json_body_of_empty_containers_is_refused_before_python_builds_them(engine, item, count, refusal):
    body = b'{"points": [' + b",".join([item] * count) + b"]}"
    tracemalloc.start()
    try:
        with pytest.raises(InvalidSweepError, match=refusal):
            engine.decode(body, media_type="application/json")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2 * len(body), f"{peak / 2**20:.1f} MiB traced for a {len(body) / 2**20:.1f} MiB body"


def test_a_json_body_of_many_unknown_keys_is_refused_before_python_builds_its_dict(engine):
    # a comma and a colon a key: the commas allow 5 a point, so only the colons bound the keys
    body = b'{"points": [[1, 2, 3, 0.5]]' + b"".join(b',"k%d":0' % i for i in range(200_000)) + b"}"
    tracemalloc.start()
    try:
        with pytest.raises(InvalidSweepError, match=r"holds 200001 colons \(keys\); it is one object"):
            engine.decode(body, media_type="application/json")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2 * len(body), f"{peak / 2**20:.1f} MiB traced for a {len(body) / 2**20:.1f} MiB body"
    # a few unknown keys still get the message that names them
    with pytest.raises(InvalidSweepError, match=r"unknown keys in the JSON body: 'speed'"):
        engine.decode(b'{"points": [[1, 2, 3, 0.5]], "speed": 3}', media_type="application/json")


# ---------------------------------------------------------------- detect


def detections_total(engine, name: str) -> float:
    return engine.metrics.registry.get_sample_value("lasernet_detections_total", {"class_name": name}) or 0.0


def test_detect_equals_the_detector_and_records_metrics(engine, kitti_bins):
    data = kitti_bins[0].read_bytes()
    decoded = engine.decode(data)
    before = {name: detections_total(engine, name) for name in engine.detector.metadata.class_names}
    with engine.admit():
        result = engine.detect(decoded.sweep, decode_ms=decoded.decode_ms, queue_ms=1.5)
    direct = engine.detector.detect(decoded.sweep)
    assert [d.to_dict() for d in result.detections] == [d.to_dict() for d in direct.detections]
    assert result.timings.decode == decoded.decode_ms
    text = engine.metrics.exposition().decode()
    assert 'lasernet_stage_duration_seconds_count{stage="network"}' in text
    assert 'lasernet_stage_duration_seconds_count{stage="queue"}' in text
    assert "lasernet_points_per_sweep_count" in text
    # detections by class: counted by the transport once the answer is the client's, not by detect (a
    # client gone meanwhile received none); then this answer's, once (the engine is shared)
    assert result.detections, "the tiny model must find something in a real sweep, or this check is void"
    assert {name: detections_total(engine, name) for name in before} == before
    engine.metrics.observe_answer((d.label for d in result.detections), result.truncated)
    for name in engine.detector.metadata.class_names:
        expected = sum(d.label == name for d in result.detections)
        assert detections_total(engine, name) - before[name] == expected, name


def test_a_request_past_its_deadline_is_not_started(engine, rng):
    sweep = sweep_from_array(_points(rng))
    with engine.admit(), pytest.raises(DeadlineExceededError, match="past its deadline"):
        engine.detect(sweep, deadline=time.monotonic() - 0.001, queue_ms=12)


def test_bad_ring_method_is_the_clients_error(engine, rng):
    sweep = sweep_from_array(_points(rng))
    with engine.admit(), pytest.raises(InvalidSweepError, match="ring"):
        engine.detect(sweep, ring_method="field")  # the sweep has no ring field


def test_model_info_has_the_open_inference_protocol_shape(engine):
    info = engine.model_info()
    m = engine.detector.metadata
    assert info["name"] == "lasernet" and info["versions"] == [m.model_version]
    assert info["platform"] == "onnxruntime_onnx"
    assert info["inputs"] == [{"name": "range_image", "datatype": "FP32", "shape": [-1, 5, m.height, -1]}]
    assert [o["name"] for o in info["outputs"]] == ["class_probs", "corners", "log_sigma", "mixture_weights"]
    assert info["classes"] == list(m.class_names)
    # what a user needs to read the detections: what the score is, the settings in effect per class
    pp = engine.detector.postprocess_config
    assert info["postprocess"]["score"] == (
        "probability * alpha / (2 sigma)" if pp.probability_score else "alpha / (2 sigma)"
    )
    assert list(info["postprocess"]["thresholds"].values()) == list(pp.thresholds)
    assert list(info["postprocess"]["bin_sizes_m"]) == list(m.class_names)
    assert info["postprocess"]["nms"] == pp.nms.value
    json.dumps(info, allow_nan=False)  # what REST sends
    from service.engine import _postprocess_info
    from service.postprocess import PostprocessConfig

    weighted = _postprocess_info(
        PostprocessConfig(probability_score=True, class_thresholds=(0.25, 0.25, 0.2))
    )
    assert weighted["score"] == "probability * alpha / (2 sigma)"
    assert weighted["thresholds"] == {"vehicle": 0.25, "pedestrian": 0.25, "bike": 0.2}
    assert weighted["min_scores"] == {"vehicle": None, "pedestrian": None, "bike": None}
    floored = _postprocess_info(PostprocessConfig(min_score=0.1, class_min_scores=(0.5, 1.0, 0.0)))
    assert floored["min_scores"] == {"vehicle": 0.5, "pedestrian": 1.0, "bike": 0.0}


def test_flip_average_is_a_setting_that_reaches_the_detector_and_model_info(
    engine, tiny_model_path, monkeypatch
):
    """LASERNET_FLIP_AVERAGE turns flip averaging on for the served detector, and model info says so."""
    assert engine.model_info()["flip_average"] is False
    monkeypatch.setenv("LASERNET_FLIP_AVERAGE", "true")
    settings = load_settings(model=tiny_model_path)
    assert settings.flip_average is True
    flipped = DetectionEngine(settings)
    flipped.load()
    assert flipped.detector.settings.flip_average is True
    assert flipped.model_info()["flip_average"] is True
    monkeypatch.setenv("LASERNET_FLIP_AVERAGE", "maybe")
    with pytest.raises(LaserNetError, match="LASERNET_FLIP_AVERAGE"):
        load_settings()


def test_postprocess_overrides_are_a_setting_the_loaded_model_takes(tiny_model_path, monkeypatch):
    """LASERNET_POSTPROCESS changes the model's post-processing defaults, and model info shows the result; a
    malformed value is refused at start-up naming the variable."""
    monkeypatch.setenv("LASERNET_POSTPROCESS", "nms=fixed 'class_thresholds=[0.3, 0.35, 0.4]'")
    settings = load_settings(model=tiny_model_path)
    assert settings.postprocess_overrides() == ("nms=fixed", "class_thresholds=[0.3, 0.35, 0.4]")
    tuned = DetectionEngine(settings)
    tuned.load()
    info = tuned.model_info()["postprocess"]
    assert info["nms"] == "fixed"
    assert info["thresholds"] == {"vehicle": 0.3, "pedestrian": 0.35, "bike": 0.4}
    for bad, message in (("'unbalanced", "cannot be split"), ("nms", "not a NAME=VALUE item")):
        monkeypatch.setenv("LASERNET_POSTPROCESS", bad)
        with pytest.raises(LaserNetError, match=rf"LASERNET_POSTPROCESS.*{message}"):
            load_settings()
    monkeypatch.setenv("LASERNET_POSTPROCESS", "  ")
    assert load_settings().postprocess_overrides() == ()


def test_outcomes_and_metric_labels(engine):
    assert outcome_of(BodyTooLargeError("x")) == "invalid_argument"
    assert outcome_of(OverloadedError("x")) == "overloaded"
    assert outcome_of(NotReadyError("x")) == "unavailable"
    assert outcome_of(DeadlineExceededError("x")) == "deadline_exceeded"
    assert outcome_of(UnauthenticatedError("x")) == "unauthenticated"
    assert outcome_of(ModelError("x")) == "internal"
    engine.metrics.observe_request("rest", "detect", "overloaded", None)
    engine.metrics.observe_request("rest", "detect", "ok", 0.12)
    text = engine.metrics.exposition().decode()
    assert 'lasernet_requests_total{method="detect",outcome="overloaded",transport="rest"} 1.0' in text
    ok_bucket = (
        'lasernet_request_duration_seconds_bucket{le="0.15",method="detect",outcome="ok",transport="rest"}'
    )
    assert f"{ok_bucket} 1.0" in text
    assert (
        'lasernet_request_duration_seconds_count{method="detect",outcome="overloaded"' not in text
    )  # untimed
    assert 'lasernet_build_info{onnxruntime="' in text
    with pytest.raises(ValueError, match="outcome"):
        engine.metrics.observe_request("rest", "detect", "weird", None)


def test_ring_method_field_is_refused_early_only_where_the_model_reads_rings(
    tiny_model_path, tmp_path
) -> None:
    """A uniform-row model maps points to rows by elevation and ignores the ring method; check_body
    refused ``field`` for a body without a ring column there, though detect answers it (a packed body was
    400 where the same points as JSON were detected)."""
    pytest.importorskip("torch")
    from model_export.export import export_onnx
    from service.detector import Detector, DetectorSettings
    from service.range_image import RangeImageConfig, RowMode
    from tests.model_fixtures import tiny_model

    uniform = tmp_path / "uniform.onnx"
    export_onnx(tiny_model(0), uniform, image=RangeImageConfig(row_mode=RowMode.UNIFORM))
    body = _points(np.random.default_rng(0)).astype("<f4").tobytes()
    for path, reads_rings in ((uniform, False), (tiny_model_path, True)):
        detector = Detector(path, settings=DetectorSettings(warmup=False))
        engine = DetectionEngine(ServiceSettings(), detector=detector)
        engine.load()
        if reads_rings:
            with pytest.raises(InvalidSweepError, match="ring"):
                engine.check_body(body, ring_method="field")
            continue
        assert engine.check_body(body, ring_method="field") == "application/octet-stream"
        result = engine.detect(engine.decode(body).sweep, ring_method="field")
        assert result.ring_method == "none"


@pytest.mark.parametrize(
    ("ran", "limit", "said"), [(60.03, 60.0, "60.03 s"), (1234.5, 60.0, "1234.50 s"), (0.6, 0.5, "0.60 s")]
)
def test_a_stuck_detection_says_how_long_it_ran_in_plain_seconds(ran, limit, said, monkeypatch) -> None:
    """'has run 0 s, longer than stuck_detection_s=0.5' (whole seconds), then '1.23e+03 s' and '60 s,
    longer than stuck_detection_s=60' (three figures): the number must show it is past the limit."""
    engine = DetectionEngine(ServiceSettings(stuck_detection_s=limit))
    monkeypatch.setattr(engine, "oldest_detection_s", lambda: ran)
    reason = engine.stuck_reason()
    assert (
        reason is not None
        and f"a detection has run {said}, longer than stuck_detection_s={limit:g}" in reason
    )
