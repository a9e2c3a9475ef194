"""Soak: a real ``lasernet serve`` under steady mixed traffic for a bounded time, loopback only.

Starts ``lasernet serve`` in a subprocess (``--model``, default the shipped model) on free loopback ports
and, for ``--minutes`` (default 10) after a ``--warmup-s`` warm-up of the same traffic, sends:

- ``--streams`` (default 2) concurrent gRPC ``StreamDetect`` streams, each paced at ``--rate-hz``
  (default 10 Hz, a LiDAR's rate) on a fixed schedule, one real KITTI sweep per frame;
- REST ``POST /v1/detect`` of the same sweep every ``--rest-interval-s`` (default 0.5 s; the next request
  waits for the previous answer, so a slow server is not flooded).

Measured: the server's RSS (``VmRSS`` of ``/proc/PID/status``, sampled every second) at the start of the
measured window (after warm-up), at its end and its maximum, with a least-squares slope; per transport
the frames sent, answered OK, DROPPED (the server's drop-oldest stream policy answers a frame DROPPED
when the CPU cannot keep up, by design: counted apart from errors) and errors (any other status, an
RPC error, a transport error, an answer out of order), p50 / p99 latency of the OK answers (send →
answer); after the traffic stops, the server's open streams and in-flight detections (from ``/metrics``),
then the exit status of ``lasernet serve`` after SIGTERM.

Exit status 0 when there were no errors, the server exited 0 and (with ``--max-rss-growth-mib``) the RSS
grew less than that; else 1. ``--json PATH`` also writes the figures as JSON.

Usage: ``python benchmarks/bench_soak.py [--minutes 10] [--streams 2] [--model M.onnx] [--sweep F.bin]
[--json out.json] [--max-rss-growth-mib 64]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from _harness import cpu_name, proc_status_kib
from bench_service import DEFAULT_SWEEP, GRPC_OPTIONS, ROOT, Server, percentile

DEFAULT_MODEL = ROOT / "models" / "lasernet.onnx"
_MiB = 1024.0


@dataclass
class Traffic:
    """What one transport saw during a phase."""

    sent: int = 0
    ok: int = 0
    dropped: int = 0
    errors: int = 0
    latency_ms: list[float] = field(default_factory=list)
    error_examples: list[str] = field(default_factory=list)

    def error(self, what: str, count: int = 1) -> None:
        self.errors += count
        if len(self.error_examples) < 5:
            self.error_examples.append(what[:300])

    def merge(self, other: Traffic) -> None:
        self.sent += other.sent
        self.ok += other.ok
        self.dropped += other.dropped
        self.errors += other.errors
        self.latency_ms += other.latency_ms
        self.error_examples += other.error_examples[: 5 - len(self.error_examples)]

    def summary(self) -> dict[str, object]:
        return {
            "sent": self.sent,
            "ok": self.ok,
            "dropped": self.dropped,
            "drop_rate": self.dropped / self.sent if self.sent else 0.0,
            "errors": self.errors,
            "p50_ms": statistics.median(self.latency_ms) if self.latency_ms else float("nan"),
            "p99_ms": percentile(self.latency_ms, 99),
            "error_examples": self.error_examples,
        }


def rss_kib(pid: int) -> int | None:
    """The resident set size of process ``pid`` in KiB (``VmRSS``), None once it has exited."""
    return proc_status_kib(pid).get("VmRSS")


class RssSampler:
    """Samples a process's RSS every ``interval_s`` seconds in a thread: ``(monotonic time, KiB)``."""

    def __init__(self, pid: int, interval_s: float = 1.0) -> None:
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            value = rss_kib(self.pid)
            if value is not None:
                self.samples.append((time.monotonic(), value))
            self._stop.wait(self.interval_s)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def window(self, start: float, end: float) -> list[tuple[float, int]]:
        return [(t, v) for t, v in self.samples if start <= t <= end]


def _every(samples: list[tuple[float, int]], start: float, period_s: float) -> list[tuple[float, float]]:
    """The first sample of each ``period_s`` after ``start`` as (minutes since start, MiB)."""
    picked: list[tuple[float, float]] = []
    for t, v in samples:
        if len(picked) <= (t - start) // period_s:
            picked.append((round((t - start) / 60.0, 2), round(v / _MiB, 1)))
    return picked


def _slope_mib_per_min(samples: list[tuple[float, int]]) -> float:
    if len(samples) < 2:
        return float("nan")
    ts = [t for t, _ in samples]
    vs = [v / _MiB for _, v in samples]
    mt, mv = statistics.fmean(ts), statistics.fmean(vs)
    var = sum((t - mt) ** 2 for t in ts)
    if var == 0:
        return float("nan")
    return 60.0 * sum((t - mt) * (v - mv) for t, v in zip(ts, vs, strict=True)) / var


def _stream(target: str, data: bytes, rate_hz: float, stop_at: float, out: Traffic) -> None:
    """One StreamDetect stream on its own channel, paced at ``rate_hz`` until ``stop_at`` (monotonic)."""
    import grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    sent: dict[str, float] = {}

    def requests() -> Iterator[detector_pb2.DetectRequest]:
        start = time.monotonic()
        i = 0
        while True:
            due = start + i / rate_hz  # a schedule, so that waiting on gRPC does not slow the rate
            if due >= stop_at:
                return
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            frame = str(i)
            sent[frame] = time.perf_counter()
            out.sent += 1
            yield detector_pb2.DetectRequest(frame_id=frame, timestamp_ns=time.time_ns(), points=data)
            i += 1

    expected = 0
    try:
        with grpc.insecure_channel(target, options=GRPC_OPTIONS) as channel:
            stub = detector_pb2_grpc.DetectorStub(channel)
            for answer in stub.StreamDetect(requests(), timeout=stop_at - time.monotonic() + 120):
                arrived = time.perf_counter()
                if answer.frame_id != str(expected):
                    out.error(f"stream answer out of order: {answer.frame_id!r}, expected {expected}")
                expected = int(answer.frame_id) + 1 if answer.frame_id.isdigit() else expected + 1
                if answer.status == detector_pb2.FRAME_STATUS_OK:
                    out.ok += 1
                    out.latency_ms.append(1e3 * (arrived - sent[answer.frame_id]))
                elif answer.status == detector_pb2.FRAME_STATUS_DROPPED:
                    out.dropped += 1
                else:
                    name = detector_pb2.FrameStatus.Name(answer.status)
                    out.error(f"frame {answer.frame_id}: {name}: {answer.message}")
    except grpc.RpcError as exc:
        out.error(f"stream ended: {exc.code().name}: {exc.details()}")  # type: ignore[attr-defined]
    missing = out.sent - expected
    if missing > 0:
        out.error(f"{missing} frames of the stream were never answered", count=missing)


def _rest(base: str, data: bytes, interval_s: float, stop_at: float, out: Traffic) -> None:
    """``POST /v1/detect`` every ``interval_s`` (the next waits for the answer) until ``stop_at``."""
    import httpx

    headers = {"content-type": "application/octet-stream"}
    with httpx.Client(base_url=base, timeout=60) as client:
        due = time.monotonic()
        while due < stop_at:
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            out.sent += 1
            start = time.perf_counter()
            try:
                response = client.post("/v1/detect", content=data, headers=headers)
            except httpx.HTTPError as exc:
                out.error(f"REST {type(exc).__name__}: {exc}")
            else:
                if response.status_code == 200:
                    out.ok += 1
                    out.latency_ms.append(1e3 * (time.perf_counter() - start))
                else:
                    out.error(f"REST {response.status_code}: {response.text[:200]}")
            due = max(due + interval_s, time.monotonic())


def run_traffic(
    server: Server, data: bytes, *, seconds: float, streams: int, rate_hz: float, rest_interval_s: float
) -> tuple[Traffic, Traffic]:
    """Both kinds of traffic at once for ``seconds``; returns (gRPC streams, REST)."""
    stop_at = time.monotonic() + seconds
    grpc_parts = [Traffic() for _ in range(streams)]
    rest = Traffic()
    threads = [
        threading.Thread(target=_stream, args=(server.grpc, data, rate_hz, stop_at, part), daemon=True)
        for part in grpc_parts
    ]
    threads.append(
        threading.Thread(target=_rest, args=(server.http, data, rest_interval_s, stop_at, rest), daemon=True)
    )
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    total = Traffic()
    for part in grpc_parts:
        total.merge(part)
    return total, rest


def _server_gauges(base: str) -> dict[str, float]:
    import httpx

    text = httpx.get(f"{base}/metrics", timeout=10).text
    gauges = {}
    for line in text.splitlines():
        name, _, value = line.partition(" ")
        if name in ("lasernet_open_streams", "lasernet_in_flight_requests"):
            gauges[name] = float(value)
    return gauges


def soak(
    *,
    model: Path,
    sweep: Path,
    minutes: float,
    warmup_s: float,
    streams: int,
    rate_hz: float,
    rest_interval_s: float,
    env: dict[str, str] | None = None,
) -> dict[str, object]:
    """Run the soak (module docstring) and return its figures."""
    data = sweep.read_bytes()
    with Server(model, {"LASERNET_LOG_LEVEL": "info", **(env or {})}) as server:
        server.wait_ready()
        sampler = RssSampler(server.process.pid)
        sampler.start()
        traffic = {"seconds": minutes * 60.0, "streams": streams, "rate_hz": rate_hz}
        warm_grpc, warm_rest = run_traffic(
            server, data, **{**traffic, "seconds": warmup_s}, rest_interval_s=rest_interval_s
        )
        start = time.monotonic()
        start_rss = rss_kib(server.process.pid) or 0
        grpc_traffic, rest_traffic = run_traffic(server, data, **traffic, rest_interval_s=rest_interval_s)
        end = time.monotonic()
        end_rss = rss_kib(server.process.pid) or 0
        sampler.stop()
        time.sleep(0.5)  # the server notices the closed streams
        gauges = _server_gauges(server.http)
    window = sampler.window(start, end) or [(end, end_rss)]
    return {
        "model": str(model),
        "sweep": sweep.name,
        "points": len(data) // 16,
        "minutes": minutes,
        "warmup_s": warmup_s,
        "streams": streams,
        "rate_hz": rate_hz,
        "rest_interval_s": rest_interval_s,
        "rss_start_mib": start_rss / _MiB,
        "rss_end_mib": end_rss / _MiB,
        "rss_max_mib": max(max(v for _, v in window), start_rss, end_rss) / _MiB,
        "rss_slope_mib_per_min": _slope_mib_per_min(window),
        "rss_samples": len(window),
        # Every 30 s of the window as (minutes from its start, MiB): a plateau and a trend look different.
        "rss_series": _every(window, start, 30.0),
        "warmup_errors": warm_grpc.errors + warm_rest.errors,
        "grpc": grpc_traffic.summary(),
        "rest": rest_traffic.summary(),
        "open_streams_after": gauges.get("lasernet_open_streams"),
        "in_flight_after": gauges.get("lasernet_in_flight_requests"),
        "exit_status": server.process.returncode,
    }


def _print_report(r: dict[str, object]) -> None:
    import onnxruntime

    from service.cpu import available_cpus

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### soak — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()} ({platform.machine()}), {available_cpus()} CPUs, "
        f"onnxruntime {onnxruntime.__version__};"
        f" `lasernet serve` (model {Path(str(r['model'])).name}) and the clients on the same machine, "
        "loopback\n"
    )
    print(
        f"{r['minutes']:g} min after {r['warmup_s']:g} s of warm-up: {r['streams']} gRPC streams at "
        f"{r['rate_hz']:g} Hz + REST every {r['rest_interval_s']:g} s; sweep {r['sweep']} "
        f"({r['points']:,} points) each time\n"
    )
    print("| transport | sent | answered OK | dropped (rate) | errors | p50 ms | p99 ms |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, key in (("gRPC StreamDetect", "grpc"), ("REST POST /v1/detect", "rest")):
        t = r[key]
        assert isinstance(t, dict)
        print(
            f"| {name} | {t['sent']} | {t['ok']} | {t['dropped']} ({100 * t['drop_rate']:.1f} %) | "
            f"{t['errors']} | {t['p50_ms']:.1f} | {t['p99_ms']:.1f} |"
        )
    print("\n| server RSS | MiB |")
    print("|---|---:|")
    print(f"| at start (after warm-up) | {r['rss_start_mib']:.1f} |")
    print(f"| at end | {r['rss_end_mib']:.1f} |")
    print(f"| max | {r['rss_max_mib']:.1f} |")
    print(f"| slope (least squares, {r['rss_samples']} samples) | {r['rss_slope_mib_per_min']:+.2f} / min |")
    series = r.get("rss_series") or []
    assert isinstance(series, list)
    print("\nRSS every 30 s of the window (minute:MiB):\n")
    print("```\n" + " ".join(f"{minute:.1f}:{mib:.0f}" for minute, mib in series) + "\n```")
    print(
        f"\nAfter the traffic: open streams {r['open_streams_after']:g}, in-flight detections "
        f"{r['in_flight_after']:g}; errors during warm-up {r['warmup_errors']}; `lasernet serve` exit "
        f"status after SIGTERM {r['exit_status']}."
    )
    for key in ("grpc", "rest"):
        t = r[key]
        assert isinstance(t, dict)
        for example in t["error_examples"]:
            print(f"- {key} error: {example}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the measured window")
    parser.add_argument(
        "--warmup-s",
        type=float,
        default=60.0,
        help="traffic before the window (not counted; RSS reaches its plateau in about a minute)",
    )
    parser.add_argument("--streams", type=int, default=2, help="concurrent 10 Hz gRPC streams")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="frames per second per stream")
    parser.add_argument("--rest-interval-s", type=float, default=0.5, help="seconds between REST requests")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="the .onnx to serve")
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument(
        "--max-rss-growth-mib", type=float, default=None, help="fail when RSS grows more than this"
    )
    args = parser.parse_args(argv)
    if not args.sweep.is_file():
        parser.error(f"{args.sweep} is not a file (pass --sweep)")
    if not args.model.is_file():
        parser.error(f"{args.model} is not a file (pass --model)")
    if args.minutes <= 0 or args.streams < 0 or args.rate_hz <= 0 or args.rest_interval_s <= 0:
        parser.error("--minutes, --rate-hz and --rest-interval-s must be > 0, --streams >= 0")
    if args.json is not None and not args.json.parent.is_dir():  # found after the whole soak, as a traceback
        parser.error(f"--json {args.json}: the folder {args.json.parent} does not exist")

    result = soak(
        model=args.model,
        sweep=args.sweep,
        minutes=args.minutes,
        warmup_s=args.warmup_s,
        streams=args.streams,
        rate_hz=args.rate_hz,
        rest_interval_s=args.rest_interval_s,
    )
    growth = float(result["rss_end_mib"]) - float(result["rss_start_mib"])  # type: ignore[arg-type]
    result["rss_growth_mib"] = growth
    _print_report(result)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=float) + "\n")
    errors = result["grpc"]["errors"] + result["rest"]["errors"]  # type: ignore[index]
    failed = errors or result["exit_status"] != 0
    if args.max_rss_growth_mib is not None and growth > args.max_rss_growth_mib:
        print(f"\nRSS grew {growth:.1f} MiB, more than --max-rss-growth-mib={args.max_rss_growth_mib:g}")
        failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
