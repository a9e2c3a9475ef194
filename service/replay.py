"""``lasernet replay``: a vehicle logger in one command — stream a folder of sweeps to ``lasernet serve``.

::

    lasernet replay DIR --server HOST:PORT [--rate 10] [--loop] [--frames N] --out detections.jsonl

DIR is a KITTI object layout (``DIR/training/velodyne/*.bin``), a split folder or a simulated drive from
``lasernet simulate`` (``DIR/velodyne/*.bin``; its ``rings/NNNNNN.npy`` laser ids are sent as the ring
field), or a folder of ``*.bin``/``*.npy``/``*.pcd`` sweeps; files go in name order. Every sweep goes over
ONE ``StreamDetect`` stream, paced at ``--rate`` (:func:`service.client.stream_sweeps`), and every frame
sent gets one JSON line in ``--out``, in send order:

``{"seq", "frame_id", "source", "timestamp_ns", "status", "message", "latency_ms", "request_id", "timings",
"detections", ...}`` — status is the server's FrameStatus ("OK", "DROPPED", "INVALID_ARGUMENT",
"DEADLINE_EXCEEDED", "INTERNAL") or "LOST": sent, but the stream broke before the server answered.
frame_id is the file's stem; timestamp_ns the wall clock when the sweep was read; latency_ms the round
trip on the client's clock; request_id the stream's ``x-request-id``, which the server's log lines about the
stream and its frames name (a reconnect opens a stream with a new one).

Before each stream the replay takes the server's message limit (GetModel) as its own, so a sweep the server
would refuse (which would end the stream) is answered ``not sent`` in its turn instead; if the server refuses
one as too large all the same, the replay ends with the limit to change rather than reconnecting to meet it
again. When the stream breaks (the server restarts, the network drops), the frames in flight are written as
LOST (a frame this client refused among them in its turn); those a draining, not-ready or busy server refused
without detecting them (its own refusal) are sent again instead. The replay reconnects with capped exponential
back-off with jitter and carries on with the next frame (one being read at the break included), for up to
``--reconnect-timeout`` seconds of outage (from the break until a frame is answered again: a stream refused as
it opens does not restart the clock or the back-off). A server that cannot be reached at the start within
``--connect-timeout`` ends the command at once with one line and exit status 2 (the ``lasernet`` CLI's
convention for errors), as does giving up on a reconnect (a server that kept refusing the stream, every
call of it taken, is said to be busy, not lost). A file that cannot be read is warned about and skipped
once, and on every later pass of ``--loop``. The summary (frames sent/answered, not sent, latency
percentiles, dropped and lost frames, errors) goes to stdout at the end; a progress line to stderr unless
``--quiet`` (also while reconnecting): rewritten every second on a terminal, a new line every 10 s in a log
(``--progress-every``). The first Ctrl-C or SIGTERM stops gracefully: no further sweep is read (the one
already read, waiting for its time, is sent at once: ``stream_sweeps`` sends a frame it has taken), the frames
in flight are answered and written, then the summary (exit 130, 143 for SIGTERM); a second stops at once.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import itertools
import json
import numbers
import os
import random
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import grpc
import numpy as np

from service.client import (
    MAX_MESSAGE_BYTES,
    MIN_MESSAGE_BYTES,
    ClientError,
    DetectorClient,
    StreamBrokenError,
    StreamResult,
    api_key_fits,
    is_positive_number,
    response_to_dict,
    stream_sweeps,
)
from service.errors import InvalidSweepError, LaserNetError
from service.files import check_output_file, simulation_meta
from service.pcd import only_missing_returns
from service.sweep import (
    DEFAULT_MAX_POINTS,
    SUPPORTED_SUFFIXES,
    Sweep,
    bin_fields,
    check_intensity_scale,
    check_max_points,
    read_ring_file,
    read_sweep,
    validate_fields,
)

__all__ = [
    "Backoff",
    "ReplayConfig",
    "ReplayError",
    "ReplaySummary",
    "SweepFile",
    "find_sweeps",
    "load_sweep",
    "run_replay",
]

#: Stream failures worth a reconnect: the server went away or was busy. Anything else (a refused API
#: key, a server without the method) would fail the same way again.
RETRYABLE_CODES = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.UNKNOWN,
        grpc.StatusCode.DEADLINE_EXCEEDED,
    }
)


class ReplayError(LaserNetError):
    """The replay could not start or had to give up; ``summary`` holds what was done until then."""

    def __init__(self, message: str, summary: ReplaySummary | None = None) -> None:
        super().__init__(message)
        self.summary = summary


# ------------------------------------------------------------------------------------------ the folder


@dataclass(frozen=True)
class SweepFile:
    """One sweep of a replay folder: its file, its frame id (the stem), and the laser-id file of a
    simulated drive (``rings/<stem>.npy``) when there is one."""

    path: Path
    frame_id: str
    ring_path: Path | None = None


def find_sweeps(directory: str | os.PathLike[str]) -> tuple[str, list[SweepFile]]:
    """The sweeps of a replay folder in name order, with a description of the layout found.

    Looked for in this order: ``training/velodyne/*.bin`` (KITTI object layout), ``velodyne/*.bin`` (a
    KITTI split folder, or a ``lasernet simulate`` output with ``rings/``), then ``*.bin``, ``*.npy`` and
    ``*.pcd`` directly in the folder.

    Raises:
        ReplayError: the folder does not exist or holds no sweeps in any of those layouts.
    """
    root = Path(directory)
    if not root.is_dir():
        if root.exists():
            raise ReplayError(f"{root} is a file, not a folder: replay takes the folder of the sweeps")
        raise ReplayError(f"{root}: no such folder")
    for sub, name in ((root / "training" / "velodyne", "KITTI training/velodyne"), (root / "velodyne", "")):
        paths = sorted(p for p in sub.glob("*.bin") if p.is_file()) if sub.is_dir() else []
        if not paths:
            continue
        rings = sub.parent / "rings"
        simulated = simulation_meta(sub.parent) is not None  # only the layout's name depends on it
        files = []
        for path in paths:
            ring = rings / f"{path.stem}.npy"
            files.append(SweepFile(path, path.stem, ring if ring.is_file() else None))
        if not name:
            name = "simulated drive velodyne/" if simulated else "KITTI velodyne/"
            if any(f.ring_path is not None for f in files):
                name += " with rings/"
        return name, files
    direct = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES)
    if direct:
        return "sweep files", [SweepFile(p, p.stem) for p in direct]
    raise ReplayError(
        f"{root}: no sweeps found; expected training/velodyne/*.bin, velodyne/*.bin, or "
        f"{'/'.join('*' + s for s in SUPPORTED_SUFFIXES)} files in the folder"
    )


def load_sweep(
    sweep_file: SweepFile,
    *,
    intensity_scale: float = 1.0,
    max_points: int = DEFAULT_MAX_POINTS,
    fields: tuple[str, ...] | None = None,
) -> Sweep:
    """Read one sweep, with its simulated laser ids as the ring field when it has a rings/ file.
    intensity_scale: the file's intensities are divided by it (255 for a 0-255 sensor). max_points: the
    most points the file may hold. fields: a ``.bin`` file's columns (None: x, y, z, intensity; the
    other formats name their own, so it applies to ``.bin`` files only).

    Raises:
        InvalidSweepError: a malformed file, one without points (all missing returns aside), or a rings
            file that does not match the sweep.
        OSError: an unreadable file.
    """
    layout = bin_fields(sweep_file.path, fields)
    sweep = read_sweep(sweep_file.path, fields=layout, intensity_scale=intensity_scale, max_points=max_points)
    if sweep.num_points == 0:
        if not only_missing_returns(sweep_file.path, max_points):
            # an empty file (a logger's cut-off write): skipped as `lasernet detect` refuses it (sent, the
            # server refused it with advice for gRPC programmers, counted an error)
            raise InvalidSweepError("the sweep has no points")
        # a frame that saw nothing: one (0, 0, 0) placeholder, answered with no detections as `lasernet
        # detect` answers it (sent empty, the server refused it as an empty request)
        sweep = Sweep(points=np.zeros((1, 4), np.float32))
    if sweep_file.ring_path is None:
        return sweep
    # the points as read (their --max-points applied once: the re-validation with the ring column
    # applied the default 300 000 and skipped a sweep the flag let in)
    return Sweep(points=sweep.points, ring=read_ring_file(sweep_file.ring_path, sweep.num_points))


# ------------------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays: ``initial_s · multiplier^attempt``, capped at ``max_s``, each drawn uniformly
    from ``[(1 - jitter) · d, d]`` so that many loggers cut off by one restart do not return in step."""

    initial_s: float = 0.2
    max_s: float = 5.0
    multiplier: float = 2.0
    jitter: float = 0.5

    def delay(self, attempt: int, rng: random.Random) -> float:
        cap = min(self.max_s, self.initial_s * self.multiplier ** min(attempt, 64))
        return cap * (1.0 - self.jitter * rng.random())


@dataclass(frozen=True)
class ReplayConfig:
    """What one replay does (the command's flags). rate_hz None: as fast as the stream accepts.
    max_frames None: every file once (with ``loop``: forever)."""

    directory: Path
    target: str
    out: Path
    rate_hz: float | None = 10.0
    loop: bool = False
    max_frames: int | None = None
    connect_timeout_s: float = 5.0
    reconnect_timeout_s: float = 60.0
    backoff: Backoff = field(default_factory=Backoff)
    quiet: bool = False
    progress_every_s: float | None = None  # None: 1 s on a terminal, 10 s in a log
    api_key: str | None = field(default=None, repr=False)
    root_certificates: bytes | None = field(default=None, repr=False)
    client_certificate: bytes | None = field(default=None, repr=False)
    client_key: bytes | None = field(default=None, repr=False)
    tls: bool = False
    #: per-class score floors sent with every frame (class name → 1/m; ``--min-scores``)
    min_scores: Mapping[str, float] | None = None
    #: the files' intensities are divided by it before they are sent (``--intensity-scale``; 255: 0-255)
    intensity_scale: float = 1.0
    #: the most points a file may hold; a larger one is skipped as unreadable (``--max-points``)
    max_points: int = DEFAULT_MAX_POINTS
    #: the columns of the folder's .bin files (``--fields``; None: x, y, z, intensity)
    fields: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # The CLI checks its flags with their names; this guards the Python API the same way.
        for name in ("rate_hz", "progress_every_s", "connect_timeout_s", "reconnect_timeout_s"):
            value = getattr(self, name)
            optional = name in ("rate_hz", "progress_every_s")
            if (value is None and optional) or is_positive_number(value):
                continue
            raise ValueError(
                f"{name} must be a finite number > 0{' or None' if optional else ''}, got {value!r}"
            )
        if not (isinstance(self.target, str) and self.target.strip()):
            raise ValueError(f"target must be 'host:port', got {self.target!r}")
        if self.api_key is not None and not api_key_fits(self.api_key):
            raise ValueError("api_key must be a non-empty string of printable ASCII characters")
        check_intensity_scale(self.intensity_scale)  # the readers' rule (InvalidSweepError is a ValueError)
        check_max_points(self.max_points)
        if self.fields is not None:  # a bad layout skipped every file as unreadable
            object.__setattr__(self, "fields", validate_fields(self.fields))
        if self.max_frames is not None and (
            isinstance(self.max_frames, bool)
            or not isinstance(self.max_frames, numbers.Integral)
            or self.max_frames < 1
        ):
            raise ValueError(f"max_frames must be an integer >= 1 or None, got {self.max_frames!r}")


# ------------------------------------------------------------------------------------------ summary


@dataclass
class ReplaySummary:
    """What a replay did. Every frame taken from the folder gets one line: answered (by the server, or
    by this client for a frame it could not send: ``not_sent``, counted among ``errors``) or lost.
    sent = lines − not_sent; errors = frames answered with an error status."""

    target: str
    layout: str = ""
    files: int = 0
    answered: int = 0
    ok: int = 0
    dropped: int = 0
    errors: int = 0
    lost: int = 0
    not_sent: int = 0
    unreadable: int = 0
    reconnects: int = 0
    elapsed_s: float = 0.0
    interrupted: bool = False
    latencies_ms: list[float] = field(default_factory=list)
    statuses: collections.Counter[str] = field(default_factory=collections.Counter)

    @property
    def lines(self) -> int:
        """Lines written to ``--out``: one per frame answered or lost."""
        return self.answered + self.lost

    @property
    def sent(self) -> int:
        """Frames that went to the server (the lines less the frames this client refused to send)."""
        return self.lines - self.not_sent

    def percentiles(self) -> dict[str, float | None]:
        """p50/p90/p99/max round-trip latency (ms) of the frames answered OK (None when there are none)."""
        if not self.latencies_ms:
            return {"p50": None, "p90": None, "p99": None, "max": None}
        values = np.asarray(self.latencies_ms)
        p50, p90, p99 = np.percentile(values, [50, 90, 99])
        return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(values.max())}

    def to_dict(self) -> dict[str, Any]:
        return {
            "target": self.target,
            "sent": self.sent,
            "answered": self.answered,
            "ok": self.ok,
            "dropped": self.dropped,
            "errors": self.errors,
            "lost": self.lost,
            "not_sent": self.not_sent,
            "unreadable": self.unreadable,
            "reconnects": self.reconnects,
            "elapsed_s": self.elapsed_s,
            "interrupted": self.interrupted,
            "statuses": dict(self.statuses),
            "latency_ms": self.percentiles(),
        }

    def format(self) -> str:
        p = self.percentiles()
        rate = self.answered / self.elapsed_s if self.elapsed_s > 0 else 0.0
        lines = [
            f"replay to {self.target}: {self.sent} frames sent, {self.answered} answered in "
            f"{self.elapsed_s:.1f} s ({rate:.1f} frames/s)" + (" — interrupted" if self.interrupted else ""),
            f"  OK {self.ok}, dropped {self.dropped} (by the server), errors {self.errors}, "
            f"lost {self.lost} (unanswered when the stream broke), reconnects {self.reconnects}, "
            f"unreadable files {self.unreadable}",
        ]
        if self.not_sent:
            lines.append(
                f"  not sent {self.not_sent} (refused by this client, among the errors: their lines say why)"
            )
        if p["p50"] is None:
            lines.append("  latency: no frame answered OK")
        else:
            lines.append(
                f"  latency (round trip, OK frames): p50 {p['p50']:.1f} ms  p90 {p['p90']:.1f} ms  "
                f"p99 {p['p99']:.1f} ms  max {p['max']:.1f} ms"
            )
        others = {k: v for k, v in self.statuses.items() if k not in ("OK", "DROPPED", "LOST")}
        if others:
            lines.append("  error statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(others.items())))
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ the replay


@dataclass(frozen=True)
class _Issued:
    seq: int
    frame_id: str
    source: str
    timestamp_ns: int
    taken: float = field(default_factory=time.monotonic)  # when it was taken from the folder


#: Seconds without an answer, while frames are out, after which the progress line says so: a frozen server
#: keeps the connection (its keepalive answers) and the stream waits for it, silent, until it comes back.
STALL_S = 3.0


class _Progress:
    """A progress line on stderr every ``every_s`` seconds: answered frames/s and recent latency; while
    no frame is answered (reconnecting), what the replay waits for, as often.

    every_s None: 1 s on a terminal (one line, rewritten), 10 s anywhere else, where every update is a
    new line: a vehicle logger replaying for hours would otherwise fill its log at 3600 lines an hour.
    Warnings go through :meth:`message`, which on a terminal clears the progress line first and draws it
    again after (they were written onto its end). Thread-safe: the folder's reader warns from the
    stream's sender thread.
    """

    def __init__(
        self,
        stream: TextIO,
        enabled: bool,
        every_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._stream = stream
        self._enabled = enabled
        self._tty = enabled and stream.isatty()
        self._every_s = every_s if every_s is not None else (1.0 if self._tty else 10.0)
        self._clock = clock
        self._last = clock()
        self._count = 0
        self._recent: collections.deque[float] = collections.deque(maxlen=50)
        self._lock = threading.Lock()
        self._drawn = ""  # the progress line on the terminal now ("" when none is)

    def begin(self) -> None:
        """The replay's start (connected): the first interval, and its rate, count from here."""
        with self._lock:
            self._last, self._count = self._clock(), 0

    def frame(self, summary: ReplaySummary, latency_ms: float | None) -> None:
        if not self._enabled:
            return
        with self._lock:
            self._count += 1
            if latency_ms is not None:
                self._recent.append(latency_ms)
            now = self._clock()
            if now - self._last < self._every_s:
                return
            rate = self._count / (now - self._last)
            recent = f"{float(np.median(self._recent)):.0f} ms" if self._recent else "-"
            self._draw(
                f"replay: {summary.answered} answered, {rate:.1f} frames/s, latency p50 {recent} (last "
                f"{len(self._recent)}), dropped {summary.dropped}, lost {summary.lost}, errors "
                f"{summary.errors}"
            )
            self._last, self._count = now, 0

    def waiting(self, what: str) -> None:
        """While no frame is answered: ``what`` the replay waits for, at most every ``every_s``."""
        if not self._enabled:
            return
        with self._lock:
            now = self._clock()
            if now - self._last < self._every_s:
                return
            self._draw(f"replay: {what}")
            self._last, self._count = now, 0

    def message(self, text: str) -> None:
        """A line of its own (a warning), whether progress is shown or not."""
        with self._lock:
            if self._drawn:
                self._stream.write("\r\x1b[K")  # the progress line's place, cleared
            self._stream.write(text + "\n")
            if self._drawn:
                self._stream.write(self._drawn)
            self._stream.flush()

    def _draw(self, line: str) -> None:
        if self._tty:
            self._stream.write("\r\x1b[K" + line)
            self._drawn = line
        else:
            self._stream.write(line + "\n")
        self._stream.flush()

    def close(self) -> None:
        with self._lock:
            if self._drawn:  # leave the last progress line, ended
                self._stream.write("\n")
                self._stream.flush()
                self._drawn = ""


def _client(config: ReplayConfig, max_message_bytes: int | None = None) -> DetectorClient:
    return DetectorClient(
        config.target,
        api_key=config.api_key,
        root_certificates=config.root_certificates,
        client_certificate=config.client_certificate,
        client_key=config.client_key,
        tls=config.tls or None,
        **({} if max_message_bytes is None else {"max_message_bytes": max_message_bytes}),
    )


def _connect(config: ReplayConfig, timeout_s: float, stop: threading.Event | None = None) -> DetectorClient:
    client = _client(config)
    try:
        client.wait_ready(timeout_s, stop=stop)
        limit = _server_message_limit(client, timeout_s)
        if limit is not None and limit > client.max_message_bytes:
            # A channel's send limit is fixed when it is made: a server taking larger sweeps (it raised
            # grpc_max_message_bytes with max_points) gets a channel of its limit
            client.close()
            client = _client(config, max_message_bytes=limit)
            client.wait_ready(timeout_s, stop=stop)
        elif limit is not None:
            client.max_message_bytes = limit
    except BaseException:
        client.close()
        raise
    return client


def _why_not_ready(config: ReplayConfig) -> str:
    """Why a server whose health says NOT_SERVING is not ready, as its GetModel tells: it answers through a
    drain (the model loaded: the server is shutting down), and refuses with the reason while its model
    loads or after it failed to load. Health alone cannot tell them apart, and "still loading" sent the
    user of a draining server to wait for it."""
    try:
        with _client(config) as client:
            client.model(timeout_s=min(config.connect_timeout_s, 5.0))
    except ClientError as exc:
        if not exc.error_type:  # not the server's own refusal (unreachable by now, or too old to say)
            return (
                "its model is still loading (a longer --connect-timeout), "
                "or failed to load (its log says why)"
            )
        if exc.details.startswith("the model is still loading"):
            return f"{exc.details} (a longer --connect-timeout waits for it)"
        return exc.details
    return (
        "the server is shutting down (its model is loaded but it takes no new work); retry on another replica"
    )


def _server_message_limit(client: DetectorClient, timeout_s: float) -> int | None:
    """The server's message limit (GetModel), which the client adopts: a sweep too large for the server
    is then refused here, answered ``not sent`` in its turn while the stream goes on, instead of by gRPC
    on the server, which ends the stream; and one the server takes is not refused by this client's
    default. None for a server that does not answer GetModel (older, or refusing it): streamed to as
    before."""
    try:
        limit = int(client.model(timeout_s=timeout_s).max_message_bytes)
    except ClientError:
        return None
    return limit if MIN_MESSAGE_BYTES <= limit <= MAX_MESSAGE_BYTES else None


def run_replay(
    config: ReplayConfig,
    *,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
    rng: random.Random | None = None,
    stop: threading.Event | None = None,
) -> ReplaySummary:
    """Replay ``config.directory`` to ``config.target`` (module docstring); returns the summary.

    stop: once set (the CLI sets it on the first Ctrl-C or SIGTERM), no further sweep is sent, the frames
    already sent are answered and written, and the summary comes back marked interrupted; a reconnect
    in progress gives up. A KeyboardInterrupt still stops at once, without the frames in flight.

    Raises:
        ReplayError: no sweeps in the folder, the server unreachable at the start, a reconnect that
            did not succeed within ``reconnect_timeout_s``, or a stream refused for good (API key).
    """
    err = sys.stderr if stderr is None else stderr
    rng = random.Random() if rng is None else rng
    stop = threading.Event() if stop is None else stop  # one that is never set: a replay to its end
    layout, files = find_sweeps(config.directory)
    # before connecting: an --out that is one of the sweeps would be emptied before it was read
    with contextlib.suppress(OSError):  # a folder it cannot make: check_output_file says why
        config.out.parent.mkdir(parents=True, exist_ok=True)
    inputs = [path for f in files for path in (f.path, f.ring_path) if path is not None]
    check_output_file(config.out, "--out", inputs=inputs)
    # this run's file from its start: one stopped while connecting holds no earlier run's lines
    config.out.open("w").close()
    summary = ReplaySummary(target=config.target, layout=layout, files=len(files))
    progress = _Progress(err, not config.quiet, config.progress_every_s)

    def warn(message: str) -> None:
        progress.message(f"lasernet replay: {message}")

    issued: collections.deque[_Issued] = collections.deque()
    # The folder's reader (the stream's sender thread, possibly a broken stream's, still reading at the
    # break) appends while this thread takes entries out.
    issued_lock = threading.Lock()

    def frames() -> Iterator[tuple[str, int, Sweep]]:
        # Runs in the stream's sender thread, one frame ahead of its send time.
        seq = 0
        # A file that failed once is skipped on later passes of --loop: warned about and counted once
        # (a replay looping for hours repeated the warning every pass).
        failed: set[Path] = set()
        for _ in itertools.count():
            read = 0
            for sweep_file in files:
                if config.max_frames is not None and seq >= config.max_frames:
                    return
                if sweep_file.path in failed:
                    continue
                try:
                    sweep = load_sweep(
                        sweep_file,
                        intensity_scale=config.intensity_scale,
                        max_points=config.max_points,
                        fields=config.fields,
                    )
                except (InvalidSweepError, OSError, ValueError) as exc:
                    failed.add(sweep_file.path)
                    summary.unreadable += 1
                    later = " (and on every later pass)" if config.loop else ""
                    warn(f"skipping {sweep_file.path}: {exc}{later}")
                    continue
                read += 1
                item = _Issued(
                    seq, sweep_file.frame_id, _relative(sweep_file.path, config.directory), time.time_ns()
                )
                with issued_lock:
                    issued.append(item)
                seq += 1
                yield item.frame_id, item.timestamp_ns, sweep
            if not config.loop or read == 0:
                return

    try:
        client = _connect(config, config.connect_timeout_s, stop)
    except ClientError as exc:
        if stop.is_set():  # Ctrl-C while connecting: nothing was sent
            summary.interrupted = True
            return summary
        plaintext = not config.tls and config.root_certificates is None
        if exc.code is not grpc.StatusCode.UNAVAILABLE:
            raise ReplayError(str(exc)) from None
        if exc.details.startswith("health status "):
            # it answered: reachable, its model not ready (the port and TLS hints would mislead)
            raise ReplayError(
                f"the LaserNet server at {config.target} answers but was not ready within "
                f"{config.connect_timeout_s:g} s ({exc.details}): {_why_not_ready(config)}"
            ) from None
        if "CERTIFICATE_VERIFY_FAILED" in exc.details:
            # it answered TLS with a certificate this client does not trust: reachable, the port right
            raise ReplayError(
                f"the server at {config.target} presents a certificate this client does not trust "
                f"({exc.details}): give its CA with --ca FILE (a self-signed server's own certificate)"
            ) from None
        raise ReplayError(
            f"cannot reach the LaserNet server at {config.target} within {config.connect_timeout_s:g} s "
            f"({exc.details}); is `lasernet serve` running there, at its gRPC port?"
            + (" If it serves TLS, add --tls (or --ca FILE)." if plaintext else "")
            + (
                " If it asks for a client certificate (mutual TLS), add --cert FILE --key FILE."
                if not plaintext and config.client_certificate is None
                else ""
            )
        ) from None

    start = time.monotonic()
    progress.begin()
    last_answer = [start]  # or the latest reconnect: a new stream's silence counts from it
    finished = threading.Event()
    # while the replay reconnects (its progress line says so): the stall line is for a stream that is
    # open and unanswered, after a reconnect too (it was held back until the first answer, for good with
    # a server stuck from the restart on)
    reconnecting = threading.Event()

    # The sender takes a frame up to one period before it sends it: a frame is out once that has passed
    # (at 0.2 Hz every frame waited 5 s for its send time and read as "no answer for 3 s").
    ahead = 0.0 if config.rate_hz is None else 1.0 / config.rate_hz

    def watch_for_stalls() -> None:
        # A server that stops answering and keeps its connection (a stuck model, a frozen process) is
        # waited for by the stream: without this the progress line stood still, nothing said why.
        while not finished.wait(0.25):
            now = time.monotonic()
            with issued_lock:
                out_now = [item for item in issued if item.taken + ahead <= now]
            if not out_now or reconnecting.is_set():  # nothing out, or reconnecting (which says so)
                continue
            oldest, count = out_now[0], len(out_now)
            silent = now - max(last_answer[0], oldest.taken + ahead)
            if silent >= STALL_S:
                progress.waiting(
                    f"no answer for {silent:.0f} s ({count} frame(s) out, the oldest {oldest.frame_id!r}): "
                    f"the server at {config.target} is slow or stuck; waiting for it"
                )

    threading.Thread(target=watch_for_stalls, name="lasernet-replay-stalls", daemon=True).start()
    source = _Resumable(frames())
    # An outage lasts from a break until a frame is answered again: a stream refused as soon as it opens
    # (RESOURCE_EXHAUSTED: every call of the server taken) must not restart the back-off and the
    # --reconnect-timeout clock at every refusal.
    outage: _Outage | None = None
    try:
        # Line-buffered: each frame's line is in the file as soon as it is answered (tail -f works).
        with config.out.open("w", encoding="utf-8", buffering=1) as out:

            def write_result(meta: _Issued, result: StreamResult) -> None:
                answer = response_to_dict(result.response)
                line = {
                    "seq": meta.seq,
                    "frame_id": meta.frame_id,
                    "source": meta.source,
                    "timestamp_ns": meta.timestamp_ns,
                    "status": answer.pop("status"),
                    "message": answer.pop("message"),
                    "latency_ms": round(result.latency_ms, 3),
                    "request_id": result.request_id,
                    **{k: v for k, v in answer.items() if k not in ("frame_id", "timestamp_ns")},
                }
                out.write(json.dumps(line, separators=(",", ":")) + "\n")
                _record(summary, line["status"], result.latency_ms)
                if result.local:
                    summary.not_sent += 1
                progress.frame(summary, result.latency_ms if result.ok else None)

            def write_lost(meta: _Issued, reason: str, request_id: str, *, undetected: bool = False) -> None:
                summary.lost += 1
                summary.statuses["LOST"] += 1
                line = _lost_line(meta, reason, request_id, undetected=undetected)
                out.write(json.dumps(line, separators=(",", ":")) + "\n")

            # Sent frames a break's server refused undetected, sent again on the next stream: those still
            # unanswered when the replay stops or gives up get their line then (they went unwritten).
            # (frame id, timestamp) → the refusal's reason and stream id; or, for a frame this client
            # refused that sat among them, its result (its "not sent" line, in its turn)
            undetected: dict[tuple[str, int], tuple[str, str] | StreamResult] = {}

            def write_undetected() -> None:
                with issued_lock:  # in the order taken, as the frames' lines go
                    owed = [m for m in issued if (m.frame_id, m.timestamp_ns) in undetected]
                for waiting in owed:
                    with issued_lock:
                        meta = _find_issued(issued, waiting.frame_id, waiting.timestamp_ns)
                    if meta is None:  # answered on a later stream, or lost there (its line written)
                        continue
                    fate = undetected[(meta.frame_id, meta.timestamp_ns)]
                    if isinstance(fate, StreamResult):
                        write_result(meta, fate)
                    else:
                        write_lost(meta, *fate, undetected=True)
                undetected.clear()

            while True:
                try:
                    for result in stream_sweeps(
                        client, source, rate_hz=config.rate_hz, min_scores=config.min_scores, stop=stop
                    ):
                        if not result.local:  # the server answered: the outage, if any, is over
                            outage = None
                            last_answer[0] = time.monotonic()
                        with issued_lock:
                            meta = issued.popleft()
                        if meta.frame_id != result.frame_id:  # the results' order is the frames' order
                            raise ReplayError(
                                f"a bug in the replay: frame {result.frame_id!r} answered where "
                                f"{meta.frame_id!r} was due",
                                summary,
                            )
                        write_result(meta, result)
                    break
                except StreamBrokenError as exc:
                    reason = f"{exc.code.name}: {' '.join(exc.details.split())}"
                    # The lost frames and those this client refused among them, in the order sent.
                    ended = sorted([*exc.unanswered, *exc.refused], key=lambda frame: frame.seq)
                    for frame in ended:
                        with issued_lock:
                            meta = _take_issued(issued, frame.frame_id, frame.timestamp_ns)
                        if isinstance(frame, StreamResult):
                            write_result(meta, frame)
                            continue
                        write_lost(meta, reason, exc.request_id)
                    # What is left in `issued` was taken from the folder but not sent: sent next, then
                    # the frame the sender was still reading at the break, then the rest.
                    source.resume(exc.unsent, exc.late)
                    with issued_lock:
                        waiting = {(meta.frame_id, meta.timestamp_ns) for meta in issued}
                    for key in [key for key in undetected if key not in waiting]:  # answered since
                        del undetected[key]
                    for frame in exc.undetected:  # refused again: the first refusal's reason is kept
                        undetected.setdefault((frame.frame_id, frame.timestamp_ns), (reason, exc.request_id))
                    for result in exc.undetected_refused:  # this client's refusals among them
                        undetected.setdefault((result.frame_id, result.timestamp_ns), result)
                    client.close()
                    if stop.is_set():
                        break
                    if not _worth_reconnecting(exc):
                        write_undetected()
                        raise ReplayError(
                            f"the server at {config.target} ended the stream ({reason})"
                            + _remedy(exc, config),
                            summary,
                        ) from None
                    refused = _refused_at_open(exc)
                    if outage is None:
                        outage = _Outage(exc, time.monotonic())
                    outage.refusing = refused
                    if not refused:
                        warn(f"{exc} [request {exc.request_id}]; reconnecting")
                    elif outage.attempts == 0:  # once an outage: every retry is refused the same way
                        warn(
                            f"the server at {config.target} refused the stream ({reason}): all its Detector "
                            "calls are taken (its LASERNET_GRPC_MAX_CONCURRENT_RPCS); retrying with back-off"
                        )
                    reconnecting.set()
                    try:
                        reconnected = _reconnect(
                            config, outage, rng, summary, stop, progress.waiting, exc.retry_after_s
                        )
                    except ReplayError:  # given up
                        write_undetected()
                        raise
                    finally:
                        last_answer[0] = time.monotonic()
                        reconnecting.clear()
                    if reconnected is None:  # stopped while reconnecting (the closed client stays)
                        break
                    client = reconnected
                    if not refused:  # a stream refused as it opened never ended a connection
                        summary.reconnects += 1
                        warn(f"reconnected to {config.target}")
            # stopped (at a break, while reconnecting, or on a later stream before they were sent again):
            # the frames a server refused undetected that went unanswered get their line now
            write_undetected()
        summary.interrupted = stop.is_set()
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        finished.set()
        client.close()
        progress.close()
        summary.elapsed_s = time.monotonic() - start
    return summary


class _Resumable:
    """The folder's frames, with those a break gave back put in front of the rest: the frames taken but
    not sent, then the one the broken stream's sender was still reading (its Future, waited for: the
    folder is not drawn from again before that read is done; None when the folder ended there). One flat
    iterator however many breaks come (a generator wrapped around the last one at each break was a
    RecursionError after about 980 reconnects of a --loop logger)."""

    _SOURCE = object()

    def __init__(self, source: Iterator[tuple[str, int, Any]]) -> None:
        self._source = source
        # the frames given back, and Futures of late reads, in the order they go out
        self._front: collections.deque[Any] = collections.deque()
        # a broken stream's sender may still be inside __next__ (a slow read) while resume() runs
        self._lock = threading.Lock()

    def resume(
        self,
        unsent: tuple[tuple[str, int, Any], ...],
        late: concurrent.futures.Future[tuple[str, int, Any] | None] | None,
    ) -> None:
        with self._lock:
            self._front.extendleft(reversed([*unsent, *(() if late is None else (late,))]))

    def __iter__(self) -> _Resumable:
        return self

    def __next__(self) -> tuple[str, int, Any]:
        with self._lock:
            entry = self._front.popleft() if self._front else self._SOURCE
        if entry is self._SOURCE:
            return next(self._source)
        if isinstance(entry, concurrent.futures.Future):
            item = entry.result()  # raises what the read raised, as the folder's generator would have
            if item is None:  # the folder ended during that read
                raise StopIteration
            return item
        return entry


def _worth_reconnecting(broken: StreamBrokenError) -> bool:
    """A break another stream may not meet: the server went away or was busy (its own RESOURCE_EXHAUSTED
    included, and gRPC's concurrent-call limit). Not a message over gRPC's size limit: the next stream
    would meet the same frame again (the replay checks frames against the server's limit, but a server's
    limit can change on a restart)."""
    if broken.code is grpc.StatusCode.RESOURCE_EXHAUSTED and _too_large(broken):
        return False
    return broken.code in RETRYABLE_CODES


def _too_large(broken: StreamBrokenError) -> bool:
    """gRPC's own refusal of a message over a size limit ("Received message larger than max (N vs. M)",
    "Sent message larger than max"): RESOURCE_EXHAUSTED without the server's outcome."""
    return not broken.error_type and "larger than max" in broken.details


@dataclass
class _Outage:
    """The break that began an outage, when it began and how many reconnects it has taken; refusing:
    the latest break was the server's refusal of the stream as it opened (busy), not a lost server."""

    broken: StreamBrokenError
    since: float
    attempts: int = 0
    refusing: bool = False


def _refused_at_open(broken: StreamBrokenError) -> bool:
    """The server refused the stream before answering any frame because every Detector call is taken
    (its own RESOURCE_EXHAUSTED, or gRPC core's at its concurrent-call limit): busy, not gone."""
    return broken.answered == 0 and broken.code is grpc.StatusCode.RESOURCE_EXHAUSTED and broken.retryable


def _find_issued(issued: collections.deque[_Issued], frame_id: str, timestamp_ns: int) -> _Issued | None:
    """Take the entry of a sent frame (the oldest of that id and time) out of ``issued``; None when it is
    not there. Frames the client refused without sending can sit between the unanswered ones."""
    for index, meta in enumerate(issued):
        if meta.frame_id == frame_id and meta.timestamp_ns == timestamp_ns:
            del issued[index]
            return meta
    return None


def _take_issued(issued: collections.deque[_Issued], frame_id: str, timestamp_ns: int) -> _Issued:
    """:func:`_find_issued` of a frame that must be there."""
    meta = _find_issued(issued, frame_id, timestamp_ns)
    if meta is None:
        raise AssertionError(f"frame {frame_id!r} at {timestamp_ns} was sent but not issued")
    return meta


def _remedy(broken: StreamBrokenError, config: ReplayConfig) -> str:
    """What to change when the server refuses the stream for good."""
    code = broken.code
    if code is grpc.StatusCode.RESOURCE_EXHAUSTED and _too_large(broken):
        return (
            "; a frame is larger than the server takes (its LASERNET_GRPC_MAX_MESSAGE_BYTES): skip such "
            "sweeps (--max-points) or raise the server's limit"
        )
    if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
        if config.api_key is None:
            return "; the server asks for an API key: --api-key-env VAR names the variable that holds it"
        return "; check the key in the --api-key-env variable"
    return ""


def _reconnect(
    config: ReplayConfig,
    outage: _Outage,
    rng: random.Random,
    summary: ReplaySummary,
    stop: threading.Event,
    waiting: Callable[[str], None] = lambda what: None,
    pushback_s: float | None = None,
) -> DetectorClient | None:
    """A client of a ready server, with back-off, within ``reconnect_timeout_s`` of the outage's start
    (not of this break's); None when ``stop`` was set meanwhile. ``waiting`` is told, about every
    quarter second, what the replay waits for (the progress line). pushback_s: how long the server's
    refusal asked a retry to wait (``grpc-retry-pushback-ms``): the first attempt waits at least that."""
    last = outage.broken.details
    while True:
        remaining = config.reconnect_timeout_s - (time.monotonic() - outage.since)
        if remaining <= 0:
            break
        delay = config.backoff.delay(outage.attempts, rng)
        if pushback_s is not None:
            delay, pushback_s = max(delay, pushback_s), None
        delay = min(delay, remaining)
        outage.attempts += 1
        until = time.monotonic() + delay
        while (left := until - time.monotonic()) > 0:
            what = "refused by a busy server" if outage.refusing else "reconnecting"
            why = " ".join(str(last).split())[:120]
            into = time.monotonic() - outage.since
            waiting(
                f"{what}: {into:.0f} s into the outage, attempt {outage.attempts}, giving up after "
                f"{config.reconnect_timeout_s:g} s ({why})"
            )
            if stop.wait(min(left, 0.25)):
                return None
        remaining = config.reconnect_timeout_s - (time.monotonic() - outage.since)
        if remaining <= 0:
            break
        try:
            return _connect(config, min(config.connect_timeout_s, remaining), stop)
        except ClientError as exc:
            if stop.is_set():
                return None
            if exc.code not in RETRYABLE_CODES:
                raise ReplayError(str(exc), summary) from None
            last = exc.details
    if outage.refusing:
        raise ReplayError(
            f"the server at {config.target} kept refusing the stream for {config.reconnect_timeout_s:g} s "
            f"(every Detector call taken: {' '.join(str(last).split())}); add replicas, raise its "
            "LASERNET_GRPC_MAX_CONCURRENT_RPCS, or a longer --reconnect-timeout",
            summary,
        )
    raise ReplayError(
        f"lost the server at {config.target} ({outage.broken.code.name}) and could not reconnect within "
        f"{config.reconnect_timeout_s:g} s ({' '.join(str(last).split())})",
        summary,
    )


def _record(summary: ReplaySummary, status: str, latency_ms: float) -> None:
    summary.answered += 1
    summary.statuses[status] += 1
    if status == "OK":
        summary.ok += 1
        summary.latencies_ms.append(latency_ms)
    elif status == "DROPPED":
        summary.dropped += 1
    else:
        summary.errors += 1


def _lost_line(meta: _Issued, reason: str, request_id: str, *, undetected: bool = False) -> dict[str, Any]:
    """A LOST frame's line: sent, never answered; ``undetected``: the server refused it undetected and the
    replay stopped (or gave up) before it was sent again."""
    message = (
        f"sent, but the server refused it undetected ({reason}), and the replay ended before sending it again"
        if undetected
        else f"sent, but the stream broke before the server answered ({reason})"
    )
    return {
        "seq": meta.seq,
        "frame_id": meta.frame_id,
        "source": meta.source,
        "timestamp_ns": meta.timestamp_ns,
        "status": "LOST",
        "message": message,
        "latency_ms": None,
        "request_id": request_id,  # the broken stream's: its frames' server log lines name it
        "detections": [],
    }


def _relative(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)
