"""Service latency and throughput: REST and gRPC against a real ``lasernet serve`` on loopback.

Starts ``lasernet serve`` (a separate process, so client and server do not share a GIL; on a 2-core
machine they do share the cores) with ``--model`` (default: the shipped model) and measures, on one real
KITTI sweep (front 90°):

1. unary latency, p50 / p99 of ``--requests`` sequential requests (the rows taking turns in ``--rounds``
   rounds): REST with the binary body (from httpx
   and from curl, when curl is installed), REST with the JSON body (encoded once, outside the timing),
   gRPC ``Detect``; with the service overhead per
   sweep = client round trip − the Detector's own total (``timings.total_ms``, decode included), the
   time spent in HTTP/gRPC, (de)serialisation and the event loop;
2. one ``StreamDetect`` stream at 10 Hz for ``--stream-seconds``: p50 / p99 latency (send → response),
   frames dropped by the server's drop-oldest policy, errors;
3. throughput: ``--streams`` concurrent streams sending as fast as the server answers them (each
   stream keeps ``--window`` frames outstanding), for ``--throughput-seconds`` each: answered OK
   sweeps/s in total.

``--rest-overhead ROUNDS`` measures only the REST overhead, per uvicorn HTTP parser (h11, httptools;
``LASERNET_HTTP_PARSER``), event loop (asyncio, uvloop; ``LASERNET_EVENT_LOOP``) and client (httpx, curl),
next to the floor: a bare FastAPI route on the same uvicorn that reads the same body and answers 50 kB
(:func:`bare_app`), once idle between requests and once running 100 ms of numpy work per request on a
worker thread as a detection does (its overhead = round trip − that work).

``--malloc-ab ROUNDS`` measures REST and gRPC unary latency and each server's memory with glibc malloc
tuned (``service/allocator.py``, the default) and with glibc's defaults (``LASERNET_MALLOC_TUNING=false``),
next to a bare grpcio server of the same proto that answers a fixed 100-detection response at once
(:func:`bare_grpc`), tuned and not: the transport's own floor.

Usage: ``python benchmarks/bench_service.py [--model M.onnx] [--sweep F.bin] [--requests 50]
[--stream-seconds 60] [--streams 1,2,4] [--throughput-seconds 15] [--quick] [--rest-overhead ROUNDS]
[--malloc-ab ROUNDS] [--rounds 5] [--surround]``
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import functools
import json
import os
import platform
import queue
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, proc_status_kib

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SWEEP = ROOT.parent / "shared" / "data" / "kitti" / "training" / "velodyne" / "000000.bin"
#: Every benchmark channel and bare server: room for any sweep (the service's own limit is 8 MiB).
GRPC_OPTIONS = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
_LISTENING = re.compile(r"listening: REST https?://[\d.]+:(\d+)\s+gRPC [\d.]+:(\d+)")


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0-100) by linear interpolation between order statistics."""
    ordered = sorted(values)
    if not ordered:
        return float("nan")
    position = (len(ordered) - 1) * q / 100.0
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


class Server:
    """``lasernet serve`` in a subprocess on free ports; ``with Server(...) as s: s.http, s.grpc``."""

    def __init__(self, model: Path | None, env: dict[str, str], *, inherit_settings: bool = True) -> None:
        """``env`` on top of this process's environment; without ``inherit_settings`` the caller's own
        ``LASERNET_*`` variables are dropped first, so every setting ``env`` leaves out is the default."""
        args = [sys.executable, "-m", "service.cli", "serve", "--http-port", "0", "--grpc-port", "0"]
        if model is not None:
            args += ["--model", str(model)]
        inherited = {k: v for k, v in os.environ.items() if inherit_settings or not k.startswith("LASERNET_")}
        self.process = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**inherited, **env}
        )
        self.log: list[str] = []
        ports: queue.Queue[tuple[int, int] | None] = queue.Queue()
        threading.Thread(target=self._read, args=(ports,), daemon=True).start()
        try:
            found = ports.get(timeout=60)
        except queue.Empty:
            found = None
        if found is None:
            # Never leave a server behind when it did not say where it listens.
            self.process.kill()
            self.process.wait()
            raise SystemExit("lasernet serve did not report its ports:\n" + "".join(self.log))
        self.http_port, self.grpc_port = found
        self.http = f"http://127.0.0.1:{self.http_port}"
        self.grpc = f"127.0.0.1:{self.grpc_port}"

    def _read(self, ports: queue.Queue) -> None:
        announced = False
        for line in self.process.stdout:  # type: ignore[union-attr]
            self.log.append(line)
            match = _LISTENING.search(line)
            if match and not announced:
                announced = True
                ports.put((int(match.group(1)), int(match.group(2))))
        if not announced:
            ports.put(None)

    def wait_ready(self, timeout: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.http}/v2/health/ready", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise SystemExit("the server never became ready:\n" + "".join(self.log))

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def _unary(server: Server, data: bytes, requests: int, rounds: int) -> list[dict[str, object]]:
    """The unary rows, measured side by side: ``rounds`` rounds in which every row takes its turn (the
    order rotated each round) with ``requests // rounds`` requests after a warm-up, so that a slower minute
    of this shared machine falls on every row alike; each row's figures pool its rounds."""
    import numpy as np

    from service.protos import detector_pb2

    points = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    json_body = json.dumps({"points": points.tolist()}).encode()
    clients = _clients()
    grpc_size = detector_pb2.DetectRequest(frame_id="bench", points=data).ByteSize()
    rows: list[tuple[str, int, Callable[[int], tuple[list[float], list[float]]]]] = [
        (name, len(body), functools.partial(_rest_pair, server.http, body, media, client))
        for name, body, media, client in (
            ("REST, binary body (httpx)", data, "application/octet-stream", "httpx"),
            ("REST, binary body (curl)", data, "application/octet-stream", "curl"),
            ("REST, JSON body (httpx)", json_body, "application/json", "httpx"),
        )
        if client in clients
    ]
    rows.append(("gRPC Detect", grpc_size, functools.partial(grpc_rtts, server.grpc, data)))
    per_round = max(1, requests // rounds)
    rtts: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    totals: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    for r in range(rounds):
        for name, _, measure in rows[r % len(rows) :] + rows[: r % len(rows)]:
            rtt, server_total = measure(per_round)
            rtts[name] += rtt
            totals[name] += server_total
    return [_row(name, size, rtts[name], totals[name]) for name, size, _ in rows]


def _rest_pair(
    base: str, data: bytes, media: str, client: str, requests: int
) -> tuple[list[float], list[float]]:
    rtt, server_total, _ = _rest_rtts(base, data, requests, media, client)
    return rtt, server_total


def grpc_rtts(target: str, data: bytes, requests: int) -> tuple[list[float], list[float]]:
    """Round trips (ms) of ``requests`` sequential Detect calls of ``data`` to ``target`` (host:port) after
    one warm-up, with the server's Detector total for each."""
    import grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    with grpc.insecure_channel(target, options=GRPC_OPTIONS) as channel:
        stub = detector_pb2_grpc.DetectorStub(channel)
        request = detector_pb2.DetectRequest(frame_id="bench", points=data)
        rtt, server_total = [], []
        for i in range(requests + 1):
            t = time.perf_counter()
            answer = stub.Detect(request, timeout=60)
            elapsed = 1e3 * (time.perf_counter() - t)
            if i:
                rtt.append(elapsed)
                server_total.append(answer.timings.total_ms)
    return rtt, server_total


def _row(name: str, size: int, rtt: list[float], server_total: list[float]) -> dict[str, object]:
    overhead = [a - b for a, b in zip(rtt, server_total, strict=True)]
    return {
        "name": name,
        "bytes": size,
        "p50": statistics.median(rtt),
        "p99": percentile(rtt, 99),
        "detector": statistics.median(server_total),
        "overhead": statistics.median(overhead),
    }


def _stream(
    server: Server, data: bytes, rate_hz: float | None, seconds: float, window: int
) -> dict[str, float]:
    """One StreamDetect stream, paced at ``rate_hz`` or unpaced with ``window`` frames outstanding."""
    import grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    sent: dict[str, float] = {}
    outstanding = threading.Semaphore(window)
    stop = time.monotonic() + seconds

    def requests() -> Iterator[detector_pb2.DetectRequest]:
        start = time.monotonic()
        i = 0
        while time.monotonic() < stop:
            if rate_hz is not None:
                if start + i / rate_hz >= stop:
                    break  # the next frame is due after the end: rate × seconds frames in all
                wait = start + i / rate_hz - time.monotonic()  # a schedule, not sleeps that drift
                if wait > 0:
                    time.sleep(wait)
            else:
                outstanding.acquire()
            frame = str(i)
            sent[frame] = time.perf_counter()
            yield detector_pb2.DetectRequest(frame_id=frame, timestamp_ns=time.time_ns(), points=data)
            i += 1

    latency: list[float] = []
    counts = {"ok": 0, "dropped": 0, "errors": 0, "out_of_order": 0, "broken": 0}
    last = -1
    t0 = time.perf_counter()
    with grpc.insecure_channel(server.grpc, options=GRPC_OPTIONS) as channel:
        try:
            for answer in detector_pb2_grpc.DetectorStub(channel).StreamDetect(requests()):
                arrived = time.perf_counter()
                if rate_hz is None:
                    outstanding.release()
                index = int(answer.frame_id)
                counts["out_of_order"] += index != last + 1
                last = index
                if answer.status == detector_pb2.FRAME_STATUS_OK:
                    counts["ok"] += 1
                    latency.append(1e3 * (arrived - sent[answer.frame_id]))
                elif answer.status == detector_pb2.FRAME_STATUS_DROPPED:
                    counts["dropped"] += 1
                else:
                    counts["errors"] += 1
        except grpc.RpcError:
            # A stream the server ended counts, with its frames never answered as errors: left out, it
            # would vanish from the totals and the row would read "errors 0".
            counts["broken"] += 1
            if rate_hz is None:
                outstanding.release()  # the sender may wait on the window: let it see the end
    elapsed = time.perf_counter() - t0
    answered = counts["ok"] + counts["dropped"] + counts["errors"]
    return {
        "sent": float(len(sent)),
        "ok": float(counts["ok"]),
        "dropped": float(counts["dropped"]),
        "errors": float(counts["errors"] + (len(sent) - answered if counts["broken"] else 0)),
        "broken": float(counts["broken"]),
        "out_of_order": float(counts["out_of_order"]),
        "p50": statistics.median(latency) if latency else float("nan"),
        "p99": percentile(latency, 99),
        "ok_per_s": counts["ok"] / elapsed,
        "latency": latency,
    }


def _throughput(server: Server, data: bytes, streams: int, seconds: float, window: int) -> dict[str, float]:
    """``streams`` concurrent unpaced streams: their counts summed, p50 and p99 over every answer of all of
    them together (not a median of the streams' medians)."""
    results: list[dict] = []
    failures: list[BaseException] = []

    def run() -> None:
        try:
            results.append(_stream(server, data, None, seconds, window))
        except Exception as exc:  # a stream that could not even start: counted, not lost with its thread
            failures.append(exc)

    threads = [threading.Thread(target=run) for _ in range(streams)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if failures:
        raise RuntimeError(f"{len(failures)} of {streams} streams failed to run: {failures[0]!r}")
    keys = ("sent", "ok", "dropped", "errors", "broken", "ok_per_s")
    total: dict[str, float] = {key: sum(r[key] for r in results) for key in keys}
    pooled = [ms for r in results for ms in r["latency"]]
    total["p50"] = statistics.median(pooled) if pooled else float("nan")
    total["p99"] = percentile(pooled, 99)
    return total


#: Environment variable of the bare app: milliseconds of CPU work per request (0: none).
BARE_WORK_ENV = "LASERNET_BENCH_BARE_WORK_MS"


def bare_app():
    """A FastAPI app with one route that reads the whole body and answers 50 kB of JSON: the floor of any
    REST detection on this machine (``--rest-overhead``), run with ``uvicorn --factory``.

    With ``LASERNET_BENCH_BARE_WORK_MS`` = W > 0 the route also runs W ms of numpy work per request on a
    worker thread, as a detection does, and reports it as ``timings.total_ms``: what the same HTTP path
    costs when the cores have just computed (caches cold) instead of idling between requests.
    """
    import anyio.to_thread
    import numpy as np
    from fastapi import FastAPI, Response

    from service.allocator import tune_malloc

    tune_malloc()  # as lasernet serve does by default: the floor is measured under the same allocator
    work_s = float(os.environ.get(BARE_WORK_ENV, "0")) / 1e3
    app = FastAPI()
    filler = "x" * 50_000

    def work() -> float:
        start = time.perf_counter()
        m = np.random.default_rng(0).random((512, 512), dtype=np.float32)
        while time.perf_counter() - start < work_s:
            m = np.tanh(m @ m)
        return 1e3 * (time.perf_counter() - start)

    async def detect(request) -> Response:  # a plain Starlette route: no FastAPI parameter parsing
        arrival = time.monotonic()
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
        timings = {}
        if work_s > 0:
            queue_ms = 1e3 * (time.monotonic() - arrival)
            timings = {"total_ms": await anyio.to_thread.run_sync(work), "queue_ms": queue_ms}
        answer = json.dumps({"detections": filler, "timings": timings}).encode()
        return Response(answer, media_type="application/json")

    app.router.add_route("/v1/detect", detect, methods=["POST"])
    return app


def _rest_rtts(
    base: str, data: bytes, requests: int, media: str = "application/octet-stream", client: str = "httpx"
) -> tuple[list[float], list[float], list[float]]:
    """Round trips (ms) of ``requests`` POSTs of ``data`` after one warm-up (it warms connections and
    caches); with the server's Detector total and queue_ms when it answers them (empty for the bare app).

    client: ``httpx`` (Python, the tests' client) or ``curl`` (one curl process, one kept-alive
    connection, ``time_total`` per transfer): httpx itself costs ≈ 1.5–3 ms per 1.8 MB POST on 2 cores, which
    is the client's time, not the service's, so both are reported.
    """
    if client == "curl":
        return _curl_rtts(base, data, requests, media)
    import httpx

    rtt, total, queue_ms = [], [], []
    with httpx.Client(base_url=base, timeout=60) as http:
        for i in range(requests + 1):
            t = time.perf_counter()
            response = http.post("/v1/detect", content=data, headers={"content-type": media})
            elapsed = 1e3 * (time.perf_counter() - t)
            response.raise_for_status()
            if not i:
                continue
            rtt.append(elapsed)
            _server_timings(response.content, total, queue_ms)
    return rtt, total, queue_ms


def _server_timings(answer: bytes, total: list[float], queue_ms: list[float]) -> None:
    timings = json.loads(answer).get("timings")
    if isinstance(timings, dict) and timings:
        total.append(timings["total_ms"])
        queue_ms.append(timings["queue_ms"])


def _curl_rtts(
    base: str, data: bytes, requests: int, media: str
) -> tuple[list[float], list[float], list[float]]:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        body = Path(tmp) / "body"
        body.write_bytes(data)
        command = ["curl", "--silent", "--show-error", "--fail"]
        for i in range(requests + 1):
            if i:
                command.append("--next")
            # "Expect:" drops curl's 100-continue handshake for bodies over 1 MiB: one more round trip
            # that a client can avoid and that is not the service's work.
            command += ["--output", str(Path(tmp) / f"{i}.json"), "--write-out", "%{time_total}\n",
                        "-H", "Expect:", "-H", f"content-type: {media}", "--data-binary", f"@{body}",
                        f"{base}/v1/detect"]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=600, check=True)
        rtt = [1e3 * float(t) for t in done.stdout.split()][1:]
        total: list[float] = []
        queue_ms: list[float] = []
        for i in range(1, requests + 1):
            _server_timings((Path(tmp) / f"{i}.json").read_bytes(), total, queue_ms)
    return rtt, total, queue_ms


def _clients() -> tuple[str, ...]:
    import shutil

    return ("httpx", "curl") if shutil.which("curl") else ("httpx",)


#: (uvicorn HTTP parser, event loop) pairs of ``--rest-overhead``: the pure-Python baseline, then each
#: serve extra added in turn (the last is what ``lasernet serve`` picks by default).
_REST_CONFIGS = (("h11", "asyncio"), ("httptools", "asyncio"), ("httptools", "uvloop"))


def rest_overhead(model: Path | None, data: bytes, requests: int, rounds: int) -> int:
    """``--rest-overhead``: REST overhead per sweep for each uvicorn HTTP parser and event loop and each
    client, against the bare route on the same parser and loop, idle and busy between requests."""
    rows: dict[tuple[str, str, str], dict[str, list[float]]] = {}
    clients = _clients()
    for _ in range(rounds):
        for parser, loop in _REST_CONFIGS:
            for work_ms, column in ((0, "bare"), (BARE_WORK_MS, "busy")):
                with _bare_server(parser, loop, work_ms) as base:
                    for client in clients:
                        row = rows.setdefault(
                            (parser, loop, client), {"bare": [], "busy": [], "overhead": [], "queue": []}
                        )
                        rtt, total, _ = _rest_rtts(base, data, requests, client=client)
                        row[column] += [r - t for r, t in zip(rtt, total, strict=True)] if total else rtt
            env = {"LASERNET_LOG_LEVEL": "info", "LASERNET_HTTP_PARSER": parser, "LASERNET_EVENT_LOOP": loop}
            with Server(model, env) as server:
                server.wait_ready()
                for client in clients:
                    row = rows[(parser, loop, client)]
                    rtt, total, queue_ms = _rest_rtts(server.http, data, requests, client=client)
                    row["overhead"] += [r - t for r, t in zip(rtt, total, strict=True)]
                    row["queue"] += queue_ms
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### REST overhead by HTTP parser, event loop and client — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()}, {len(data):,}-byte binary body, client on the same machine; {rounds} rounds of "
        f"{requests} requests per configuration and client, the configurations taking turns; medians over "
        "all rounds\n"
    )
    print(
        "| uvicorn parser | event loop | client | bare route round trip ms | bare route after "
        f"{BARE_WORK_MS} ms of work: overhead ms | lasernet overhead ms | of it before detection (queue_ms) |"
    )
    print("|---|---|---|---:|---:|---:|---:|")
    for (parser, loop, client), row in rows.items():
        print(
            f"| {parser} | {loop} | {client} | {statistics.median(row['bare']):.1f} | "
            f"{statistics.median(row['busy']):.1f} | {statistics.median(row['overhead']):.1f} | "
            f"{statistics.median(row['queue']):.1f} |"
        )
    return 0


#: CPU work per request of the busy bare route: about one detection on the 2-vCPU VM.
BARE_WORK_MS = 100


@contextlib.contextmanager
def _bare_server(parser: str, loop: str, work_ms: float) -> Iterator[str]:
    """:func:`bare_app` on uvicorn with this parser and loop on a free port; yields its base URL."""
    import socket

    # The socket is bound here and handed to uvicorn (--fd), so no other process can take the port
    # between choosing it and serving on it.
    with socket.socket() as sock:
        # uvicorn wraps an --fd socket as AF_UNIX, so asyncio does not set TCP_NODELAY on the connections
        # it accepts as it does for a port it binds; they inherit it from the listener (Linux). Without it
        # Nagle holds the response's body behind its headers until the client's delayed ACK: 40 ms.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        bare = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "bench_service:bare_app", "--app-dir",
             str(Path(__file__).resolve().parent), "--fd", str(sock.fileno()), "--http", parser,
             "--loop", loop, "--log-level", "warning"],
            env={**os.environ, BARE_WORK_ENV: str(work_ms)},
            pass_fds=(sock.fileno(),),
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit("the bare app did not start") from None
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}"
    finally:
        bare.terminate()
        bare.wait(timeout=30)


def _memory_mib(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MiB: resident now and its peak (NaN where unknown)."""
    sizes = proc_status_kib(pid)
    rss, peak = (sizes.get(key, float("nan")) / 1024 for key in ("VmRSS", "VmHWM"))
    return rss, peak


def bare_grpc(tuned: bool) -> int:
    """``--bare-grpc``: a grpcio server of the LaserNet proto whose Detect answers a fixed 100-detection
    response at once, with malloc tuned or not: the gRPC floor of ``--malloc-ab``. Prints its port."""
    from concurrent import futures

    import grpc

    from service.allocator import tune_malloc
    from service.protos import detector_pb2, detector_pb2_grpc

    if tuned:
        tune_malloc()
    answer = detector_pb2.DetectResponse(frame_id="bare", status=detector_pb2.FRAME_STATUS_OK)
    for i in range(100):
        answer.detections.add(label="vehicle", score=1.0 / (i + 1), corners=[float(i)] * 8, num_points=40)

    class Bare(detector_pb2_grpc.DetectorServicer):
        def Detect(self, request, context):
            return answer

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=GRPC_OPTIONS)
    detector_pb2_grpc.add_DetectorServicer_to_server(Bare(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()
    return 0


class _BareGrpc:
    """:func:`bare_grpc` in a subprocess; ``.grpc`` is its address (what :func:`grpc_rtts` takes)."""

    def __init__(self, tuned: bool) -> None:
        self.process = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--bare-grpc", "tuned" if tuned else "default"],
            stdout=subprocess.PIPE,
            text=True,
        )
        line = self.process.stdout.readline()  # type: ignore[union-attr]
        if not line.strip().isdigit():
            self.process.kill()
            raise SystemExit("the bare gRPC server did not start")
        self.grpc = f"127.0.0.1:{int(line)}"

    def __enter__(self) -> _BareGrpc:
        return self

    def __exit__(self, *exc: object) -> None:
        self.process.kill()
        self.process.wait()


def malloc_ab(model: Path | None, data: bytes, requests: int, rounds: int) -> int:
    """``--malloc-ab``: the same service with glibc malloc tuned (the default) and with glibc's defaults
    (``LASERNET_MALLOC_TUNING=false``), both servers up, taking turns request block by request block:
    round trip, Detector total and overhead per transport and client, and each server's memory."""
    modes = (("tuned (default)", "true"), ("glibc defaults", "false"))
    clients = _clients()
    transports = [f"REST binary ({client})" for client in clients] + ["gRPC Detect", "bare gRPC echo"]
    rows = {(mode, t): {"rtt": [], "total": []} for mode, _ in modes for t in transports}
    with contextlib.ExitStack() as stack:
        servers, bare = {}, {}
        for mode, value in modes:
            env = {"LASERNET_LOG_LEVEL": "info", "LASERNET_MALLOC_TUNING": value}
            servers[mode] = stack.enter_context(Server(model, env))
            servers[mode].wait_ready()
            bare[mode] = stack.enter_context(_BareGrpc(tuned=value == "true"))
        for _ in range(rounds):
            for mode, _value in modes:
                rtt, _ = grpc_rtts(bare[mode].grpc, data, requests)
                rows[(mode, "bare gRPC echo")]["rtt"] += rtt
                rows[(mode, "bare gRPC echo")]["total"] += [0.0] * len(rtt)
                server = servers[mode]
                for client in clients:
                    rtt, total, _ = _rest_rtts(server.http, data, requests, client=client)
                    rows[(mode, f"REST binary ({client})")]["rtt"] += rtt
                    rows[(mode, f"REST binary ({client})")]["total"] += total
                rtt, total = grpc_rtts(server.grpc, data, requests)
                rows[(mode, "gRPC Detect")]["rtt"] += rtt
                rows[(mode, "gRPC Detect")]["total"] += total
        memory = {mode: _memory_mib(server.process.pid) for mode, server in servers.items()}
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### malloc tuning A/B — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()}, {len(data):,}-byte binary body, model {model or 'shipped'}, client on the same "
        f"machine; both servers up, {rounds} rounds of {requests} requests per server, transport and client, "
        "the servers taking turns; medians over all rounds\n"
    )
    print("| malloc | request | round trip p50 ms | Detector total ms | service overhead ms |")
    print("|---|---|---:|---:|---:|")
    for (mode, transport), row in rows.items():
        overhead = [r - t for r, t in zip(row["rtt"], row["total"], strict=True)]
        print(
            f"| {mode} | {transport} | {statistics.median(row['rtt']):.1f} | "
            f"{statistics.median(row['total']):.1f} | {statistics.median(overhead):.1f} |"
        )
    print("\n| malloc | server RSS after the run MiB | server peak RSS MiB |")
    print("|---|---:|---:|")
    for mode, (rss, hwm) in memory.items():
        print(f"| {mode} | {rss:.0f} | {hwm:.0f} |")
    return 0


def check_served_surround(http: str, asked: bool) -> None:
    """Stop unless the server at ``http`` runs surround detection as asked (by its own account, GET
    /v2/models/lasernet), so that no row is labelled with a setting the server did not run."""
    import httpx

    served = bool(httpx.get(f"{http}/v2/models/lasernet", timeout=10).json().get("surround"))
    if served != asked:
        raise SystemExit(
            f"asked for surround {'on' if asked else 'off'}, the server runs it {'on' if served else 'off'}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="the .onnx to serve (default: the shipped)")
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument("--requests", type=count, default=50, help="unary requests per row")
    parser.add_argument(
        "--rounds", type=count, default=5, help="the unary rows take turns in this many rounds (default 5)"
    )
    parser.add_argument("--stream-seconds", type=float, default=60.0, help="length of the 10 Hz stream")
    parser.add_argument("--streams", default="1,2,4", help="concurrent streams for the throughput rows")
    parser.add_argument("--throughput-seconds", type=float, default=15.0)
    parser.add_argument("--window", type=count, default=2, help="frames outstanding per throughput stream")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 5 requests, 5 s stream, 1 stream")
    parser.add_argument(
        "--surround",
        action="store_true",
        help="serve with surround detection (LASERNET_SURROUND: four turned images a sweep)",
    )
    parser.add_argument(
        "--rest-overhead",
        type=count,
        metavar="ROUNDS",
        default=None,
        help="only the REST overhead per HTTP parser and event loop against a bare route, ROUNDS rounds",
    )
    parser.add_argument(
        "--malloc-ab",
        type=count,
        metavar="ROUNDS",
        default=None,
        help="only REST and gRPC unary latency with glibc malloc tuned and not (LASERNET_MALLOC_TUNING), "
        "ROUNDS rounds",
    )
    parser.add_argument("--bare-grpc", choices=("tuned", "default"), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.bare_grpc is not None:
        return bare_grpc(args.bare_grpc == "tuned")
    if args.quick:
        args.requests, args.stream_seconds, args.streams, args.throughput_seconds = 5, 5.0, "1", 5.0
        args.rounds = 1
    if args.rounds < 1 or args.requests < args.rounds:
        parser.error(f"--rounds must be at least 1 and at most --requests ({args.requests})")
    if not args.sweep.is_file():
        parser.error(f"{args.sweep} is not a file (pass --sweep)")
    data = args.sweep.read_bytes()
    if args.rest_overhead is not None:
        return rest_overhead(args.model, data, args.requests, args.rest_overhead)
    if args.malloc_ab is not None:
        return malloc_ab(args.model, data, args.requests, args.malloc_ab)
    streams = [int(s) for s in args.streams.split(",") if s.strip()]

    import onnxruntime

    from service.cpu import available_cpus

    env = {"LASERNET_LOG_LEVEL": "info", "LASERNET_SURROUND": str(args.surround).lower()}
    with Server(args.model, env) as server:
        server.wait_ready()
        check_served_surround(server.http, args.surround)
        unary = _unary(server, data, args.requests, args.rounds)
        stream = _stream(server, data, 10.0, args.stream_seconds, window=1)
        throughput = [
            (n, _throughput(server, data, n, args.throughput_seconds, args.window)) for n in streams
        ]

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### service latency and throughput — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()} ({platform.machine()}), {available_cpus()} CPUs, "
        f"onnxruntime {onnxruntime.__version__}; "
        f"server `lasernet serve` (model {args.model or 'shipped'}"
        f"{', surround detection on' if args.surround else ''}) and client on the same machine\n"
    )
    print(f"sweep {args.sweep.name}: {len(data) // 16} points\n")
    print(
        "| request | body bytes | p50 ms | p99 ms | Detector total ms (median) "
        "| service overhead ms (median) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for r in unary:
        print(
            f"| {r['name']} | {r['bytes']:,} | {r['p50']:.1f} | {r['p99']:.1f} | {r['detector']:.1f} | "
            f"{r['overhead']:.1f} |"
        )
    per_round = max(1, args.requests // args.rounds)
    print(
        f"\n{per_round * args.rounds} sequential requests per row, in {args.rounds} rounds of {per_round} "
        "(each after one warm-up) in which the rows take turns, the order rotated each round.\n"
    )
    print(f"One 10 Hz StreamDetect stream for {args.stream_seconds:.0f} s:\n")
    print("| frames sent | answered OK | dropped | errors | out of order | p50 ms | p99 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    s = stream
    print(
        f"| {s['sent']:.0f} | {s['ok']:.0f} | {s['dropped']:.0f} | {s['errors']:.0f} | "
        f"{s['out_of_order']:.0f} | {s['p50']:.1f} | {s['p99']:.1f} |"
    )
    print(
        f"\nThroughput: concurrent streams, each with {args.window} frames outstanding, "
        f"{args.throughput_seconds:.0f} s each:\n"
    )
    print("| streams | sweeps/s answered OK | dropped | errors | streams broken | p50 ms | p99 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n, t in throughput:
        print(
            f"| {n} | {t['ok_per_s']:.2f} | {t['dropped']:.0f} | {t['errors']:.0f} | {t['broken']:.0f} | "
            f"{t['p50']:.1f} | {t['p99']:.1f} |"
        )
    print("\np50 and p99 over every OK answer of the row's streams together.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
