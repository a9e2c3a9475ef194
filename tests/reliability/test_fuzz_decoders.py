"""Property-based fuzzing of every decoder a client reaches: whatever the bytes, the answer is a valid sweep
or an InvalidSweepError (HTTP 4xx / gRPC INVALID_ARGUMENT) that says what is wrong, never another
exception (which the transports would turn into a 500 / INTERNAL).

Decoders: ``DetectionEngine.decode`` for the three request encodings (octet-stream with every ``fields``
layout, npy, JSON), PCD through ``service.pcd`` and ``read_sweep`` on files, and ``DetectRequest`` messages
(wire bytes and field values). Example counts come from the ``lasernet-fuzz`` profile
(tests/reliability/strategies.py; ``LASERNET_FUZZ_EXAMPLES`` raises them for a long run).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import given
from hypothesis import strategies as st

from service.engine import MEDIA_TYPES, DetectionEngine
from service.errors import InvalidSweepError, LaserNetError
from service.pcd import parse_pcd
from service.protos import detector_pb2 as pb
from service.settings import ServiceSettings
from service.sweep import read_sweep
from tests.reliability.strategies import (
    FUZZ,
    check_refusal,
    check_sweep,
    decode_request,
    detect_request_bytes,
    detect_requests,
    intensity_scales,
    json_bodies,
    layouts,
    npy_bodies,
    packed_bodies,
    pcd_bodies,
)

#: The shipped limits, and small ones the generated inputs cross (points and body size).
ENGINES = {
    "default": DetectionEngine(ServiceSettings()),
    "small": DetectionEngine(ServiceSettings(max_points=16, max_body_bytes=2048)),
}
engines = st.sampled_from(sorted(ENGINES))
media_types = st.one_of(
    st.sampled_from(MEDIA_TYPES),
    st.sampled_from(
        ["APPLICATION/JSON; charset=utf-8", "application/x-npy;", " ", "", "text/plain", "a;b;c"]
    ),
    st.text(max_size=30),
)


def decode_or_refuse(engine: DetectionEngine, body: bytes, **kwargs: object) -> None:
    """The property: engine.decode gives a valid non-empty sweep within the limits, or refuses properly;
    and what check_body (run before a detection slot) refuses, decode refuses too, as the same kind of
    error (the message may differ where a body has two faults: decode sees a bad intensity scale first)."""
    checks = {k: v for k, v in kwargs.items() if k != "intensity_scale"}
    try:
        engine.check_body(body, **checks)
    except LaserNetError as refused:
        with pytest.raises(type(refused)):
            engine.decode(body, **kwargs)
    try:
        decoded = engine.decode(body, **kwargs)
    except InvalidSweepError as exc:
        check_refusal(exc)
        return
    check_sweep(decoded.sweep, engine.settings.max_points)
    assert decoded.sweep.num_points > 0
    assert decoded.decode_ms >= 0.0


@FUZZ
@given(name=engines, body=packed_bodies, fields=layouts, scale=intensity_scales)
def test_octet_stream_bodies_decode_or_are_refused(name: str, body: bytes, fields, scale: float) -> None:
    decode_or_refuse(
        ENGINES[name], body, media_type="application/octet-stream", fields=fields, intensity_scale=scale
    )


@FUZZ
@given(name=engines, body=npy_bodies, scale=intensity_scales)
def test_npy_bodies_decode_or_are_refused(name: str, body: bytes, scale: float) -> None:
    decode_or_refuse(ENGINES[name], body, media_type="application/x-npy", intensity_scale=scale)


@FUZZ
@given(name=engines, body=json_bodies, scale=intensity_scales)
def test_json_bodies_decode_or_are_refused(name: str, body: bytes, scale: float) -> None:
    decode_or_refuse(ENGINES[name], body, media_type="application/json", intensity_scale=scale)


@FUZZ
@given(
    name=engines,
    body=st.one_of(packed_bodies, npy_bodies, json_bodies),
    media_type=media_types,
    fields=layouts,
)
def test_any_body_with_any_media_type_decodes_or_is_refused(name: str, body: bytes, media_type: str, fields):
    # Mismatched pairs on purpose: npy bytes sent as JSON, JSON as packed floats, fields with npy, ...
    decode_or_refuse(ENGINES[name], body, media_type=media_type, fields=fields)


@pytest.fixture(scope="module")
def pcd_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One file the PCD examples overwrite in turn (read_sweep reads files, not bytes)."""
    return tmp_path_factory.mktemp("fuzz-pcd") / "sweep.pcd"


@FUZZ
@given(data=pcd_bodies, max_points=st.sampled_from([300_000, 4]))
def test_pcd_files_read_or_are_refused_the_same_from_bytes_and_files(
    pcd_path: Path, data: bytes, max_points: int
) -> None:
    pcd_path.write_bytes(data)
    outcomes = []
    for read in (
        lambda: parse_pcd(data, max_points=max_points),
        lambda: read_sweep(pcd_path, max_points=max_points),
    ):
        try:
            sweep = read()
        except InvalidSweepError as exc:
            check_refusal(exc)
            outcomes.append(None)
            continue
        check_sweep(sweep, max_points)
        outcomes.append(sweep)
    from_bytes, from_file = outcomes
    # The in-memory and the file reader must agree (the file reader checks sizes before reading).
    assert (from_bytes is None) == (from_file is None), "parse_pcd and read_sweep disagree"
    if from_bytes is not None:
        np.testing.assert_array_equal(from_bytes.points, from_file.points)
        assert (from_bytes.ring is None) == (from_file.ring is None)


@FUZZ
@given(data=detect_request_bytes, name=engines)
def test_detect_request_wire_bytes_parse_and_decode_or_are_refused(data: bytes, name: str) -> None:
    try:
        request = pb.DetectRequest.FromString(data)
    except DecodeError:
        return  # gRPC's deserializer refuses it before the servicer (test_fuzz_servers checks the status)
    try:
        sweep = decode_request(ENGINES[name], request)
    except InvalidSweepError as exc:
        check_refusal(exc)
        return
    check_sweep(sweep, ENGINES[name].settings.max_points)


@FUZZ
@given(request=detect_requests, name=engines)
def test_detect_request_field_values_decode_or_are_refused(request: pb.DetectRequest, name: str) -> None:
    try:
        sweep = decode_request(ENGINES[name], request)
    except InvalidSweepError as exc:
        check_refusal(exc)
        return
    check_sweep(sweep, ENGINES[name].settings.max_points)


# ------------------------------------------------------------------ regressions found by the fuzzing
def test_a_json_integer_longer_than_pythons_digit_limit_is_a_clear_refusal() -> None:
    # Found by test_json_bodies_decode_or_are_refused: json.loads raises a plain ValueError (not a
    # JSONDecodeError) for an integer of more than sys.get_int_max_str_digits() digits, which answered 500.
    digits = sys.get_int_max_str_digits() + 1
    body = json.dumps({"points": [[1.0, 2.0, 0.5, 0.5]]}).replace("1.0", "9" * digits).encode()
    with pytest.raises(InvalidSweepError, match=f"more than {digits - 1} digits") as info:
        ENGINES["default"].decode(body, media_type="application/json")
    check_refusal(info.value)


def test_a_refusal_quotes_at_most_a_short_piece_of_a_huge_field_name() -> None:
    # Found by test_octet_stream_bodies_decode_or_are_refused: the message quoted the whole layout, so a
    # client's 20,000-character name made a 40 kB message (too big for gRPC's status trailers).
    with pytest.raises(InvalidSweepError, match=r"unknown field 'qqq.*… \(20002 characters\)") as info:
        ENGINES["default"].decode(b"\0" * 20, fields=["x", "y", "z", "intensity", "q" * 20_000])
    check_refusal(info.value)
    assert len(str(info.value)) < 500


def test_a_layout_of_many_names_is_refused_in_linear_time() -> None:
    # Found by review while fuzzing the gRPC fields: validate_fields ran names.count(name) for every name,
    # quadratic: 30,000 names took 3.2 s, and an 8 MiB DetectRequest holds millions (hours, holding an
    # admission slot). 200,000 names took about 140 s; now milliseconds.
    start = time.perf_counter()
    with pytest.raises(InvalidSweepError, match="'ring' appears twice") as info:
        ENGINES["default"].decode(b"\0" * 20, fields=["x", "y", "z", "intensity", *(["ring"] * 200_000)])
    assert time.perf_counter() - start < 2.0
    check_refusal(info.value)


def test_unknown_json_keys_are_quoted_short_and_few() -> None:
    # Found by the atheris json target (fuzz/): the message listed every unknown key whole, so a body of
    # long or many keys came back in the 400's message.
    body = json.dumps({"points": [], **{f"{i}" + "k" * 5000: 0 for i in range(50)}}).encode()
    with pytest.raises(InvalidSweepError, match=r"unknown keys in the JSON body: '0kkk.*and 45 more") as info:
        ENGINES["default"].decode(body, media_type="application/json")
    check_refusal(info.value)
    assert len(str(info.value)) < 1000
