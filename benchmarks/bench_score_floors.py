"""What per-class score floors save a client: answer bytes and round trip, against a real ``lasernet serve``.

Starts ``lasernet serve`` (``--model``, default the shipped model) on loopback and sends the same real KITTI
sweep as unary gRPC ``Detect`` calls and REST binary POSTs, with and without the request's floors
(``--min-scores``, ``CLASS:SCORE,...``: gRPC ``DetectRequest.min_scores``, REST ``?min_scores=``), the two
taking turns call by call so that the VM's slow minutes fall on both. Per transport and setting: the median
round trip, the median of the server's own Detector total (``timings.total_ms``), the answer's size (protobuf
bytes; JSON bytes) and its detections. The floors run in the server's post-processing (candidates below them
never enter NMS), so the round trip saves post-processing, serialisation and transfer.

Usage: ``python benchmarks/bench_score_floors.py [--min-scores vehicle:0.3954,pedestrian:0.9878,bike:0.9404]
[--requests 30] [--model M.onnx] [--sweep F.bin]``
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name
from bench_service import DEFAULT_SWEEP, GRPC_OPTIONS, Server

from service.postprocess import parse_score_floors

#: The shipped 8-bit model's best-F1 floors on sim-dev (models/README.md "Score thresholds").
DEFAULT_FLOORS = "vehicle:0.3954,pedestrian:0.9878,bike:0.9404"


def measure(server: Server, data: bytes, floors: dict[str, float], requests: int) -> list[dict[str, object]]:
    """``requests`` calls per (transport, setting) after one warm-up each, settings alternating: one row per
    (transport, setting) with the median round trip and server total (ms), the answer's bytes and
    detections."""
    import grpc
    import httpx

    from service.protos import detector_pb2, detector_pb2_grpc

    settings = (("none", {}), ("request floors", floors))
    samples: dict[tuple[str, str], dict[str, list[float]]] = {}
    with (
        grpc.insecure_channel(server.grpc, options=GRPC_OPTIONS) as channel,
        httpx.Client(base_url=server.http, timeout=60) as client,
    ):
        stub = detector_pb2_grpc.DetectorStub(channel)
        query = ",".join(f"{name}:{value!r}" for name, value in floors.items())

        def grpc_call(asked: dict[str, float]) -> tuple[float, float, int, int]:
            request = detector_pb2.DetectRequest(frame_id="bench", points=data, min_scores=asked)
            t = time.perf_counter()
            try:
                answer = stub.Detect(request, timeout=60)
            except grpc.RpcError as exc:  # as REST's refusal below: one line (a floor for no class, say)
                raise SystemExit(f"gRPC answered {exc.code().name}: {exc.details()}") from None
            rtt = 1e3 * (time.perf_counter() - t)
            return rtt, answer.timings.total_ms, answer.ByteSize(), len(answer.detections)

        def rest_call(asked: dict[str, float]) -> tuple[float, float, int, int]:
            params = {"min_scores": query} if asked else {}
            headers = {"content-type": "application/octet-stream"}
            t = time.perf_counter()
            answer = client.post("/v1/detect", content=data, headers=headers, params=params)
            rtt = 1e3 * (time.perf_counter() - t)
            if answer.status_code != 200:
                raise SystemExit(f"REST answered {answer.status_code}: {answer.text}")
            body = answer.json()
            return rtt, body["timings"]["total_ms"], len(answer.content), len(body["detections"])

        for transport, call in (("gRPC Detect", grpc_call), ("REST, binary body", rest_call)):
            for _, asked in settings:
                call(asked)  # warm-up
            for _ in range(requests):
                for name, asked in settings:
                    rtt, total, size, found = call(asked)
                    cell = samples.setdefault(
                        (transport, name), {"rtt": [], "total": [], "bytes": [], "n": []}
                    )
                    cell["rtt"].append(rtt)
                    cell["total"].append(total)
                    cell["bytes"].append(size)
                    cell["n"].append(found)
    return [
        {
            "transport": transport,
            "setting": name,
            "rtt_ms": statistics.median(cell["rtt"]),
            "server_total_ms": statistics.median(cell["total"]),
            "bytes": int(statistics.median(cell["bytes"])),
            "detections": int(statistics.median(cell["n"])),
        }
        for (transport, name), cell in samples.items()
    ]


def table(rows: Sequence[dict[str, object]]) -> str:
    lines = [
        "| transport | floors | round trip ms (median) | server total ms (median) | answer bytes "
        "| detections |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['transport']} | {r['setting']} | {r['rtt_ms']:.1f} | {r['server_total_ms']:.1f} "
            f"| {r['bytes']} | {r['detections']} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="the .onnx to serve (default: the shipped)")
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument("--requests", type=count, default=30, help="calls per transport and setting")
    parser.add_argument(
        "--min-scores", default=DEFAULT_FLOORS, metavar="CLASS:SCORE,...", help="the request's floors"
    )
    args = parser.parse_args(argv)
    try:
        floors = parse_score_floors(args.min_scores)
    except ValueError as exc:
        parser.error(f"--min-scores: {exc}")
    if not floors:
        parser.error("--min-scores names no floor: there is nothing to compare")
    if not args.sweep.is_file():
        parser.error(f"--sweep {args.sweep} not found (a KITTI velodyne .bin)")
    data = args.sweep.read_bytes()
    with Server(args.model, {}, inherit_settings=False) as server:
        server.wait_ready()
        rows = measure(server, data, floors, args.requests)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### score floors on the wire — {platform.node()}, {cpu_name()}, {stamp}\n")
    print(
        f"{args.sweep.name}; {args.requests} calls per transport and setting, the settings taking turns; "
        f"request floors {args.min_scores}\n"
    )
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
