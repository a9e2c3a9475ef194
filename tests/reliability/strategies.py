"""Hypothesis strategies and properties shared by the fuzz tests: what a hostile or careless client can send.

Each encoding gets a generator that builds inputs close to valid (so the fuzzing gets past the first check
and reaches the ones behind it) and one that mutates them; :func:`check_sweep` and :func:`check_refusal`
are the two acceptable outcomes of decoding any of them.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
from typing import Any

import numpy as np
import numpy.lib.format as npy_format
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service.engine import DetectionEngine, outcome_of
from service.errors import InvalidSweepError
from service.protos import detector_pb2 as pb
from service.sweep import KNOWN_FIELDS, MAX_COORDINATE, MAX_RING, Sweep
from tests.strategies import mutated_bytes

#: Examples per property test. CI runs the default; a long run raises it: LASERNET_FUZZ_EXAMPLES=20000.
FUZZ_EXAMPLES = int(os.environ.get("LASERNET_FUZZ_EXAMPLES", "200"))

settings.register_profile(
    "lasernet-fuzz",
    max_examples=FUZZ_EXAMPLES,
    # A decode of a few hundred bytes takes microseconds; 10 s means "stuck", not "slow machine".
    deadline=10_000,
    # Inputs are built big on purpose (long digit runs, many rows); generation time is not the point.
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    print_blob=True,
)
#: The settings of every fuzz test (a profile object used as a decorator, so loading it changes no other
#: test's settings).
FUZZ = settings.get_profile("lasernet-fuzz")
#: The same, for tests whose examples make a network round trip or run the model (tens of ms each).
FUZZ_SLOW = settings(FUZZ, max_examples=max(10, FUZZ_EXAMPLES // 2))


# ------------------------------------------------------------------------------------------ properties
def check_sweep(sweep: Sweep, max_points: int) -> None:
    """Everything the runtime promises about a decoded sweep (sweep.py's contract)."""
    points = sweep.points
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
    assert points.flags.c_contiguous
    assert 0 <= sweep.num_points <= max_points
    assert np.isfinite(points).all()
    assert (np.abs(points[:, :3]) <= MAX_COORDINATE).all()
    assert ((points[:, 3] >= 0.0) & (points[:, 3] <= 1.0)).all()
    if sweep.ring is not None:
        assert sweep.ring.dtype == np.int16 and sweep.ring.shape == (sweep.num_points,)
        assert ((sweep.ring >= 0) & (sweep.ring <= MAX_RING)).all()


def check_refusal(exc: InvalidSweepError) -> None:
    """A refusal must be the client's error (4xx / INVALID_ARGUMENT) and say what is wrong."""
    assert outcome_of(exc) == "invalid_argument", exc
    message = str(exc)
    assert message.strip(), f"{type(exc).__name__} without a message"
    assert len(message) < 2000, f"a {len(message)}-character message (it should not echo the input)"


def decode_request(engine: DetectionEngine, request: pb.DetectRequest) -> Sweep:
    """The decode half of the gRPC servicer's ``_run`` (service/grpc_server.py): the checks a DetectRequest
    meets before the model runs. The server tests exercise the real servicer end to end."""
    from service.grpc_server import _RING_METHODS

    if request.ring_method not in _RING_METHODS:
        raise InvalidSweepError(f"unknown ring_method {request.ring_method}")
    return engine.decode(
        request.points, fields=list(request.fields) or None, intensity_scale=request.intensity_scale or 1.0
    ).sweep


# -------------------------------------------------------------------------------------------- values
#: Values at and just across every threshold the validation has (intensity tolerance, coordinate limit,
#: float32 overflow, ring range), plus the non-finite ones.
EDGE_VALUES = (
    0.0, -0.0, 0.5, 1.0, 1.0 + 5e-7, 1.0 + 2e-6, -5e-7, -2e-6, 2.5, 63.0, 255.0, 256.0, -1.0,
    MAX_COORDINATE, MAX_COORDINATE + 0.01, -MAX_COORDINATE - 0.01, 3.4e38, -3.4e38, 1e39,
    math.nan, math.inf, -math.inf, 1e-45,
)  # fmt: skip
with np.errstate(over="ignore"):  # 1e39 becomes inf in float32, on purpose
    _EDGE_FLOAT32 = [float(value) for value in np.array(EDGE_VALUES, dtype=np.float32)]
#: Values for float32 columns: the edge values as float32 rounds them (arrays need exact float32 values).
column_values = st.one_of(
    st.sampled_from(_EDGE_FLOAT32),
    st.floats(-80.0, 80.0, width=32),
    st.floats(0.0, 1.0, width=32),
    st.floats(width=32),
)
#: Values for JSON numbers (float64): the edge values as written.
json_numbers = st.one_of(st.sampled_from(EDGE_VALUES), column_values, st.floats())
field_names = st.one_of(
    st.sampled_from([*KNOWN_FIELDS, "X", "ring ", "", "i", "t"]),
    st.text(max_size=6),
    st.integers(500, 20_000).map(lambda n: "x" * n),  # a message that echoed it would not fit gRPC trailers
)
#: ``fields`` layouts: mostly valid (any order, ring or not), sometimes not.
layouts = st.one_of(
    st.none(),
    st.permutations(["x", "y", "z", "intensity"]),
    st.permutations(list(KNOWN_FIELDS)),
    st.lists(field_names, max_size=7),
    # As many names as a gRPC message holds (an 8 MiB one: millions); checking them must stay linear.
    st.integers(1_000, 200_000).map(lambda n: ["x", "y", "z", "intensity", *(["ring"] * n)]),
)
intensity_scales = st.one_of(
    st.just(1.0), st.just(255.0), st.sampled_from([0.0, -1.0, math.nan, math.inf, 1e-30, 1e30]), st.floats()
)


def point_arrays(width: int | None = None, max_rows: int = 40) -> st.SearchStrategy[np.ndarray]:
    """float32 [N, width] arrays (width 4 or 5 when None) of values around the thresholds."""
    widths = st.sampled_from([4, 5]) if width is None else st.just(width)
    return widths.flatmap(
        lambda w: hnp.arrays(
            np.float32, st.tuples(st.integers(0, max_rows), st.just(w)), elements=column_values
        )
    )


@st.composite
def plausible_sweeps(draw: st.DrawFn, max_rows: int = 300, ring: bool | None = None) -> np.ndarray:
    """float32 [N, 4 or 5] that pass validation but are odd for the model: all at the origin, one point,
    duplicates, the coordinate limit, straight up or down, rings the sensor does not have."""
    n = draw(st.integers(1, max_rows))
    kind = draw(st.sampled_from(["random", "origin", "duplicates", "far", "vertical", "line"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "random":
        xyz = rng.uniform(-60.0, 60.0, (n, 3)) * [1.0, 1.0, 0.05]
    elif kind == "origin":
        xyz = np.zeros((n, 3))
    elif kind == "duplicates":
        xyz = np.repeat(rng.uniform(-30.0, 30.0, (1, 3)), n, axis=0)
    elif kind == "far":
        xyz = rng.choice([-MAX_COORDINATE, MAX_COORDINATE, 0.0], (n, 3))
    elif kind == "vertical":
        xyz = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-50.0, 50.0, n)])
    else:
        xyz = np.column_stack([np.linspace(0.01, 80.0, n), np.zeros(n), np.full(n, -1.7)])
    intensity = rng.choice([0.0, 1.0, 0.5], n) if draw(st.booleans()) else rng.uniform(0.0, 1.0, n)
    columns = [xyz, intensity[:, None]]
    with_ring = draw(st.booleans()) if ring is None else ring
    if with_ring:
        columns.append(rng.integers(0, draw(st.sampled_from([1, 64, MAX_RING + 1])), (n, 1)))
    return np.concatenate(columns, axis=1).astype(np.float32)


# ------------------------------------------------------------------------------------- octet-stream
def _valid_packed() -> list[bytes]:
    rng = np.random.default_rng(3)
    plain = np.column_stack([rng.normal(0, 20, (5, 3)), rng.uniform(0, 1, 5)]).astype("<f4")
    ringed = np.column_stack([plain, rng.integers(0, 64, 5)]).astype("<f4")
    return [plain.tobytes(), ringed.tobytes()]


#: Bodies of application/octet-stream: random bytes, packed arrays of edge values, and mutations.
packed_bodies = st.one_of(
    st.binary(max_size=200),
    point_arrays().map(lambda a: a.astype("<f4").tobytes()),
    mutated_bytes(_valid_packed()),
)


# ---------------------------------------------------------------------------------------------- npy
_NPY_DESCRS = (
    "<f4", ">f4", "<f8", "<f2", "<i2", ">i4", "|u1", "|i1", "<u8", "<i8", "<c8", "|b1", "<U2", "|S3", "|V4",
    "<M8[s]", "<m8[ns]", "|O", "<f16", "f4", "float32", "<f5", "",
)  # fmt: skip
_STRUCT_FIELDS = [
    ("x", "<f4"), ("y", ">f8"), ("z", "<i2"), ("intensity", "|u1"), ("ring", "<u2"), ("pad", "|V3"),
    ("t", "<f8"), ("ring", "<f4"), ("x", "<f4"), ("intensity", ("<f4", (2,))), ("i", "<f4"), ("z", "|O"),
]  # fmt: skip


def _npy(header: object, data: bytes, version: tuple[int, int] = (1, 0)) -> bytes:
    """An .npy payload with the header literal ``header`` (a dict, or any text) and ``data`` after it."""
    text = header if isinstance(header, str) else repr(header)
    buffer = io.BytesIO()
    if isinstance(header, dict) and version in ((1, 0), (2, 0)):
        writer = npy_format.write_array_header_1_0 if version == (1, 0) else npy_format.write_array_header_2_0
        writer(buffer, header)
    else:
        length = struct.pack("<H" if version[0] == 1 else "<I", len(text.encode("latin1", "replace")))
        buffer.write(npy_format.magic(*version) + length + text.encode("latin1", "replace"))
    return buffer.getvalue() + data


@st.composite
def npy_payloads(draw: st.DrawFn) -> bytes:
    """.npy payloads whose headers promise anything numpy.save could write (and some it could not), with
    data of the promised length or not."""
    kind = draw(st.sampled_from(["saved", "plain", "structured", "text"]))
    if kind == "saved":
        array = draw(point_arrays())
        if draw(st.booleans()):
            dtype = draw(st.sampled_from(["<f8", ">f4", "<f2", "<i4"]))
            with np.errstate(over="ignore", invalid="ignore"):  # inf/NaN into f2 or i4: garbage, on purpose
                array = np.asfortranarray(array.astype(dtype))
        buffer = io.BytesIO()
        np.save(buffer, array, allow_pickle=False)
        return buffer.getvalue()
    if kind == "text":
        header = draw(
            st.one_of(
                st.text(max_size=80),
                st.builds(
                    "{{'descr': {}, 'fortran_order': {}, 'shape': {}, }}".format,
                    st.sampled_from(["'<f4'", "'<f4", "[('x', '<f4')]", "1", "None", "'O'", "{}" * 200]),
                    st.sampled_from(["False", "True", "0", "'no'"]),
                    st.sampled_from(
                        ["(2, 4)", "(-1, 4)", "(2**70, 4)", "(2.5, 4)", "()", "(0, 5)", "[2, 4]"]
                    ),
                ),
            )
        )
        return _npy(header, draw(st.binary(max_size=64)), draw(st.sampled_from([(1, 0), (2, 0), (3, 0)])))
    if kind == "plain":
        descr = draw(st.sampled_from(_NPY_DESCRS))
        shape = draw(
            st.one_of(
                st.tuples(st.integers(0, 12), st.sampled_from([4, 5])),
                st.lists(st.integers(0, 6), max_size=3).map(tuple),
                st.tuples(st.sampled_from([10**6, 2**40, 2**62]), st.just(4)),
            )
        )
        header: dict[str, Any] = {"descr": descr, "fortran_order": draw(st.booleans()), "shape": shape}
    else:
        descr = draw(st.lists(st.sampled_from(_STRUCT_FIELDS), min_size=1, max_size=7))
        shape = draw(st.one_of(st.tuples(st.integers(0, 12)), st.just(()), st.just((2, 2))))
        header = {"descr": descr, "fortran_order": False, "shape": shape}
    try:
        itemsize = np.dtype(npy_format.descr_to_dtype(header["descr"])).itemsize
    except Exception:
        itemsize = 4
    needed = min(math.prod(shape) * itemsize, 4096)
    size = max(0, needed + draw(st.sampled_from([0, 0, 0, -1, 1, -itemsize, 7])))
    return _npy(
        header, draw(st.binary(min_size=size, max_size=size)), draw(st.sampled_from([(1, 0), (2, 0)]))
    )


npy_bodies = st.one_of(npy_payloads(), npy_payloads().flatmap(lambda b: mutated_bytes([b])))


# --------------------------------------------------------------------------------------------- JSON
json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(-(2**1100), 2**1100),  # beyond float64 (overflow) yet a plain JSON integer
    st.floats(),  # NaN and ±Infinity: Python's json writes and reads them, strict JSON does not have them
    st.text(max_size=8),
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=25,
)
json_rows = st.lists(
    st.lists(st.one_of(json_numbers, json_values), min_size=3, max_size=6)
    | point_arrays(max_rows=1).map(lambda a: a.tolist()[0] if len(a) else [])
    | json_values,
    max_size=30,
)
json_documents = st.builds(
    lambda extra, known: {**extra, **known},
    # Unknown keys, some long (a message that quoted them whole would echo the body back).
    st.dictionaries(
        st.one_of(st.text(max_size=8), st.integers(2_000, 20_000).map("k".__mul__)), json_values, max_size=8
    ),
    st.fixed_dictionaries(
        {"points": st.one_of(json_rows, point_arrays().map(lambda a: a.tolist()), json_values)},
        optional={
            "frame_id": st.one_of(st.text(max_size=20), json_values),
            "timestamp_ns": st.one_of(st.integers(-(2**64), 2**64), json_values),
        },
    ),
)


def _number_token(digits: int, kind: str) -> str:
    body = "9" * digits
    return {"int": body, "negative": "-" + body, "float": body + ".5", "exponent": "1e" + body[:6]}[kind]


#: A valid row with one number written out with a chosen count of digits: JSON has no limit on a number's
#: length, Python's int() refuses more than ``sys.get_int_max_str_digits()`` (4300) digits.
long_number_bodies = st.builds(
    lambda digits, kind, column: json.dumps({"points": [[1.0, 2.0, 0.5, 0.5]]}).replace(
        ["1.0", "2.0", "0.5"][column], _number_token(digits, kind), 1
    ),
    st.one_of(st.integers(1, 400), st.integers(4200, 4400), st.integers(1, 20_000)),
    st.sampled_from(["int", "negative", "float", "exponent"]),
    st.integers(0, 2),
).map(str.encode)


def _encode_json(document: object, how: str) -> bytes:
    text = json.dumps(document, ensure_ascii=how != "utf-8-raw")
    return text.encode("utf-16" if how == "utf-16" else "utf-8")


json_bodies = st.one_of(
    st.builds(_encode_json, json_documents, st.sampled_from(["ascii", "utf-8-raw", "ascii", "utf-16"])),
    st.builds(_encode_json, json_values, st.just("ascii")),
    long_number_bodies,
    json_documents.map(lambda d: json.dumps(d).encode()).flatmap(lambda b: mutated_bytes([b], digits=True)),
    st.binary(max_size=100),
    st.sampled_from(
        [b"[" * 100_000, b'{"points":' + b"[" * 50_000, b"{" * 10_000, b'"\\ud800"', b"\xef\xbb\xbf{}"]
    ),
)


# ---------------------------------------------------------------------------------------------- PCD
_PCD_NAMES = [
    "x", "y", "z", "intensity", "i", "reflectance", "reflectivity", "ring", "laser_id", "ring_id",
    "t", "rgb", "_", "normal_x", "X", "Intensity", "RING",
]  # fmt: skip
_PCD_TYPES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}


def _pcd_token(value: float) -> str:
    return repr(float(value)) if not math.isfinite(value) else f"{value:.9g}"


@st.composite
def pcd_files(draw: st.DrawFn) -> bytes:
    """PCD files with headers mostly right (fields in any order and type, COUNTs, organised clouds,
    comments, CRLF) and sometimes wrong, with ascii or binary data of the promised size or not."""
    names = draw(
        st.one_of(
            st.permutations(["x", "y", "z", "intensity"]).map(list),
            st.lists(st.sampled_from(_PCD_NAMES), min_size=0, max_size=8),
        )
    )
    if draw(st.booleans()):
        names = [*names, draw(st.sampled_from(["ring", "laser_id", "t", "rgb"]))]
    types, sizes, counts = [], [], []
    for _ in names:
        kind = draw(st.sampled_from("FFFIU" if draw(st.integers(0, 20)) else "FIUXf"))
        types.append(kind)
        sizes.append(draw(st.sampled_from(_PCD_TYPES.get(kind, (4,)))) if draw(st.integers(0, 15)) else 3)
        counts.append(1 if draw(st.integers(0, 5)) else draw(st.integers(0, 3)))
    n = draw(st.integers(0, 12))
    height = draw(st.sampled_from([1, 1, 2, 3]))
    width = n // height if n % height == 0 else n
    height = height if n % height == 0 else 1
    lines = {
        "VERSION": draw(st.sampled_from(["0.7", "0.7", ".7", "0.6", "0.7 extra"])),
        "FIELDS": " ".join(names),
        "SIZE": " ".join(map(str, sizes)),
        "TYPE": " ".join(types),
        "COUNT": " ".join(map(str, counts)),
        "WIDTH": str(width),
        "HEIGHT": str(height),
        "VIEWPOINT": draw(
            st.sampled_from(["0 0 0 1 0 0 0", "0 0 0 1 0 0 0", "1 0 0 1 0 0 0", "0 0 0 1", "a"])
        ),
        "POINTS": str(n),
        "DATA": draw(st.sampled_from(["ascii", "binary", "ascii", "binary", "binary_compressed", "Binary"])),
    }
    for key in ("WIDTH", "HEIGHT", "POINTS", "COUNT", "SIZE"):
        if not draw(st.integers(0, 25)):  # rarely: a hostile number in place of the right one
            lines[key] = draw(st.sampled_from(["-1", "1.5", "abc", "9" * 19, "10" + "0" * 17, "2 2", ""]))
    keys = [key for key in lines if key not in ("VERSION", "COUNT", "HEIGHT", "VIEWPOINT", "POINTS")]
    keys = [key for key in lines if key in keys or draw(st.integers(0, 8))]  # optional lines, sometimes
    if not draw(st.integers(0, 10)):
        keys = draw(st.permutations(keys))
    eol = "\r\n" if not draw(st.integers(0, 6)) else "\n"
    header = "# .PCD v0.7 - fuzz" + eol + "".join(f"{key} {lines[key]}{eol}" for key in keys)
    if lines["DATA"] == "binary":
        point_size = sum(s * c for s, c in zip(sizes, counts, strict=True))
        size = max(0, min(n * point_size, 4096) + draw(st.sampled_from([0, 0, 0, -1, 1, point_size])))
        body = draw(st.binary(min_size=size, max_size=size))
        if names and draw(st.booleans()):  # real float values in the rows, not only random bits
            values = draw(hnp.arrays(np.float32, (n, max(1, sum(counts))), elements=column_values))
            body = values.astype("<f4").tobytes()[:size].ljust(size, b"\0")
    else:
        values_per_point = sum(counts) + draw(st.sampled_from([0, 0, 0, 0, -1, 1]))
        tokens = st.one_of(
            column_values.map(_pcd_token), st.sampled_from(["nan", "1e999", "abc", "0x1", "1_0"])
        )
        width = max(0, values_per_point)
        extra_rows = draw(st.sampled_from([0, 0, 0, 1]))
        rows = draw(
            st.lists(st.lists(tokens, min_size=width, max_size=width), min_size=n, max_size=n + extra_rows)
        )
        body = "".join(" ".join(row) + eol for row in rows).encode()
    return header.encode() + body


pcd_bodies = st.one_of(
    pcd_files(), pcd_files().flatmap(lambda b: mutated_bytes([b], max_cut=16, max_insert=8, digits=True))
)


# --------------------------------------------------------------------------------------- DetectRequest
detect_requests = st.builds(
    pb.DetectRequest,
    frame_id=st.text(max_size=40),
    timestamp_ns=st.integers(-(2**63), 2**63 - 1),
    points=st.one_of(packed_bodies, plausible_sweeps(max_rows=50).map(lambda a: a.astype("<f4").tobytes())),
    fields=st.one_of(st.just([]), layouts.map(lambda f: list(f or []))),
    intensity_scale=st.one_of(st.just(0.0), st.floats(width=32)),
    ring_method=st.one_of(st.integers(0, 4), st.integers(-(2**31), 2**31 - 1)),
    # score floors: the model's classes and others, any double (NaN, ±inf, negative, huge)
    min_scores=st.dictionaries(
        st.one_of(st.sampled_from(["vehicle", "pedestrian", "bike", "car", ""]), st.text(max_size=8)),
        st.floats(),
        max_size=4,
    ),
)
#: Serialised DetectRequests as they would arrive on the wire: random bytes, good messages, mutations of them.
detect_request_bytes = st.one_of(
    st.binary(max_size=200),
    detect_requests.map(lambda r: r.SerializeToString()),
    detect_requests.map(lambda r: r.SerializeToString()).flatmap(lambda b: mutated_bytes([b], max_cut=8)),
)
