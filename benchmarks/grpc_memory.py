"""Memory a real ``lasernet serve`` holds for gRPC streams at their worst, against the frames they hold.

Each open ``StreamDetect`` call holds up to ``stream_queue_size + 2`` requests by the service's own
accounting: the queued ones, the one being detected (or waiting for a detection slot), and the one its reader
thread has taken off the call and is waiting to queue; so the naive bound of the requests held is ``streams ×
(stream_queue_size + 2) × frame bytes``. What a real server holds beyond it, gRPC's own buffers, the copies a
message passes through, concurrent detections' arrays and what the allocator keeps, is what this script
measures: it starts ``lasernet serve`` (``--model``, default the shipped model) with
``LASERNET_GRPC_MAX_MESSAGE_BYTES`` = the frame size and ``LASERNET_MAX_POINTS`` raised so that the frames are
valid (a harsher case than frames refused at decode), then opens ``--streams`` streams that each send the same
frame of ``--frame-mib`` MiB (a real KITTI sweep tiled and jittered to that size) as fast as gRPC takes them,
for ``--seconds``: faster than two cores detect, so every stream's queue fills. The server's RSS (``VmRSS``)
is sampled every 100 ms, and its ``VmHWM`` (the kernel's peak RSS over the process's life, which a spike
between two samples cannot escape) read at the end of the load. Every other setting is the service's default
(``grpc_max_concurrent_rpcs`` is raised when ``--streams`` exceeds it).

With ``--rest-uploads`` K (a comma list, default 0) K REST clients load the same server at the same time
at REST's own worst: each sends a body of ``max_body_bytes`` (the default 32 MiB) but its last byte, holds
it for ``--hold-s`` seconds (within ``request_timeout_s``, so the server keeps the body), then sends the
byte and starts again. At ``max_uploads`` (8) of them the service holds 256 MiB of bodies on their way in,
its documented REST bound; ``--streams 0`` measures them alone. The bound column then adds
``rest_uploads × max_body_bytes``.

Per configuration (``--policies``, ``--malloc``, ``--arenas``, ``--bdp``, ``--flip-average``
(``LASERNET_FLIP_AVERAGE``: every detection runs the network on the image and its mirror image, so each of the
``max_in_flight`` detections holds twice the network's buffers), ``--surround`` (``LASERNET_SURROUND``: four
turned images a detection, so four times the network's buffers), ``--rest-uploads``; ``--rounds``
servers each, interleaved; medians): the median latency of 20 unary ``Detect`` calls of the real sweep before
the load (what the common path pays for the setting), the RSS at rest (after one warm-up detection of the
frame, so a detection's own buffers are in it), the peak under load (sampled, and VmHWM), the growth (of the
sampled peak), the bound for the open streams (streams × (stream_queue_size + 2) × frame bytes, plus the REST
bodies) and growth / bound.

Usage: ``python benchmarks/grpc_memory.py [--streams 8] [--frame-mib 8] [--seconds 20]
[--policies queue,drop-oldest] [--malloc tuned,default] [--arenas default,2] [--bdp off,on]
[--flip-average off,on] [--surround off,on]
[--rest-uploads 0,8] [--hold-s 3] [--rounds 3] [--model M.onnx] [--sweep F.bin]``
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import math
import platform
import socket
import statistics
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, proc_status_kib
from bench_service import DEFAULT_SWEEP, GRPC_OPTIONS, Server, grpc_rtts
from bench_soak import RssSampler, rss_kib

from service.settings import ServiceSettings

MiB = 1 << 20
DEFAULT_RPCS = int(ServiceSettings.model_fields["grpc_max_concurrent_rpcs"].default)
DEFAULT_BODY_BYTES = int(ServiceSettings.model_fields["max_body_bytes"].default)
#: frame_id, timestamp and the field tags: what a DetectRequest adds to its points.
REQUEST_OVERHEAD = 64
#: unary Detect requests of the real sweep, before the load: what the common path pays per setting.
LATENCY_REQUESTS = 20


def frame_points(sweep: np.ndarray, frame_bytes: int, seed: int = 0) -> np.ndarray:
    """float32[N, 4]: ``sweep`` (float32[M, 4]) tiled to the most points whose request fits ``frame_bytes``,
    each copy after the first jittered by up to 2 cm so no two points coincide."""
    n = (frame_bytes - REQUEST_OVERHEAD) // 16
    if n < 1:
        raise ValueError(f"a frame of {frame_bytes} bytes holds no point")
    copies = -(-n // len(sweep))
    rng = np.random.default_rng(seed)
    tiled = np.tile(sweep, (copies, 1))[:n].copy()
    extra = max(0, n - len(sweep))  # a frame smaller than the sweep is its first points, unjittered
    tiled[len(sweep) :, :3] += rng.uniform(-0.02, 0.02, (extra, 3)).astype(np.float32)
    return tiled


class DelayProxy:
    """A TCP proxy on 127.0.0.1 that delivers every chunk ``delay_s`` after it arrived, in order, both ways:
    a link with that one-way delay (round trip 2 × ``delay_s``), loopback's bandwidth and deep buffers, as
    a long-distance path has. ``with DelayProxy(port, 0.025) as proxy: ... f"127.0.0.1:{proxy.port}"``."""

    def __init__(self, target_port: int, delay_s: float) -> None:
        self.target_port = target_port
        self.delay_s = delay_s
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="delay-proxy", daemon=True)
        self._thread.start()
        self._server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._handle, "127.0.0.1", 0), self.loop
        ).result(timeout=10)
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            upstream_reader, upstream_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.close()
            return
        try:
            await asyncio.gather(self._pipe(reader, upstream_writer), self._pipe(upstream_reader, writer))
        except asyncio.CancelledError:
            # close() cancels the connections; the server's done-callback would log a cancelled task
            pass
        finally:
            writer.close()
            upstream_writer.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        chunks: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await chunks.get()
                wait = due - self.loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if not data:
                    writer.close()
                    return
                writer.write(data)
                await writer.drain()

        delivery = asyncio.ensure_future(deliver())
        try:
            while True:
                data = await reader.read(1 << 16)
                await chunks.put((self.loop.time() + self.delay_s, data))
                if not data:
                    break
        except ConnectionError:
            await chunks.put((self.loop.time(), b""))
        try:
            await delivery
        except ConnectionError:
            pass

    def close(self) -> None:
        """Stop listening, end every connection's tasks, then the loop and its thread."""

        async def shutdown() -> None:
            self._server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), self.loop).result(timeout=10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=10)
        self.loop.close()

    def __enter__(self) -> DelayProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stream(target: str, points: bytes, stop: threading.Event, counts: dict[str, int]) -> None:
    import grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    request = detector_pb2.DetectRequest(frame_id="f", points=points)

    def requests() -> Iterator[detector_pb2.DetectRequest]:
        while not stop.is_set():
            counts["sent"] += 1
            yield request

    with grpc.insecure_channel(target, options=GRPC_OPTIONS) as channel:
        call = detector_pb2_grpc.DetectorStub(channel).StreamDetect(requests())
        threading.Thread(target=lambda: (stop.wait(), call.cancel()), daemon=True).start()
        try:
            for answer in call:
                key = detector_pb2.FrameStatus.Name(answer.status)
                counts[key] = counts.get(key, 0) + 1
        except grpc.RpcError as exc:
            if exc.code() is not grpc.StatusCode.CANCELLED:  # type: ignore[attr-defined]
                counts["errors"] += 1


def _upload(port: int, body_bytes: int, hold_s: float, stop: threading.Event, counts: dict[str, int]) -> None:
    """REST bodies of ``body_bytes`` zeros, one after another until ``stop``: each but its last byte at
    once, the last byte ``hold_s`` later, so the server holds the body meanwhile. Counts the answers by
    status ("REST 503": refused, the detection slots being taken by the streams)."""
    head = (
        "POST /v1/detect HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n"
        f"Content-Length: {body_bytes}\r\nConnection: close\r\n\r\n"
    ).encode()
    chunk = memoryview(bytes(MiB))
    while not stop.is_set():
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=60) as conn:
                try:
                    conn.sendall(head)
                    left = body_bytes - 1
                    while left:
                        n = min(left, len(chunk))
                        conn.sendall(chunk[:n])
                        left -= n
                    stop.wait(hold_s)
                    conn.sendall(b"\0")
                except (BrokenPipeError, ConnectionResetError):
                    pass  # answered before the whole body (503 at max_uploads, 408): read the answer
                answer = b""
                try:
                    while data := conn.recv(65536):  # Connection: close: the server ends the answer
                        answer += data
                except ConnectionResetError:
                    pass  # what arrived before the reset is the answer
            parts = answer.split(b" ", 2)
            if answer.startswith(b"HTTP/") and len(parts) > 1:
                key = f"REST {parts[1].decode('ascii', 'replace')}"
            else:
                key = "REST no answer"
        except OSError:
            key = "REST errors"
        counts[key] = counts.get(key, 0) + 1


def measure(
    model: Path | None,
    points: np.ndarray,
    *,
    streams: int,
    queue_size: int,
    policy: str,
    seconds: float,
    malloc: str = "tuned",
    bdp: str = "off",
    arenas: str = "default",
    flip: str = "off",
    surround: str = "off",
    latency_points: bytes | None = None,
    delay_ms: float = 0.0,
    extra_env: dict[str, str] | None = None,
    rest_uploads: int = 0,
    hold_s: float = 3.0,
) -> dict[str, object]:
    """One server, ``streams`` streams of ``points`` and ``rest_uploads`` held REST bodies for ``seconds``;
    RSS figures in MiB."""
    import grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    data = points.tobytes()
    frame_bytes = detector_pb2.DetectRequest(frame_id="f", points=data).ByteSize()
    body_bytes = int((extra_env or {}).get("LASERNET_MAX_BODY_BYTES", DEFAULT_BODY_BYTES))
    env = {
        # the frame exactly (the worst case), or the real sweep of the latency calls if that is larger
        "LASERNET_GRPC_MAX_MESSAGE_BYTES": str(
            max(frame_bytes, len(latency_points or b"") + REQUEST_OVERHEAD)
        ),
        "LASERNET_MAX_POINTS": str(max(len(points), len(latency_points or b"") // 16)),
        "LASERNET_STREAM_QUEUE_SIZE": str(queue_size),
        "LASERNET_STREAM_POLICY": policy,
        "LASERNET_MALLOC_TUNING": str(malloc == "tuned").lower(),
        "LASERNET_GRPC_BDP_PROBE": str(bdp == "on").lower(),
        "LASERNET_FLIP_AVERAGE": str(flip == "on").lower(),
        "LASERNET_SURROUND": str(surround == "on").lower(),
        "LASERNET_GRPC_MAX_CONCURRENT_RPCS": str(max(streams, DEFAULT_RPCS)),
        "LASERNET_LOG_LEVEL": "info",  # the "listening:" line gives the ports
    }
    if arenas != "default":
        env["MALLOC_ARENA_MAX"] = arenas  # glibc reads it at the process's first malloc
    env.update(extra_env or {})
    with Server(model, env, inherit_settings=False) as server:
        server.wait_ready()
        # what the server runs, by its own account (GET /v2/models/lasernet)
        with urllib.request.urlopen(
            f"http://127.0.0.1:{server.http_port}/v2/models/lasernet", timeout=10
        ) as reply:
            served = json.load(reply)
        served_flip = "on" if served["flip_average"] else "off"
        if served_flip != flip:
            raise SystemExit(f"asked for flip averaging {flip}, the server runs it {served_flip}")
        served_surround = "on" if served.get("surround") else "off"
        if served_surround != surround:
            raise SystemExit(f"asked for surround {surround}, the server runs it {served_surround}")
        with grpc.insecure_channel(server.grpc, options=GRPC_OPTIONS) as channel:
            answer = detector_pb2_grpc.DetectorStub(channel).Detect(
                detector_pb2.DetectRequest(frame_id="f", points=data), timeout=120
            )
            if answer.status != detector_pb2.FRAME_STATUS_OK:
                raise SystemExit(f"the warm-up frame was answered {answer.status}: {answer.message}")
        latency_ms = delayed_ms = float("nan")
        if latency_points is not None:
            latency_ms = statistics.median(grpc_rtts(server.grpc, latency_points, LATENCY_REQUESTS)[0])
            if delay_ms > 0:
                with DelayProxy(server.grpc_port, delay_ms / 1e3) as proxy:
                    rtts, _ = grpc_rtts(f"127.0.0.1:{proxy.port}", latency_points, LATENCY_REQUESTS)
                    delayed_ms = statistics.median(rtts)
        time.sleep(1.0)
        rest = rss_kib(server.process.pid) or 0
        sampler = RssSampler(server.process.pid, interval_s=0.1)
        sampler.start()
        stop = threading.Event()
        counts = [{"sent": 0, "errors": 0} for _ in range(streams)]
        threads = [
            threading.Thread(target=_stream, args=(server.grpc, data, stop, c), daemon=True) for c in counts
        ]
        uploads: list[dict[str, int]] = [{} for _ in range(rest_uploads)]
        threads += [
            threading.Thread(
                target=_upload, args=(server.http_port, body_bytes, hold_s, stop, c), daemon=True
            )
            for c in uploads
        ]
        start = time.monotonic()
        for thread in threads:
            thread.start()
        time.sleep(seconds)
        stop.set()
        for thread in threads:
            thread.join(timeout=60)
        sampler.stop()
        window = sampler.window(start, time.monotonic())
        peak = max(kib for _, kib in window) if window else rest
        # The kernel's own peak of the process's RSS: what a spike between two samples reached. It spans
        # the process's whole life, start-up and warm-up included, so it is at least the sampled peak.
        hwm = proc_status_kib(server.process.pid).get("VmHWM", float("nan"))
    total: dict[str, int] = {"sent": 0, "errors": 0}
    for c in (*counts, *uploads):
        for key, value in c.items():
            total[key] = total.get(key, 0) + value
    total["errors"] += total.pop("REST errors", 0) + total.pop("REST no answer", 0)
    bound = streams * (queue_size + 2) * frame_bytes + rest_uploads * body_bytes
    growth = (peak - rest) * 1024
    return {
        "policy": policy,
        "malloc": malloc,
        "bdp": bdp,
        "arenas": arenas,
        "flip": flip,
        "surround": surround,
        "latency_ms": latency_ms,
        "delayed_ms": delayed_ms,
        "delay_ms": delay_ms,
        "streams": streams,
        "rest_uploads": rest_uploads,
        "queue_size": queue_size,
        "frame_mib": frame_bytes / MiB,
        "rest_mib": rest / 1024,
        "peak_mib": peak / 1024,
        "hwm_mib": hwm / 1024,
        "growth_mib": growth / MiB,
        "bound_mib": bound / MiB,
        "growth_over_bound": growth / bound,
        "answers": {k: v for k, v in total.items() if k not in ("sent", "errors")},
        "sent": total["sent"],
        "errors": total["errors"],
    }


def summarise(runs: Sequence[dict[str, object]]) -> dict[str, object]:
    """The rounds of one configuration: the median of each MiB figure, with the growths' range."""
    row = dict(runs[0])
    medians = ("rest_mib", "peak_mib", "hwm_mib", "growth_mib", "growth_over_bound")
    for key in (*medians, "latency_ms", "delayed_ms"):
        row[key] = statistics.median(float(r[key]) for r in runs)  # type: ignore[arg-type]
    growths = [float(r["growth_mib"]) for r in runs]  # type: ignore[arg-type]
    row["growth_range"] = (min(growths), max(growths))
    answers: dict[str, int] = {}
    for r in runs:
        for k, v in r["answers"].items():  # type: ignore[union-attr]
            answers[k] = answers.get(k, 0) + v
    row["answers"] = answers
    row["errors"] = sum(int(r["errors"]) for r in runs)  # type: ignore[arg-type]
    row["rounds"] = len(runs)
    return row


def _ms(value: object) -> str:
    # nan: not measured in this run (no --delay-ms, or no latency sweep)
    return f"{value:.1f}" if isinstance(value, float) and not math.isnan(value) else "—"


def _mib(value: object) -> str:
    # nan: the kernel gave no VmHWM (not Linux)
    return f"{value:.0f}" if isinstance(value, float) and not math.isnan(value) else "—"


def table(rows: Sequence[dict[str, object]]) -> str:
    lines = [
        "| policy | malloc | arenas | BDP probe | flip averaging | surround | streams | REST uploads | queue "
        "| frame MiB "
        "| unary ms, real sweep "
        "| the same over the delayed link "
        "| RSS at rest MiB | peak RSS MiB | VmHWM MiB | growth MiB (range) | bound MiB | growth / bound "
        "| answers, all rounds |",
        "|---|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        answers = ", ".join(f"{k.removeprefix('FRAME_STATUS_')} {v}" for k, v in sorted(r["answers"].items()))  # type: ignore[union-attr]
        low, high = r["growth_range"]  # type: ignore[misc]
        lines.append(
            f"| {r['policy']} | {r['malloc']} | {r['arenas']} | {r['bdp']} | {r['flip']} | {r['surround']} "
            f"| {r['streams']} "
            f"| {r['rest_uploads']} "
            f"| {r['queue_size']} "
            f"| {r['frame_mib']:.2f} | {_ms(r['latency_ms'])} | {_ms(r['delayed_ms'])} | {r['rest_mib']:.0f} "
            f"| {r['peak_mib']:.0f} | {_mib(r['hwm_mib'])} "
            f"| {r['growth_mib']:.0f} ({low:.0f}–{high:.0f}) | {r['bound_mib']:.0f} "
            f"| {r['growth_over_bound']:.2f} | {answers} |"
        )
    return "\n".join(lines)


def _off_on(parser: argparse.ArgumentParser, flag: str, text: str) -> list[str]:
    """A comma-separated list of ``off`` and/or ``on`` (a configuration dimension); parser.error otherwise."""
    values = text.split(",")
    if any(v not in ("off", "on") for v in values):
        parser.error(f"{flag} takes off and/or on, comma-separated; got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="the .onnx (default: the shipped model)")
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin to tile")
    parser.add_argument("--streams", type=int, default=8)
    parser.add_argument("--queue-size", type=int, default=2, help="LASERNET_STREAM_QUEUE_SIZE")
    parser.add_argument("--frame-mib", type=float, default=8.0, help="request size, MiB")
    parser.add_argument("--seconds", type=float, default=20.0, help="load per policy")
    parser.add_argument("--policies", default="queue,drop-oldest")
    parser.add_argument(
        "--malloc",
        default="tuned",
        help="tuned (the default) and/or default: LASERNET_MALLOC_TUNING, comma-separated",
    )
    parser.add_argument("--bdp", default="off", help="off (the default) and/or on: LASERNET_GRPC_BDP_PROBE")
    parser.add_argument(
        "--flip-average", default="off", help="off (the default) and/or on: LASERNET_FLIP_AVERAGE"
    )
    parser.add_argument("--surround", default="off", help="off (the default) and/or on: LASERNET_SURROUND")
    parser.add_argument(
        "--arenas",
        default="default",
        help="default and/or a number: MALLOC_ARENA_MAX of the server, comma-separated",
    )
    parser.add_argument(
        "--delay-ms",
        type=float,
        default=0.0,
        help="also time the unary calls through a local proxy that delays each direction by this much "
        "(a link with twice it as round trip); 0: not",
    )
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a server environment variable for every configuration, e.g. "
        "LASERNET_GRPC_LOOKAHEAD_BYTES=65536 "
        "(repeatable)",
    )
    parser.add_argument(
        "--rest-uploads",
        default="0",
        help="REST clients that each hold a max_body_bytes body on its way in, alongside the streams "
        "(comma-separated counts; max_uploads, 8, is REST's worst)",
    )
    parser.add_argument(
        "--hold-s", type=float, default=3.0, help="how long each REST body's last byte is held back"
    )
    parser.add_argument("--rounds", type=count, default=3, help="servers per configuration, interleaved")
    args = parser.parse_args(argv)
    try:
        rest_counts = [int(v) for v in args.rest_uploads.split(",")]
    except ValueError:
        parser.error(f"--rest-uploads {args.rest_uploads!r}: expected counts such as 0,8")
    if args.streams < 0 or min(rest_counts) < 0:
        parser.error("--streams and --rest-uploads count clients: 0 or more")
    if args.streams == 0 and 0 in rest_counts:
        parser.error("--streams 0 with --rest-uploads 0 loads nothing: give streams, REST uploads or both")
    if not args.sweep.is_file():
        parser.error(f"--sweep {args.sweep} not found (a KITTI velodyne .bin)")
    extra_env = {}
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--env {item!r}: expected KEY=VALUE")
        extra_env[key] = value
    sweep = np.fromfile(args.sweep, dtype="<f4").reshape(-1, 4)
    points = frame_points(sweep, int(args.frame_mib * MiB))
    flips = _off_on(parser, "--flip-average", args.flip_average)
    surrounds = _off_on(parser, "--surround", args.surround)
    configs = [
        (policy, malloc, arenas, bdp, flip, around, uploads)
        for policy in args.policies.split(",")
        for malloc in args.malloc.split(",")
        for arenas in args.arenas.split(",")
        for bdp in args.bdp.split(",")
        for flip in flips
        for around in surrounds
        for uploads in rest_counts
    ]
    runs: dict[tuple[str, str, str, str, str, str, int], list[dict[str, object]]] = {c: [] for c in configs}
    for _ in range(args.rounds):  # interleaved, so a noisy minute falls on every configuration
        for policy, malloc, arenas, bdp, flip, around, uploads in configs:
            runs[(policy, malloc, arenas, bdp, flip, around, uploads)].append(
                measure(
                    args.model,
                    points,
                    streams=args.streams,
                    queue_size=args.queue_size,
                    policy=policy,
                    seconds=args.seconds,
                    malloc=malloc,
                    bdp=bdp,
                    arenas=arenas,
                    flip=flip,
                    surround=around,
                    latency_points=sweep.tobytes(),
                    delay_ms=args.delay_ms,
                    extra_env=extra_env,
                    rest_uploads=uploads,
                    hold_s=args.hold_s,
                )
            )
    rows = [summarise(runs[c]) for c in configs]
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### gRPC stream memory — {platform.node()}, {cpu_name()}, {stamp}")
    print(
        f"{len(points)} points a frame, {args.seconds:g} s of load per server, "
        f"medians of {args.rounds} rounds\n"
    )
    print(table(rows))
    return 1 if any(r["errors"] for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
