"""``lasernet detect``: run the detector on one sweep file and print (or write) the detections as JSON."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from service.cli_args import add_detector_options, add_max_points_option, add_sweep_options
from service.errors import InvalidSweepError, LaserNetError, SensorModelError
from service.files import check_output_file, replacing

__all__ = ["add_detect_command"]


def add_detect_command(sub: argparse._SubParsersAction) -> None:
    from service.range_image import FOVS
    from service.rings import RING_METHODS

    p = sub.add_parser(
        "detect",
        help="detect objects in a sweep with an ONNX LaserNet model; print them as JSON",
        description=(
            "Detect the objects of one sweep (.bin, .npy, .pcd) and print the detections, the model and the "
            "timings as JSON. The model defaults to $LASERNET_MODEL, then the packaged model, then the "
            "repository's models/lasernet.onnx."
        ),
    )
    p.add_argument("sweep", metavar="SWEEP", help="a sweep file (.bin, .npy, .pcd)")
    p.add_argument("--model", metavar="MODEL.onnx", default=None, help="the model (default: see above)")
    p.add_argument("--json", metavar="OUT", default=None, help="also write the JSON to this file")
    p.add_argument("--png", metavar="OUT", default=None, help="write a top view picture (.png)")
    p.add_argument(
        "--fov",
        choices=FOVS,
        default=None,
        help="the field of view to detect in, checked against the model: front, or full for a 360° model "
        "or with --surround (default: what the model sees)",
    )
    p.add_argument("--ring", choices=RING_METHODS, default="auto", help="how to get laser ids (default auto)")
    p.add_argument(
        "--threads", type=int, default=None, metavar="N", help="onnxruntime threads (default: all CPUs)"
    )
    add_detector_options(p)
    add_sweep_options(p)
    add_max_points_option(p)
    p.add_argument(
        "--top",
        type=int,
        default=50,
        metavar="N",
        help="print (and draw) the N most likely detections (default 50; 0: all)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=0.0,
        metavar="S",
        help="only detections with score ≥ S (1/m; default 0): every class's score floor, raised to S "
        "(the answer's model.min_scores names the floors applied)",
    )
    p.set_defaults(handler=_cmd_detect)


def _cmd_detect(args: argparse.Namespace) -> int:
    from service.cli import read_sweep_file
    from service.cpu import MAX_THREADS
    from service.detector import Detector, DetectorSettings, default_model_path

    if args.top < 0:
        raise LaserNetError(f"--top must be ≥ 0, got {args.top}")
    if not (math.isfinite(args.min_score) and args.min_score >= 0):
        # as replay's --min-scores and REST's min_scores refuse it (a negative floor was no floor, silently)
        raise LaserNetError(f"--min-score must be a finite score ≥ 0 (1/m), got {args.min_score}")
    if args.threads is not None and not 1 <= args.threads <= MAX_THREADS:
        raise LaserNetError(f"--threads must be in [1, {MAX_THREADS}], got {args.threads}")
    if args.png is not None and Path(args.png).suffix.lower() != ".png":
        raise LaserNetError(f"--png must end in .png, got {Path(args.png).name!r}")
    sweep_path = Path(args.sweep)
    model_path = Path(args.model) if args.model is not None else default_model_path()
    # Every output checked before any work: a failure writes none of them (no --json beside a failed --png)
    outputs = [
        (flag, value) for flag, value in (("--json", args.json), ("--png", args.png)) if value is not None
    ]
    for flag, value in outputs:
        check_output_file(value, flag, inputs=(sweep_path, model_path))
    if len(outputs) == 2 and Path(args.json).resolve() == Path(args.png).resolve():
        raise LaserNetError("--json and --png name the same file")
    # Read before the model loads: a missing or empty sweep file costs no model load.
    start = time.perf_counter()
    sweep = read_sweep_file(
        sweep_path, intensity_scale=args.intensity_scale, max_points=args.max_points, fields=args.fields
    )
    decode_ms = 1e3 * (time.perf_counter() - start)
    settings = DetectorSettings(
        intra_op_threads=args.threads,
        flip_average=args.flip_average,
        postprocess_overrides=tuple(args.postprocess),
        surround=args.surround,
    )
    detector = Detector(model_path, settings=settings)
    if args.fov is not None and args.fov != detector.view:
        fov = detector.metadata.image.fov
        exported = f"the model {model_path} was exported for the {fov!r} field of view"
        if args.surround:  # a front model all around; --fov front asks for the front alone
            remedy = "--surround detects all around: leave it out to detect in the front alone"
        elif args.fov == "full":
            remedy = "detect all around with this model: --surround, or export another model"
        else:
            remedy = "export another model for this one"
        raise LaserNetError(f"--fov {args.fov}: {exported}; {remedy}")
    try:
        # --min-score as every class's score floor, so the answer's model.min_scores says it was applied
        floors = (
            {name: args.min_score for name in detector.metadata.class_names} if args.min_score > 0 else None
        )
        result = detector.detect(sweep, ring_method=args.ring, decode_ms=decode_ms, min_scores=floors)
    except (InvalidSweepError, SensorModelError) as exc:  # the sensor's: ring ids beyond its lasers
        if str(sweep_path) in str(exc):
            raise
        raise type(exc)(f"{sweep_path}: {exc}") from None
    document = {
        "sweep": str(sweep_path),
        "model": {"path": str(model_path), **detector.answer_model(result.score_floors)},
        **result.to_dict(),
    }
    # Detections come sorted by score; a weakly trained model keeps hundreds of unlikely boxes
    # (soft NMS removes none), which nobody wants to read: show the most likely ones.
    shown = result.detections[: args.top] if args.top else result.detections
    document["detections"] = [d.to_dict() for d in shown]
    document["detections_total"] = len(result.detections)
    text = json.dumps(document, indent=1, allow_nan=False)
    picture = None
    if args.png is not None:  # rendered before anything is written
        from service.topview import render_topview, view_region

        x_range, y_range = view_region(detector.view)
        picture = render_topview(sweep.points, shown, x_range=x_range, y_range=y_range)
    # Each file whole or not at all (a full disk, Ctrl-C)
    if args.json is not None:
        with replacing(args.json) as temporary:
            temporary.write_text(text + "\n", encoding="utf-8")
    if picture is not None:
        with replacing(args.png) as temporary:
            temporary.write_bytes(picture)
    sys.stdout.write(text + "\n")
    return 0
