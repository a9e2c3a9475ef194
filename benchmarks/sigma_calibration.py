"""The detections' σ calibration taken apart: by how detections are matched, by NMS, by cluster size.

``lasernet evaluate`` scores σ on the detections matched to a ground truth at the class's IoU threshold
(0.7 for vehicles), so a box whose corners err by more than that allows is left out, and the observed
frequencies lean high: σ looks too large. Here, for every ``--model`` on the first ``--frames`` frames,
from one network run per frame, post-processed with adaptive soft NMS (the default: it *raises* the σ
of every box it would suppress, paper §3.6) and with adaptive hard NMS (σ as fused), per class:

- **IoU match**: ``evaluate``'s calibration (:func:`model_export.evaluation.laplace_calibration`);
- **centre match**: each object of the region paired with the best-scoring detection of its class
  within 1.5 m of its centre (``benchmarks/train_ablation.py``'s match), whatever its IoU;

each with the matched boxes, the calibration error and the σ scale: the factor s for which
Laplace(b = s·σ) fits the corner errors best (1: right on average; < 1: σ too large). Then the centre
matches by the size of the detection's cluster (its ``num_points``): the product-of-Gaussians fusion
gives σ̂ = (Σ 1/σᵢ²)^(−1/2), which shrinks as 1/√n for n members whose errors are taken as independent.

Usage: ``python benchmarks/sigma_calibration.py --model models/lasernet-fp32.onnx [--model B.onnx ...]
[--data sim-val] [--frames 200]``
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import report_each_model
from train_ablation import matched_objects

from model_export.evaluation import (
    CalibrationResult,
    EvalConfig,
    FrameDetections,
    GroundTruth,
    evaluate,
    laplace_calibration,
)
from service.detector import Detector
from service.postprocess import NmsMode
from service.progress import ProgressLine

#: Cluster sizes (detection ``num_points``), half-open [low, high); None: no upper bound.
SIZE_BINS: tuple[tuple[int, int | None], ...] = ((1, 5), (5, 20), (20, 80), (80, None))
MODES = (NmsMode.ADAPTIVE_SOFT, NmsMode.ADAPTIVE_HARD)


@dataclass(frozen=True, eq=False)
class Pairs:
    """Detections paired with ground truth, one class.

    pred, gt: float64[N, 4, 2] BEV corners, metres; sigma: float64[N] metres; points: int64[N], the
    detection's cluster size (pixels); turns: the corner orders taken as the same footprint
    (``EvalConfig.calibration_turns`` of the class).
    """

    pred: np.ndarray
    sigma: np.ndarray
    gt: np.ndarray
    points: np.ndarray
    turns: int = 2

    @property
    def size(self) -> int:
        return int(self.sigma.size)

    def calibration(self, keep: np.ndarray | None = None) -> CalibrationResult:
        chosen = slice(None) if keep is None else keep
        return laplace_calibration(self.pred[chosen], self.sigma[chosen], self.gt[chosen], turns=self.turns)


def centre_pairs(
    gts: list[GroundTruth],
    dets: list[FrameDetections],
    points: list[np.ndarray],
    config: EvalConfig,
    class_index: int,
) -> Pairs:
    """Every object of class ``class_index`` in the region that has a detection within 1.5 m, paired
    with the best-scoring one (``points[i]``: int[D_i], the cluster sizes of ``dets[i]``)."""
    pred, sigma, gt, size = [], [], [], []
    for m in matched_objects(gts, dets, config, class_index):
        if m.detection < 0:
            continue
        det = dets[m.frame]
        if det.sigma is None:
            raise ValueError(f"frame {m.frame}: detections without σ cannot be calibrated")
        pred.append(det.corners[m.detection])
        sigma.append(det.sigma[m.detection])
        gt.append(gts[m.frame].corners[m.obj])
        size.append(points[m.frame][m.detection])
    return Pairs(
        pred=np.array(pred, dtype=np.float64).reshape(-1, 4, 2),
        sigma=np.array(sigma, dtype=np.float64),
        gt=np.array(gt, dtype=np.float64).reshape(-1, 4, 2),
        points=np.array(size, dtype=np.int64),
        turns=config.calibration_turns[class_index],
    )


def size_bin_labels() -> list[str]:
    """The :data:`SIZE_BINS` as table headings, e.g. "5–19" and "≥ 80"."""
    return [f"≥ {low}" if high is None else f"{low}–{high - 1}" for low, high in SIZE_BINS]


def size_bin_masks(points: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(label, bool[N]) per :data:`SIZE_BINS`, e.g. ("5–19", mask)."""
    out = []
    for label, (low, high) in zip(size_bin_labels(), SIZE_BINS, strict=True):
        upper = np.inf if high is None else high
        out.append((label, (points >= low) & (points < upper)))
    return out


def _cells(c: CalibrationResult, sep: str = " | ") -> str:
    if c.num_boxes == 0:
        return sep.join(("0", "—", "—"))
    return sep.join((str(c.num_boxes), f"{c.error:.3f}", f"{c.scale:.2f}"))


def _median(values: np.ndarray) -> str:
    return f"{float(np.median(values)):.3f}" if values.size else "—"


def tables(name: str, class_names: tuple[str, ...], results: dict[NmsMode, tuple[dict, list[Pairs]]]) -> str:
    """Both tables of one model: ``results[mode] = (evaluate's calibration per class, centre pairs
    per class)``."""
    lines = [
        f"{name}",
        "",
        "| class | NMS | IoU match: boxes | error | σ scale "
        "| centre match: boxes | error | σ scale | median σ (m) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c, cls in enumerate(class_names):
        for mode, (by_iou, pairs) in results.items():
            lines.append(
                f"| {cls} | {mode.value} | {_cells(by_iou[cls])} | {_cells(pairs[c].calibration())} "
                f"| {_median(pairs[c].sigma)} |"
            )
    lines += [
        "",
        "centre matches by cluster size (the detection's pixels): boxes | error | σ scale | median σ (m)",
        "",
        "| class | NMS | " + " | ".join(size_bin_labels()) + " |",
        "|---|---|" + "---|" * len(SIZE_BINS),
    ]
    for c, cls in enumerate(class_names):
        for mode, (_, pairs) in results.items():
            cells = [
                f"{_cells(pairs[c].calibration(mask), ' / ')} / {_median(pairs[c].sigma[mask])}"
                for _, mask in size_bin_masks(pairs[c].points)
            ]
            lines.append(f"| {cls} | {mode.value} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def measure(model: Path, frames: list) -> tuple[tuple[str, ...], dict[NmsMode, tuple[dict, list[Pairs]]]]:
    detector = Detector(model)
    names = tuple(detector.metadata.class_names)
    config = EvalConfig.for_classes(names)  # as `lasernet evaluate`
    settings = {mode: replace(detector.postprocess_config, nms=mode) for mode in MODES}
    gts: list[GroundTruth] = []
    dets: dict[NmsMode, list[FrameDetections]] = {mode: [] for mode in MODES}
    points: dict[NmsMode, list[np.ndarray]] = {mode: [] for mode in MODES}
    progress = ProgressLine(model.name, max(len(frames), 1), sys.stderr)
    for k, frame in enumerate(frames, start=1):
        gts.append(GroundTruth.from_kitti_frame(frame, names))
        image, outputs = detector.network_outputs(frame.sweep)
        for mode, setting in settings.items():
            found = detector.detections_from_outputs(outputs, image, frame.sweep, config=setting)
            dets[mode].append(FrameDetections.from_detections(found, names))
            points[mode].append(np.array([d.num_points for d in found], dtype=np.int64))
        progress.update(k)
    progress.close()
    results = {}
    for mode in MODES:
        by_iou = evaluate(gts, dets[mode], config).calibration
        pairs = [centre_pairs(gts, dets[mode], points[mode], config, c) for c in range(len(names))]
        results[mode] = (by_iou, pairs)
    return names, results


def report(model: Path, frames: list) -> str:
    """One model's tables on ``frames``."""
    return tables(str(model), *measure(model, frames))


def main(argv: list[str] | None = None) -> int:
    return report_each_model(argv, __doc__.splitlines()[0], "σ calibration", report, needs_sigma=True)


if __name__ == "__main__":
    raise SystemExit(main())
