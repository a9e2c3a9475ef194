"""PCD v0.7 reading and writing."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import InvalidSweepError
from service.pcd import MAX_HEADER_BYTES, parse_pcd, parse_pcd_header, read_pcd, write_pcd
from service.sweep import Sweep, read_sweep
from tests.strategies import mutated_bytes


def random_sweep(rng: np.random.Generator, num_points: int, with_ring: bool) -> Sweep:
    points = np.empty((num_points, 4), dtype=np.float32)
    points[:, :3] = rng.normal(0.0, 20.0, (num_points, 3))
    points[:, 3] = rng.uniform(0.0, 1.0, num_points)
    ring = rng.integers(0, 64, num_points).astype(np.int16) if with_ring else None
    return Sweep(points=points, ring=ring)


def assert_same_sweep(actual: Sweep, expected: Sweep) -> None:
    assert actual.points.dtype == np.float32 and actual.points.flags.c_contiguous
    assert actual.points.shape == expected.points.shape
    np.testing.assert_array_equal(actual.points, expected.points)
    if expected.ring is None:
        assert actual.ring is None
    else:
        assert actual.ring is not None and actual.ring.dtype == np.int16
        np.testing.assert_array_equal(actual.ring, expected.ring)


def header(fields: str, size: str, type_: str, count: str, points: int, data: str, height: int = 1) -> bytes:
    return (
        "# .PCD v0.7 - written by hand in the test\n"
        "VERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
        f"WIDTH {points // height}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {points}\nDATA {data}\n"
    ).encode("ascii")


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_ring", [False, True])
@pytest.mark.parametrize("num_points", [0, 1, 1000])
def test_pcd_round_trip(
    rng: np.random.Generator, tmp_path, binary: bool, with_ring: bool, num_points: int
) -> None:
    sweep = random_sweep(rng, num_points, with_ring)
    path = tmp_path / "sweep.pcd"
    encoded = write_pcd(path, sweep, binary=binary)
    assert path.read_bytes() == encoded
    assert_same_sweep(parse_pcd(encoded), sweep)
    assert_same_sweep(read_sweep(path), sweep)
    assert_same_sweep(read_pcd(path), sweep)


def test_write_pcd_binary_layout_is_packed_little_endian(rng: np.random.Generator) -> None:
    sweep = random_sweep(rng, 5, with_ring=True)
    encoded = write_pcd(None, sweep)
    head, body = encoded.split(b"DATA binary\n", 1)
    assert b"FIELDS x y z intensity ring\n" in head and b"POINTS 5\n" in head and b"WIDTH 5\n" in head
    rows = [
        struct.pack("<4fH", *map(float, point), int(ring))
        for point, ring in zip(sweep.points, sweep.ring, strict=True)
    ]
    assert body == b"".join(rows)


def test_write_pcd_ascii_lines(rng: np.random.Generator) -> None:
    sweep = random_sweep(rng, 4, with_ring=False)
    lines = write_pcd(None, sweep, binary=False).split(b"DATA ascii\n", 1)[1].decode().splitlines()
    assert len(lines) == 4
    parsed = np.array([[float(token) for token in line.split()] for line in lines], dtype=np.float32)
    np.testing.assert_array_equal(parsed, sweep.points)


# ---------------------------------------------------------------- hand-written files

# x F4, y F8, z F4, 3 bytes of padding, intensity U1 (0-255), time F8, a 3-vector normal, ring U2.
EXTRA_FIELDS = ("x y z _ intensity t normal ring", "4 8 4 1 1 8 4 2", "F F F U U F F U", "1 1 1 3 1 1 3 1")
EXTRA_ROW = "<fdf3BBd3fH"


def _extra_points(rng: np.random.Generator, num_points: int) -> list[tuple]:
    return [
        (
            float(np.float32(rng.normal(0, 20))),
            float(rng.normal(0, 20)),
            float(np.float32(rng.normal(0, 2))),
            7,
            8,
            9,
            int(rng.integers(0, 256)),
            float(rng.uniform(0, 0.1)),
            *map(float, rng.normal(size=3).astype(np.float32)),
            int(rng.integers(0, 64)),
        )
        for _ in range(num_points)
    ]


def _expected_from_extra(values: list[tuple]) -> Sweep:
    points = np.array(
        [[np.float32(v[0]), np.float32(v[1]), np.float32(v[2]), np.float32(v[6] / 255.0)] for v in values],
        dtype=np.float32,
    ).reshape(-1, 4)
    return Sweep(points=points, ring=np.array([v[-1] for v in values], dtype=np.int16))


def test_binary_pcd_with_extra_and_multi_count_fields(rng: np.random.Generator) -> None:
    values = _extra_points(rng, 50)
    data = header(*EXTRA_FIELDS, points=50, data="binary") + b"".join(
        struct.pack(EXTRA_ROW, *v) for v in values
    )
    assert_same_sweep(parse_pcd(data, intensity_scale=255), _expected_from_extra(values))


def test_ascii_pcd_with_extra_and_multi_count_fields(rng: np.random.Generator) -> None:
    values = _extra_points(rng, 50)
    body = "".join(" ".join(repr(value) for value in v) + "\r\n" for v in values)  # CRLF, as Windows writes
    data = header(*EXTRA_FIELDS, points=50, data="ascii") + body.encode("ascii")
    assert_same_sweep(parse_pcd(data, intensity_scale=255), _expected_from_extra(values))


def test_header_offsets_follow_size_and_count() -> None:
    parsed = parse_pcd_header(header(*EXTRA_FIELDS, points=0, data="binary"))
    assert parsed.point_size == struct.calcsize(EXTRA_ROW)
    prefixes = ["<", "<f", "<fd", "<fdf", "<fdf3B", "<fdf3BB", "<fdf3BBd", "<fdf3BBd3f"]
    assert [field.offset for field in parsed.fields] == [struct.calcsize(p) for p in prefixes]
    assert parsed.columns == (0, 1, 2, 4, 7) and parsed.has_ring


@pytest.mark.parametrize("intensity", ["intensity", "i", "reflectance", "reflectivity", "Intensity"])
@pytest.mark.parametrize("ring", ["ring", "laser_id", "ring_id", None])
def test_field_aliases(intensity: str, ring: str | None) -> None:
    names = f"x y z {intensity}" + (f" {ring}" if ring else "")
    width = 5 if ring else 4
    data = header(
        names, " ".join(["4"] * width), " ".join(["F"] * width), " ".join(["1"] * width), 1, "ascii"
    )
    sweep = parse_pcd(data + (b"1 2 3 0.5 7\n" if ring else b"1 2 3 0.5\n"))
    np.testing.assert_array_equal(sweep.points, [[1, 2, 3, 0.5]])
    assert (sweep.ring is None) == (ring is None)
    if ring:
        assert sweep.ring.tolist() == [7]


def test_intensity_is_preferred_over_reflectivity_like_in_ouster_clouds() -> None:
    data = header("x y z reflectivity intensity", "4 4 4 4 4", "F F F F F", "1 1 1 1 1", 1, "ascii")
    assert parse_pcd(data + b"1 2 3 0.9 0.25\n").intensity.tolist() == [0.25]


def test_organised_cloud_drops_points_with_nan_x() -> None:
    rows = [
        (1.0, 2.0, 3.0, 0.1),
        (np.nan, np.nan, np.nan, 0.0),
        (4.0, 5.0, 6.0, 0.2),
        (7.0, 8.0, 9.0, 0.3),
        (np.nan, 1.0, 1.0, 0.0),
        (10.0, 11.0, 12.0, 0.4),
    ]
    head = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 6, "binary", height=2)
    data = head + b"".join(struct.pack("<4f", *row) for row in rows)
    expected = np.array([rows[i] for i in (0, 2, 3, 5)], dtype=np.float32)
    sweep = parse_pcd(data)
    np.testing.assert_array_equal(sweep.points, expected)
    ascii_head = head.replace(b"DATA binary", b"DATA ascii")
    text = "".join(" ".join(str(v) for v in row) + "\n" for row in rows)
    np.testing.assert_array_equal(parse_pcd(ascii_head + text.encode()).points, expected)


@pytest.mark.parametrize("row", ["1 nan 3 0.5", "1 2 3 nan", "1 2 inf 0.5"])
def test_nan_elsewhere_in_a_kept_point_is_an_error(row: str) -> None:
    data = (
        header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 2, "ascii") + f"0 0 0 0\n{row}\n".encode()
    )
    with pytest.raises(InvalidSweepError, match="row 1"):
        parse_pcd(data)
    # after missing returns were dropped, the refusal still names the file's point (it said row 1 here)
    missing = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 4, "ascii")
    with pytest.raises(InvalidSweepError, match="row 3"):
        parse_pcd(missing + f"nan nan nan 0\n0 0 0 0\nnan 0 0 0\n{row}\n".encode())


def test_a_refused_point_is_named_by_its_number_in_the_file_after_missing_returns() -> None:
    """An organised cloud's missing returns are dropped first: "row 50" was the file's point 150."""
    rows = [(np.nan, 0.0, 0.0, 0.0)] * 100 + [(1.0, 1.0, 1.0, 0.5)] * 100
    rows[150] = (1.0, 2e4, 1.0, 0.5)  # beyond ±10 km
    head = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 200, "binary")
    with pytest.raises(InvalidSweepError, match=r"the first is row 150:"):
        parse_pcd(head + b"".join(struct.pack("<4f", *r) for r in rows))
    rows[150] = (1.0, 1.0, 1.0, 0.5)
    rows[180] = (1.0, 1.0, 1.0, 7.0)  # intensity past [0, 1]
    with pytest.raises(InvalidSweepError, match=r"in row 180\)"):
        parse_pcd(head + b"".join(struct.pack("<4f", *r) for r in rows))


def test_0_255_intensity_needs_the_scale() -> None:
    data = header("x y z intensity", "4 4 4 1", "F F F U", "1 1 1 1", 1, "ascii") + b"1 2 3 200\n"
    with pytest.raises(InvalidSweepError, match="intensity_scale=255"):
        parse_pcd(data)
    np.testing.assert_array_equal(parse_pcd(data, intensity_scale=255).intensity, [np.float32(200 / 255)])


# ---------------------------------------------------------------- malformed files

GOOD = (
    "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
    "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 0.5\n4 5 6 0.25\n"
)


def test_the_good_file_parses() -> None:
    np.testing.assert_array_equal(parse_pcd(GOOD.encode()).points, [[1, 2, 3, 0.5], [4, 5, 6, 0.25]])


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 1 0 0 " + "9" * 20_000),
        ("FIELDS x y z intensity", "FIELDS x y z " + "i" * 20_000),  # no intensity field
        (
            "FIELDS x y z intensity\nSIZE 4 4 4 4",
            "FIELDS x y z " + "i" * 20_000 + "\nSIZE 4 4 4 3",
        ),  # bad size
    ],
    ids=["viewpoint", "field names", "field size"],
)
def test_a_refusal_quotes_at_most_a_short_piece_of_a_huge_header_value(old: str, new: str) -> None:
    """A header line can be 64 KiB: its VIEWPOINT or its field names came back whole in the message
    (20 170 characters), which goes into logs and answers (found by fuzzing, helper-101)."""
    assert old in GOOD
    with pytest.raises(InvalidSweepError) as info:
        parse_pcd(GOOD.replace(old, new).encode())
    assert len(str(info.value)) < 400, str(info.value)[:200]


def test_a_viewpoint_quaternion_of_w_minus_one_is_the_identity_too() -> None:
    # q and −q are one rotation; a writer may normalise to either sign
    negated = GOOD.replace("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 -1 0 0 0").encode()
    np.testing.assert_array_equal(parse_pcd(negated).points, parse_pcd(GOOD.encode()).points)


@pytest.mark.parametrize(
    ("old", "new", "facts"),
    [
        ("FIELDS x y z intensity\n", "", ["no FIELDS"]),
        ("WIDTH 2\n", "", ["no WIDTH"]),
        ("SIZE 4 4 4 4", "SIZE 4 4 4", ["4 FIELDS but 3 SIZE"]),
        ("TYPE F F F F", "TYPE F F F", ["4 FIELDS but 3 TYPE"]),
        ("COUNT 1 1 1 1", "COUNT 1 1 1 1 1", ["4 FIELDS but 5 COUNT"]),
        ("TYPE F F F F", "TYPE F F F Q", ["TYPE Q"]),
        ("SIZE 4 4 4 4", "SIZE 4 4 4 2", ["SIZE 2", "F4 F8"]),
        ("COUNT 1 1 1 1", "COUNT 1 1 1 0", ["COUNT 0"]),
        ("COUNT 1 1 1 1", "COUNT 3 1 1 1", ["'x' has COUNT 3"]),
        ("SIZE 4 4 4 4", "SIZE 4 4 4 four", ["'four'"]),
        ("WIDTH 2", "WIDTH 3", ["POINTS 2", "3·1 = 3"]),
        ("WIDTH 2", "WIDTH -2", ["'-2'"]),
        ("WIDTH 2", "WIDTH 2 2", ["one integer"]),
        ("WIDTH 2", "WIDTH " + "9" * 5000, ["below 10^18"]),
        (
            "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2",
            "WIDTH 1\nPOINTS 1",
            ["POINTS 1", "2 non-empty"],
        ),
        ("DATA ascii", "DATA binary_compressed", ["binary_compressed", "not supported", "pcl_convert_pcd"]),
        ("DATA ascii", "DATA lzf", ["'lzf'", "not supported"]),
        ("DATA ascii\n1 2 3 0.5\n4 5 6 0.25\n", "", ["no DATA"]),
        ("HEIGHT 1\n", "HEIGHT 1\nWIDTH 2\n", ["WIDTH appears twice"]),
        ("HEIGHT 1\n", "HEIGHT 1\nCOLOR red\n", ["unknown key 'COLOR'"]),
        ("VERSION 0.7", "VERSION 0.6", ["VERSION 0.6"]),
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 1 0 0 1 0 0 0", ["not the identity"]),
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 1 0 0 -1 0 0 0", ["not the identity"]),
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 0 0 0 1", ["not the identity"]),
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0", ["7"]),
        ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 1 0 0 zero", ["VIEWPOINT"]),
        ("FIELDS x y z intensity", "FIELDS x y z t", ["lack intensity", "reflectivity", "laser_id"]),
        ("FIELDS x y z intensity", "FIELDS x y t intensity", ["lack z"]),
        ("FIELDS x y z intensity", "FIELDS x y z x", ["'x' more than once"]),
        ("FIELDS x y z intensity", "FIELDS", ["no fields"]),
        ("4 5 6 0.25", "4 5 0.25", ["point 1 has 3 values", "need 4"]),
        ("4 5 6 0.25", "4 5 six 0.25", ["point 1", "'six'"]),
        ("4 5 6 0.25", "4 5 6 1.5", ["intensity", "row 1"]),
        ("4 5 6 0.25\n", "4 5 6 0.25\n7 8 9 0.5\n", ["POINTS 2", "3 non-empty"]),
        ("VERSION 0.7", "VERSION 0.7 \u00e9", ["line 1", "not ASCII"]),
        ("4 5 6 0.25", "4 5 6 0.\u00e9", ["non-ASCII"]),
    ],
)
def test_malformed_pcd_is_rejected_with_the_reason(old: str, new: str, facts: list[str]) -> None:
    assert old in GOOD
    data = GOOD.replace(old, new).encode("utf-8")
    with pytest.raises(InvalidSweepError) as info:
        parse_pcd(data)
    assert all(fact in str(info.value) for fact in facts), str(info.value)


def test_ring_must_be_an_integral_laser_id() -> None:
    data = header("x y z intensity ring", "4 4 4 4 4", "F F F F F", "1 1 1 1 1", 1, "ascii")
    with pytest.raises(InvalidSweepError, match="ring"):
        parse_pcd(data + b"1 2 3 0.5 2.5\n")


@pytest.mark.parametrize(("delta", "fact"), [(-1, "truncated"), (1, "longer than its header says")])
def test_binary_data_length_must_match_the_header(delta: int, fact: str) -> None:
    head = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 10, "binary")
    with pytest.raises(InvalidSweepError) as info:
        parse_pcd(head + bytes(160 + delta))
    assert (
        fact in str(info.value) and "160 bytes" in str(info.value) and f"got {160 + delta}" in str(info.value)
    )


def test_header_without_data_line_within_the_limit() -> None:
    data = b"VERSION 0.7\n" + b"# comment\n" * (MAX_HEADER_BYTES // 10 + 1)
    with pytest.raises(InvalidSweepError, match=f"first {MAX_HEADER_BYTES} bytes"):
        parse_pcd(data)


@pytest.mark.parametrize("data", ["VERSION 0.7", None, 12])
def test_parse_pcd_rejects_non_bytes(data: object) -> None:
    with pytest.raises(InvalidSweepError, match="bytes"):
        parse_pcd(data)  # type: ignore[arg-type]


def test_point_limit_is_checked_from_the_header_before_allocating() -> None:
    head = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 10**12, "binary")
    tracemalloc.start()
    try:
        with pytest.raises(InvalidSweepError) as info:
            parse_pcd(head + bytes(16 * 1000))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "POINTS 1000000000000" in str(info.value) and "max_points=300000" in str(info.value)
    assert peak < 1_000_000
    with pytest.raises(InvalidSweepError, match="max_points=5"):
        parse_pcd(GOOD.replace("WIDTH 2", "WIDTH 6").replace("POINTS 2", "POINTS 6").encode(), max_points=5)


def test_read_pcd_checks_a_binary_files_size_before_reading(tmp_path) -> None:
    path = tmp_path / "huge.pcd"
    with path.open("wb") as fp:
        fp.write(header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 10, "binary"))
        fp.truncate(1_000_000_000)  # sparse
    tracemalloc.start()
    try:
        with pytest.raises(InvalidSweepError, match="longer than its header says"):
            read_sweep(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000


def test_ascii_pcd_memory_stays_near_the_body_s_size_whatever_its_lines() -> None:
    # One point then 2 M blank lines (2 MB): a list of every line took about 175 bytes a line (350 MB).
    head = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 1, "ascii")
    body = b"1 2 3 0.5\n" + b"\n" * 2_000_000
    tracemalloc.start()
    try:
        sweep = parse_pcd(head + body)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert sweep.num_points == 1
    assert peak < 10 * len(body)
    # lines beyond POINTS are counted, not kept
    with pytest.raises(InvalidSweepError, match="POINTS 1 but DATA ascii has 3 non-empty lines"):
        parse_pcd(head + b"1 2 3 0.5\n" * 3)


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_ascii_pcd_memory_stays_near_the_body_s_size_whatever_its_values() -> None:
    """Every line's tokens were kept as strings (~50 bytes a value) until the end: a KITTI sweep took 14×
    its text, a cloud of 33-value descriptors 25×, and one line of 3 million values 231 MB before it was
    refused for its count."""
    rng = np.random.default_rng(5)
    points = 20_000
    values = np.round(rng.uniform(-50, 50, (points, 4)), 3)
    lines = "".join(f"{x} {y} {z} {abs(i) / 100:.3f} " + "10 " * 33 + "\n" for x, y, z, i in values)
    head = header("x y z intensity fpfh", "4 4 4 4 4", "F F F F F", "1 1 1 1 33", points, "ascii")
    body = lines.encode()
    sweep = None

    def parse() -> None:
        nonlocal sweep
        sweep = parse_pcd(head + body)

    assert _peak(parse) < 3 * len(body)
    np.testing.assert_array_equal(sweep.points[:, :3], values[:, :3].astype(np.float32))
    one = header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 1, "ascii")
    long_line = b"10 " * 3_000_000 + b"\n"

    def refuse() -> None:
        with pytest.raises(InvalidSweepError, match="point 0's line has 9000000 characters"):
            parse_pcd(one + long_line)

    assert _peak(refuse) < 3 * len(long_line)
    # float() reads 1_2.5 as 12.5; no PCD writer means it
    with pytest.raises(InvalidSweepError, match=r"DATA ascii has '_' at data offset 1"):
        parse_pcd(one + b"1_2.5 0 3 0.5\n")


def test_read_pcd_reports_a_header_that_has_no_data_line(tmp_path) -> None:
    path = tmp_path / "comments.pcd"
    path.write_bytes(b"# comment\n" * (MAX_HEADER_BYTES // 10 + 100))
    with pytest.raises(InvalidSweepError, match=f"first {MAX_HEADER_BYTES} bytes"):
        read_pcd(path)


# ---------------------------------------------------------------- hostile bytes


def _valid_pcds() -> list[bytes]:
    rng = np.random.default_rng(11)
    values = _extra_points(rng, 3)
    return [
        write_pcd(None, random_sweep(rng, 3, with_ring=True), binary=True),
        write_pcd(None, random_sweep(rng, 3, with_ring=False), binary=False),
        header(*EXTRA_FIELDS, points=3, data="binary") + b"".join(struct.pack(EXTRA_ROW, *v) for v in values),
        GOOD.encode(),
    ]


@settings(max_examples=300, deadline=None)
@given(
    data=st.one_of(
        st.binary(max_size=300), mutated_bytes(_valid_pcds(), max_cut=32, max_insert=12, digits=True)
    )
)
def test_hostile_bytes_only_ever_raise_invalid_sweep_error(data: bytes) -> None:
    try:
        sweep = parse_pcd(data)
    except InvalidSweepError:
        return
    assert sweep.points.dtype == np.float32 and sweep.points.ndim == 2 and sweep.points.shape[1] == 4
    assert np.isfinite(sweep.points).all()
