"""Box shapes per class: what the network predicts on each object's own points, and what detection it gets.

For every labelled object in the evaluation region (front 90°, 0–70 m) of the first ``--frames`` frames
of ``--data``, on the pixels that the training targets give that object (``targets_from_frame``):

- the mean probability of its class and the fraction of its points whose most likely class it is;
- each point's box of that class (the component of largest mixture weight), against the object's box:
  length and width ratios, centre error, heading error modulo 180°, and the best IoU of any point's box.

Per class, the medians over objects (probabilities: means). Then the detections of the runtime's
post-processing (mean shift, fusion, NMS, the model's defaults), matched as in
``benchmarks/train_ablation.py`` (the best-scoring detection of the class within 1.5 m): length and
width ratios and heading errors, medians over the matched objects.

It tells apart a classifier that does not fire from boxes of the wrong shape, which AP alone does not:
both give AP 0. Several ``--model`` are measured side by side on the same frames.

Usage: ``python benchmarks/box_shapes.py --model models/lasernet-fp32.onnx [--model B.onnx ...]
[--data sim-val] [--frames 200] [--objects]``; ``--objects`` adds a table of every object and its matched
detection (size, centre and heading errors, IoU, score and rank), the view a handful of real frames needs.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import models_on_first_frames
from train_ablation import BoxErrors, MatchedObject, matched_objects, summarize

from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, in_region
from model_export.targets import targets_from_frame
from service.boxes import box_centers, corners_to_boxes, rotated_iou_bev, wrap_angle
from service.detector import Detector

#: Columns of :func:`object_rows`.
COLUMNS = (
    "class",
    "points",
    "own_prob",
    "argmax_own",
    "length",
    "width",
    "centre",
    "heading_pi",
    "best_iou",
    "fused_length",
    "fused_width",
)


def object_rows(
    probs: np.ndarray,
    corners: np.ndarray,
    log_sigma: np.ndarray,
    weights: np.ndarray,
    labels: np.ndarray,
    object_index: np.ndarray,
    gt_corners: np.ndarray,
    keep: np.ndarray,
    *,
    sigma_range: tuple[float, float] = (1e-3, 1e3),
    components: tuple[int, ...] | None = None,
) -> np.ndarray:
    """One row (:data:`COLUMNS`) per kept object with at least one pixel.

    probs: float[C+1, H, W] class probabilities (0 background); corners: float[C, K, 8, H, W] metres;
    log_sigma: float[C, K, H, W] (log m); weights: float[C, K, H, W] mixture weights; labels: int[H, W] (1
    + class, 0 background or ignored); object_index: int[H, W] (−1: none); gt_corners: float[M, 4, 2]
    metres of the M objects; keep: bool[M], the objects to measure. Returns float64[R, 11]: the class, the
    pixel count, the mean probability of the class, the fraction of pixels it is the most likely class of,
    the medians over the pixels' boxes of l / l_gt, w / w_gt, the centre error (m) and the heading error
    modulo 180° (degrees), the best pixel box's IoU, and l / l_gt, w / w_gt of the fusion of the object's
    pixel boxes as the runtime fuses a cluster of exactly those pixels: per mixture component k, the k-th
    boxes' product of Gaussians (corners averaged in their own order with weights 1/σ_k², σ clamped to
    ``sigma_range``, metres), scored α̅_k / (2σ̂_k), over the class's ``components`` (K_c per class; None:
    every plane); the best-scoring component's box (the candidate the
    runtime ranks first). Components are never mixed: their boxes may number the corners differently (a
    vehicle's 0° and 180° components), and averaged together they shrank the box (before 2026-12-25).
    """
    low, high = sigma_range
    rows = []
    for m in np.flatnonzero(keep):
        pixels = (object_index == m) & (labels > 0)
        if not pixels.any():
            continue
        c = int(labels[pixels][0]) - 1
        component = weights[c][:, pixels].argmax(axis=0)  # [P]
        boxes = corners[c][:, :, pixels]  # [K, 8, P]
        own = boxes[component, :, np.arange(component.size)].reshape(-1, 4, 2)
        k_c = boxes.shape[0] if components is None else components[c]  # planes beyond K_c: never read
        sigmas = np.clip(np.exp(log_sigma[c][:k_c, pixels].astype(np.float64)), low, high)  # [K_c, P]
        precision = sigmas**-2
        fused_k = np.einsum("kp,kip->ki", precision, boxes[:k_c]) / precision.sum(axis=1)[:, None]
        scores = weights[c][:k_c, pixels].mean(axis=1) * np.sqrt(precision.sum(axis=1)) / 2  # α̅ / (2σ̂)
        fused = fused_k[int(np.argmax(scores))].reshape(4, 2)
        _, fused_size, _ = corners_to_boxes(fused[None])
        centre, size, heading = corners_to_boxes(own)
        g_centre, g_size, g_heading = corners_to_boxes(gt_corners[m][None])
        turn = np.abs(wrap_angle(heading - g_heading[0]))
        iou = rotated_iou_bev(own, gt_corners[m][None])[:, 0]
        p = probs[:, pixels]
        rows.append(
            (
                c,
                int(pixels.sum()),
                float(p[c + 1].mean()),
                float(np.mean(p.argmax(axis=0) == c + 1)),
                float(np.median(size[:, 0] / g_size[0, 0])),
                float(np.median(size[:, 1] / g_size[0, 1])),
                float(np.median(np.hypot(*(centre - g_centre[0]).T))),
                math.degrees(float(np.median(np.minimum(turn, np.pi - turn)))),
                float(iou.max()),
                float(fused_size[0, 0] / g_size[0, 0]),
                float(fused_size[0, 1] / g_size[0, 1]),
            )
        )
    return np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS))


@dataclass(frozen=True)
class ModelShapes:
    """One model's measurements: its classes, :func:`object_rows` of all frames, per class the
    :func:`matched_objects` and their :class:`BoxErrors`, and what the matches index: each frame's
    ground truth and detections."""

    names: tuple[str, ...]
    rows: np.ndarray
    matched: tuple[list[MatchedObject], ...]
    detections: tuple[BoxErrors, ...]
    ground_truth: tuple[GroundTruth, ...]
    found: tuple[FrameDetections, ...]


def measure(model: Path, frames: list, class_names_check: tuple[str, ...] | None = None) -> ModelShapes:
    detector = Detector(model)
    names = detector.metadata.class_names
    if class_names_check is not None and tuple(names) != class_names_check:
        raise SystemExit(f"{model}: classes {names} differ from the first model's {class_names_check}")
    config = EvalConfig.for_classes(names, difficulty=False)
    rows, gts, dets = [], [], []
    for frame in frames:
        image, outputs = detector.network_outputs(frame.sweep)
        probs, corners, log_sigma, weights = (o[0] for o in outputs)
        targets = targets_from_frame(image.image, frame, names)
        # the objects in frame order, as the targets' object_index counts them
        gt = GroundTruth.from_kitti_frame(frame, names)
        keep = in_region(box_centers(gt.corners), config)
        post = detector.postprocess_config
        rows.append(
            object_rows(
                *(probs, corners, log_sigma, weights),
                *(targets.labels, targets.object_index, gt.corners, keep),
                sigma_range=(post.min_sigma, post.max_sigma),
                components=tuple(detector.metadata.components_per_class),
            )
        )
        found = detector.detections_from_outputs(outputs, image, frame.sweep)
        gts.append(gt)
        dets.append(FrameDetections.from_detections(found, names))
    matched = tuple(matched_objects(gts, dets, config, c) for c in range(len(names)))
    errors = tuple(summarize(m) for m in matched)
    return ModelShapes(tuple(names), np.concatenate(rows), matched, errors, tuple(gts), tuple(dets))


def _cell(value: float, fmt: str) -> str:
    return "—" if math.isnan(value) else format(value, fmt)


def table(name: str, shapes: ModelShapes) -> str:
    lines = [
        f"**{name}**",
        "",
        "| class | objects | P(own class) | points it wins | point box l / l_gt | w / w_gt | centre err (m) "
        "| heading err mod 180° | best point IoU | own pixels fused l / l_gt | w / w_gt "
        "| detected (1.5 m) | det. l / l_gt | det. w / w_gt "
        "| det. heading mod 180° / 360° | det. IoU |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c, cls in enumerate(shapes.names):
        r = shapes.rows[shapes.rows[:, 0] == c]
        e = shapes.detections[c]
        if len(r):
            mean = r[:, 2:4].mean(axis=0)
            med = np.median(r[:, 4:], axis=0)
            point = (
                f"{len(r)} | {mean[0]:.3f} | {mean[1]:.3f} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} "
                f"| {med[3]:.1f}° | {med[4]:.2f} | {med[5]:.2f} | {med[6]:.2f}"
            )
        else:
            point = "0 | — | — | — | — | — | — | — | — | —"
        lines.append(
            f"| {cls} | {point} | {e.matched} of {e.objects} | {_cell(e.length, '.2f')} "
            f"| {_cell(e.width, '.2f')} | {_cell(e.heading_pi, '.1f')}° / {_cell(e.heading_2pi, '.1f')}° "
            f"| {_cell(e.iou, '.2f')} |"
        )
    return "\n".join(lines)


def object_table(name: str, shapes: ModelShapes, frame_ids: list[str]) -> str:
    """Object by object (``--objects``): each labelled object of the region and its matched detection.

    The detection's rank is its place among the frame's detections of the class by score (1 = first);
    AP counts it a true positive only where its IoU reaches the class's threshold.
    """
    lines = [
        f"**{name}**, object by object",
        "",
        "| frame | class | range (m) | true l × w (m) | detected l × w (m) | centre err (m) "
        "| heading err mod 360° | IoU | score | rank in frame |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for cls, objects in zip(shapes.names, shapes.matched, strict=True):
        for m in objects:
            centre, size, _ = corners_to_boxes(shapes.ground_truth[m.frame].corners[m.obj][None])
            head = (
                f"| {frame_ids[m.frame]} | {cls} | {np.hypot(*centre[0]):.1f} "
                f"| {size[0, 0]:.2f} × {size[0, 1]:.2f} "
            )
            if m.detection < 0:
                lines.append(head + "| — | — | — | — | — | — |")
                continue
            score = shapes.found[m.frame].score[m.detection]
            lines.append(
                head + f"| {m.length * size[0, 0]:.2f} × {m.width * size[0, 1]:.2f} | {m.centre:.2f} "
                f"| {m.heading:.1f}° | {m.iou:.2f} | {score:.3f} | {m.rank} |"
            )
    return "\n".join(lines)


def _add_objects(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--objects",
        action="store_true",
        help="also print every object and its matched detection (for a few frames, e.g. the real KITTI ones)",
    )


def main(argv: list[str] | None = None) -> int:
    args, frames = models_on_first_frames(argv, __doc__.splitlines()[0], "box shapes", _add_objects)
    first: tuple[str, ...] | None = None
    for model in args.model:
        shapes = measure(model, frames, first)
        first = first or shapes.names
        print(table(str(model), shapes))
        print()
        if args.objects:
            print(object_table(str(model), shapes, [frame.frame_id for frame in frames]))
            print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
