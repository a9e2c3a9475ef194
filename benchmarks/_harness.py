"""What every benchmark script shares: one-core pinning, timed medians, the machine's name and a process's
memory.

The scripts run as ``python benchmarks/bench_*.py`` from any folder: Python puts this folder first on
``sys.path``, so ``import _harness`` finds this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def count(text: str) -> int:
    """An argparse ``type`` for a count of runs, frames, rounds, threads: an integer ≥ 1 (0 ended in a
    traceback: the median of nothing, a division by zero)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def median_ms(fn: Callable[[], object], repeats: int, *, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeats`` runs, after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def medians_taking_turns(
    fns: Sequence[Callable[[], object]], repeats: int, *, warmup: int = 1
) -> list[float]:
    """Median wall time of each of ``fns`` in milliseconds over ``repeats`` runs, the functions taking
    turns run by run (after ``warmup`` untimed runs of each), so that a VM's slow and fast minutes fall
    on all of them and their ratios compare one moment; :func:`median_ms` of each in a row compared as
    many moments as there were functions."""
    for fn in fns:
        for _ in range(warmup):
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            start = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - start)
    return [1e3 * statistics.median(t) for t in times]


def pin_to_one_core() -> str:
    """Pin this process to the first CPU it may use; returns a phrase for the report."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to cpu {cpu}"


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def proc_status_kib(pid: int) -> dict[str, int]:
    """The size fields of ``/proc/PID/status`` in KiB (``VmRSS``, ``VmHWM``, ...); empty once the process
    has exited or where there is no /proc."""
    sizes: dict[str, int] = {}
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return sizes
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        parts = rest.split()
        if len(parts) == 2 and parts[1] == "kB" and parts[0].isdigit():
            sizes[key] = int(parts[0])
    return sizes


def add_model_data_frames(parser: argparse.ArgumentParser, *, frames: int = 200) -> None:
    """``--model`` (repeatable ONNX files, side by side), ``--data`` (sim-val or a KITTI-layout folder) and
    ``--frames`` (the first N), for the scripts that score models on the same frames."""
    parser.add_argument(
        "--model", type=Path, action="append", required=True, help="an ONNX model (repeatable)"
    )
    parser.add_argument(
        "--data", default="sim-val", help="sim-val, sim-dev or a KITTI-layout folder (default sim-val)"
    )
    parser.add_argument("--frames", type=count, default=frames, help=f"the first N frames (default {frames})")


def check_models(parser: argparse.ArgumentParser, models: list[Path], *, needs_sigma: bool = False) -> None:
    """``parser.error`` (one line, exit 2) for a model that is not a file or does not load (a bad file, a
    runtime too old for it), or, with ``needs_sigma``, predicts no σ: before the frames, which may take
    minutes to simulate, and before any report, instead of a traceback part way."""
    from service.detector import Detector, DetectorSettings
    from service.errors import ModelError

    for model in models:
        if not model.is_file():
            parser.error(f"{model} is not a file")
        try:
            detector = Detector(model, settings=DetectorSettings(warmup=False))
        except ModelError as exc:
            parser.error(str(exc))
        if needs_sigma and detector.postprocess_config.mean_only:
            parser.error(f"{model} is a mean-only model (its network predicts no σ): it has no σ to score")


def load_first_frames(
    parser: argparse.ArgumentParser, args: argparse.Namespace, *, needs_sigma: bool = False
) -> list:
    """The first ``args.frames`` frames of ``args.data`` (sim-val is generated once, cached), after the
    checks of :func:`add_model_data_frames`'s arguments and :func:`check_models` (``parser.error`` on a
    bad one)."""
    check_models(parser, args.model, needs_sigma=needs_sigma)
    return labelled_frames(parser, args.data, args.frames)


def labelled_dataset(parser: argparse.ArgumentParser, data: str, frames: int) -> tuple[Any, list[str]]:
    """The dataset of ``data`` (sim-val, sim-dev or a KITTI-layout folder) and the ids of its first
    ``frames`` frames: ``parser.error`` for data that is not there, or whose frames are not each labelled
    (a frame without a label file reads as a scene without objects: its detections false positives), as
    ``lasernet evaluate`` refuses it."""
    from model_export.data.kitti import DatasetError, KittiDataset
    from model_export.kitti_results import check_labelled, evaluation_data

    try:
        dataset = KittiDataset(evaluation_data(data, frames))
        frame_ids = list(dataset.frame_ids[:frames])
        check_labelled(dataset, frame_ids)
    except DatasetError as exc:
        parser.error(f"--data {data}: {exc}")
    return dataset, frame_ids


def labelled_frames(parser: argparse.ArgumentParser, data: str, frames: int) -> list:
    """The frames of :func:`labelled_dataset`, loaded (``parser.error`` for one that does not load)."""
    from model_export.data.kitti import DatasetError

    dataset, frame_ids = labelled_dataset(parser, data, frames)
    try:
        return [dataset.load_frame(i) for i in frame_ids]
    except DatasetError as exc:
        parser.error(f"--data {data}: {exc}")


def frames_header(what: str, frames: int, data: str) -> str:
    """A report's first line: what, over how many frames of which data, machine, CPU, Python, UTC time."""
    now = datetime.datetime.now(datetime.UTC)
    return (
        f"{what} on the first {frames} frames of {data}; {platform.node()}, {cpu_name()}, "
        f"Python {platform.python_version()}, {now:%Y-%m-%d %H:%M} UTC"
    )


def models_on_first_frames(
    argv: list[str] | None,
    description: str,
    what: str,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    *,
    needs_sigma: bool = False,
) -> tuple[argparse.Namespace, list]:
    """The start of a script that scores models side by side: its arguments (``--model`` / ``--data`` /
    ``--frames``, :func:`add_model_data_frames`, and those ``add_arguments`` adds), the frames
    (:func:`load_first_frames`), and the :func:`frames_header` line printed. Returns (args, frames)."""
    parser = argparse.ArgumentParser(description=description)
    add_model_data_frames(parser)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    frames = load_first_frames(parser, args, needs_sigma=needs_sigma)
    print(frames_header(what, len(frames), args.data) + "\n")
    return args, frames


def report_each_model(
    argv: list[str] | None,
    description: str,
    what: str,
    report: Callable[[Path, list], str],
    *,
    needs_sigma: bool = False,
) -> int:
    """The ``main`` of a script that scores models side by side (:func:`models_on_first_frames`), then
    ``report(model, frames)`` of each model in turn, a blank line after each. Returns the exit status (0)."""
    args, frames = models_on_first_frames(argv, description, what, needs_sigma=needs_sigma)
    for model in args.model:
        print(report(model, frames))
        print()
    return 0


def mirrored_sweep(sweep, sensor):
    """``sweep`` mirrored in y (y → −y), carrying the laser ids ``auto`` finds for ``sweep`` itself.

    A KITTI ``.bin`` has no ring field, and its ring-after-ring order, which ``auto`` reads, runs the other
    way round once mirrored (``auto`` would fall back to ``geometry``): with the sweep's own ids the mirrored
    range image is the flip of the sweep's (training's flip), so the row measures the weights alone.
    """
    from service.rings import recover_rings

    ring = sweep.ring
    if ring is None:
        ring, _ = recover_rings(sweep.xyz, sensor=sensor)
    points = sweep.points.copy()
    points[:, 1] = -points[:, 1]
    return dataclasses.replace(sweep, points=points, ring=ring)


def mirrored_back(detections):
    """Detections found on a :func:`mirrored_sweep` (a ``model_export.evaluation.FrameDetections``), mirrored
    back into the sweep's own frame."""
    from service.boxes import mirror_corners

    return dataclasses.replace(detections, corners=mirror_corners(detections.corners))
