"""Memory of decoding a JSON request body: what ``json.loads`` alone takes, against the service's decode.

``json.loads`` builds a Python object for every array and number of a body before the service can count
its points, so a hostile body can take many times its size in memory inside a detection slot. The service
counts braces, brackets, commas and colons against ``max_points`` first
(``service.engine._check_json_counts``).
For each body this script gives the peak memory ``tracemalloc`` traces while (a) ``json.loads`` alone
parses it (the service's path before that check) and (b) ``DetectionEngine.decode`` decodes it or refuses
it, as a multiple of the body's size; and the median time of the counts against json.loads's.

Bodies: a real KITTI sweep written by ``json.dumps`` at full float precision and rounded to 3 decimals
(what clients send), and five hostile ones of ``--hostile-mib`` MiB: empty arrays ``[],[],...``,
rows of four zeros, one row of floats ``1e0,1e0,...``, nested objects ``{"":{"":{"":{}}}},...``; unknown keys
``"1":0,"2":0,...``, as many as the commas let through (five a point) within that size; and
the largest body the counts let through,
``max_points`` rows of five short floats.

Usage: ``python benchmarks/json_memory.py --kitti-bin ../shared/data/kitti/training/velodyne/000000.bin
[--hostile-mib 2] [--max-points 300000]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import tracemalloc
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import cpu_name, median_ms

from service.engine import DetectionEngine, _check_json_counts
from service.errors import InvalidSweepError, LaserNetError
from service.settings import ServiceSettings
from service.sweep import DEFAULT_MAX_POINTS, read_sweep


def traced_peak(fn: Callable[[], object]) -> tuple[int, str]:
    """(peak bytes tracemalloc traced while ``fn()`` ran, "decoded" or the refusal's message)."""
    tracemalloc.start()
    try:
        try:
            fn()
            outcome = "decoded"
        except LaserNetError as exc:
            outcome = f"refused: {exc}"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, outcome


def bodies(points: np.ndarray | None, hostile_bytes: int, max_points: int) -> dict[str, bytes]:
    """The benchmark's bodies by name (the KITTI ones only when ``points``: float32[N, 4] is given)."""
    out: dict[str, bytes] = {}
    if points is not None:
        exact = points.astype(np.float64)
        out["KITTI sweep, full precision"] = json.dumps({"points": exact.tolist()}).encode()
        out["KITTI sweep, 3 decimals"] = json.dumps({"points": np.round(exact, 3).tolist()}).encode()
    for name, head, unit, tail in (
        ("empty arrays", b'{"points": [', b"[],", b"[]]}"),
        ("rows of four zeros", b'{"points": [', b"[0,0,0,0],", b"[0,0,0,0]]}"),
        ("one row of floats", b'{"points": [[', b"1e0,", b"1e0]]}"),
        # no bracket and one comma an item: refused by the count of braces alone
        ("nested objects", b'{"points": [', b'{"":{"":{"":{}}}},', b"{}]}"),
    ):
        # at most hostile_bytes in all, so a body of max_body_bytes is still read
        repeats = max(0, (hostile_bytes - len(head) - len(tail)) // len(unit))
        out[name] = head + unit * repeats + tail
    # a comma and a colon a key, distinct keys (a repeated one replaces the last), as many as the commas
    # let through (5 a point): refused by the colons
    keys, size = [b'{"points": [[0,0,0,0]]'], 23
    while len(keys) <= 5 * max_points and size + len(b',"%x":0' % len(keys)) + 1 <= hostile_bytes:
        keys.append(b',"%x":0' % len(keys))
        size += len(keys[-1])
    out["unknown keys"] = b"".join(keys) + b"}"
    # the most that passes the counts: max_points rows of 5 short floats (a legal sweep, if a dull one)
    out["max_points rows of five floats"] = (
        b'{"points": [' + b"[1e0,1e0,1e0,1e0,1e0]," * (max_points - 1) + b"[1e0,1e0,1e0,1e0,1e0]]}"
    )
    return out


def measure(engine: DetectionEngine, named: dict[str, bytes], repeats: int = 5) -> list[dict[str, object]]:
    rows = []
    for name, body in named.items():
        loads_peak, _ = traced_peak(lambda b=body: json.loads(b.decode("utf-8")))
        decode_peak, outcome = traced_peak(lambda b=body: engine.decode(b, media_type="application/json"))
        # the time the counts add, against json.loads's own (untraced: tracemalloc slows both)
        count_ms = median_ms(lambda b=body: _count(b, engine.settings.max_points), repeats)
        loads_ms = median_ms(lambda b=body: json.loads(b.decode("utf-8")), repeats)
        rows.append(
            {"body": name, "bytes": len(body), "loads": loads_peak, "decode": decode_peak, "outcome": outcome,
             "count_ms": count_ms, "loads_ms": loads_ms}
        )  # fmt: skip
    return rows


def _count(body: bytes, max_points: int) -> None:
    try:
        _check_json_counts(body, max_points)
    except InvalidSweepError:
        pass


def table(rows: Sequence[dict[str, object]]) -> str:
    lines = [
        "| body | size MiB | json.loads alone: peak MiB (× size) | the service's decode: peak MiB (× size) "
        "| the counts ms | json.loads ms | outcome |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    mib = 1 << 20
    for r in rows:
        size = int(r["bytes"])  # type: ignore[arg-type]
        loads, decode = int(r["loads"]), int(r["decode"])  # type: ignore[arg-type]
        outcome = str(r["outcome"])
        short = outcome if len(outcome) <= 70 else outcome[:67] + "..."
        lines.append(
            f"| {r['body']} | {size / mib:.2f} | {loads / mib:.1f} ({loads / size:.1f}×) | "
            f"{decode / mib:.1f} ({decode / size:.1f}×) | {float(r['count_ms']):.1f} | "  # type: ignore[arg-type]
            f"{float(r['loads_ms']):.0f} | {short} |"  # type: ignore[arg-type]
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti-bin", type=Path, help="a KITTI velodyne .bin for the realistic bodies")
    parser.add_argument("--hostile-mib", type=float, default=2.0, help="size of each hostile body, MiB")
    parser.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, help="the service's max_points")
    args = parser.parse_args(argv)
    if args.hostile_mib <= 0:
        parser.error("--hostile-mib must be positive")
    if args.max_points < 1:
        parser.error("--max-points must be at least 1")
    points = None
    if args.kitti_bin is not None:
        try:
            points = read_sweep(args.kitti_bin).points
        except (OSError, LaserNetError) as exc:
            parser.error(f"--kitti-bin {args.kitti_bin}: {exc}")
    # decode only: no model is loaded, so this measures the body's parsing and checks alone
    engine = DetectionEngine(ServiceSettings(max_points=args.max_points))
    rows = measure(engine, bodies(points, int(args.hostile_mib * (1 << 20)), engine.settings.max_points))
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"### JSON body memory — {platform.node() or 'this machine'}, {cpu_name()}, Python "
        f"{platform.python_version()}, {now}"
    )
    print(f"max_points {engine.settings.max_points}, max_body_bytes {engine.settings.max_body_bytes}\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
