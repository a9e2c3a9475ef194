"""PCD (Point Cloud Library) v0.7 reading and writing.

Supported: headers with ``VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA`` (``#``
comment lines allowed; ``COUNT`` defaults to 1 per field and ``HEIGHT`` to 1, ``POINTS`` to
``WIDTH·HEIGHT``), ``DATA ascii`` and ``DATA binary`` (little-endian, packed rows), types
``F4 F8 I1 I2 I4 I8 U1 U2 U4 U8``. ``DATA binary_compressed`` (LZF) is refused with a hint on how
to convert the file.

Fields (matched case-insensitively):

- ``x``, ``y``, ``z``: required, COUNT 1.
- intensity: required, the first present of ``intensity``, ``i``, ``reflectance``, ``reflectivity``
  (Ouster clouds carry both ``intensity`` and ``reflectivity``; ``intensity`` wins).
- ring: optional, the first present of ``ring``, ``laser_id``, ``ring_id``.
- anything else (``t``, ``ambient``, ``rgb``, ``normal_x``, padding ``_``, …) is skipped; its SIZE
  and COUNT still place the following fields.

Points whose x is NaN are dropped (organised clouds mark missing returns that way); NaN or inf in
any other value of a kept point is an error. ``max_points`` applies to the header's ``POINTS``,
before any point is dropped. A ``VIEWPOINT`` other than the identity is refused: points must be in
the sensor's own frame for the range image to be right.
"""

from __future__ import annotations

import itertools
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.errors import InvalidSweepError, quoted
from service.sweep import DEFAULT_MAX_POINTS, Sweep, check_max_points, sweep_from_array

INTENSITY_ALIASES = ("intensity", "i", "reflectance", "reflectivity")
RING_ALIASES = ("ring", "laser_id", "ring_id")
#: A PCD header is a dozen short lines; the DATA line must come within this many bytes.
MAX_HEADER_BYTES = 65_536

_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_VALID_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}
_IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
# 18 digits bound every value below 10^18 and keep int() clear of Python's digit limit on hostile input.
_UNSIGNED_INT = re.compile(r"[0-9]{1,18}")
_CONVERT_HINT = (
    "convert it with PCL's `pcl_convert_pcd_ascii_binary in.pcd out.pcd 1` (binary) or `... 0` (ascii)"
)


@dataclass(frozen=True)
class PcdField:
    """One FIELDS entry: ``size`` bytes per value, ``type`` F/I/U, ``count`` values, at byte ``offset``
    within a binary row."""

    name: str
    size: int
    type: str
    count: int
    offset: int

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(f"<{'f' if self.type == 'F' else self.type.lower()}{self.size}")


@dataclass(frozen=True)
class PcdHeader:
    """A checked PCD header.

    Attributes:
        fields: every field, in file order.
        width, height, points: the cloud's size (``points == width * height``).
        data: ``"ascii"`` or ``"binary"``.
        data_offset: byte offset of the first data byte in the file.
        point_size: bytes per binary row (Σ size·count).
        columns: the field indices feeding x, y, z, intensity and (when present) ring, in that order.
    """

    fields: tuple[PcdField, ...]
    width: int
    height: int
    points: int
    data: str
    data_offset: int
    point_size: int
    columns: tuple[int, ...]

    @property
    def has_ring(self) -> bool:
        return len(self.columns) == 5


def parse_pcd_header(data: bytes | memoryview, *, max_points: int = DEFAULT_MAX_POINTS) -> PcdHeader:
    """Parse and check a PCD header (the bytes up to and including the ``DATA`` line).

    Only the first ``MAX_HEADER_BYTES`` bytes of ``data`` are looked at; the point data need not be there.

    Raises:
        InvalidSweepError: missing, duplicate, unknown or malformed header lines; sizes/types/counts
            that do not match FIELDS; POINTS ≠ WIDTH·HEIGHT; POINTS > max_points; missing
            x/y/z/intensity; unsupported DATA.
    """
    limit = check_max_points(max_points)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidSweepError(f"PCD data must be bytes, got {type(data).__name__}")
    view = memoryview(data)
    head = bytes(view[:MAX_HEADER_BYTES])
    values: dict[str, list[str]] = {}
    position = 0
    line_number = 0
    data_offset = -1
    while data_offset < 0 and position < len(head):
        end = head.find(b"\n", position)
        if end < 0:
            if view.nbytes > len(head):
                raise InvalidSweepError(
                    f"PCD header has no DATA line in its first {MAX_HEADER_BYTES} bytes; is this a PCD file?"
                )
            end = len(head)
        raw = head[position:end]
        line_number += 1
        position = end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise InvalidSweepError(
                f"PCD header line {line_number} is not ASCII text; is this a PCD file?"
            ) from None
        if not line or line.startswith("#"):
            continue
        key, *tokens = line.split()
        key = key.upper()
        if key not in _KEYS:
            raise InvalidSweepError(
                f"PCD header line {line_number} starts with unknown key {key[:40]!r}; "
                f"expected one of {' '.join(_KEYS)}"
            )
        if key in values:
            raise InvalidSweepError(f"PCD header line {line_number}: {key} appears twice")
        values[key] = tokens
        if key == "DATA":
            data_offset = min(position, len(head))
    if data_offset < 0:
        raise InvalidSweepError("PCD header has no DATA line (expected 'DATA ascii' or 'DATA binary')")
    return _check_header(values, data_offset, limit)


def _check_header(values: dict[str, list[str]], data_offset: int, max_points: int) -> PcdHeader:
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in values:
            raise InvalidSweepError(f"PCD header has no {key} line; a v0.7 header needs {' '.join(_KEYS)}")
    version = values.get("VERSION", ["0.7"])
    if version not in (["0.7"], [".7"]):
        raise InvalidSweepError(
            f"PCD VERSION {' '.join(version)[:40]} is not supported (only 0.7); re-save the cloud with PCL"
        )
    data = values["DATA"]
    if data == ["binary_compressed"]:
        raise InvalidSweepError(f"PCD DATA binary_compressed (LZF) is not supported; {_CONVERT_HINT}")
    if data not in (["ascii"], ["binary"]):
        raise InvalidSweepError(
            f"PCD DATA {' '.join(data)[:40]!r} is not supported; expected 'ascii' or 'binary'"
        )

    names = values["FIELDS"]
    if not names:
        raise InvalidSweepError("PCD FIELDS line names no fields")
    sizes = _ints(values, "SIZE")
    types = values["TYPE"]
    counts = _ints(values, "COUNT") if "COUNT" in values else [1] * len(names)
    for key, entries in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(entries) != len(names):
            raise InvalidSweepError(
                f"PCD header has {len(names)} FIELDS but {len(entries)} {key} values; give one per field"
            )
    fields = []
    offset = 0
    for name, size, kind, count in zip(names, sizes, types, counts, strict=True):
        if kind not in _VALID_SIZES or size not in _VALID_SIZES[kind]:
            raise InvalidSweepError(
                f"PCD field {quoted(name)} has TYPE {kind[:8]} SIZE {size}; "
                "supported: F4 F8 I1 I2 I4 I8 U1 U2 U4 U8"
            )
        if count < 1:
            raise InvalidSweepError(f"PCD field {quoted(name)} has COUNT {count}; counts must be ≥ 1")
        fields.append(PcdField(name=name, size=size, type=kind, count=count, offset=offset))
        offset += size * count

    width = _single_int(values, "WIDTH")
    height = _single_int(values, "HEIGHT") if "HEIGHT" in values else 1
    points = _single_int(values, "POINTS") if "POINTS" in values else width * height
    if points != width * height:
        raise InvalidSweepError(
            f"PCD header says POINTS {points} but WIDTH·HEIGHT = {width}·{height} = {width * height}"
        )
    if points > max_points:
        raise InvalidSweepError(
            f"PCD header says POINTS {points}, more than the limit max_points={max_points}; "
            "split the cloud or raise the limit (a server's LASERNET_MAX_POINTS, a command's --max-points)"
        )
    if "VIEWPOINT" in values:
        _check_viewpoint(values["VIEWPOINT"])
    columns = _resolve_columns(fields)
    return PcdHeader(
        fields=tuple(fields),
        width=width,
        height=height,
        points=points,
        data=data[0],
        data_offset=data_offset,
        point_size=offset,
        columns=columns,
    )


def _ints(values: dict[str, list[str]], key: str) -> list[int]:
    tokens = values[key]
    for token in tokens:
        if not _UNSIGNED_INT.fullmatch(token):
            raise InvalidSweepError(
                f"PCD {key} value {token[:40]!r} is not a non-negative integer below 10^18"
            )
    return [int(token) for token in tokens]


def _single_int(values: dict[str, list[str]], key: str) -> int:
    numbers = _ints(values, key)
    if len(numbers) != 1:
        raise InvalidSweepError(f"PCD {key} line must hold one integer, got {len(numbers)} values")
    return numbers[0]


def _cut(text: str, limit: int = 80) -> str:
    """``text`` for an error message: a header line can be 64 KiB, and the message goes into logs and
    answers (as :func:`service.errors.quoted`, unquoted)."""
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _check_viewpoint(tokens: list[str]) -> None:
    try:
        viewpoint = tuple(float(token) for token in tokens)
    except ValueError:
        raise InvalidSweepError(f"PCD VIEWPOINT {' '.join(tokens)[:80]!r} is not 7 numbers") from None
    if len(viewpoint) != 7:
        raise InvalidSweepError(
            f"PCD VIEWPOINT has {len(viewpoint)} values; it must be 7 (tx ty tz qw qx qy qz)"
        )
    # q and −q are the same rotation: w = −1 is the identity too
    if viewpoint != _IDENTITY_VIEWPOINT and viewpoint != (*_IDENTITY_VIEWPOINT[:3], -1.0, 0.0, 0.0, 0.0):
        raise InvalidSweepError(
            f"PCD VIEWPOINT {_cut(' '.join(tokens))} is not the identity (0 0 0 1 0 0 0); transform the "
            "cloud into the sensor's frame (x forward, y left, z up, origin at the sensor) before sending"
        )


def _resolve_columns(fields: list[PcdField]) -> tuple[int, ...]:
    index_of: dict[str, int] = {}
    for index, field in enumerate(fields):
        index_of.setdefault(field.name.lower(), index)
    lowered = [field.name.lower() for field in fields]
    names = _cut(" ".join(field.name for field in fields))

    def pick(candidates: tuple[str, ...]) -> int | None:
        for name in candidates:
            if name in index_of:
                if lowered.count(name) > 1:
                    raise InvalidSweepError(f"PCD FIELDS ({names}) name {quoted(name)} more than once")
                field = fields[index_of[name]]
                if field.count != 1:
                    raise InvalidSweepError(
                        f"PCD field {quoted(field.name)} has COUNT {field.count}; it must hold one value per "
                        "point"
                    )
                return index_of[name]
        return None

    columns = []
    for role, candidates in (("x", ("x",)), ("y", ("y",)), ("z", ("z",)), ("intensity", INTENSITY_ALIASES)):
        index = pick(candidates)
        if index is None:
            raise InvalidSweepError(
                f"PCD FIELDS ({names}) lack {role}; needed: x y z and an intensity field (one of "
                f"{' '.join(INTENSITY_ALIASES)}); optional ring ({' '.join(RING_ALIASES)})"
            )
        columns.append(index)
    ring = pick(RING_ALIASES)
    if ring is not None:
        columns.append(ring)
    return tuple(columns)


def parse_pcd(
    data: bytes | memoryview,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Decode a PCD v0.7 file's bytes (``DATA ascii`` or ``binary``) into a :class:`Sweep`.

    See the module docstring for the fields used and skipped. Points with NaN x are dropped.

    Raises:
        InvalidSweepError: a malformed header (see :func:`parse_pcd_header`), data whose length or
            line count does not match the header, non-numeric ascii values, or any check of
            :func:`service.sweep.sweep_from_array`.
    """
    header = parse_pcd_header(data, max_points=max_points)
    body = memoryview(data)[header.data_offset :]
    if header.data == "binary":
        columns = _binary_columns(header, body)
    else:
        columns = _ascii_columns(header, body)
    return _finish(header, columns, intensity_scale, max_points)


def read_pcd(
    path: str | os.PathLike[str],
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Read a ``.pcd`` file: the header is checked first, and a binary file's size against it, before
    the points are read. (An ascii file is read whole once its header passes.)

    Raises:
        FileNotFoundError: no such file.
        InvalidSweepError: as :func:`parse_pcd`.
    """
    file_path = Path(path)
    size = file_path.stat().st_size
    with file_path.open("rb") as fp:
        # One byte more than the header may span, so a header without DATA is told from a short file.
        header = parse_pcd_header(fp.read(MAX_HEADER_BYTES + 1), max_points=max_points)
        fp.seek(header.data_offset)
        if header.data == "binary":
            _check_binary_length(header, size - header.data_offset)
            columns = _binary_columns(header, memoryview(fp.read()))
        else:
            columns = _ascii_columns(header, memoryview(fp.read()))
    return _finish(header, columns, intensity_scale, max_points)


def _check_binary_length(header: PcdHeader, available: int) -> None:
    expected = header.points * header.point_size
    if available != expected:
        problem = "is truncated" if available < expected else "is longer than its header says"
        raise InvalidSweepError(
            f"PCD binary data {problem}: POINTS {header.points} × {header.point_size} bytes per point "
            f"= {expected} bytes, got {available}"
        )


def _binary_columns(header: PcdHeader, body: memoryview) -> np.ndarray:
    """float64[N, 4 or 5] of the used fields."""
    _check_binary_length(header, body.nbytes)
    if header.points == 0:
        return np.empty((0, len(header.columns)), dtype=np.float64)
    used = [header.fields[index] for index in header.columns]
    # Only the used fields get a name; the rest of each row is skipped through the offsets and itemsize.
    row = np.dtype(
        {
            "names": [f"c{j}" for j in range(len(used))],
            "formats": [field.dtype for field in used],
            "offsets": [field.offset for field in used],
            "itemsize": header.point_size,
        }
    )
    records = np.frombuffer(body, dtype=row, count=header.points)
    columns = np.empty((header.points, len(used)), dtype=np.float64)
    for j in range(len(used)):
        columns[:, j] = records[f"c{j}"]
    return columns


def _ascii_columns(header: PcdHeader, body: memoryview) -> np.ndarray:
    """float64[N, 4 or 5] of the used fields."""
    try:
        text = str(body, "ascii")  # from the buffer, without a copy of its bytes first
    except UnicodeDecodeError as exc:
        raise InvalidSweepError(
            f"PCD DATA ascii has a non-ASCII byte at data offset {exc.start}; is the DATA line right?"
        ) from None
    # Python's float() reads "1_2.5" as 12.5, which no PCD writer means (PCL's reader stops at the "_")
    underscore = text.find("_")
    if underscore >= 0:
        raise InvalidSweepError(
            f"PCD DATA ascii has '_' at data offset {underscore}: not part of a number (1_2.5 is not 12.5)"
        )
    values_per_point = sum(field.count for field in header.fields)
    starts = [0, *itertools.accumulate(field.count for field in header.fields)]
    positions = [starts[index] for index in header.columns]
    # a value is at most a few dozen characters: a longer line is refused before it is split (one line of
    # 3 million values took 231 MB as strings)
    longest = 64 * values_per_point + 64
    # Line by line into the float columns, the used fields only: the lines' tokens, kept as strings until
    # the end, took 14-26× the text (a point's value ~50 bytes as a str); blank lines are only skipped (a
    # list of every line held about 175 bytes per blank one: 8 M of them in 7 MiB took 1.3 GiB).
    columns = np.empty((header.points, len(positions)), dtype=np.float64)
    count = 0
    # one line at a time, found in the text (an io.StringIO of it held 4 bytes a character)
    end = -1
    while end < len(text):
        begin, end = end + 1, text.find("\n", end + 1)  # lines end at \n only, as PCD writes them
        if end < 0:
            end = len(text)
        if begin == end:
            continue
        if count < header.points and end - begin > longest:  # before a copy of it is made
            raise InvalidSweepError(
                f"PCD DATA ascii point {count}'s line has {end - begin} characters, more than "
                f"{values_per_point} values take; the header's FIELDS/COUNT need {values_per_point}"
            )
        tokens = text[begin:end].split()
        if not tokens:
            continue
        if count < header.points:
            if len(tokens) != values_per_point:
                raise InvalidSweepError(
                    f"PCD DATA ascii point {count} has {len(tokens)} values; the header's FIELDS/COUNT "
                    f"need {values_per_point}"
                )
            try:
                columns[count] = [float(tokens[position]) for position in positions]
            except ValueError:
                j = next(j for j, position in enumerate(positions) if not _is_float(tokens[position]))
                raise InvalidSweepError(
                    f"PCD DATA ascii point {count}: field {quoted(header.fields[header.columns[j]].name)} is "
                    f"{tokens[positions[j]][:40]!r}, not a number"
                ) from None
        count += 1
    if count != header.points:
        raise InvalidSweepError(
            f"PCD header says POINTS {header.points} but DATA ascii has {count} non-empty lines"
        )
    return columns


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _finish(header: PcdHeader, columns: np.ndarray, intensity_scale: float, max_points: int) -> Sweep:
    keep = ~np.isnan(columns[:, 0])
    numbers = None
    if not keep.all():
        # a refusal names the file's point, not its row among those kept (an organised cloud's first
        # half missing returns: "row 50" was point 150)
        numbers = np.flatnonzero(keep)
        columns = columns[keep]
    fields = ("x", "y", "z", "intensity", "ring") if header.has_ring else ("x", "y", "z", "intensity")
    return sweep_from_array(
        columns, fields, intensity_scale=intensity_scale, max_points=max_points, row_numbers=numbers
    )


def only_missing_returns(path: str | os.PathLike[str], max_points: int = DEFAULT_MAX_POINTS) -> bool:
    """Whether ``path`` is a ``.pcd`` whose header counts points that were all missing returns (NaN x,
    which the reader drops): a measurement with nothing in it, answered as a sweep of (0, 0, 0)
    placeholders is (no detections), not refused as an empty file (``lasernet detect``, ``replay``)."""
    if Path(path).suffix.lower() != ".pcd":
        return False
    with open(path, "rb") as handle:
        return parse_pcd_header(handle.read(MAX_HEADER_BYTES), max_points=max_points).points > 0


def write_pcd(path: str | os.PathLike[str] | None, sweep: Sweep, binary: bool = True) -> bytes:
    """Encode a sweep as PCD v0.7 (``x y z intensity`` F4, plus ``ring`` U2 when present), an
    unorganised cloud (WIDTH N, HEIGHT 1). ascii values are written with 9 significant digits, so
    float32 values read back exactly.

    Args:
        path: where to write the file, or None to only return the bytes.
        binary: ``DATA binary`` (True) or ``DATA ascii``.

    Returns:
        The encoded file.
    """
    points = np.asarray(sweep.points, dtype="<f4")
    has_ring = sweep.ring is not None
    num_points = int(points.shape[0])
    names = "x y z intensity" + (" ring" if has_ring else "")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {names}\n"
        f"SIZE 4 4 4 4{' 2' if has_ring else ''}\n"
        f"TYPE F F F F{' U' if has_ring else ''}\n"
        f"COUNT 1 1 1 1{' 1' if has_ring else ''}\n"
        f"WIDTH {num_points}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {num_points}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    ).encode("ascii")
    if binary:
        row = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
        if has_ring:
            row.append(("ring", "<u2"))
        records = np.empty(num_points, dtype=row)
        for j, name in enumerate(("x", "y", "z", "intensity")):
            records[name] = points[:, j]
        if has_ring:
            records["ring"] = sweep.ring
        body = records.tobytes()
    else:
        lines = [" ".join(f"{value:.9g}" for value in point) for point in points.tolist()]
        if has_ring:
            lines = [f"{line} {int(ring)}" for line, ring in zip(lines, sweep.ring.tolist(), strict=True)]
        body = "".join(f"{line}\n" for line in lines).encode("ascii")
    encoded = header + body
    if path is not None:
        Path(path).write_bytes(encoded)
    return encoded
