"""One LiDAR sweep: points in the LiDAR frame, with an optional laser id per point.

Frame (contract): x forward, y left, z up, metres. Intensity is in [0, 1] (KITTI's convention);
readers of sensors that report 0-255 divide by ``intensity_scale``.

Every decoder a client can reach (packed bytes, ``.npy`` payloads, JSON point lists, files) ends in
:func:`sweep_from_array`, the one validation path. Malformed input of any kind raises
:class:`~service.errors.InvalidSweepError` whose message says what is wrong and how to fix it; sizes
are checked against ``max_points`` before anything proportional to the claimed size is allocated.
"""

from __future__ import annotations

import ast
import collections
import io
import itertools
import math
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np
import numpy.lib.format as npy_format

from service.errors import InvalidSweepError, quoted
from service.files import input_file_problem
from service.sensor import MAX_LASERS

#: characters of a frame id, in the JSON body as in the REST query and gRPC (it is echoed in every answer)
MAX_FRAME_ID = 256
#: A decimal number as a person writes one in a query or a flag (inf and nan included, for the checks that
#: say why they are refused): Python's float() also reads "2_55" as 255 and Arabic-Indic digits, and a
#: typo came through as another value.
DECIMAL_NUMBER = re.compile(
    r"[+-]?(?:(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:e[+-]?[0-9]+)?|inf(?:inity)?|nan)", re.IGNORECASE
)
#: An integer as written in a query: int() reads "1_0" as 10 too.
DECIMAL_INTEGER = re.compile(r"[+-]?[0-9]+")


def check_frame_id(frame_id: str) -> None:
    """Refuse a frame id no answer can echo: over :data:`MAX_FRAME_ID` characters (REST and gRPC
    alike), or a lone surrogate (JSON's ``\\ud800`` escapes decode to one, and no UTF-8 answer can
    carry it), before the detection runs rather than when the answer is encoded. Raises
    InvalidSweepError."""
    if len(frame_id) > MAX_FRAME_ID:
        raise InvalidSweepError(f"'frame_id' has {len(frame_id)} characters, more than {MAX_FRAME_ID}")
    if not frame_id.isascii():
        try:
            frame_id.encode("utf-8")
        except UnicodeEncodeError:
            raise InvalidSweepError(
                "'frame_id' is not valid Unicode: it holds a lone surrogate (\\ud800-\\udfff)"
            ) from None


#: Default upper bound on points per sweep; a 360° HDL-64E sweep has about 120k.
DEFAULT_MAX_POINTS = 300_000
#: The bound on a sweep file a command reads from the user's own data (a dataset to train on or evaluate,
#: int8 calibration frames), not a client's request: past any sensor (a 128-beam sensor's dual returns
#: are some 520 000 points), still a bound on what a corrupt file makes the reader allocate (64 MB).
LOCAL_MAX_POINTS = 4_000_000


@dataclass(frozen=True, eq=False)
class Sweep:
    """A validated sweep.

    Attributes:
        points: float32[N, 4] ``x, y, z, intensity`` (metres, metres, metres, [0, 1]).
        ring: int16[N] laser id per point (0-based, in the sensor's own laser numbering), or
            ``None`` when the source had no ring field; the range image then recovers it.
    """

    points: np.ndarray
    ring: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def xyz(self) -> np.ndarray:
        """float32[N, 3] positions in metres."""
        return self.points[:, :3]

    @property
    def intensity(self) -> np.ndarray:
        """float32[N] intensity in [0, 1]."""
        return self.points[:, 3]


#: Every field name a layout may use. ``x, y, z, intensity`` are required (once each), ``ring`` optional.
KNOWN_FIELDS = ("x", "y", "z", "intensity", "ring")
REQUIRED_FIELDS = ("x", "y", "z", "intensity")
#: The KITTI ``.bin`` layout.
DEFAULT_FIELDS = ("x", "y", "z", "intensity")
#: Largest laser id accepted in a ``ring`` column; generic rather than per sensor (an HDL-64E uses 0..63),
#: and the last laser a sensor model may have (:data:`service.sensor.MAX_LASERS`).
MAX_RING = MAX_LASERS - 1
#: Intensities this far outside [0, 1] (after scaling) are rounding, not a wrong scale; they are clipped.
INTENSITY_TOLERANCE = 1e-6
SUPPORTED_SUFFIXES = (".bin", ".npy", ".pcd")
#: Largest |x|, |y| or |z| accepted, metres. Finite but absurd coordinates (1e30) would overflow the
#: range channel (r² in float32) into inf and poison the network; no LiDAR sees past a few hundred metres.
MAX_COORDINATE = 10_000.0

_FIELDS_HELP = (
    f"known fields: {', '.join(KNOWN_FIELDS)} "
    "(x, y, z and intensity are required, each exactly once; ring is optional)"
)
# An .npy header is a short dict literal; numpy itself refuses more than 10000 characters.
_MAX_NPY_HEADER_BYTES = 10_000 + 64


# What a message may quote of a client's value: gRPC sends the message in the call's trailers, whose
# size it limits (a 40 kB message no longer arrives), so quoting a long field name would turn an
# INVALID_ARGUMENT into a transport error.
def validate_fields(fields: Sequence[str]) -> tuple[str, ...]:
    """Check a field layout (the column order of a packed sweep) and return it as a tuple.

    A layout names each column: it must contain ``x``, ``y``, ``z`` and ``intensity`` exactly once
    and may contain ``ring``; nothing else.

    Raises:
        InvalidSweepError: unknown, duplicate or missing names, or ``fields`` is not a sequence of str.
    """
    if isinstance(fields, (str, bytes)):
        raise InvalidSweepError(
            f"fields must be a sequence of names such as ('x', 'y', 'z', 'intensity'), not the string "
            f"{quoted(fields)}; use parse_fields() for a comma-separated list"
        )
    try:
        names = tuple(fields)
    except TypeError:
        raise InvalidSweepError(
            f"fields must be a sequence of names, got {type(fields).__name__}; {_FIELDS_HELP}"
        ) from None
    for name in names:
        if not isinstance(name, str):
            raise InvalidSweepError(f"field names must be strings, got {quoted(name)}; {_FIELDS_HELP}")
    shown = quoted(",".join(names))
    unknown = [name for name in names if name not in KNOWN_FIELDS]
    if unknown:
        raise InvalidSweepError(f"unknown field {quoted(unknown[0])} in fields {shown}; {_FIELDS_HELP}")
    # One pass (a gRPC request may carry millions of names: names.count per name would take hours).
    duplicated = next((name for name, count in collections.Counter(names).items() if count > 1), None)
    if duplicated is not None:
        raise InvalidSweepError(f"field {duplicated!r} appears twice in fields {shown}; {_FIELDS_HELP}")
    missing = [name for name in REQUIRED_FIELDS if name not in names]
    if missing:
        raise InvalidSweepError(f"fields {shown} lack {', '.join(missing)}; {_FIELDS_HELP}")
    return names


def parse_fields(text: str) -> tuple[str, ...]:
    """Parse a comma-separated layout such as ``"x,y,z,intensity,ring"`` (a query-string value).

    Whitespace around names is ignored. The result is checked as by :func:`validate_fields`.
    """
    if not isinstance(text, str):
        raise InvalidSweepError(f"fields must be a comma-separated string, got {type(text).__name__}")
    names = tuple(name.strip() for name in text.split(","))
    if any(not name for name in names):
        raise InvalidSweepError(
            f"fields {quoted(text)} has an empty name; write them comma-separated, "
            "e.g. 'x,y,z,intensity,ring'"
        )
    return validate_fields(names)


def check_max_points(max_points: int) -> int:
    """Return ``max_points`` as an int, or raise ValueError when it is not a non-negative int."""
    # A bad limit is the server's configuration, not the client's input: plain ValueError, not a 4xx.
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 0:
        raise ValueError(f"max_points must be a non-negative int, got {max_points!r}")
    return int(max_points)


def check_intensity_scale(intensity_scale: float) -> float:
    """``intensity_scale`` as a float, or InvalidSweepError (a ValueError) unless it is a finite number > 0:
    the rule for every reader, the CLI's ``--intensity-scale`` and :class:`service.replay.ReplayConfig`."""
    ok = isinstance(intensity_scale, (int, float, np.integer, np.floating)) and not isinstance(
        intensity_scale, bool
    )
    if not ok or not math.isfinite(intensity_scale) or intensity_scale <= 0:
        raise InvalidSweepError(
            f"intensity_scale must be a finite number > 0 (1 for [0, 1] intensities, 255 for 0-255 "
            f"sensors), got {intensity_scale!r}"
        )
    return float(intensity_scale)


def _check_count(num_points: int, max_points: int, what: str) -> None:
    if num_points > max_points:
        raise InvalidSweepError(
            f"{what} has {num_points} points, more than the limit max_points={max_points}; "
            "split the sweep or raise the limit (a server's LASERNET_MAX_POINTS, a command's --max-points)"
        )


def sweep_from_array(
    array: np.ndarray,
    fields: Sequence[str] = DEFAULT_FIELDS,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
    row_numbers: np.ndarray | None = None,
) -> Sweep:
    """Validate an array of points and build a :class:`Sweep` (the one validation path).

    Args:
        array: [N, len(fields)] of any integer or floating dtype; column j holds ``fields[j]``
            (x, y, z in metres; intensity in [0, intensity_scale]; ring an integral laser id).
        fields: the column layout (see :func:`validate_fields`).
        intensity_scale: the sensor's full-scale intensity; intensities are divided by it (255 for 0-255).
        max_points: the largest N accepted.
        row_numbers: int[N], the number each row had where it was read (a PCD's point numbers, its
            missing returns dropped), for the messages; None: the rows' own.

    Returns:
        A Sweep with ``points`` float32[N, 4] C-contiguous (x, y, z, intensity in [0, 1]; intensities
        within ``INTENSITY_TOLERANCE`` outside [0, 1] are clipped) and ``ring`` int16[N] or None.
        N = 0 gives ``points`` of shape [0, 4]. The input is never modified or aliased.

    Raises:
        InvalidSweepError: wrong type, dtype, ndim or column count; N > max_points; NaN/inf (also
            values beyond float32's range); intensity outside [0, 1] after scaling; ring not integral
            or outside [0, MAX_RING].
    """
    layout = validate_fields(fields)
    limit = check_max_points(max_points)
    scale = check_intensity_scale(intensity_scale)
    if not isinstance(array, np.ndarray):
        raise InvalidSweepError(
            f"expected a numpy array of points, got {type(array).__name__} "
            "(use sweep_from_json_points for lists of numbers)"
        )
    if array.dtype.kind not in "iuf":
        raise InvalidSweepError(
            f"point values must be integers or floats, got dtype {array.dtype}; "
            "send float32 columns " + ",".join(layout)
        )
    if array.ndim != 2 or array.shape[1] != len(layout):
        raise InvalidSweepError(
            f"expected an array of shape [N, {len(layout)}] with columns {','.join(layout)}, "
            f"got shape {tuple(array.shape)}"
        )
    num_points = int(array.shape[0])
    _check_count(num_points, limit, "the sweep")

    column = {name: index for index, name in enumerate(layout)}
    points = np.empty((num_points, 4), dtype=np.float32)
    # Casting can overflow float32 (→ inf), caught just below as the data's. The raw intensity is cast
    # first: a tiny intensity_scale can overflow the scaled one, which is then out of [0, 1] (below), not
    # a non-finite value of the client's points.
    with np.errstate(over="ignore", invalid="ignore"):
        for j, name in enumerate(REQUIRED_FIELDS[:3]):
            points[:, j] = array[:, column[name]]
        points[:, 3] = array[:, column["intensity"]]
    ring_source = array[:, column["ring"]] if "ring" in column else None

    def shown(row: int) -> int:
        return row if row_numbers is None else int(row_numbers[row])

    finite = np.isfinite(points)
    ring_finite = np.isfinite(ring_source) if ring_source is not None else None
    bad_values = int(finite.size - np.count_nonzero(finite))
    bad_values += 0 if ring_finite is None else int(ring_finite.size - np.count_nonzero(ring_finite))
    if bad_values:
        bad_rows = ~finite.all(axis=1)
        if ring_finite is not None:
            bad_rows |= ~ring_finite
        row = int(np.flatnonzero(bad_rows)[0])
        values = ", ".join(f"{name}={_number(array[row, column[name]])}" for name in layout)
        raise InvalidSweepError(
            f"the sweep has {bad_values} non-finite values (NaN, ±inf, or beyond float32's range); "
            f"the first is in row {shown(row)} ({values}); drop or fix those points before sending"
        )

    far = np.abs(points[:, :3]) > MAX_COORDINATE
    if far.any():
        row = int(np.flatnonzero(far.any(axis=1))[0])
        values = ", ".join(f"{name}={_number(array[row, column[name]])}" for name in ("x", "y", "z"))
        raise InvalidSweepError(
            f"{int(np.count_nonzero(far.any(axis=1)))} points have a coordinate beyond ±{MAX_COORDINATE:g} m "
            f"(the first is row {shown(row)}: {values}); coordinates are metres in the sensor frame"
        )

    with np.errstate(over="ignore"):
        intensity = array[:, column["intensity"]].astype(np.float64) / scale  # inf beyond float64: > 1
    out_of_range = (intensity < -INTENSITY_TOLERANCE) | (intensity > 1.0 + INTENSITY_TOLERANCE)
    if out_of_range.any():
        raw = array[:, column["intensity"]]
        row = int(np.flatnonzero(out_of_range)[0])
        raise InvalidSweepError(
            f"{int(np.count_nonzero(out_of_range))} intensity values are outside [0, 1] after dividing by "
            f"intensity_scale={scale:g} (raw values range {_number(raw.min())}..{_number(raw.max())}; the "
            f"first is {_number(raw[row])} in row {shown(row)}); for a sensor reporting 0-255 "
            "pass intensity_scale=255 (lasernet's --intensity-scale, REST's ?intensity_scale=, gRPC's "
            "DetectRequest.intensity_scale)"
        )
    points[:, 3] = intensity
    np.clip(points[:, 3], 0.0, 1.0, out=points[:, 3])

    ring = None
    if ring_source is not None:
        bad = (ring_source < 0) | (ring_source > MAX_RING)
        if ring_source.dtype.kind == "f":
            bad |= ring_source != np.floor(ring_source)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InvalidSweepError(
                f"{int(np.count_nonzero(bad))} ring values are not integers in [0, {MAX_RING}] "
                f"(the first is {_number(ring_source[row])} in row {shown(row)}); ring is the 0-based laser "
                "id"
            )
        ring = ring_source.astype(np.int16)
    return Sweep(points=points, ring=ring)


#: The file name a client's .npy header is compiled under. The tokenizer warns about some malformed
#: literals ("invalid decimal literal", invalid escapes) on stderr, once per request and outside the log's
#: format and rate limits; the header is refused or read on its own terms, so its warnings are ignored.
_NPY_HEADER_FILE = "<npy-header>"
warnings.filterwarnings("ignore", module=re.escape(_NPY_HEADER_FILE))


def _npy_header_fields(header: object) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of a parsed .npy header dict, by numpy's rules for its keys
    (``numpy.lib.format``'s reader, which would parse the text again). Raises ValueError."""
    if not isinstance(header, dict):
        raise ValueError(f"the header is not a dictionary but {type(header).__name__}")
    keys = {"descr", "fortran_order", "shape"}
    if set(header) != keys:
        raise ValueError(f"the header's keys are {sorted(map(str, header))}, not {sorted(keys)}")
    shape = header["shape"]
    if not isinstance(shape, tuple) or not all(isinstance(n, int) for n in shape):
        raise ValueError(f"shape is not a tuple of integers: {str(shape)[:80]}")
    if not isinstance(header["fortran_order"], bool):
        raise ValueError(f"fortran_order is not True or False: {str(header['fortran_order'])[:80]}")
    try:
        dtype = npy_format.descr_to_dtype(header["descr"])
    except TypeError as exc:
        raise ValueError(f"descr is not a valid dtype description ({exc})") from None
    return shape, header["fortran_order"], dtype


def _number(value: np.generic) -> str:
    """A numpy scalar as a plain number for messages (``nan``, ``254``, ``0.5``), not ``np.float32(...)``."""
    item = value.item()
    if isinstance(item, (bool, int, float)):
        return repr(item)
    # a longdouble stays a numpy scalar, whose repr spells out every digit: thousands for 1e4000
    if np.isfinite(value) and abs(value) < 1e16:
        return np.format_float_positional(value, precision=8, trim="-")
    return np.format_float_scientific(value, precision=8, trim="-")


def _byte_view(data: bytes | bytearray | memoryview, what: str) -> memoryview:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidSweepError(f"{what} must be bytes, got {type(data).__name__}")
    view = memoryview(data)
    if not view.c_contiguous:
        raise InvalidSweepError(f"{what} must be a contiguous buffer")
    return view.cast("B") if view.format != "B" or view.ndim != 1 else view


def sweep_from_bytes(
    data: bytes | memoryview,
    fields: Sequence[str] = DEFAULT_FIELDS,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Decode packed float32 little-endian rows (a KITTI ``.bin`` body, a gRPC ``bytes`` field).

    Args:
        data: N · len(fields) float32 little-endian values, row after row; ``ring``, when in
            ``fields``, is a float32 column too. Empty data gives an empty sweep (whether an empty
            body is acceptable is the transport's decision).
        fields, intensity_scale, max_points: as for :func:`sweep_from_array`.

    Raises:
        InvalidSweepError: the length is not a multiple of the row size, N > max_points (both checked
            before decoding), or any check of :func:`sweep_from_array` fails.
    """
    layout = validate_fields(fields)
    limit = check_max_points(max_points)
    view = _byte_view(data, "sweep data")
    num_points = check_packed_size(view.nbytes, layout, max_points=limit)
    array = np.frombuffer(view, dtype="<f4").reshape(num_points, len(layout))
    return sweep_from_array(array, layout, intensity_scale=intensity_scale, max_points=limit)


def check_packed_size(
    size: int, fields: Sequence[str] = DEFAULT_FIELDS, *, max_points: int = DEFAULT_MAX_POINTS
) -> int:
    """The row count of ``size`` bytes of packed float32 rows of ``fields``: what
    :func:`sweep_from_bytes` checks before it reads a value, from the length alone.

    Raises:
        InvalidSweepError: an unknown or repeated field, a length that is not a whole number of rows, or
            more than ``max_points`` rows.
    """
    layout = validate_fields(fields)
    limit = check_max_points(max_points)
    row_bytes = 4 * len(layout)
    if size % row_bytes:
        hint = ""
        for other in (DEFAULT_FIELDS, (*DEFAULT_FIELDS, "ring")):
            if len(other) != len(layout) and size % (4 * len(other)) == 0:
                hint = (
                    f"; the length fits {len(other)} fields: did you mean fields={','.join(other)}? "
                    "(lasernet's --fields, REST's ?fields=, gRPC's DetectRequest.fields)"
                )
        raise InvalidSweepError(
            f"got {size} bytes, not a multiple of {row_bytes} = {len(layout)} fields × 4 bytes "
            f"({','.join(layout)}); send whole rows of float32 little-endian values{hint}"
        )
    num_points = size // row_bytes
    _check_count(num_points, limit, f"the data ({size} bytes = {num_points} rows of {row_bytes} bytes)")
    return num_points


@dataclass(frozen=True)
class _NpyLayout:
    """What an .npy header promises, checked before its data are read."""

    dtype: np.dtype
    shape: tuple[int, ...]
    fortran_order: bool
    data_offset: int
    data_bytes: int
    fields: tuple[str, ...]


def _read_npy_header(fp: BinaryIO, total_bytes: int, max_points: int) -> _NpyLayout:
    try:
        version = npy_format.read_magic(fp)
    except ValueError:
        raise InvalidSweepError(
            "not a .npy payload (it does not start with the .npy magic b'\\x93NUMPY'); send the bytes "
            "written by numpy.save of an [N, 4] or [N, 5] float32 array"
        ) from None
    # 3.0 is 2.0 with a UTF-8 header: numpy.save writes it for field names beyond latin-1
    if version not in ((1, 0), (2, 0), (3, 0)):
        raise InvalidSweepError(
            f".npy format version {version[0]}.{version[1]} is not supported (only 1.0, 2.0 and 3.0); "
            "save a plain float32 array with numpy.save"
        )
    # Read the header ourselves first: a 2.0 header may claim 4 GiB (numpy would try to read it), and a
    # header that is not a plain literal would send numpy into its Python 2 fallback, which warns and
    # raises tokenizer errors of its own.
    start = fp.tell()
    length_bytes = 2 if version == (1, 0) else 4
    header_length = int.from_bytes(fp.read(length_bytes), "little")
    if header_length > _MAX_NPY_HEADER_BYTES:
        raise InvalidSweepError(
            f".npy header claims {header_length} bytes, more than {_MAX_NPY_HEADER_BYTES}; "
            "this is not an array saved by numpy.save"
        )
    header_bytes = fp.read(header_length)
    if len(header_bytes) != header_length:
        raise InvalidSweepError(
            f".npy header claims {header_length} bytes but the payload ends after {len(header_bytes)}; "
            "send the whole file written by numpy.save"
        )
    try:
        header_text = header_bytes.decode("utf-8" if version == (3, 0) else "latin1")
    except UnicodeDecodeError:
        raise InvalidSweepError(
            ".npy 3.0 header is not UTF-8; send the bytes written by numpy.save"
        ) from None
    if "\\" in header_text:
        # numpy.save writes none (its dtype strings and field names here are plain), and a string
        # literal with an invalid escape would make ast.literal_eval warn on the server's log
        raise InvalidSweepError(
            ".npy header holds a backslash, which numpy.save does not write; send the bytes written by "
            "numpy.save of an [N, 4] or [N, 5] float32 array"
        )
    try:
        # ast.literal_eval raises SyntaxError, ValueError, TypeError, or RecursionError/MemoryError on
        # deep nesting (the parser's limit, not real memory pressure); all mean a malformed header.
        # Compiled under a file name of its own, whose warnings are ignored (_NPY_HEADER_FILE), and read
        # here rather than again by numpy's reader, whose parse would print them.
        # leading blanks stripped, as ast.literal_eval (numpy's parser) strips them
        tree = compile(header_text.lstrip(" \t"), _NPY_HEADER_FILE, "eval", ast.PyCF_ONLY_AST)
        header = ast.literal_eval(tree)
        shape, fortran_order, dtype = _npy_header_fields(header)
    # numpy documents no closed set of errors for a malformed header (ValueError, TypeError,
    # SyntaxError, KeyError, ... leak from ast and np.dtype); any of them means the client's header
    # is bad. Nothing but header parsing runs inside this block.
    except Exception as exc:
        # without the addresses of ast's objects ("<ast.Name object at 0x7f...>"): the same header gets
        # the same message
        problem = re.sub(r" at 0x[0-9a-fA-F]+", "", str(exc))[:200]
        raise InvalidSweepError(
            f"not a valid .npy header ({problem}); send the bytes written by numpy.save of an "
            "[N, 4] or [N, 5] float32 array"
        ) from None
    data_offset = start + length_bytes + header_length

    if dtype.hasobject:
        raise InvalidSweepError(
            f".npy payload holds Python objects (dtype {dtype}), which would need pickle and is refused; "
            "send a numeric float32 array"
        )
    if dtype.subdtype is not None:
        raise InvalidSweepError(f".npy dtype {dtype} is a sub-array type; send a plain [N, 4] float32 array")
    # numpy's header parser takes any literal ints, bools among them ((True, 4) reshapes nothing)
    if any(type(dim) is not int or dim < 0 for dim in shape):
        raise InvalidSweepError(f".npy header has an invalid shape {shape}")

    if dtype.names is None:
        if dtype.kind not in "iuf":
            raise InvalidSweepError(
                f".npy dtype {dtype} is not numeric; send an [N, 4] or [N, 5] float32 array"
            )
        if len(shape) != 2 or shape[1] not in (4, 5):
            raise InvalidSweepError(
                f".npy array has shape {shape}; expected [N, 4] (x, y, z, intensity) or [N, 5] "
                "(x, y, z, intensity, ring)"
            )
        layout = DEFAULT_FIELDS if shape[1] == 4 else (*DEFAULT_FIELDS, "ring")
    else:
        missing = [name for name in REQUIRED_FIELDS if name not in dtype.names]
        if missing:
            raise InvalidSweepError(
                f".npy structured dtype has fields {', '.join(map(quoted, dtype.names[:8]))}"
                f"{f' and {len(dtype.names) - 8} more' if len(dtype.names) > 8 else ''} but lacks "
                f"{', '.join(missing)}; name them {', '.join(KNOWN_FIELDS)} (ring optional)"
            )
        layout = tuple(name for name in KNOWN_FIELDS if name in dtype.names)
        for name in layout:
            sub = dtype.fields[name][0]
            if sub.kind not in "iuf" or sub.shape != ():
                raise InvalidSweepError(
                    f".npy structured field {name!r} has dtype {sub}; it must be a scalar int or float"
                )
        if len(shape) != 1:
            raise InvalidSweepError(f".npy structured array has shape {shape}; expected a 1-D array [N]")

    num_points = shape[0]
    _check_count(num_points, max_points, f"the .npy array (shape {shape})")
    data_bytes = math.prod(shape) * dtype.itemsize
    available = total_bytes - data_offset
    if available != data_bytes:
        problem = "is truncated" if available < data_bytes else "has trailing bytes"
        raise InvalidSweepError(
            f".npy payload {problem}: its header (shape {shape}, dtype {dtype}) needs {data_bytes} data "
            f"bytes after the {data_offset}-byte header, got {available}"
        )
    return _NpyLayout(dtype, tuple(shape), fortran_order, data_offset, data_bytes, layout)


def _sweep_from_npy_buffer(
    layout: _NpyLayout, buffer: memoryview | bytes, offset: int, intensity_scale: float, max_points: int
) -> Sweep:
    if layout.dtype.names is None:
        count = math.prod(layout.shape)
        flat = np.frombuffer(buffer, dtype=layout.dtype, count=count, offset=offset)
        array = flat.reshape(layout.shape, order="F" if layout.fortran_order else "C")
    else:
        records = np.frombuffer(buffer, dtype=layout.dtype, count=layout.shape[0], offset=offset)
        array = np.column_stack([records[name] for name in layout.fields])
    return sweep_from_array(array, layout.fields, intensity_scale=intensity_scale, max_points=max_points)


def sweep_from_npy_bytes(
    data: bytes | memoryview,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Decode a ``.npy`` payload safely (never unpickles; header checked before the data are read).

    Accepted: a numeric array [N, 4] (x, y, z, intensity) or [N, 5] (ring as the 5th column), any
    int/float dtype and byte order, C or Fortran order; or a 1-D structured array [N] with fields
    named ``x, y, z, intensity`` and optionally ``ring`` (other fields are ignored).

    Raises:
        InvalidSweepError: bad magic or header, unsupported version, object/pickled or non-numeric
            dtype, wrong shape, N > max_points, truncated or over-long data, or any check of
            :func:`sweep_from_array`.
    """
    limit = check_max_points(max_points)
    view = _byte_view(data, ".npy payload")
    layout = _read_npy_header(_npy_head(view), view.nbytes, limit)
    return _sweep_from_npy_buffer(layout, view, layout.data_offset, intensity_scale, limit)


def _npy_head(view: memoryview) -> io.BytesIO:
    # The magic and version (8 bytes), the header's length (2 or 4) and the longest header accepted: all
    # that _read_npy_header reads. BytesIO copies what it is given, so not the whole payload.
    return io.BytesIO(view[: 8 + 4 + _MAX_NPY_HEADER_BYTES])


class NpyHeader(NamedTuple):
    """What an ``.npy`` payload's header promises: its rows and the sweep fields its columns are."""

    rows: int
    fields: tuple[str, ...]


def check_npy_header(data: bytes | memoryview, *, max_points: int = DEFAULT_MAX_POINTS) -> NpyHeader:
    """The rows and fields an ``.npy`` payload's header promises: what :func:`sweep_from_npy_bytes` checks
    before it reads a value (magic, version, header, dtype, shape, the count against ``max_points``, the
    data's length), reading the header only.

    Raises:
        InvalidSweepError: as :func:`sweep_from_npy_bytes` for everything but the values themselves.
    """
    limit = check_max_points(max_points)
    view = _byte_view(data, ".npy payload")
    layout = _read_npy_header(_npy_head(view), view.nbytes, limit)
    return NpyHeader(layout.shape[0], layout.fields)


def sweep_from_json_points(
    points: object,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Build a sweep from the decoded JSON value of ``"points"`` in ``{"points": [[x, y, z, i], ...]}``.

    Args:
        points: a list of rows, each a list of 4 numbers (x, y, z, intensity) or 5 (… , ring); all
            rows the same width. Booleans and strings are refused even though JSON decoders and
            numpy would coerce them. ``[]`` gives an empty sweep.

    Raises:
        InvalidSweepError: not a list, too many rows (checked first), a row that is not a list, has
            the wrong width or holds a non-number (the message names the row index), or any check of
            :func:`sweep_from_array`.
    """
    limit = check_max_points(max_points)
    if isinstance(points, dict):
        raise InvalidSweepError(
            "expected the list under the 'points' key, got the whole object; pass body['points']"
        )
    if not isinstance(points, (list, tuple)):
        raise InvalidSweepError(
            f"'points' must be a list of [x, y, z, intensity] rows, got {type(points).__name__}"
        )
    _check_count(len(points), limit, "'points'")
    if not points:
        return sweep_from_array(
            np.empty((0, 4), dtype=np.float32), intensity_scale=intensity_scale, max_points=limit
        )
    first = points[0]
    width = len(first) if isinstance(first, (list, tuple)) else -1
    if width not in (4, 5):
        raise InvalidSweepError(
            f"'points' row 0 is {_describe_row(first)}; each row must be [x, y, z, intensity] or "
            "[x, y, z, intensity, ring]"
        )
    for index, row in enumerate(points):
        if not isinstance(row, (list, tuple)) or len(row) != width:
            raise InvalidSweepError(
                f"'points' row {index} is {_describe_row(row)}, but row 0 has {width} numbers; "
                "all rows must have the same width"
            )
    # One pass over the element types is fast; the row-by-row search below runs only on bad input.
    types = set(map(type, itertools.chain.from_iterable(points)))
    if not all(_is_json_number_type(kind) for kind in types):
        for index, row in enumerate(points):
            for value in row:
                if not _is_json_number_type(type(value)):
                    raise InvalidSweepError(
                        f"'points' row {index} holds {quoted(value)} ({type(value).__name__}); "
                        "every value must be a number"
                    )
    try:
        array = np.array(points, dtype=np.float64)
    except OverflowError:
        raise InvalidSweepError(
            "'points' holds an integer too large for a float; coordinates are metres"
        ) from None
    fields = DEFAULT_FIELDS if width == 4 else (*DEFAULT_FIELDS, "ring")
    return sweep_from_array(array, fields, intensity_scale=intensity_scale, max_points=limit)


def _is_json_number_type(kind: type) -> bool:
    return issubclass(kind, (int, float)) and not issubclass(kind, bool)


def _describe_row(row: object) -> str:
    if isinstance(row, (list, tuple)):
        return f"a list of {len(row)} values"
    return f"{type(row).__name__} {row!r}"[:80]


def read_sweep(
    path: str | os.PathLike[str],
    *,
    fields: Sequence[str] | None = None,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
) -> Sweep:
    """Read a sweep file, chosen by suffix (case-insensitive).

    - ``.bin``: packed float32 little-endian rows, KITTI's N×4 x, y, z, reflectance unless ``fields``
      gives another layout; the file size is checked before it is read.
    - ``.npy``: as :func:`sweep_from_npy_bytes`; the header is checked before the data are read.
    - ``.pcd``: as :func:`service.pcd.read_pcd`.

    ``fields`` applies to ``.bin`` only; the other formats describe their own columns.

    Raises:
        FileNotFoundError: the file does not exist (left for the caller to report).
        InvalidSweepError: unsupported suffix, ``fields`` given for a self-describing format, a path
            that is no regular file (a directory, a pipe, a device), or malformed content.
    """
    # Deferred: service.pcd builds its sweeps with this module's sweep_from_array.
    from service import pcd

    limit = check_max_points(max_points)
    file_path = Path(path)
    suffix = file_path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise InvalidSweepError(
            f"{file_path}: unsupported file type {suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(SUPPORTED_SUFFIXES)}"
        )
    if fields is not None and suffix != ".bin":
        raise InvalidSweepError(
            f"{file_path}: fields apply to .bin files only; {suffix} files name their own"
        )
    # Sizes are checked before a file is read, which a device or a pipe has none of (0): /dev/zero
    # behind a .bin name was read until the memory ran out. A missing file is the caller's to report.
    problem = input_file_problem(file_path)
    if problem is not None and file_path.exists():
        raise InvalidSweepError(f"{file_path} {problem}")
    if suffix == ".pcd":
        return pcd.read_pcd(file_path, intensity_scale=intensity_scale, max_points=limit)

    size = file_path.stat().st_size  # FileNotFoundError
    with file_path.open("rb") as fp:
        if suffix == ".npy":
            layout = _read_npy_header(fp, size, limit)
            buffer = fp.read(layout.data_bytes)
            return _sweep_from_npy_buffer(layout, buffer, 0, intensity_scale, limit)
        layout_fields = validate_fields(DEFAULT_FIELDS if fields is None else fields)
        row_bytes = 4 * len(layout_fields)
        # Checked here too so an oversized or ragged file fails before it is read into memory.
        if size % row_bytes == 0:
            _check_count(size // row_bytes, limit, f"{file_path} ({size} bytes)")
        else:
            check_packed_size(size, layout_fields, max_points=limit)  # raises: not whole rows
        return sweep_from_bytes(fp.read(), layout_fields, intensity_scale=intensity_scale, max_points=limit)


def bin_fields(path: str | os.PathLike[str], fields: Sequence[str] | None) -> Sequence[str] | None:
    """``fields`` as :func:`read_sweep` takes them for ``path`` of a folder of mixed files (a command's
    ``--fields``): the column layout of a ``.bin`` file, None for the formats that name their own."""
    return fields if Path(path).suffix.lower() == ".bin" else None


def _sweep_columns(sweep: Sweep) -> np.ndarray:
    """float32[N, 4 or 5]: the points, with ring as a 5th column when present."""
    points = np.asarray(sweep.points, dtype="<f4")
    if sweep.ring is None:
        return np.ascontiguousarray(points)
    return np.column_stack([points, np.asarray(sweep.ring, dtype="<f4")])


def write_kitti_bin(path: str | os.PathLike[str], sweep: Sweep) -> None:
    """Write ``sweep.points`` as KITTI ``.bin`` (float32 little-endian N×4). The ring is not written
    (the format has no column for it); use :func:`write_npy` or ``.pcd`` to keep it."""
    Path(path).write_bytes(np.ascontiguousarray(sweep.points, dtype="<f4").tobytes())


def write_npy(path: str | os.PathLike[str], sweep: Sweep) -> None:
    """Write the sweep as ``.npy``: float32 [N, 4], or [N, 5] with ring as the 5th column when present.

    The file is written at ``path`` exactly (numpy.save would append ``.npy`` to other names).
    """
    with Path(path).open("wb") as fp:
        np.save(fp, _sweep_columns(sweep), allow_pickle=False)


def read_ring_file(path: str | os.PathLike[str], num_points: int) -> np.ndarray:
    """The laser ids of a sweep's ``rings/`` file (``lasernet simulate`` writes one beside each sweep):
    ``.npy`` int[num_points] → int16[num_points] in [0, MAX_RING].

    The file is mapped, not read, so its header's shape is checked against ``num_points`` before the ids
    are: a header claiming 10^12 ids was a 1.8 TiB allocation (MemoryError, a traceback).

    Raises:
        InvalidSweepError: naming the file: empty, truncated or not ``.npy``, not integer ids, not one
            per point, or ids outside [0, MAX_RING].
    """
    try:
        ids = np.load(path, allow_pickle=False, mmap_mode="r")
    except (OSError, ValueError, EOFError) as exc:  # EOFError: empty; ValueError: not .npy, or pickled
        raise InvalidSweepError(f"{path}: not an .npy array of laser ids ({exc or 'empty'})") from None
    if not isinstance(ids, np.ndarray) or ids.dtype.kind not in "iu":  # an .npz is a zip of arrays
        kind = ids.dtype if isinstance(ids, np.ndarray) else type(ids).__name__
        raise InvalidSweepError(f"{path}: laser ids must be integers, got {kind}")
    if ids.ndim != 1 or ids.shape[0] != num_points:
        raise InvalidSweepError(f"{path}: {ids.shape} laser ids for a sweep of {num_points} points")
    ids = np.array(ids)
    if ids.size and (ids.min() < 0 or ids.max() > MAX_RING):
        raise InvalidSweepError(
            f"{path}: laser ids must lie in [0, {MAX_RING}], got {ids.min()}..{ids.max()}"
        )
    return ids.astype(np.int16)
