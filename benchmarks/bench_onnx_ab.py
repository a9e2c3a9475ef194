"""Network time of several exported ``.onnx`` files side by side: an A/B test for a graph change.

Each model runs on the same range image (a real KITTI sweep's, front 90°, built with the first model's
sensor and image settings), the models taking turns run after run so that the VM's slow and fast
phases fall on all of them alike. Reports the median network time of each and its ratio to the first,
and onnxruntime's per-operator profile of each (the op types taking the most time), so that a change
to the exported graph (``model_export.network``) shows where its time went.

Usage: ``python benchmarks/bench_onnx_ab.py A.onnx B.onnx [...] [--sweep F.bin] [--runs 21] [--threads 2]
[--top 8]``
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name

DEFAULT_SWEEP = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "training" / "velodyne" / "000000.bin"
)


def _session(path: Path, threads: int, profile_dir: str | None = None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    # As the Detector: without it each idle session's pool would busy-wait while the next model runs.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if profile_dir is not None:
        options.enable_profiling = True
        options.profile_file_prefix = os.path.join(profile_dir, path.stem)
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def op_profile(path: Path, image, threads: int, runs: int = 5) -> dict[str, float]:
    """Milliseconds per run by operator type over ``runs`` runs after a warm-up one (onnxruntime's
    profiler; its own overhead included)."""
    from service.model_metadata import INPUT_NAME

    with tempfile.TemporaryDirectory() as tmp:
        session = _session(path, threads, tmp)
        for _ in range(runs + 1):
            session.run(None, {INPUT_NAME: image})
        events = json.loads(Path(session.end_profiling()).read_text())
    return kernel_ms_per_run(events)


def kernel_ms_per_run(events: list[dict]) -> dict[str, float]:
    """Per operator type, the mean kernel milliseconds of the profiled runs but the first (the cold one,
    which the timed loop's warm-up runs leave out too: 56 ms against 35-37 for the runs after it), from
    onnxruntime's profile ``events``; the types by descending time."""
    ends = sorted(e["ts"] + e["dur"] for e in events if e.get("name") == "model_run")
    if len(ends) < 2:
        raise ValueError(f"the profile holds {len(ends)} run(s); a warm-up one and at least one more")
    first_ends = ends[0]
    per_op: collections.Counter[str] = collections.Counter()
    for event in events:
        if (
            event.get("cat") == "Node"
            and event["name"].endswith("_kernel_time")
            and event["ts"] >= first_ends
        ):
            per_op[event["args"]["op_name"]] += event["dur"]
    return {op: us / 1e3 / (len(ends) - 1) for op, us in per_op.most_common()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", type=Path, nargs="+", help="exported .onnx files (the first is the base)")
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument("--runs", type=count, default=21, help="timed runs per model (after 3 warm-up runs)")
    parser.add_argument("--threads", type=count, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--top", type=int, default=8, help="operator types listed per model")
    args = parser.parse_args(argv)
    for path in [*args.models, args.sweep]:
        if not path.is_file():
            parser.error(f"{path} is not a file")

    import onnxruntime

    from service.model_metadata import INPUT_NAME, ModelMetadata
    from service.range_image import build_range_image
    from service.sweep import read_sweep

    sessions = [_session(path, args.threads) for path in args.models]
    metadata = [ModelMetadata.from_props(s.get_modelmeta().custom_metadata_map) for s in sessions]
    image = build_range_image(read_sweep(args.sweep), metadata[0].sensor, metadata[0].image).image[None]
    for session in sessions:
        for _ in range(3):
            session.run(None, {INPUT_NAME: image})
    times: list[list[float]] = [[] for _ in sessions]
    for _ in range(args.runs):
        for i, session in enumerate(sessions):
            start = time.perf_counter()
            session.run(None, {INPUT_NAME: image})
            times[i].append(1e3 * (time.perf_counter() - start))
    medians = [statistics.median(t) for t in times]

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### ONNX A/B — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()} ({platform.machine()}), onnxruntime {onnxruntime.__version__}, "
        f"{args.threads} threads; "
        f"sweep {args.sweep.name}, image {' × '.join(str(d) for d in image.shape[1:])}; "
        f"median of {args.runs} runs each, the models taking turns\n"
    )
    print("| model | name, version, precision | network ms (median) | min ms | ratio to the first |")
    print("|---|---|---:|---:|---:|")
    for path, meta, t, median in zip(args.models, metadata, times, medians, strict=True):
        print(
            f"| {path} | {meta.model_name} {meta.model_version} {meta.precision} | {median:.1f} | "
            f"{min(t):.1f} | {median / medians[0]:.2f} |"
        )
    print(
        f"\nonnxruntime's profile (ms per run by operator type, the top {args.top}; "
        "profiling adds overhead):\n"
    )
    for path in args.models:
        ops = op_profile(path, image, args.threads)
        top = ", ".join(f"{op} {ms:.1f}" for op, ms in list(ops.items())[: args.top])
        print(f"- {path}: total {sum(ops.values()):.1f}: {top}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
