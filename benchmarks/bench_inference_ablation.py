"""Inference-side ablation (the rows of the paper's Table 3 that need no retraining), on one model.

One network run per frame; its outputs are post-processed several ways and each way is scored with
the paper's evaluation (BEV AP, front 90°, 0–70 m): mean shift on/off × NMS fixed at IoU 0.1 (hard),
Soft-NMS (Bodla et al.), adaptive hard, adaptive soft. The two soft NMS rows without mean shift are left
out: every pixel is its own candidate there, and soft NMS removes none (seconds per frame). The rows
use the model's post-processing bounds (``max_candidates``, ``max_detections``, ``min_score`` of
:class:`service.postprocess.PostprocessConfig`, printed in the header); ``--unbounded`` lifts them.

``--bounds`` measures the bounds instead: the model's own post-processing (its NMS mode) with every
combination of the ``--max-candidates``, ``--max-detections`` and ``--min-score`` values (``none`` =
unbounded), each with its AP, its vehicle AP@40 change against the fully unbounded setting, and its
post-processing time per frame (``Detector.detections_from_outputs``: post-processing and building
the detections, the ``postprocess`` figure of the detector's timings), median and mean over the frames.
The settings take turns on each frame's outputs, so machine noise hits them alike.

Usage: ``python benchmarks/bench_inference_ablation.py --model MODEL.onnx [--data DIR|sim-val] [--frames N]
[--mean-shift-only] [--unbounded] [--bounds [--max-candidates none,300] [--max-detections none,100]
[--min-score none]]``
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import math
import platform
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, labelled_dataset

from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
from service.detector import Detector
from service.errors import ModelError
from service.postprocess import NmsMode, PostprocessConfig
from service.progress import ProgressLine

ROWS = (
    ("yes", "0.1", "hard", True, NmsMode.FIXED),
    ("yes", "N/A", "soft", True, NmsMode.SOFT),
    ("yes", "adaptive", "hard", True, NmsMode.ADAPTIVE_HARD),
    ("yes", "adaptive", "soft", True, NmsMode.ADAPTIVE_SOFT),
    ("no", "0.1", "hard", False, NmsMode.FIXED),
    ("no", "adaptive", "hard", False, NmsMode.ADAPTIVE_HARD),
)
UNBOUNDED = {"max_candidates": None, "max_detections": None, "min_score": None, "class_min_scores": None}


@dataclass(frozen=True)
class Setting:
    """One way to post-process: the table cells that name it and the config."""

    cells: tuple[str, ...]
    config: PostprocessConfig


def _values(text: str, kind: type) -> list:
    """``none,300,100`` → [None, 300, 100] (``kind`` converts the rest)."""
    out = []
    for item in text.split(","):
        item = item.strip().lower()
        out.append(None if item in ("none", "") else kind(item))
    return out


def _cell(value: object) -> str:
    return "none" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def _bounds_of(config: PostprocessConfig) -> str:
    return ", ".join(f"{name} {_cell(getattr(config, name))}" for name in UNBOUNDED)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, type=Path, help="the ONNX model")
    parser.add_argument("--data", default="sim-val", help="KITTI-layout folder, or sim-val (default)")
    parser.add_argument("--frames", type=count, default=100, help="frames to score (default 100)")
    parser.add_argument(
        "--mean-shift-only",
        action="store_true",
        help="skip the rows without mean shift (every foreground pixel a candidate: slow on a noisy model)",
    )
    parser.add_argument("--unbounded", action="store_true", help="ablation rows without the model's bounds")
    parser.add_argument("--bounds", action="store_true", help="sweep the bounds instead of the ablation rows")
    parser.add_argument("--max-candidates", default="none,1000,500,300,200,100", help="with --bounds")
    parser.add_argument("--max-detections", default="none,300,200,100,50", help="with --bounds")
    parser.add_argument("--min-score", default="none", help="with --bounds (1/m)")
    args = parser.parse_args(argv)

    try:
        detector = Detector(args.model)
    except ModelError as exc:  # a bad or missing file: one line, as check_models says it
        parser.error(str(exc))
    base = detector.postprocess_config
    if args.bounds:
        try:
            grid = list(
                itertools.product(
                    _values(args.max_candidates, int),
                    _values(args.max_detections, int),
                    _values(args.min_score, float),
                )
            )
        except ValueError as exc:
            parser.error(f"--max-candidates, --max-detections, --min-score take 'none' or numbers: {exc}")
        settings = [Setting(("none", "none", "none"), replace(base, **UNBOUNDED))]
        for candidates, detections, floor in grid:
            if (candidates, detections, floor) == (None, None, None):
                continue
            try:
                config = replace(
                    base,
                    max_candidates=candidates,
                    max_detections=detections,
                    min_score=floor,
                    class_min_scores=None,
                )
            except ValueError as exc:  # PostprocessConfig's own bounds (a negative count)
                parser.error(str(exc))
            settings.append(Setting((_cell(candidates), _cell(detections), _cell(floor)), config))
    else:
        rows = tuple(row for row in ROWS if row[3] or not args.mean_shift_only)
        if base.mean_only:
            # a network without σ: adaptive NMS reads σ, so only its fixed and soft rows can be scored
            rows = tuple(row for row in rows if row[4] in (NmsMode.FIXED, NmsMode.SOFT))
            print(f"{args.model} predicts no σ: the adaptive NMS rows are left out", file=sys.stderr)
        bounds = UNBOUNDED if args.unbounded else {}
        settings = [
            Setting(row[:3], replace(base, mean_shift=row[3], nms=row[4], fixed_iou_threshold=0.1, **bounds))
            for row in rows
        ]

    config = EvalConfig.for_classes(base.class_names, difficulty=False)
    dataset, frame_ids = labelled_dataset(parser, args.data, args.frames)
    gts: list[GroundTruth] = []
    dets: list[list[FrameDetections]] = [[] for _ in settings]
    spent: list[list[float]] = [[] for _ in settings]
    counts: list[list[int]] = [[] for _ in settings]
    progress = ProgressLine("inference ablation", max(len(frame_ids), 1), sys.stderr)
    for k, frame_id in enumerate(frame_ids, start=1):
        frame = dataset.load_frame(frame_id)
        gts.append(GroundTruth.from_kitti_frame(frame, config.class_names))
        image, outputs = detector.network_outputs(frame.sweep)
        for s, setting in enumerate(settings):
            t = time.perf_counter()
            found = detector.detections_from_outputs(outputs, image, frame.sweep, config=setting.config)
            spent[s].append(1e3 * (time.perf_counter() - t))
            counts[s].append(len(found))
            dets[s].append(FrameDetections.from_detections(found, config.class_names))
        progress.update(k)
    progress.close()

    now = datetime.datetime.now(datetime.UTC)
    title = "post-processing bounds" if args.bounds else "inference ablation"
    print(f"# {title} — {platform.node()}, {cpu_name()}, {now:%Y-%m-%d %H:%M} UTC")
    print(
        f"model {args.model.name} ({detector.model_version}), data {args.data}, {len(frame_ids)} frames; "
        "BEV AP@40 (AP@11) 0–70 m, front 90°"
    )
    names = config.class_names
    results = [evaluate(gts, frame_dets, config) for frame_dets in dets]

    def ap_cells(result) -> list[str]:
        cells = []
        for name in names:
            m = result.get(name)
            cells.append("—" if m.num_gt == 0 else f"{100 * m.ap40:.2f} ({100 * m.ap11:.2f})")
        return cells

    if args.bounds:
        print(f"NMS {base.nms.value}; post-processing time: median / mean ms per frame\n")
        reference = results[0].get(names[0]).ap40
        print(
            "| max_candidates | max_detections | min_score | "
            + " | ".join(names)
            + f" | Δ {names[0]} AP@40 | detections/frame (median, max) | post-processing ms/frame |"
        )
        print("|---|---|---|" + "---|" * len(names) + "---|---|---|")
        for setting, result, ms, n in zip(settings, results, spent, counts, strict=True):
            delta = 100 * (result.get(names[0]).ap40 - reference)
            delta_cell = "—" if math.isnan(delta) else f"{delta:+.2f}"
            print(
                "| "
                + " | ".join(setting.cells)
                + " | "
                + " | ".join(ap_cells(result))
                + f" | {delta_cell} | {statistics.median(n):.0f}, {max(n)} "
                + f"| {statistics.median(ms):.1f} / {statistics.fmean(ms):.1f} |"
            )
    else:
        print(f"bounds: {'none' if args.unbounded else _bounds_of(base)}\n")
        print("| mean shift | IoU threshold | NMS | " + " | ".join(names) + " | post-processing ms/frame |")
        print("|---|---|---|" + "---|" * len(names) + "---|")
        for setting, result, ms in zip(settings, results, spent, strict=True):
            cells = ap_cells(result)
            print(
                "| "
                + " | ".join(setting.cells)
                + " | "
                + " | ".join(cells)
                + f" | {statistics.fmean(ms):.1f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
