"""``lasernet replay``: the command line of the vehicle-logger replay (:mod:`service.replay`).

Kept apart from :mod:`service.replay` so that registering the sub-command costs no grpc import: every
``lasernet`` invocation builds the whole parser.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.cli_args import add_sweep_options
from service.errors import LaserNetError
from service.files import input_file_problem

if TYPE_CHECKING:
    from service.replay import ReplayConfig

__all__ = ["add_replay_command", "cmd_replay", "config_from_args", "main"]


# ------------------------------------------------------------------------------------------ the command


def add_replay_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lasernet replay`` on a CLI's sub-parsers (handler :func:`cmd_replay`)."""
    p = subparsers.add_parser(
        "replay",
        help="stream a folder of sweeps to a LaserNet server over gRPC at the sensor's rate (a logger)",
        description=(
            "Stream the sweeps of a folder (KITTI layout, a `lasernet simulate` drive, or sweep files) "
            "over one gRPC StreamDetect stream at the sensor's rate; one JSON line per frame; latency "
            "percentiles, dropped and lost frames at the end; reconnects when the server restarts."
        ),
    )
    p.add_argument("directory", type=Path, metavar="DIR", help="the folder of sweeps")
    p.add_argument(
        "--server", required=True, metavar="HOST:PORT", help="the gRPC address of `lasernet serve`"
    )
    p.add_argument("--out", required=True, type=Path, metavar="FILE.jsonl", help="one JSON line per frame")
    p.add_argument(
        "--rate", type=float, default=10.0, metavar="HZ", help="sweeps per second (default 10; 0: unpaced)"
    )
    p.add_argument("--loop", action="store_true", help="start over at the end (until --frames or Ctrl-C)")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="give up at the start when the server is not ready within S seconds (default 5)",
    )
    p.add_argument(
        "--reconnect-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="after the stream breaks, keep trying to reconnect for S seconds (default 60)",
    )
    p.add_argument(
        "--api-key-env",
        metavar="VAR",
        default=None,
        help="the environment variable holding the API key (a key on the command line would be visible "
        "to other users of the machine)",
    )
    p.add_argument("--tls", action="store_true", help="TLS with the system's CA certificates")
    p.add_argument("--ca", type=Path, metavar="FILE", default=None, help="PEM CA bundle of the server (TLS)")
    p.add_argument(
        "--cert", type=Path, metavar="FILE", default=None, help="PEM client certificate (mutual TLS)"
    )
    p.add_argument("--key", type=Path, metavar="FILE", default=None, help="PEM key of --cert")
    p.add_argument(
        "--min-scores",
        default=None,
        metavar="CLASS:SCORE,...",
        help="per-class score floors sent with every frame (e.g. vehicle:0.4,pedestrian:1): only the "
        "detections at or above them come back; the server checks the class names",
    )
    add_sweep_options(p)
    p.add_argument(
        "--max-points",
        type=int,
        default=None,
        metavar="N",
        help="the most points a sweep file may hold (default 300000, the server's default "
        "LASERNET_MAX_POINTS); a larger one is skipped as unreadable",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument(
        "--progress-every",
        type=float,
        metavar="S",
        default=None,
        help="a progress line every S seconds (default: 1, rewritten in place, on a terminal; 10 in a log)",
    )
    p.set_defaults(handler=cmd_replay)
    return p


def config_from_args(args: argparse.Namespace) -> ReplayConfig:
    """A :class:`ReplayConfig` from parsed arguments. Raises LaserNetError for bad values."""
    from service.replay import ReplayConfig

    if not args.server.strip():  # --server "$VAR" with the variable unset
        raise LaserNetError("--server is empty: give the gRPC address HOST:PORT (e.g. 127.0.0.1:50051)")
    if args.server.lower().startswith(("http://", "https://")):
        raise LaserNetError(
            f"--server takes the gRPC address HOST:PORT (e.g. 127.0.0.1:50051), not a REST URL: {args.server}"
        )
    if not (math.isfinite(args.rate) and args.rate >= 0):
        raise LaserNetError(f"--rate must be a number >= 0 (0: unpaced), got {args.rate}")
    if args.frames is not None and args.frames < 1:
        raise LaserNetError(f"--frames must be >= 1, got {args.frames}")
    if args.max_points is not None and args.max_points < 1:
        raise LaserNetError(f"--max-points must be >= 1, got {args.max_points}")
    from service.client import MAX_TIMEOUT_S

    for flag, value in (
        ("--connect-timeout", args.connect_timeout),
        ("--reconnect-timeout", args.reconnect_timeout),
    ):
        if not (math.isfinite(value) and 0 < value <= MAX_TIMEOUT_S):  # the client's bound on a wait
            raise LaserNetError(f"{flag} must be a number of seconds in (0, {MAX_TIMEOUT_S:g}], got {value}")
    if args.progress_every is not None and not (
        math.isfinite(args.progress_every) and args.progress_every > 0
    ):
        raise LaserNetError(f"--progress-every must be a number of seconds > 0, got {args.progress_every}")
    min_scores = None
    if args.min_scores is not None:
        from service.postprocess import parse_score_floors

        try:
            min_scores = parse_score_floors(args.min_scores)
        except ValueError as exc:
            raise LaserNetError(f"--min-scores: {exc}") from None
    if (args.cert is None) != (args.key is None):
        raise LaserNetError("--cert and --key go together (mutual TLS): give both or neither")
    api_key = None
    if args.api_key_env is not None:
        api_key = os.environ.get(args.api_key_env, "").strip()
        if not api_key:
            raise LaserNetError(
                f"--api-key-env {args.api_key_env}: that environment variable is not set or empty"
            )
        from service.client import api_key_fits

        if not api_key_fits(api_key):
            raise LaserNetError(
                f"--api-key-env {args.api_key_env}: the key holds characters gRPC metadata cannot carry "
                "(printable ASCII only; a byte-order mark or a tab copied in with it?)"
            )
    pem: dict[str, bytes | None] = {}
    for flag, name, path in (
        ("--ca", "ca", args.ca),
        ("--cert", "cert", args.cert),
        ("--key", "key", args.key),
    ):
        if path is None:
            pem[name] = None
            continue
        problem = input_file_problem(path)
        if problem is not None:
            raise LaserNetError(f"{flag} {path} {problem}")
        pem[name] = path.read_bytes()
        # gRPC would log its own complaint and report the server as unreachable, never naming the file
        if b"-----BEGIN " not in pem[name]:
            raise LaserNetError(f"{flag} {path} is not a PEM file (it has no -----BEGIN line)")
    _check_tls_files(args.ca, args.cert, args.key)
    return ReplayConfig(
        directory=args.directory,
        target=args.server,
        out=args.out,
        rate_hz=args.rate or None,
        loop=args.loop,
        max_frames=args.frames,
        connect_timeout_s=args.connect_timeout,
        reconnect_timeout_s=args.reconnect_timeout,
        quiet=args.quiet,
        progress_every_s=args.progress_every,
        min_scores=min_scores,
        intensity_scale=args.intensity_scale,
        fields=args.fields,
        **({} if args.max_points is None else {"max_points": args.max_points}),
        api_key=api_key,
        root_certificates=pem["ca"],
        client_certificate=pem["cert"],
        client_key=pem["key"],
        tls=args.tls,
    )


class _StopOnSignals:
    """SIGINT (Ctrl-C) and SIGTERM (systemd, Kubernetes) end a replay gracefully: the first sets ``stop``
    (no further sweep is sent; the frames in flight are answered and written), a second one of either
    stops at once (KeyboardInterrupt: the frames in flight then get no line)."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers belong to the main thread; a KeyboardInterrupt still stops
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: object) -> None:
        if self.stop.is_set():
            raise KeyboardInterrupt
        self.received = signum
        self.stop.set()
        # On a terminal the progress line is cleared first (the handler cannot take the progress's lock:
        # it may interrupt the very thread holding it); the next progress line draws it again.
        print(
            ("\r\x1b[K" if sys.stderr.isatty() else "")
            + f"lasernet replay: {signal.Signals(signum).name}: stopping after the frames in flight are "
            "answered (again to stop at once)",
            file=sys.stderr,
            flush=True,
        )


def cmd_replay(args: argparse.Namespace) -> int:
    """The handler of ``lasernet replay``: 0 when the replay finished, 1 when no frame was answered OK
    (all refused, or no file readable), 130 when interrupted (143 on SIGTERM); raises
    LaserNetError (the CLI prints one line, exit 2) when it could not start or gave up."""
    from service.replay import ReplayError, run_replay

    config = config_from_args(args)
    stop = threading.Event()
    signals = _StopOnSignals(stop)
    signals.install()
    try:
        summary = run_replay(config, stop=stop)
    except ReplayError as exc:
        if exc.summary is not None and exc.summary.lines:
            print(exc.summary.format())
        raise
    finally:
        signals.restore()
    print(summary.format())
    print(f"  wrote {summary.lines} line(s) to {config.out}")
    if summary.interrupted:
        return 128 + (signals.received or signal.SIGINT)
    if not summary.ok and (summary.lines or summary.unreadable):
        # every frame refused (a --min-scores class the model lacks, sweeps the sensor cannot take) or no
        # file readable: a script running the replay must not read it as done
        print(
            f"lasernet replay: no frame was answered OK ({summary.sent} sent, "
            f"{summary.unreadable} unreadable file(s))",
            file=sys.stderr,
        )
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``lasernet replay`` on its own: ``lasernet replay ARGS`` (the same parser and error convention)."""
    from service.cli import main as lasernet

    return lasernet(["replay", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())


def _check_tls_files(ca: Path | None, cert: Path | None, key: Path | None) -> None:
    """Load the CA certificates, and the client certificate with its key, as a TLS client would: a key
    given as --ca, a key of another certificate or swapped files are named here by their flags. gRPC logged
    its own lines and reported the server unreachable ("is lasernet serve running there?")."""
    import ssl

    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    # whether the files load and match, not OpenSSL's policy on key sizes: gRPC's TLS takes a 1024-bit
    # client key that this context's default level refused (EE_KEY_TOO_SMALL)
    context.set_ciphers("DEFAULT:@SECLEVEL=0")
    if ca is not None:
        try:
            context.load_verify_locations(cafile=ca)
        except ssl.SSLError as exc:
            raise LaserNetError(
                f"--ca {ca} holds no CA certificate OpenSSL can load ({exc.reason or exc}): it names the "
                "certificate(s) the server's is checked against"
            ) from None
    if cert is not None and key is not None:

        def no_passphrase() -> bytes:
            raise LaserNetError(f"--key {key} is encrypted (it asks for a passphrase); gRPC needs it plain")

        try:
            context.load_cert_chain(cert, key, password=no_passphrase)
        except ssl.SSLError as exc:
            raise LaserNetError(
                f"--cert {cert} and --key {key} cannot be loaded as a certificate and its private key "
                f"({exc.reason or exc}): check that each holds what its flag says and that the key is the "
                "certificate's"
            ) from None
