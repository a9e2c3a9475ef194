"""Reading and validating sweeps: packed bytes, arrays, .npy, JSON lists and files."""

from __future__ import annotations

import io
import struct
import subprocess
import sys
import tracemalloc
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import InvalidSweepError
from service.sweep import (
    DEFAULT_MAX_POINTS,
    KNOWN_FIELDS,
    Sweep,
    check_npy_header,
    check_packed_size,
    parse_fields,
    read_sweep,
    sweep_from_array,
    sweep_from_bytes,
    sweep_from_json_points,
    sweep_from_npy_bytes,
    validate_fields,
    write_kitti_bin,
    write_npy,
)
from tests.strategies import mutated_bytes

RING_FIELDS = ("x", "y", "z", "intensity", "ring")
BAD_HEADER = "not a valid .npy header"


def random_sweep(rng: np.random.Generator, num_points: int, with_ring: bool) -> Sweep:
    points = np.empty((num_points, 4), dtype=np.float32)
    points[:, :3] = rng.normal(0.0, 20.0, (num_points, 3))
    points[:, 3] = rng.uniform(0.0, 1.0, num_points)
    ring = rng.integers(0, 64, num_points).astype(np.int16) if with_ring else None
    return Sweep(points=points, ring=ring)


def npy_bytes(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def reference_decode(
    data: bytes, fields: tuple[str, ...], scale: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Slow, obviously correct: one struct.unpack per row, then pick the columns by name."""
    row_bytes = 4 * len(fields)
    points, rings = [], []
    for start in range(0, len(data), row_bytes):
        row = dict(
            zip(fields, struct.unpack(f"<{len(fields)}f", data[start : start + row_bytes]), strict=True)
        )
        points.append([row["x"], row["y"], row["z"], row["intensity"] / scale])
        rings.append(row.get("ring"))
    ring = np.array(rings, dtype=np.int16) if "ring" in fields else None
    return np.array(points, dtype=np.float32).reshape(-1, 4), ring


def assert_same_sweep(actual: Sweep, expected: Sweep) -> None:
    assert actual.points.dtype == np.float32
    assert actual.points.shape == expected.points.shape
    assert actual.points.flags.c_contiguous
    np.testing.assert_array_equal(actual.points, expected.points)
    if expected.ring is None:
        assert actual.ring is None
    else:
        assert actual.ring is not None and actual.ring.dtype == np.int16
        np.testing.assert_array_equal(actual.ring, expected.ring)


def peak_traced_bytes(call) -> tuple[int, str]:
    """Peak bytes allocated (numpy buffers included) while ``call`` runs and raises InvalidSweepError."""
    tracemalloc.start()
    try:
        with pytest.raises(InvalidSweepError) as info:
            call()
        return tracemalloc.get_traced_memory()[1], str(info.value)
    finally:
        tracemalloc.stop()


# ---------------------------------------------------------------- fields


def test_validate_fields_accepts_any_order_with_optional_ring() -> None:
    assert validate_fields(["ring", "intensity", "z", "y", "x"]) == ("ring", "intensity", "z", "y", "x")
    assert validate_fields(("x", "y", "z", "intensity")) == ("x", "y", "z", "intensity")


def test_parse_fields_splits_and_strips() -> None:
    assert parse_fields("x,y,z,intensity,ring") == RING_FIELDS
    assert parse_fields(" x , y,z ,intensity") == ("x", "y", "z", "intensity")


@pytest.mark.parametrize(
    ("fields", "fact"),
    [
        (("x", "y", "z", "intensity", "foo"), "unknown field 'foo'"),
        (("x", "y", "z", "intensity", "x"), "'x' appears twice"),
        (("x", "y", "z"), "lack intensity"),
        (("x", "y", "z", "ring"), "lack intensity"),
        ("x,y,z,intensity", "not the string"),
        (("x", "y", "z", 3), "must be strings"),
        (42, "sequence of names"),
    ],
)
def test_bad_fields_name_the_problem_and_the_known_fields(fields: object, fact: str) -> None:
    with pytest.raises(InvalidSweepError) as info:
        validate_fields(fields)  # type: ignore[arg-type]
    assert fact in str(info.value)
    if not isinstance(fields, str):
        assert all(name in str(info.value) for name in KNOWN_FIELDS)


@pytest.mark.parametrize("text", ["x,y,z,,intensity", "", "x,y,z,intensity,ring,ring", "x;y;z;intensity"])
def test_parse_fields_rejects_malformed_lists(text: str) -> None:
    with pytest.raises(InvalidSweepError):
        parse_fields(text)


# ---------------------------------------------------------------- sweep_from_array


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", "<i4", "<u2", "<f2"])
def test_sweep_from_array_converts_any_real_dtype(rng: np.random.Generator, dtype: str) -> None:
    low = 0 if np.dtype(dtype).kind == "u" else -50  # unsigned types hold no negative coordinates
    raw = np.column_stack([rng.integers(low, 50, (40, 3)), rng.integers(0, 2, 40)]).astype(dtype)
    sweep = sweep_from_array(raw)
    assert sweep.points.dtype == np.float32 and sweep.points.flags.c_contiguous
    np.testing.assert_array_equal(sweep.points, raw.astype(np.float64).astype(np.float32))
    assert sweep.ring is None


def test_sweep_from_array_reorders_columns_by_field_name(rng: np.random.Generator) -> None:
    expected = random_sweep(rng, 100, with_ring=True)
    fields = ("ring", "z", "intensity", "x", "y")
    by_name = {"x": 0, "y": 1, "z": 2, "intensity": 3}
    columns = [
        expected.ring.astype(np.float64) if name == "ring" else expected.points[:, by_name[name]]
        for name in fields
    ]
    assert_same_sweep(sweep_from_array(np.column_stack(columns), fields), expected)


def test_sweep_from_array_scales_intensity(rng: np.random.Generator) -> None:
    raw = np.column_stack([rng.normal(size=(50, 3)), rng.integers(0, 256, 50)])
    sweep = sweep_from_array(raw, intensity_scale=255)
    np.testing.assert_array_equal(sweep.intensity, (raw[:, 3] / 255.0).astype(np.float32))
    assert sweep.intensity.max() <= 1.0


def test_sweep_from_array_copies_its_input(rng: np.random.Generator) -> None:
    raw = random_sweep(rng, 10, with_ring=False).points
    before = raw.copy()
    sweep = sweep_from_array(raw)
    raw[:] = 0.5
    np.testing.assert_array_equal(sweep.points, before)


@pytest.mark.parametrize("fields", [("x", "y", "z", "intensity"), RING_FIELDS])
def test_sweep_from_array_empty(fields: tuple[str, ...]) -> None:
    sweep = sweep_from_array(np.empty((0, len(fields)), dtype=np.float32), fields)
    assert sweep.points.shape == (0, 4) and sweep.points.dtype == np.float32
    assert sweep.num_points == 0
    assert (sweep.ring is None) == ("ring" not in fields)
    if sweep.ring is not None:
        assert sweep.ring.shape == (0,) and sweep.ring.dtype == np.int16


def test_intensity_rounding_is_clipped_but_real_excess_is_not() -> None:
    sweep = sweep_from_array(np.array([[0, 0, 0, 1.0 + 1e-7], [0, 0, 0, -1e-7]]))
    np.testing.assert_array_equal(sweep.intensity, [1.0, 0.0])
    with pytest.raises(InvalidSweepError, match="outside"):
        sweep_from_array(np.array([[0, 0, 0, 1.001]]))


@pytest.mark.parametrize(
    ("array", "fields", "facts"),
    [
        (np.zeros((5,)), None, ["shape [N, 4]", "(5,)"]),
        (np.zeros((5, 4, 1)), None, ["shape [N, 4]", "(5, 4, 1)"]),
        (np.zeros((5, 3)), None, ["shape [N, 4]", "(5, 3)"]),
        (np.zeros((5, 4)), RING_FIELDS, ["shape [N, 5]", "(5, 4)"]),
        (np.zeros((5, 4), dtype=object), None, ["dtype object"]),
        (np.zeros((5, 4), dtype=bool), None, ["dtype bool"]),
        (np.zeros((5, 4), dtype=complex), None, ["dtype complex"]),
        (np.array([[0, 0, 0, 0], [1, np.nan, 0, 0], [np.inf, 0, 0, 0]]), None, ["2 non-finite", "row 1"]),
        (np.array([[0, 0, 0, 0], [0, 0, 1e39, 0]]), None, ["1 non-finite", "row 1", "float32"]),
        (np.array([[0, 0, 0, 0.5, np.nan]]), RING_FIELDS, ["1 non-finite", "row 0"]),
        (np.array([[0, 0, 0, 0], [1, 2, 3, 0], [0, -2e4, 0, 0]]), None, ["1 points", "±10000 m", "row 2"]),
        (np.array([[0, 0, 1e30, 0]]), None, ["beyond ±10000 m", "z=1e+30"]),
        (np.array([[0, 0, 0, 0.5], [0, 0, 0, 200.0]]), None, ["1 intensity", "row 1", "intensity_scale=255"]),
        (np.array([[0, 0, 0, -0.5]]), None, ["1 intensity", "-0.5"]),
        (np.array([[0, 0, 0, 0.5, 3.5]]), RING_FIELDS, ["ring", "3.5", "row 0"]),
        (np.array([[0, 0, 0, 0.5, 1], [0, 0, 0, 0.5, 256]]), RING_FIELDS, ["ring", "256", "row 1"]),
        (np.array([[0, 0, 0, 0.5, -1]], dtype=np.int64), RING_FIELDS, ["ring", "-1"]),
    ],
)
def test_sweep_from_array_rejects_bad_arrays(
    array: np.ndarray, fields: tuple[str, ...] | None, facts: list[str]
) -> None:
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_array(array, fields or ("x", "y", "z", "intensity"))
    assert all(fact in str(info.value) for fact in facts), str(info.value)


def test_sweep_from_array_rejects_non_arrays() -> None:
    with pytest.raises(InvalidSweepError, match="sweep_from_json_points"):
        sweep_from_array([[0.0, 0.0, 0.0, 0.0]])  # type: ignore[arg-type]


def test_sweep_from_array_enforces_the_point_limit() -> None:
    sweep_from_array(np.zeros((10, 4)), max_points=10)
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_array(np.zeros((11, 4)), max_points=10)
    assert "11 points" in str(info.value) and "max_points=10" in str(info.value)


@pytest.mark.parametrize("scale", [1e-39, 1e-300])
def test_a_tiny_intensity_scale_is_said_to_push_intensities_out_of_range_not_to_be_non_finite_data(
    scale: float,
) -> None:
    # the scaled intensity overflows float32 (or float64): the client's values are all finite
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_array(np.array([[10, 1, 1, 0.5], [11, 1, 1, 0.0]]), intensity_scale=scale)
    assert "intensity values are outside [0, 1] after dividing by intensity_scale" in str(info.value)
    assert "non-finite" not in str(info.value)


def test_a_malformed_npy_header_writes_nothing_to_stderr() -> None:
    """Python's tokenizer warns about some malformed literals on stderr; a client's header must not make
    the server print a line per request outside its log's format and rate limits."""
    script = (
        "from service.sweep import sweep_from_npy_bytes\n"
        "from service.errors import InvalidSweepError\n"
        "d = \"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 4), 'x': 1if 1 else 2}\"\n"
        "s = d + ' ' * ((64 - (11 + len(d)) % 64) % 64) + '\\n'\n"
        "body = b'\\x93NUMPY\\x01\\x00' + len(s).to_bytes(2, 'little') + s.encode('latin1') + bytes(32)\n"
        "for _ in range(2):\n"
        "    try:\n"
        "        sweep_from_npy_bytes(body)\n"
        "    except InvalidSweepError as exc:\n"
        "        print('refused:', exc)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("refused: not a valid .npy header") == 2
    assert done.stderr == ""


@pytest.mark.parametrize("scale", [0, -255, float("nan"), float("inf"), "255", True, None])
def test_bad_intensity_scale_is_the_clients_error(scale: object) -> None:
    with pytest.raises(InvalidSweepError, match="intensity_scale"):
        sweep_from_array(np.zeros((1, 4)), intensity_scale=scale)  # type: ignore[arg-type]


@pytest.mark.parametrize("limit", [-1, 2.5, None, True])
def test_bad_max_points_is_a_configuration_error_not_a_client_error(limit: object) -> None:
    with pytest.raises(ValueError, match="max_points") as info:
        sweep_from_bytes(b"", max_points=limit)  # type: ignore[arg-type]
    assert not isinstance(info.value, InvalidSweepError)


# ---------------------------------------------------------------- sweep_from_bytes


@pytest.mark.parametrize(
    ("fields", "scale"),
    [
        (("x", "y", "z", "intensity"), 1.0),
        (RING_FIELDS, 1.0),
        (("ring", "intensity", "y", "z", "x"), 255.0),
        (("intensity", "x", "y", "z"), 100.0),
    ],
)
def test_sweep_from_bytes_agrees_with_a_per_row_struct_decoder(
    rng: np.random.Generator, fields: tuple[str, ...], scale: float
) -> None:
    for num_points in (0, 1, 7, 500):
        columns = {
            "x": rng.normal(0, 30, num_points),
            "y": rng.normal(0, 30, num_points),
            "z": rng.normal(0, 3, num_points),
            "intensity": rng.uniform(0, scale, num_points),
            "ring": rng.integers(0, 256, num_points),
        }
        data = np.column_stack([columns[name] for name in fields]).astype("<f4").tobytes()
        expected_points, expected_ring = reference_decode(data, fields, scale)
        sweep = sweep_from_bytes(data, fields, intensity_scale=scale)
        assert_same_sweep(sweep, Sweep(expected_points, expected_ring))


def test_sweep_from_bytes_accepts_memoryview_and_bytearray(rng: np.random.Generator) -> None:
    data = random_sweep(rng, 20, with_ring=False).points.astype("<f4").tobytes()
    expected = sweep_from_bytes(data)
    assert_same_sweep(sweep_from_bytes(memoryview(data)), expected)
    assert_same_sweep(sweep_from_bytes(bytearray(data)), expected)
    assert_same_sweep(sweep_from_bytes(memoryview(data).cast("f")), expected)


def test_sweep_from_bytes_empty_is_an_empty_sweep() -> None:
    sweep = sweep_from_bytes(b"")
    assert sweep.points.shape == (0, 4) and sweep.ring is None


def test_sweep_from_bytes_wrong_length_gives_the_numbers() -> None:
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_bytes(bytes(1_000_003))
    message = str(info.value)
    assert "1000003 bytes" in message and "multiple of 16" in message and "4 fields × 4 bytes" in message


def test_sweep_from_bytes_suggests_the_layout_the_length_fits() -> None:
    with pytest.raises(InvalidSweepError, match="x,y,z,intensity,ring"):
        sweep_from_bytes(bytes(20 * 3))


@pytest.mark.parametrize("data", ["abcd", 1234, [0.0] * 4, None])
def test_sweep_from_bytes_rejects_non_bytes(data: object) -> None:
    with pytest.raises(InvalidSweepError, match="bytes"):
        sweep_from_bytes(data)  # type: ignore[arg-type]


def test_sweep_from_bytes_checks_the_limit_before_decoding() -> None:
    limit = 100_000
    payload = bytes(16 * (limit + 1))
    peak, message = peak_traced_bytes(lambda: sweep_from_bytes(payload, max_points=limit))
    assert f"{limit + 1} rows" in message and f"max_points={limit}" in message
    assert peak < len(payload) // 10  # decoding would copy the 1.6 MB payload


def test_sweep_from_bytes_nan_names_count_and_row(rng: np.random.Generator) -> None:
    points = random_sweep(rng, 10, with_ring=False).points
    points[[3, 7], 1] = np.nan
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_bytes(points.astype("<f4").tobytes())
    assert "2 non-finite" in str(info.value) and "row 3" in str(info.value)


# ---------------------------------------------------------------- .npy payloads


@pytest.mark.parametrize("with_ring", [False, True])
@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", ">f8"])
@pytest.mark.parametrize("order", ["C", "F"])
def test_sweep_from_npy_bytes_decodes_plain_arrays(
    rng: np.random.Generator, with_ring: bool, dtype: str, order: str
) -> None:
    expected = random_sweep(rng, 64, with_ring)
    array = expected.points if not with_ring else np.column_stack([expected.points, expected.ring])
    payload = npy_bytes(np.asarray(array, dtype=dtype, order=order))
    assert_same_sweep(sweep_from_npy_bytes(payload), expected)


def test_sweep_from_npy_bytes_decodes_structured_arrays(rng: np.random.Generator) -> None:
    expected = random_sweep(rng, 30, with_ring=True)
    row = np.dtype(
        [("t", "<f8"), ("ring", "u1"), ("z", "<f4"), ("intensity", "<f4"), ("y", "<f4"), ("x", ">f8")]
    )
    records = np.zeros(30, dtype=row)
    records["t"] = rng.normal(size=30)
    records["ring"] = expected.ring
    for j, name in enumerate(("x", "y", "z", "intensity")):
        records[name] = expected.points[:, j]
    assert_same_sweep(sweep_from_npy_bytes(npy_bytes(records)), expected)


def test_sweep_from_npy_bytes_structured_without_ring_and_empty() -> None:
    row = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    sweep = sweep_from_npy_bytes(npy_bytes(np.zeros(0, dtype=row)))
    assert sweep.points.shape == (0, 4) and sweep.ring is None


def test_refusals_of_client_values_quote_at_most_a_short_piece_of_them() -> None:
    """A structured .npy field named 'a' × 9000 (its dtype listed whole: 9 114 characters) and a JSON row
    holding a 10 M-character string (echoed whole: a 50 MB answer to a 20 MB body), found by fuzzing."""
    named = np.zeros(2, [("a" * 9000, "<f4"), ("x", "<f4")])
    with pytest.raises(InvalidSweepError, match="lacks") as info:
        sweep_from_npy_bytes(npy_bytes(named))
    assert len(str(info.value)) < 400
    many = np.zeros(2, [(f"f{i}", "<f4") for i in range(50)])
    with pytest.raises(InvalidSweepError, match="and 42 more") as info:
        sweep_from_npy_bytes(npy_bytes(many))
    assert len(str(info.value)) < 400
    with pytest.raises(InvalidSweepError, match="every value must be a number") as info:
        sweep_from_json_points([[1.0, 2.0, 3.0, "\u0080" * 100_000]])
    assert len(str(info.value)) < 400


def test_an_npy_header_with_leading_blanks_reads_as_numpy_reads_it() -> None:
    points = np.array([[1, 2, 3, 0.5], [4, 5, 6, 0.25]], dtype=np.float32)
    written = io.BytesIO()
    np.save(written, points)
    data = bytearray(written.getvalue())
    length = int.from_bytes(data[8:10], "little")
    header = data[10 : 10 + length].decode("latin1")
    shifted = ("  " + header.rstrip(" \n")).ljust(length - 1) + "\n"  # same length: blanks moved ahead
    data[10 : 10 + length] = shifted.encode("latin1")
    np.testing.assert_array_equal(np.load(io.BytesIO(bytes(data))), points)  # numpy reads it
    np.testing.assert_array_equal(sweep_from_npy_bytes(bytes(data)).points, points)


def test_sweep_from_npy_bytes_accepts_a_memoryview(rng: np.random.Generator) -> None:
    expected = random_sweep(rng, 5, with_ring=False)
    assert_same_sweep(sweep_from_npy_bytes(memoryview(npy_bytes(expected.points))), expected)


def _npy_with_header(header: str, data: bytes = b"", version: tuple[int, int] = (1, 0)) -> bytes:
    body = header.encode("latin1")
    length = struct.pack("<H" if version == (1, 0) else "<I", len(body))
    return b"\x93NUMPY" + bytes(version) + length + body + data


@pytest.mark.parametrize(
    ("payload", "facts"),
    [
        (b"", ["magic"]),
        (b"PK\x03\x04" + bytes(100), ["magic"]),
        (npy_bytes(np.zeros((10, 4), "<f4"))[:-1], ["truncated", "160", "159"]),
        (npy_bytes(np.zeros((10, 4), "<f4")) + b"\0", ["trailing", "160", "161"]),
        (npy_bytes(np.array([[{"a": 1}] * 4], dtype=object), allow_pickle=True), ["pickle"]),
        (npy_bytes(np.zeros((10, 4, 1), "<f4")), ["shape (10, 4, 1)"]),
        (npy_bytes(np.zeros(40, "<f4")), ["shape (40,)"]),
        (npy_bytes(np.zeros((10, 3), "<f4")), ["shape (10, 3)", "[N, 4]"]),
        (npy_bytes(np.zeros((10, 4), "<c8")), ["not numeric"]),
        (npy_bytes(np.zeros((10, 4), "?")), ["not numeric"]),
        (npy_bytes(np.zeros((10, 4), "<U3")), ["not numeric"]),
        (npy_bytes(np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")])), ["lacks intensity"]),
        (
            npy_bytes(np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4", (2,))])),
            ["'intensity'", "scalar"],
        ),
        (npy_bytes(np.zeros((3, 1), [(n, "f4") for n in ("x", "y", "z", "intensity")])), ["1-D"]),
        (npy_bytes(np.full((2, 4), np.nan, "<f4")), ["8 non-finite"]),
        # float128 beyond float32's range: the message names the value in a few characters, not 4951
        (
            npy_bytes(np.array([[np.longdouble("1e4000"), 0, 0, 0]])),
            ["1 non-finite", "(x=1e+4000, y=0, z=0, intensity=0)"],
        ),
        (_npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (-3, 4), }\n"), ["shape"]),
        (
            _npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (True, 4), }\n", bytes(16)),
            ["invalid shape (True, 4)"],
        ),
        (
            _npy_with_header(
                "{'descr': [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4')], "
                "'fortran_order': False, 'shape': (True,), }\n",
                bytes(16),
            ),
            ["invalid shape (True,)"],
        ),
        (
            _npy_with_header("{'descr': 'ZZ9', 'fortran_order': False, 'shape': (3, 4), }\n"),
            [BAD_HEADER],
        ),
        (_npy_with_header("[" * 5000 + "]" * 5000), [BAD_HEADER]),
        (_npy_with_header("{'descr': '<f4'}\n"), [BAD_HEADER]),
        (
            _npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }\n", version=(4, 0)),
            ["4.0", "only 1.0, 2.0 and 3.0"],
        ),
        (b"\x93NUMPY\x02\x00" + struct.pack("<I", 2**32 - 1), ["4294967295"]),
    ],
)
def test_sweep_from_npy_bytes_rejects_malformed_payloads(payload: bytes, facts: list[str]) -> None:
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_npy_bytes(payload)
    assert all(fact in str(info.value) for fact in facts), str(info.value)


def test_a_format_3_file_is_read_as_numpy_saved_it() -> None:
    """numpy.save writes format 3.0 (2.0 with a UTF-8 header) for a field name beyond latin-1: a valid
    structured sweep with such an extra field was refused, "save ... with numpy.save"."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("温度", "<f4")])
    array = np.zeros(5, dtype)
    array["x"], array["intensity"] = np.arange(1, 6), 0.5
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy says it writes 3.0
        np.save(buffer, array)
    payload = buffer.getvalue()
    assert payload[6:8] == b"\x03\x00"
    sweep = sweep_from_npy_bytes(payload)
    np.testing.assert_array_equal(sweep.points[:, 0], np.arange(1, 6))
    assert sweep.intensity.tolist() == [0.5] * 5
    with pytest.raises(InvalidSweepError, match="not UTF-8"):
        sweep_from_npy_bytes(payload[:20] + b"\xff" + payload[21:])  # a byte of the header


def test_a_header_with_an_invalid_escape_is_refused_without_a_warning() -> None:
    """Python warns (DeprecationWarning, SyntaxWarning from 3.12) when it parses ``'\\<tab>'``; a client's
    malformed header must not put warnings in the server's log."""
    payload = _npy_with_header("{'descr': '<f4\\\t', 'fortran_order': False, 'shape': (3, 4), }\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InvalidSweepError, match="backslash"):
            sweep_from_npy_bytes(payload)


_UNPICKLED: list[bool] = []


def _mark_unpickled() -> bool:
    _UNPICKLED.append(True)
    return True


class _Trap:
    """Pickles to a call of ``_mark_unpickled``: loading it with pickle leaves a trace."""

    def __reduce__(self):
        return (_mark_unpickled, ())


def test_sweep_from_npy_bytes_never_unpickles() -> None:
    payload = npy_bytes(np.array([[_Trap()] * 4], dtype=object), allow_pickle=True)
    with pytest.raises(InvalidSweepError, match="pickle"):
        sweep_from_npy_bytes(payload)
    assert not _UNPICKLED
    np.load(io.BytesIO(payload), allow_pickle=True)  # the trap works: numpy with pickle springs it
    assert _UNPICKLED


def test_sweep_from_npy_bytes_checks_the_limit_before_the_data() -> None:
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 4), }"
    payload = _npy_with_header(header + " " * (118 - len(header)) + "\n")
    peak, message = peak_traced_bytes(lambda: sweep_from_npy_bytes(payload))
    assert "1000000000000 points" in message and f"max_points={DEFAULT_MAX_POINTS}" in message
    assert peak < 1_000_000


# ---------------------------------------------------------------- JSON point lists


def test_sweep_from_json_points_matches_the_numbers(rng: np.random.Generator) -> None:
    expected = random_sweep(rng, 50, with_ring=True)
    rows = [
        [*map(float, point), int(ring)] for point, ring in zip(expected.points, expected.ring, strict=True)
    ]
    assert_same_sweep(sweep_from_json_points(rows), expected)
    plain = Sweep(expected.points)
    assert_same_sweep(sweep_from_json_points([row[:4] for row in rows]), plain)


def test_sweep_from_json_points_accepts_ints_and_empty() -> None:
    sweep = sweep_from_json_points([[1, 2, 3, 200]], intensity_scale=255)
    np.testing.assert_array_equal(sweep.points, np.array([[1, 2, 3, 200 / 255]], dtype=np.float32))
    empty = sweep_from_json_points([])
    assert empty.points.shape == (0, 4) and empty.ring is None


@pytest.mark.parametrize(
    ("points", "facts"),
    [
        ({"points": []}, ["body['points']"]),
        ("[[0,0,0,0]]", ["list", "str"]),
        (None, ["list"]),
        ([1, 2, 3, 4], ["row 0", "int"]),
        ([[0, 0, 0]], ["row 0", "3 values"]),
        ([[0, 0, 0, 0, 0, 0]], ["row 0", "6 values"]),
        ([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0]], ["row 2", "3 values"]),
        ([[0, 0, 0, 0], [0, 0, 0, 0, 1]], ["row 1"]),
        ([[0, 0, 0, 0], [0, True, 0, 0]], ["row 1", "True"]),
        ([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, "1", 0]], ["row 2", "'1'"]),
        ([[0, 0, 0, None]], ["row 0", "None"]),
        ([[0, 0, 0, [0]]], ["row 0"]),
        ([[10**400, 0, 0, 0]], ["too large"]),
        ([[0, 0, 0, float("nan")]], ["non-finite"]),
        ([[0, 0, 0, 0.5, 2.5]], ["ring", "2.5"]),
    ],
)
def test_sweep_from_json_points_rejects_bad_values(points: object, facts: list[str]) -> None:
    with pytest.raises(InvalidSweepError) as info:
        sweep_from_json_points(points)
    assert all(fact in str(info.value) for fact in facts), str(info.value)


def test_sweep_from_json_points_checks_the_limit_first() -> None:
    with pytest.raises(InvalidSweepError, match="max_points=3"):
        sweep_from_json_points(["not a row"] * 4, max_points=3)


# ---------------------------------------------------------------- files


@pytest.mark.parametrize("num_points", [0, 1, 1000])
def test_kitti_bin_round_trip_drops_the_ring(rng: np.random.Generator, tmp_path, num_points: int) -> None:
    sweep = random_sweep(rng, num_points, with_ring=True)
    path = tmp_path / "sweep.bin"
    write_kitti_bin(path, sweep)
    assert path.stat().st_size == 16 * num_points
    assert_same_sweep(read_sweep(path), Sweep(sweep.points))


@pytest.mark.parametrize("with_ring", [False, True])
@pytest.mark.parametrize("num_points", [0, 1, 1000])
def test_npy_round_trip(rng: np.random.Generator, tmp_path, with_ring: bool, num_points: int) -> None:
    sweep = random_sweep(rng, num_points, with_ring)
    path = tmp_path / "sweep.npy"
    write_npy(path, sweep)
    assert np.load(path, allow_pickle=False).shape == (num_points, 5 if with_ring else 4)
    assert_same_sweep(read_sweep(path), sweep)
    assert_same_sweep(sweep_from_npy_bytes(path.read_bytes()), sweep)


def test_write_npy_keeps_the_given_name(rng: np.random.Generator, tmp_path) -> None:
    path = tmp_path / "frame.points"
    write_npy(path, random_sweep(rng, 3, with_ring=False))
    assert path.exists() and not (tmp_path / "frame.points.npy").exists()


def test_read_sweep_bin_with_a_ring_layout_and_any_case_suffix(rng: np.random.Generator, tmp_path) -> None:
    sweep = random_sweep(rng, 100, with_ring=True)
    path = tmp_path / "SWEEP.BIN"
    path.write_bytes(np.column_stack([sweep.points, sweep.ring]).astype("<f4").tobytes())
    assert_same_sweep(read_sweep(path, fields=parse_fields("x,y,z,intensity,ring")), sweep)


def test_read_sweep_bin_with_a_0_255_sensor(tmp_path) -> None:
    path = tmp_path / "s.bin"
    path.write_bytes(np.array([[1, 2, 3, 255], [4, 5, 6, 51]], dtype="<f4").tobytes())
    with pytest.raises(InvalidSweepError, match="intensity_scale=255"):
        read_sweep(path)
    np.testing.assert_allclose(read_sweep(path, intensity_scale=255).intensity, [1.0, 0.2], rtol=1e-6)


def test_read_sweep_unknown_suffix_names_the_supported_ones(tmp_path) -> None:
    path = tmp_path / "sweep.las"
    path.write_bytes(b"")
    with pytest.raises(InvalidSweepError) as info:
        read_sweep(path)
    assert all(suffix in str(info.value) for suffix in (".las", ".bin", ".npy", ".pcd"))


def test_read_sweep_missing_file_raises_file_not_found(tmp_path) -> None:
    for name in ("none.bin", "none.npy", "none.pcd"):
        with pytest.raises(FileNotFoundError):
            read_sweep(tmp_path / name)


def test_read_sweep_refuses_what_is_no_regular_file(tmp_path) -> None:
    """Sizes are checked before reading, and a device or a pipe has none: /dev/zero behind a .bin name was
    read until the memory ran out, a pipe with an endless writer likewise."""
    import os

    for name in ("zero.bin", "zero.npy", "zero.pcd"):
        (tmp_path / name).symlink_to("/dev/zero")
        with pytest.raises(InvalidSweepError, match=r"is not a regular file \(a pipe or a device\)"):
            read_sweep(tmp_path / name)
    os.mkfifo(tmp_path / "pipe.bin")  # no writer: opening it would block for good
    with pytest.raises(InvalidSweepError, match="not a regular file"):
        read_sweep(tmp_path / "pipe.bin")
    (tmp_path / "folder.bin").mkdir()
    with pytest.raises(InvalidSweepError, match="is a directory, not a file"):
        read_sweep(tmp_path / "folder.bin")


def test_read_sweep_refuses_fields_for_self_describing_formats(rng: np.random.Generator, tmp_path) -> None:
    path = tmp_path / "s.npy"
    write_npy(path, random_sweep(rng, 3, with_ring=False))
    with pytest.raises(InvalidSweepError, match=r"\.bin files only"):
        read_sweep(path, fields=("x", "y", "z", "intensity"))


def test_read_sweep_checks_file_sizes_before_reading(tmp_path) -> None:
    small = tmp_path / "small.bin"
    small.write_bytes(np.zeros((2, 4), "<f4").tobytes())
    read_sweep(small)  # its first call imports service.pcd, which is not what is measured
    bin_path = tmp_path / "huge.bin"
    with bin_path.open("wb") as fp:
        fp.truncate(16 * 100_000_000)  # sparse: 1.6 GB that are never written
    peak, message = peak_traced_bytes(lambda: read_sweep(bin_path))
    assert "100000000 points" in message and peak < 1_000_000
    with bin_path.open("r+b") as fp:
        fp.truncate(16 * 10_000_000 + 1)  # not whole rows: refused from the size as well
    peak, message = peak_traced_bytes(lambda: read_sweep(bin_path))
    assert "not a multiple of 16" in message and peak < 1_000_000

    npy_path = tmp_path / "huge.npy"
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000000, 4), }"
    with npy_path.open("wb") as fp:
        fp.write(_npy_with_header(header + " " * (118 - len(header)) + "\n"))
        fp.truncate(128 + 16 * 100_000_000)
    peak, message = peak_traced_bytes(lambda: read_sweep(npy_path))
    assert "100000000 points" in message and peak < 1_000_000


def test_read_sweep_npy_file_length_is_checked(rng: np.random.Generator, tmp_path) -> None:
    path = tmp_path / "s.npy"
    write_npy(path, random_sweep(rng, 10, with_ring=False))
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(InvalidSweepError, match="truncated"):
        read_sweep(path)


# ---------------------------------------------------------------- hostile bytes


def _valid_payloads() -> list[bytes]:
    rng = np.random.default_rng(7)
    plain = random_sweep(rng, 3, with_ring=False)
    ringed = random_sweep(rng, 3, with_ring=True)
    structured = np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "u1")])
    return [
        plain.points.astype("<f4").tobytes(),
        npy_bytes(plain.points),
        npy_bytes(np.column_stack([ringed.points, ringed.ring]).astype("<f8"), allow_pickle=False),
        npy_bytes(np.asfortranarray(plain.points)),
        npy_bytes(structured),
    ]


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(st.binary(max_size=300), mutated_bytes(_valid_payloads())))
def test_hostile_bytes_only_ever_raise_invalid_sweep_error(data: bytes) -> None:
    for decode in (
        lambda: sweep_from_bytes(data),
        lambda: sweep_from_bytes(data, RING_FIELDS, intensity_scale=255),
        lambda: sweep_from_npy_bytes(data),
    ):
        try:
            sweep = decode()
        except InvalidSweepError:
            continue
        assert sweep.points.dtype == np.float32 and sweep.points.ndim == 2 and sweep.points.shape[1] == 4
        assert np.isfinite(sweep.points).all()
        assert ((sweep.intensity >= 0) & (sweep.intensity <= 1)).all()


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(st.binary(max_size=300), mutated_bytes(_valid_payloads())))
def test_the_length_and_header_checks_refuse_what_the_decoders_refuse_before_reading_a_value(
    data: bytes,
) -> None:
    """check_packed_size and check_npy_header (what the servers run before a detection slot) refuse a body
    exactly when its decoder refuses it for its length or header, with the same message; what passes
    them is refused, if at all, for a value, and decodes to the rows they counted."""
    for check, decode in (
        (lambda: check_packed_size(len(data)), lambda: sweep_from_bytes(data)),
        (lambda: check_packed_size(len(data), RING_FIELDS), lambda: sweep_from_bytes(data, RING_FIELDS)),
        (lambda: check_npy_header(data).rows, lambda: sweep_from_npy_bytes(data)),
    ):
        try:
            rows = check()
        except InvalidSweepError as refused:
            with pytest.raises(InvalidSweepError) as info:
                decode()
            assert str(info.value) == str(refused)
            continue
        try:
            sweep = decode()
        except InvalidSweepError:
            continue  # for a value (non-finite, out of range, a ring id): what only decoding reads
        assert sweep.num_points == rows


def test_the_header_check_reads_neither_the_values_nor_a_copy_of_the_payload(
    rng: np.random.Generator,
) -> None:
    nan = npy_bytes(np.full((2, 4), np.nan, "<f4"))
    assert check_npy_header(nan) == (2, ("x", "y", "z", "intensity"))  # refused only when decoded
    with pytest.raises(InvalidSweepError, match="non-finite"):
        sweep_from_npy_bytes(nan)
    assert check_packed_size(0) == 0 and check_npy_header(npy_bytes(np.zeros((0, 5), "<f4"))).rows == 0
    large = npy_bytes(rng.standard_normal((500_000, 4)).astype("<f4"))  # 8 MB
    tracemalloc.start()
    try:
        assert check_npy_header(large, max_points=1_000_000).rows == 500_000
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100_000
    with pytest.raises(InvalidSweepError, match="max_points=1000"):
        check_npy_header(large, max_points=1000)
    with pytest.raises(InvalidSweepError, match="max_points=10"):
        check_packed_size(16 * 11, max_points=10)


# ---------------------------------------------------------------- real KITTI


@pytest.mark.kitti
def test_real_kitti_sweeps_read_as_documented(kitti_bins) -> None:
    for path in kitti_bins:
        sweep = read_sweep(path)
        assert 115_000 <= sweep.num_points <= 127_000, path
        assert sweep.ring is None
        assert sweep.intensity.min() >= 0.0 and sweep.intensity.max() <= 1.0
        np.testing.assert_array_equal(sweep.points, np.fromfile(path, dtype="<f4").reshape(-1, 4))
