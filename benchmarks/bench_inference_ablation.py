"""Inference-side ablation (the rows of the paper's Table 3 that need no retraining), on one model.

One network run per frame; its outputs are post-processed several ways and each way is scored with
the paper's evaluation (BEV AP, front 90°, 0–70 m): mean shift on/off × NMS fixed at IoU 0.1 (hard),
Soft-NMS (Bodla et al.), adaptive hard, adaptive soft. Adaptive soft NMS without mean shift is left
out: every pixel is its own candidate there, and soft NMS removes none (seconds per frame).

Usage: ``python benchmarks/bench_inference_ablation.py --model MODEL.onnx [--data DIR|sim-val] [--frames N]``
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

from model_export.data.kitti import KittiDataset
from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate
from model_export.kitti_results import evaluation_data
from service.detector import Detector
from service.postprocess import NmsMode

ROWS = (
    ("yes", "0.1", "hard", True, NmsMode.FIXED),
    ("yes", "N/A", "soft", True, NmsMode.SOFT),
    ("yes", "adaptive", "hard", True, NmsMode.ADAPTIVE_HARD),
    ("yes", "adaptive", "soft", True, NmsMode.ADAPTIVE_SOFT),
    ("no", "0.1", "hard", False, NmsMode.FIXED),
    ("no", "adaptive", "hard", False, NmsMode.ADAPTIVE_HARD),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, type=Path, help="the ONNX model")
    parser.add_argument("--data", default="sim-val", help="KITTI-layout folder, or sim-val (default)")
    parser.add_argument("--frames", type=int, default=100, help="frames to score (default 100)")
    parser.add_argument(
        "--mean-shift-only",
        action="store_true",
        help="skip the rows without mean shift (every foreground pixel a candidate: slow on a noisy model)",
    )
    args = parser.parse_args(argv)

    rows = tuple(row for row in ROWS if row[3] or not args.mean_shift_only)
    detector = Detector(args.model)
    base = detector.postprocess_config
    config = EvalConfig(class_names=base.class_names, difficulty=False)
    dataset = KittiDataset(evaluation_data(args.data, args.frames))
    frame_ids = dataset.frame_ids[: args.frames]
    gts, dets = [], {row: [] for row in rows}
    spent = {row: 0.0 for row in rows}
    for k, frame_id in enumerate(frame_ids, start=1):
        frame = dataset.load_frame(frame_id)
        gts.append(GroundTruth.from_kitti_frame(frame, config.class_names))
        image, outputs = detector.network_outputs(frame.sweep)
        for row in rows:
            post = replace(base, mean_shift=row[3], nms=row[4], fixed_iou_threshold=0.1)
            t = time.perf_counter()
            found = detector.detections_from_outputs(outputs, image, frame.sweep, config=post)
            spent[row] += time.perf_counter() - t
            dets[row].append(FrameDetections.from_detections(found, config.class_names))
        print(f"\r{k}/{len(frame_ids)} frames", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)

    print(
        f"# inference ablation — {platform.node()}, {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC"
    )
    print(f"model {args.model.name} ({detector.model_version}), data {args.data}, {len(frame_ids)} frames; "
          "BEV AP@40 (AP@11) 0–70 m, front 90°\n")  # fmt: skip
    names = config.class_names
    print("| mean shift | IoU threshold | NMS | " + " | ".join(names) + " | post-processing ms/frame |")
    print("|---|---|---|" + "---|" * len(names) + "---|")
    for row in rows:
        result = evaluate(gts, dets[row], config)
        cells = []
        for name in names:
            m = result.get(name)
            cells.append("—" if m.num_gt == 0 else f"{100 * m.ap40:.2f} ({100 * m.ap11:.2f})")
        ms = 1e3 * spent[row] / max(1, len(frame_ids))
        print(f"| {row[0]} | {row[1]} | {row[2]} | " + " | ".join(cells) + f" | {ms:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
