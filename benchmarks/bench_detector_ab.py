"""The Detector in several configurations side by side, per-stage medians and peak memory on one real KITTI
sweep: models (``--model``, repeatable) × malloc modes (``--malloc``: ``tuned`` is ``service/allocator.py``,
what ``lasernet serve`` does; ``default`` is glibc's own behaviour) × flip averaging (``--flip-average
off,on``: ``DetectorSettings.flip_average``, the network on the image and its mirror image; its rows say
``[flip-averaged]`` after the model) × surround detection (``--surround off,on``:
``DetectorSettings.surround``, the sweep turned to face each of its four quarters, one batch of four
images; ``[surround]``) × post-processing (``--postprocess-variant "NAME=VALUE ..."``,
repeatable: items as ``LASERNET_POSTPROCESS`` takes them, applied on top of the model's defaults; ``""``
is the defaults; the rows name their items after the model).

mallopt is process-wide, so each configuration runs in its own worker process (this script with
``--worker``); the workers take turns, ``--rounds`` rounds of ``--repeats`` detections each, never two at
once, and every timing is a median over all of a configuration's rounds. Decode (``sweep_from_bytes`` of
the file's bytes, what the servers do with a request body) is timed with the rest, as the service's
Detector total counts it. Beside the timings each model's work on the sweep is counted: the foreground
pixels per class (p_c above the model's threshold: the points mean shift and fusion take, times the
class's K) and the detections returned, the first things to read when post-processing times differ.

Usage: ``python benchmarks/bench_detector_ab.py [--model A.onnx [--model B.onnx]] [--malloc tuned,default]
[--flip-average off,on] [--surround off,on] [--postprocess-variant "" --postprocess-variant
"class_min_scores=[0.4,1,0.9]"] [--sweep F.bin] [--rounds 4] [--repeats 10]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name

if TYPE_CHECKING:  # the workers import nothing heavy before tune_malloc
    import numpy as np

DEFAULT_SWEEP = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "training" / "velodyne" / "000000.bin"
)
STAGES = ("decode", "range_image", "network", "postprocess", "total")
MODES = ("tuned", "default")


def foreground_counts(
    class_probs: np.ndarray, valid: np.ndarray, threshold: float | Sequence[float]
) -> list[int]:
    """Per class, how many pixels post-processing takes as foreground
    (:func:`service.postprocess.foreground_pixels`).

    Args:
        class_probs: float[C+1, H, W], the background first; valid: bool[H, W]; threshold: a probability,
            or one per class.

    Returns:
        C counts, the background's left out.
    """
    from service.postprocess import foreground_pixels  # imported late, as the worker's others

    return [int(pixels.size) for pixels in foreground_pixels(class_probs, valid, threshold)]


def worker(
    mode: str,
    model: Path | None,
    sweep: Path,
    flip_average: bool = False,
    postprocess: Sequence[str] = (),
    surround: bool = False,
) -> int:
    """Detect on request: reads a repeat count per stdin line, answers one JSON line of stage timings."""
    if mode == "tuned":
        from service.allocator import tune_malloc

        tuning = tune_malloc()
        if not tuning.applied:
            raise SystemExit(tuning.describe())
    from service.detector import Detector, DetectorSettings, default_model_path
    from service.sweep import DEFAULT_FIELDS, sweep_from_bytes

    settings = DetectorSettings(
        flip_average=flip_average, postprocess_overrides=tuple(postprocess), surround=surround
    )
    detector = Detector(model if model is not None else default_model_path(), settings=settings)
    data = sweep.read_bytes()

    def once() -> dict[str, float]:
        start = time.perf_counter()
        points = sweep_from_bytes(data, DEFAULT_FIELDS)
        result = detector.detect(points, decode_ms=1e3 * (time.perf_counter() - start))
        t = result.timings
        return {stage: getattr(t, stage) for stage in STAGES}

    for _ in range(3):
        once()
    points = sweep_from_bytes(data, DEFAULT_FIELDS)
    image, outputs = detector.network_outputs(points)
    work = {
        "foreground": foreground_counts(
            outputs[0][0], image.mask > 0, detector.postprocess_config.thresholds
        ),
        # the answer's (with surround, the four quarters'); the foreground is the model's own image
        "detections": len(detector.detect(points).detections),
    }
    print(json.dumps({"ready": True, **work}), flush=True)
    for line in sys.stdin:
        rows = [once() for _ in range(int(line))]
        peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB
        print(json.dumps({"rows": rows, "peak_mib": peak_mib}), flush=True)
    return 0


def _off_on(parser: argparse.ArgumentParser, flag: str, text: str) -> list[str]:
    """A comma-separated list of ``off`` and ``on`` (a configuration dimension); parser.error otherwise."""
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not values or any(v not in ("off", "on") for v in values):
        parser.error(f"{flag} takes off, on, comma-separated; got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument(
        "--model",
        type=Path,
        action="append",
        default=None,
        help="an .onnx (repeatable; default: the shipped)",
    )
    parser.add_argument(
        "--malloc", default="tuned,default", help="malloc modes, comma-separated: tuned, default"
    )
    parser.add_argument(
        "--flip-average", default="off", help="flip averaging, comma-separated: off, on (default off)"
    )
    parser.add_argument(
        "--postprocess-variant",
        action="append",
        default=None,
        metavar='"NAME=VALUE ..."',
        help='post-processing overrides, quoted as in a shell (repeatable; "", the default: the model\'s)',
    )
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument("--rounds", type=count, default=4)
    parser.add_argument("--repeats", type=count, default=10, help="detections per configuration and round")
    parser.add_argument("--worker", choices=MODES, default=None, help=argparse.SUPPRESS)
    parser.add_argument(
        "--surround", default="off", help="surround detection, comma-separated: off, on (default off)"
    )
    parser.add_argument("--worker-flip-average", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-surround", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-postprocess", action="append", default=[], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not args.sweep.is_file():
        parser.error(f"{args.sweep} is not a file (pass --sweep)")
    if args.worker is not None:
        model = args.model[0] if args.model else None
        return worker(
            args.worker,
            model,
            args.sweep,
            args.worker_flip_average,
            args.worker_postprocess,
            args.worker_surround,
        )
    modes = [m.strip() for m in args.malloc.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        parser.error(f"--malloc takes {', '.join(MODES)}, comma-separated; got {args.malloc!r}")
    flips = _off_on(parser, "--flip-average", args.flip_average)
    surrounds = _off_on(parser, "--surround", args.surround)
    variants: list[tuple[str, ...]] = []
    for text in args.postprocess_variant or [""]:
        try:
            variants.append(tuple(shlex.split(text)))
        except ValueError as exc:
            parser.error(f"--postprocess-variant {text!r}: {exc}")
    models: list[Path | None] = list(args.model) if args.model else [None]
    for model in models:
        if model is not None and not model.is_file():
            parser.error(f"{model} is not a file")

    configs = [
        (model, mode, flip == "on", around == "on", variant)
        for model in models
        for mode in modes
        for flip in flips
        for around in surrounds
        for variant in variants
    ]
    # by position, not by configuration: a configuration given twice (an A/A check of the noise) has its own
    # worker (as keys, the second replaced the first, and both rows read one worker: a ratio of 1.000)
    workers: list[subprocess.Popen[str]] = []
    for model, mode, flip, around, variant in configs:
        command = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--sweep",
            str(args.sweep),
            "--worker",
            mode,
        ]
        if model is not None:
            command += ["--model", str(model)]
        if flip:
            command.append("--worker-flip-average")
        if around:
            command.append("--worker-surround")
        command += [f"--worker-postprocess={item}" for item in variant]
        workers.append(subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
    timings: list[dict[str, list[float]]] = [{s: [] for s in STAGES} for _ in configs]
    peak: list[float] = [0.0] * len(configs)
    work: list[dict] = [{} for _ in configs]
    try:
        for config, process in enumerate(workers):
            work[config] = json.loads(process.stdout.readline() or "{}")  # type: ignore[union-attr]
            if work[config].get("ready") is not True:
                raise SystemExit("a worker did not start (see its error above)")
        for _ in range(args.rounds):
            for config, process in enumerate(workers):  # one at a time: they never share the cores
                process.stdin.write(f"{args.repeats}\n")  # type: ignore[union-attr]
                process.stdin.flush()  # type: ignore[union-attr]
                answer = json.loads(process.stdout.readline())  # type: ignore[union-attr]
                for row in answer["rows"]:
                    for stage in STAGES:
                        timings[config][stage].append(row[stage])
                peak[config] = answer["peak_mib"]
    finally:
        for process in workers:
            process.stdin.close()  # type: ignore[union-attr]
            process.wait(timeout=60)

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### Detector A/B — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()}, sweep {args.sweep.name}; {args.rounds} rounds of {args.repeats} detections per "
        "configuration, the configurations taking turns; medians in ms\n"
    )
    print(
        "| model | malloc | "
        + " | ".join(STAGES)
        + " | peak RSS MiB | foreground px per class | detections |"
    )
    print("|---|---|" + "---:|" * (len(STAGES) + 1) + "---|---:|")
    for config, (model, mode, flip, around, variant) in enumerate(configs):
        cells = " | ".join(f"{statistics.median(timings[config][s]):.1f}" for s in STAGES)
        foreground = " / ".join(str(n) for n in work[config]["foreground"])
        name = f"{model or 'shipped'}" + (" [flip-averaged]" if flip else "")
        name += " [surround]" if around else ""
        name += "".join(f" [{item}]" for item in variant)
        print(
            f"| {name} | {mode} | {cells} | {peak[config]:.0f} | {foreground} | "
            f"{work[config]['detections']} |"
        )
    if len(configs) == 2:
        first, second = (statistics.median(timings[c]["total"]) for c in range(2))
        print(f"\ntotal, first / second: {first / second:.3f}")
    elif len(configs) > 2:
        last = statistics.median(timings[-1]["total"])
        print()
        for k in range(1, len(configs)):
            ratio = statistics.median(timings[k - 1]["total"]) / last
            print(f"total, configuration {k} / the last: {ratio:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
