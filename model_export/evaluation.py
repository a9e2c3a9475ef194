"""Evaluation as the paper does it: BEV average precision by range and KITTI difficulty, and the
calibration of the predicted corner distribution (Meyer et al., CVPR 2019, section 4, Table 2 and
Figure 5).

numpy only (never torch), so it runs in a serving install; Pillow is imported by the two plotting
functions alone.

Inputs, per frame: a :class:`GroundTruth` (BEV boxes of the labels) and a :class:`FrameDetections`
(BEV boxes, class, score and optionally the corners' σ, the Laplace scale the network predicts).
Boxes are BEV corners float[., 4, 2] in the LiDAR frame, in the order of :mod:`service.boxes`.

Rules (per frame and class c; IoU is the rotated BEV IoU of :func:`service.boxes.rotated_iou_bev`):

- **Pool.** Detections of class c are matched against the ground truth of class c together with
  every ignored-type object (KITTI's Tram, Misc, ...: ``label == -1`` and ``ignored``), so that the
  detection matched to a tram is not a false positive of any class. As in KITTI's devkit, a tram is
  matched once: a second detection on it (soft NMS keeps such duplicates) is a false positive.
- **Matching.** Greedy, once per frame and class: detections in order of descending score (ties
  keep their input order) each take the still unmatched ground truth of highest IoU, if that IoU
  is ≥ the class's threshold (vehicle 0.7, pedestrian 0.5, bike 0.5). Care and ignored ground
  truth compete alike on IoU. Matching does not depend on difficulty or range bin; those only
  decide, afterwards, how a detection and a ground truth count.
- **Ignored ground truth** (never counted as missed; a detection matched to one is neither TP nor
  FP): a ground truth with no LiDAR points, of an ignored type, whose centre lies in a DontCare
  region, or whose centre lies outside the evaluation region; at a KITTI difficulty level, also
  one harder than the level (or without a difficulty at all). Ground truth outside the region are
  thus not counted, but a detection on one is not punished either (the region's edge is not a
  cliff for a detector whose box centre is a few centimetres off).
- **Unmatched detections** are false positives unless their centre lies in a DontCare region
  (tested at the detection's centre height, ``FrameDetections.center_z`` or
  ``EvalConfig.default_center_z``) or outside the evaluation region; then they are neither.
- **Labels in the camera's view only.** Real KITTI frames are labelled where camera 2 sees (about
  ±41°), the evaluation region spans ±45°: for them (``IgnoreRegions.outside_view``, every folder the
  simulator did not write) all beyond the camera's left and right edges counts as a DontCare region,
  so a detection of an unlabelled car there is no false positive (and a labelled object whose centre
  lies there is ignored). The simulator labels every object in its front image, and its frames have
  no such region.
- **Evaluation region**: the front 90° (|atan2(y, x)| ≤ 45° of the box centre) up to 70 m (the
  BEV range hypot(x, y) of the box centre), as in the paper.
- **Range bins** (0–30, 30–50, 50–70 m; each bin is [lo, hi), the last one includes 70 m): a
  ground truth belongs to the bin of its centre's range, a detection to the bin of its centre.
  In a bin, a detection matched to a care ground truth counts as a TP when that ground truth is in
  the bin, and is ignored otherwise (it matched a ground truth of another bin); an unmatched
  detection counts as an FP in its own bin. The overall column ("0-70") is the union of the bins.
- **Difficulty** (KITTI's easy/moderate/hard, :class:`model_export.data.kitti.Difficulty`):
  cumulative as in KITTI — MODERATE counts every ground truth with difficulty ≤ MODERATE, easy
  ones included; harder ones (and those without a difficulty) are ignored. Unlike KITTI's devkit,
  an unmatched detection is a false positive at every level: the devkit also ignores detections
  whose image box is lower than the level's minimum height (40 px easy, 25 px otherwise), which a
  BEV detector's boxes do not have; on that count alone the levels' APs are at most KITTI's. The other
  rules here (matching in score order, Tram/Misc and DontCare regions ignored, Van and Truck counted as
  vehicles, Person_sitting as pedestrians) depart from the devkit either way, so these figures are this
  protocol's, not the devkit's (the real frames' results can be scored by it: ``--kitti-results``).
  Level ``"all"`` uses no difficulty (every care ground truth with points counts); it is the paper's
  ATG4D protocol and the one Table 2 reports.
- **AP.** All frames' counted detections of one (level, class, bin) are sorted by descending
  score; the precision/recall curve has one point per distinct score (tied detections enter
  together, so their input order cannot change the AP). Interpolated precision at recall r is the
  largest precision at recall ≥ r (0 when the curve never reaches r). AP@40 is its mean over r ∈
  {1/40, 2/40, …, 1} (today's KITTI), AP@11 over r ∈ {0, 0.1, …, 1} (the paper's era). Recalls
  are compared with a 1e-12 tolerance so that 3/10 reaches the point 0.3. With no ground truth
  the AP, precision and recall are undefined: NaN (shown as "—" in tables, null in JSON); with
  ground truth but no detection the AP is 0.
- **Where the AP departs from the devkit's** (besides the rules above). The devkit samples the curve
  at one score threshold per recall point, the true positive whose recall is *nearest* k/40 (it may
  lie below it), and gives an unfilled point precision 0. With hundreds of objects the two agree to
  a fraction of a point (50 objects, 6 found, 5 false, 44 found: 91.82 here, 92.05 by the devkit's
  sampling); with fewer than 40 the devkit's AP cannot reach 100 (3 objects, all found first: 100
  here, 5.00 AP@40 and 9.09 AP@11 there), which would make a sparse range bin's cell meaningless.
  The devkit also gives AP 0 where there is no ground truth (NaN here), counts an object with no
  LiDAR points as missed (ignored here: a LiDAR detector cannot see it) and needs IoU > the
  threshold (≥ here; equal only on constructed boxes). Reviewed against OpenPCDet's port of the
  devkit, 2026-12-24.
- **Calibration** (Figure 5): for every care ground truth matched by a detection that has a σ
  (level "all", every range), each of the 8 corner coordinates of the ground truth is scored under
  the predicted Laplace distribution with mean = the predicted corner and scale b = σ (the
  paper's loss |x − μ|/σ + log σ is that distribution's negative log-likelihood). Construction:
  central intervals. u = F(gt) is the Laplace CDF; the ground truth lies inside the central
  interval of probability p exactly when 2·|u − 0.5| = 1 − exp(−|gt − μ|/σ) ≤ p. The observed
  frequency at expected level p is the fraction of coordinates for which that holds; a calibrated
  model gives observed = expected (2·|u − 0.5| is then uniform on [0, 1]). Calibration error =
  mean |observed − expected| over p ∈ {0.01, 0.02, …, 0.99}. Corner correspondence: a box and
  the same box turned by 180° have the same footprint, so per pair the prediction's corners are
  used either as they are or re-ordered b1↔b3, b2↔b4, whichever has the smaller sum of squared
  corner distances to the ground truth; for a class whose ``EvalConfig.calibration_turns`` is 4
  (pedestrians by default) also renumbered one place either way, the same rectangle turned 90°.
  The σ scale is the factor s for which Laplace(b = s·σ) fits the same coordinates best (maximum
  likelihood: s = mean |gt − μ|/σ): 1 when σ is right on average, below 1 when σ is too large.
  Only matched detections count, so errors too large for the IoU threshold are left out and the
  observed frequencies lean high (``benchmarks/sigma_calibration.py`` measures the same with a
  1.5 m centre match).
- **Operating points** (:func:`operating_points`): what a client that keeps only the detections scoring
  at least a threshold gets, read off the overall curve of level "all": the threshold of the best F1,
  and for each precision in :data:`OPERATING_PRECISIONS` the lowest threshold whose precision reaches
  it (the most recall at that precision). The runtime's score floors (``class_min_scores``) keep exactly
  the detections at or above them, so a floor set to a threshold here gives its precision and recall on
  these frames (as long as ``max_detections`` does not bind).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from model_export.data.kitti import CLASS_NAMES, Difficulty, IgnoreRegions, KittiFrame
from service.boxes import box_centers, rotated_iou_bev
from service.files import replacing

if TYPE_CHECKING:
    from service.detection import Detection
    from service.postprocess import RawDetections

__all__ = [
    "LEVELS",
    "OPERATING_PRECISIONS",
    "CalibrationResult",
    "ClassMatch",
    "CurveResult",
    "EvalConfig",
    "EvalResult",
    "FrameDetections",
    "GroundTruth",
    "OperatingPoint",
    "curve_counts",
    "evaluate",
    "format_calibration",
    "format_operating_points",
    "format_table",
    "greedy_match",
    "interpolated_ap",
    "laplace_calibration",
    "match_class",
    "operating_points",
    "plot_calibration",
    "plot_pr_curves",
    "precision_recall_curve",
]

#: Evaluation levels: no difficulty, then KITTI's three cumulative levels.
LEVELS = ("all", "easy", "moderate", "hard")
#: The precisions :func:`operating_points` finds a score threshold for.
OPERATING_PRECISIONS = (0.5, 0.7, 0.9)
_LEVEL_DIFFICULTY = {"easy": Difficulty.EASY, "moderate": Difficulty.MODERATE, "hard": Difficulty.HARD}
# Recall tolerance: tp / num_gt is computed in floating point and must reach the grid point it equals.
_RECALL_EPS = 1e-12
_CALIBRATION_LEVELS = np.round(np.arange(1, 100) / 100.0, 2)
# KITTI's sensor height above the road and the mean height of the KITTI training vehicles (1.644 m):
# the centre height at which a detection without z is tested against DontCare regions.
_DEFAULT_CENTER_Z = -1.73 + 0.5 * 1.644
#: Corner renumberings (``np.roll`` shifts, one place = 90°) per allowed number of turns.
_TURNS: dict[int, tuple[int, ...]] = {1: (0,), 2: (0, 2), 4: (0, 2, 1, 3)}


def _corners(value: npt.ArrayLike, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.size == 0:
        return np.zeros((0, 4, 2))
    if array.ndim != 3 or array.shape[1:] != (4, 2):
        raise ValueError(f"{name} must have shape [N, 4, 2], got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _vector(
    value: npt.ArrayLike | None, n: int, name: str, dtype: type, default: float | None = None
) -> np.ndarray:
    if value is None:
        if default is None:
            raise ValueError(f"{name} is required")
        return np.full(n, default, dtype=dtype)
    array = np.asarray(value)
    if array.size == 0 and n == 0:
        return np.zeros(0, dtype=dtype)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape [{n}], got {list(array.shape)}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array.astype(dtype)


# --------------------------------------------------------------------------------------------------
# Data types


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """The ground truth of one frame.

    Attributes:
        corners: float64[G, 4, 2] BEV corners, metres, LiDAR frame.
        label: int64[G] class index into ``EvalConfig.class_names``, or −1 for an object of no
            evaluated class (with ``ignored`` set, an ignored type that joins every class's pool;
            without it, a class not being evaluated, which joins none).
        ignored: bool[G] neither TP nor FP when matched and never missed, whatever the level: an
            ignored KITTI type (Tram, Misc, ...) or a centre inside a DontCare region.
        num_points: int64[G] LiDAR points inside the box (0 makes the object ignored).
        difficulty: int64[G] KITTI :class:`Difficulty` value, −1 when it has none.
        regions: the frame's DontCare regions (and, for a frame labelled in the camera's view only,
            all outside it), against which unmatched detections are tested, or None (no regions).

    For synthetic ground truth, ``ignored``, ``num_points`` and ``difficulty`` may be given as
    None: nothing ignored, one point each, every object EASY.
    """

    corners: np.ndarray
    label: np.ndarray
    ignored: np.ndarray
    num_points: np.ndarray
    difficulty: np.ndarray
    regions: IgnoreRegions | None = None

    def __post_init__(self) -> None:
        corners = _corners(self.corners, "corners")
        g = corners.shape[0]
        object.__setattr__(self, "corners", corners)
        object.__setattr__(self, "label", _vector(self.label, g, "label", np.int64))
        object.__setattr__(self, "ignored", _vector(self.ignored, g, "ignored", bool, default=False))
        object.__setattr__(self, "num_points", _vector(self.num_points, g, "num_points", np.int64, default=1))
        object.__setattr__(self, "difficulty", _vector(self.difficulty, g, "difficulty", np.int64, default=0))

    def __len__(self) -> int:
        return int(self.corners.shape[0])

    def turned(self, quarter_turns: int) -> GroundTruth:
        """The same objects turned counter-clockwise about the sensor's z axis by ``quarter_turns`` × 90°
        (:func:`service.surround.turn_corners`, exactly), as surround detection turns a sweep to face a
        quarter.

        Raises ValueError for a frame with DontCare regions turned by other than whole turns: they are
        boxes in camera 2's image, which a turn of the sweep does not move (the simulator's frames have none).
        """
        from service.surround import turn_corners

        if quarter_turns % 4 == 0:
            return self
        if self.regions is not None and not self.regions.covers_nothing:
            raise ValueError(
                "a frame with DontCare regions or labels only in the camera's view cannot be turned: they "
                "lie in the camera's image"
            )
        return replace(self, corners=turn_corners(self.corners, quarter_turns), regions=None)

    @classmethod
    def empty(cls) -> GroundTruth:
        """A frame without objects or DontCare regions."""
        return cls(
            corners=np.zeros((0, 4, 2)),
            label=np.zeros(0, np.int64),
            ignored=None,
            num_points=None,
            difficulty=None,
        )

    @classmethod
    def from_kitti_frame(cls, frame: KittiFrame, class_names: Sequence[str] = CLASS_NAMES) -> GroundTruth:
        """The ground truth of a KITTI frame: its objects' BEV corners, class (−1 for ignored types
        and for classes not in ``class_names``), points inside, difficulty, and DontCare regions
        (objects whose centre is in one are ``ignored``)."""
        objects = frame.objects
        if not objects:
            return cls(
                corners=np.zeros((0, 4, 2)),
                label=np.zeros(0, np.int64),
                ignored=None,
                num_points=None,
                difficulty=None,
                regions=frame.ignore,
            )
        names = list(class_names)
        label = np.array([names.index(o.cls) if o.cls in names else -1 for o in objects], dtype=np.int64)
        ignored_type = np.array([o.cls is None for o in objects])
        in_dontcare = frame.ignore.contains_boxes([o.box for o in objects])
        return cls(
            corners=np.stack([o.box.corners_bev() for o in objects]),
            label=label,
            ignored=ignored_type | in_dontcare,
            num_points=np.array([o.num_points for o in objects], dtype=np.int64),
            difficulty=np.array([-1 if o.difficulty is None else int(o.difficulty) for o in objects]),
            regions=frame.ignore,
        )


@dataclass(frozen=True, eq=False)
class FrameDetections:
    """The detections of one frame.

    Attributes:
        corners: float64[D, 4, 2] BEV corners, metres, LiDAR frame.
        label: int64[D] class index into ``EvalConfig.class_names``.
        score: float64[D] confidence; higher is more confident (any scale).
        sigma: float64[D] the paper's corner σ in metres (> 0): the scale b of the Laplace
            distribution the loss assumes (its standard deviation is √2·b), or None when the detector
            gives none (then the frame adds nothing to the calibration).
        center_z: float64[D] height of the box centre in metres, used only to test the centre
            against DontCare regions, or None (``EvalConfig.default_center_z`` is used).
    """

    corners: np.ndarray
    label: np.ndarray
    score: np.ndarray
    sigma: np.ndarray | None = None
    center_z: np.ndarray | None = None

    def __post_init__(self) -> None:
        corners = _corners(self.corners, "corners")
        d = corners.shape[0]
        object.__setattr__(self, "corners", corners)
        object.__setattr__(self, "label", _vector(self.label, d, "label", np.int64))
        object.__setattr__(self, "score", _vector(self.score, d, "score", np.float64))
        if self.sigma is not None:
            sigma = _vector(self.sigma, d, "sigma", np.float64)
            if np.any(sigma <= 0):
                raise ValueError("sigma must be > 0")
            object.__setattr__(self, "sigma", sigma)
        if self.center_z is not None:
            object.__setattr__(self, "center_z", _vector(self.center_z, d, "center_z", np.float64))

    def __len__(self) -> int:
        return int(self.corners.shape[0])

    @classmethod
    def empty(cls) -> FrameDetections:
        """No detections."""
        return cls(corners=np.zeros((0, 4, 2)), label=np.zeros(0, np.int64), score=np.zeros(0))

    @classmethod
    def from_raw(cls, raw: RawDetections) -> FrameDetections:
        """From :class:`service.postprocess.RawDetections` (its ``label`` must index the evaluation's
        ``class_names``; its likelihood ``score`` ranks, its fused ``sigma`` is the σ)."""
        return cls(corners=raw.corners, label=raw.label, score=raw.score, sigma=raw.sigma)

    @classmethod
    def from_detections(cls, detections: Sequence[Detection], class_names: Sequence[str]) -> FrameDetections:
        """From the Detector's :class:`service.detection.Detection` list (labels are class names,
        looked up in ``class_names``; σ and the box centre height come along)."""
        index = {name: k for k, name in enumerate(class_names)}
        return cls(
            corners=np.array([d.corners for d in detections], dtype=np.float64).reshape(-1, 4, 2),
            label=np.array([index[d.label] for d in detections], dtype=np.int64),
            score=np.array([d.score for d in detections], dtype=np.float64),
            sigma=np.array([d.sigma for d in detections], dtype=np.float64),
            center_z=np.array([d.z for d in detections], dtype=np.float64),
        )


@dataclass(frozen=True)
class EvalConfig:
    """How detections are scored (see the module docstring for the rules).

    class_names: the classes, in the order of the labels' indices.
    iou_thresholds: BEV IoU a match needs, per class (KITTI/paper: vehicle 0.7, others 0.5).
    max_range: metres; the evaluation region ends at this BEV range of the box centre.
    half_fov: radians; the region is |azimuth of the centre| ≤ this (the front 90°).
    range_bins: (lo, hi) metres, [lo, hi) each, the last one closed; they should tile [0, max_range].
    difficulty: also evaluate KITTI's easy/moderate/hard levels (level "all" is always evaluated).
    default_center_z: metres; the centre height at which a detection without ``center_z`` is
        tested against DontCare regions (KITTI: ground at −1.73 m plus half a mean car's 1.644 m).
    calibration_turns: per class, the renumberings of a box's corners under which the calibration
        takes it as the same footprint (:func:`align_corners`): 2 (modulo 180°, the paper's corners)
        or 4 (modulo 90°: the same rectangle turned 90° with l and w swapped, for a class whose
        heading means something modulo 90° only, as the shipped model's pedestrians).
    """

    class_names: tuple[str, ...] = CLASS_NAMES
    iou_thresholds: tuple[float, ...] = (0.7, 0.5, 0.5)
    max_range: float = 70.0
    half_fov: float = math.pi / 4
    range_bins: tuple[tuple[float, float], ...] = ((0.0, 30.0), (30.0, 50.0), (50.0, 70.0))
    difficulty: bool = True
    default_center_z: float = _DEFAULT_CENTER_Z
    calibration_turns: tuple[int, ...] = (2, 4, 2)

    @classmethod
    def for_classes(cls, class_names: Sequence[str], **fields: Any) -> EvalConfig:
        """The config for a model's classes, whatever their order: IoU 0.7 for ``vehicle`` and 0.5 for
        the others (KITTI/paper), 4 calibration turns for ``pedestrian`` and 2 for the others (the
        defaults' rules by name, not by position); ``fields`` set the rest."""
        names = tuple(class_names)
        return cls(
            class_names=names,
            iou_thresholds=tuple(0.7 if name == "vehicle" else 0.5 for name in names),
            calibration_turns=tuple(4 if name == "pedestrian" else 2 for name in names),
            **fields,
        )

    def __post_init__(self) -> None:
        if not self.class_names:
            raise ValueError("class_names must name at least one class")
        if len(self.calibration_turns) != len(self.class_names) or any(
            turns not in _TURNS for turns in self.calibration_turns
        ):
            raise ValueError(
                f"calibration_turns needs one of {sorted(_TURNS)} per class ({len(self.class_names)}), "
                f"got {self.calibration_turns}"
            )
        if len(self.iou_thresholds) != len(self.class_names):
            raise ValueError(
                f"iou_thresholds needs one value per class ({len(self.class_names)}), "
                f"got {len(self.iou_thresholds)}"
            )
        if not all(0.0 < t <= 1.0 for t in self.iou_thresholds):
            raise ValueError(f"iou_thresholds must lie in (0, 1], got {self.iou_thresholds}")
        if not (self.max_range > 0 and 0 < self.half_fov <= math.pi):
            raise ValueError("max_range must be > 0 and half_fov in (0, π]")
        if not self.range_bins or any(not (0 <= lo < hi) for lo, hi in self.range_bins):
            raise ValueError(
                f"range_bins must be non-empty (lo, hi) pairs with 0 <= lo < hi, got {self.range_bins}"
            )

    @property
    def levels(self) -> tuple[str, ...]:
        return LEVELS if self.difficulty else LEVELS[:1]

    @property
    def bin_names(self) -> tuple[str, ...]:
        """The overall column, then one per range bin: ``("0-70", "0-30", "30-50", "50-70")``."""
        return (f"0-{self.max_range:g}", *(f"{lo:g}-{hi:g}" for lo, hi in self.range_bins))


# --------------------------------------------------------------------------------------------------
# Matching and AP


def greedy_match(iou: npt.ArrayLike, score: npt.ArrayLike, threshold: float) -> np.ndarray:
    """Greedy matching of detections to ground truth.

    iou: float[D, G] IoU of each detection with each ground truth; score: float[D]; threshold: the
    IoU a match needs. Detections in order of descending score (ties keep input order) take the
    unmatched ground truth of highest IoU ≥ threshold (ties: the lowest index). Returns int64[D],
    the matched ground-truth index per detection, −1 when unmatched (D = 0 or G = 0: all −1).
    """
    iou = np.asarray(iou, dtype=np.float64)
    score = np.asarray(score, dtype=np.float64)
    if iou.ndim != 2 or score.shape != (iou.shape[0],):
        raise ValueError(f"iou must be [D, G] and score [D], got {list(iou.shape)} and {list(score.shape)}")
    d, g = iou.shape
    match = np.full(d, -1, dtype=np.int64)
    if d == 0 or g == 0:
        return match
    available = iou >= threshold
    for i in np.argsort(-score, kind="stable"):
        candidates = np.where(available[i], iou[i], -1.0)
        j = int(np.argmax(candidates))
        if candidates[j] >= 0:
            match[i] = j
            available[:, j] = False
    return match


def curve_counts(score: npt.ArrayLike, is_tp: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true and false positives kept at each threshold of the precision/recall curve.

    score: float[N]; is_tp: bool[N] (False = false positive). Returns ``(tp, fp, threshold)``: int64[P]
    counts of the detections with score ≥ threshold, and float64[P] the distinct scores, descending.
    N = 0 gives empty arrays.
    """
    score = np.asarray(score, dtype=np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, dtype=bool).reshape(-1)
    if score.shape != is_tp.shape:
        raise ValueError(f"score and is_tp must have the same length, got {score.size} and {is_tp.size}")
    if score.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    order = np.argsort(-score, kind="stable")
    score, is_tp = score[order], is_tp[order]
    tp = np.cumsum(is_tp, dtype=np.int64)
    fp = np.cumsum(~is_tp, dtype=np.int64)
    last_of_tie = np.append(score[1:] != score[:-1], True)
    return tp[last_of_tie], fp[last_of_tie], score[last_of_tie]


def precision_recall_curve(
    score: npt.ArrayLike, is_tp: npt.ArrayLike, num_gt: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The precision/recall curve of counted detections.

    score: float[N]; is_tp: bool[N] (False = false positive); num_gt: counted ground truth.
    Returns ``(precision, recall, threshold)`` float64[P], one point per distinct score in
    descending order (the point after every detection with score ≥ threshold is taken). N = 0
    gives empty arrays; num_gt = 0 gives recall NaN.
    """
    tp, fp, threshold = curve_counts(score, is_tp)
    return (*_precision_recall(tp, fp, num_gt), threshold)


def _precision_recall(tp: np.ndarray, fp: np.ndarray, num_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall float64[P] at the points of :func:`curve_counts` (recall NaN for num_gt 0)."""
    if num_gt < 0:
        raise ValueError(f"num_gt must be >= 0, got {num_gt}")
    if tp.size == 0:
        return np.zeros(0), np.zeros(0)
    precision = tp / (tp + fp)
    recall = tp / num_gt if num_gt > 0 else np.full(tp.shape, np.nan)
    return precision, recall.astype(np.float64)


def interpolated_ap(precision: npt.ArrayLike, recall: npt.ArrayLike, num_points: int) -> float:
    """Interpolated AP: the mean over the recall grid of the largest precision at recall ≥ r.

    precision, recall: float[P] (a curve of :func:`precision_recall_curve`); num_points: 40 gives
    r ∈ {1/40, …, 1}, 11 gives r ∈ {0, 0.1, …, 1}, any other n ≥ 2 gives n points in [0, 1].
    Returns a float in [0, 1]; NaN when recall is NaN (no ground truth); 0 for an empty curve.
    """
    precision = np.asarray(precision, dtype=np.float64).reshape(-1)
    recall = np.asarray(recall, dtype=np.float64).reshape(-1)
    if num_points == 40:
        grid = np.arange(1, 41) / 40.0
    elif num_points >= 2:
        grid = np.linspace(0.0, 1.0, num_points)
    else:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    if recall.size and np.isnan(recall).any():
        return math.nan
    if recall.size == 0:
        return 0.0
    # Suffix maximum of precision in the recall order of the curve (recall never decreases along it).
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    first = np.searchsorted(recall, grid - _RECALL_EPS, side="left")
    reached = first < recall.size
    values = np.where(reached, best_after[np.minimum(first, recall.size - 1)], 0.0)
    return float(values.mean())


@dataclass(frozen=True)
class OperatingPoint:
    """What keeping the detections with score ≥ ``threshold`` (1/m) gives: precision and recall in [0, 1]
    (recall NaN without ground truth) and the counts behind them."""

    threshold: float
    precision: float
    recall: float
    num_tp: int
    num_fp: int
    #: the curve's next lower score: a floor for this point must lie above it (−inf: none below)
    below: float = -math.inf

    @property
    def f1(self) -> float:
        """The harmonic mean of precision and recall (0 when both are 0; NaN without ground truth)."""
        if not math.isfinite(self.recall):
            return math.nan
        total = self.precision + self.recall
        return 2.0 * self.precision * self.recall / total if total > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "min_score": self.threshold,
            "precision": self.precision,
            "recall": _json_float(self.recall),
            "f1": _json_float(self.f1),
            "num_tp": self.num_tp,
            "num_fp": self.num_fp,
        }


def operating_points(
    curve: CurveResult, precisions: Sequence[float] = OPERATING_PRECISIONS
) -> dict[str, OperatingPoint | None]:
    """The score thresholds a client may keep detections at, from one precision/recall curve.

    Returns ``"best_f1"``: the point of the highest F1 (ties: the higher threshold, fewer detections;
    None when no threshold keeps a true positive), and ``"precision_P"`` for each P of ``precisions``:
    of the points whose precision is at least P the one with the most recall (ties: the higher
    threshold). A key maps to None when no point qualifies: no detection, no ground truth (every key),
    or a precision never reached.
    """
    thresholds = [float(t) for t in curve.threshold_curve]  # from the highest down
    points = [
        OperatingPoint(t, float(p), float(r), int(tp), int(fp), below)
        for t, p, r, tp, fp, below in zip(
            thresholds,
            curve.precision_curve,
            curve.recall_curve,
            curve.tp_curve,
            curve.fp_curve,
            [*thresholds[1:], -math.inf][: len(thresholds)],
            strict=True,
        )
    ]
    usable = [pt for pt in points if math.isfinite(pt.recall)]
    out: dict[str, OperatingPoint | None] = {}
    # The curve runs from the highest threshold down: max() keeps the first of equals, the higher one.
    best = max(usable, key=lambda pt: pt.f1, default=None)
    out["best_f1"] = best if best is not None and best.num_tp > 0 else None
    for target in precisions:
        reaching = [pt for pt in usable if pt.precision >= target]
        out[f"precision_{target:g}"] = max(reaching, key=lambda pt: pt.recall, default=None)
    return out


# --------------------------------------------------------------------------------------------------
# Calibration


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Observed vs expected frequency of the ground truth in the predicted central intervals.

    expected: float64[P] levels p; observed: float64[P] fractions (NaN without boxes);
    error: mean |observed − expected| (NaN without boxes); num_boxes: matched boxes used;
    scale: the maximum-likelihood factor s of Laplace(b = s·σ), mean |gt − μ|/σ over every
    coordinate (< 1: σ too large; NaN without boxes).
    """

    expected: np.ndarray
    observed: np.ndarray
    error: float
    num_boxes: int
    scale: float = math.nan

    def to_dict(self) -> dict:
        return {
            "error": _json_float(self.error),
            "num_boxes": self.num_boxes,
            "scale": _json_float(self.scale),
            "expected": [float(v) for v in self.expected],
            "observed": [_json_float(v) for v in self.observed],
        }


def align_corners(pred: npt.ArrayLike, gt: npt.ArrayLike, turns: int = 2) -> np.ndarray:
    """``pred`` with each box's corners renumbered to the order closest to ``gt``.

    pred, gt: float[N, 4, 2] metres; turns: the orders tried, each the same footprint: 1 (as given),
    2 (also b1↔b3, b2↔b4: turned 180°) or 4 (also one place on either way: turned ±90°, l and w
    swapped). Closest: the smallest sum of squared corner distances; ties keep the earlier order
    (the identity first). Returns float64[N, 4, 2].
    """
    pred = _corners(pred, "pred")
    gt = _corners(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {list(pred.shape)} and {list(gt.shape)}")
    if turns not in _TURNS:
        raise ValueError(f"turns must be one of {sorted(_TURNS)}, got {turns}")
    orders = np.stack([np.roll(pred, -shift, axis=1) for shift in _TURNS[turns]])  # [T, N, 4, 2]
    distance = ((orders - gt[None]) ** 2).sum(axis=(2, 3))  # [T, N]
    return orders[distance.argmin(axis=0), np.arange(pred.shape[0])]


def laplace_calibration(
    pred_corners: npt.ArrayLike,
    sigma: npt.ArrayLike,
    gt_corners: npt.ArrayLike,
    levels: npt.ArrayLike | None = None,
    *,
    turns: int = 2,
) -> CalibrationResult:
    """Calibration of Laplace(μ = predicted corner, b = σ) per corner coordinate (module docstring).

    pred_corners, gt_corners: float[N, 4, 2] metres (paired); sigma: float[N] metres, > 0;
    levels: expected probabilities in (0, 1), default 0.01 … 0.99; turns: the corner orders taken as
    the same footprint (:func:`align_corners`). N = 0 gives NaN observed/error.
    """
    pred = _corners(pred_corners, "pred_corners")
    gt = _corners(gt_corners, "gt_corners")
    n = pred.shape[0]
    sigma = _vector(sigma, n, "sigma", np.float64)
    if np.any(sigma <= 0):
        raise ValueError("sigma must be > 0")
    expected = _CALIBRATION_LEVELS if levels is None else np.asarray(levels, dtype=np.float64).reshape(-1)
    if expected.size == 0 or np.any((expected <= 0) | (expected >= 1)):
        raise ValueError("levels must be a non-empty set of probabilities in (0, 1)")
    if n == 0:
        return CalibrationResult(expected, np.full(expected.shape, np.nan), math.nan, 0)
    pred = align_corners(pred, gt, turns)
    z = (np.abs(gt - pred) / sigma[:, None, None]).reshape(-1)
    central = -np.expm1(-z)  # 2·|F(gt) − 0.5| = 1 − exp(−|gt − μ|/b), the central interval's mass
    observed = (central[None, :] <= expected[:, None]).mean(axis=1)
    error = float(np.abs(observed - expected).mean())
    return CalibrationResult(expected, observed, error, n, scale=float(z.mean()))


# --------------------------------------------------------------------------------------------------
# Evaluation


@dataclass(frozen=True, eq=False)
class CurveResult:
    """The metrics of one (level, class, range bin).

    ap40, ap11: interpolated AP (NaN without ground truth); recall: recall at the end of the curve
    (NaN without ground truth); num_gt, num_tp, num_fp: counts; precision_curve, recall_curve,
    threshold_curve: float64[P] (:func:`precision_recall_curve`); tp_curve, fp_curve: int64[P], the
    true and false positives at each of its points (:func:`curve_counts`).
    """

    ap40: float
    ap11: float
    recall: float
    num_gt: int
    num_tp: int
    num_fp: int
    precision_curve: np.ndarray
    recall_curve: np.ndarray
    threshold_curve: np.ndarray
    tp_curve: np.ndarray
    fp_curve: np.ndarray

    @classmethod
    def from_scores(cls, score: npt.ArrayLike, is_tp: npt.ArrayLike, num_gt: int) -> CurveResult:
        """The metrics of counted detections: score float[N], is_tp bool[N], num_gt counted ground truth."""
        is_tp = np.asarray(is_tp, dtype=bool).reshape(-1)
        tp, fp, threshold = curve_counts(score, is_tp)  # one sort for the curve and its counts
        precision, recall = _precision_recall(tp, fp, num_gt)
        num_tp = int(is_tp.sum())
        return cls(
            ap40=interpolated_ap(precision, recall, 40) if num_gt else math.nan,
            ap11=interpolated_ap(precision, recall, 11) if num_gt else math.nan,
            recall=num_tp / num_gt if num_gt else math.nan,
            num_gt=num_gt,
            num_tp=num_tp,
            num_fp=int((~is_tp).sum()),
            precision_curve=precision,
            recall_curve=recall,
            threshold_curve=threshold,
            tp_curve=tp,
            fp_curve=fp,
        )

    def to_dict(self, *, curves: bool = False) -> dict:
        out = {
            "ap40": _json_float(self.ap40),
            "ap11": _json_float(self.ap11),
            "recall": _json_float(self.recall),
            "num_gt": self.num_gt,
            "num_tp": self.num_tp,
            "num_fp": self.num_fp,
        }
        if curves:
            out["precision_curve"] = [float(v) for v in self.precision_curve]
            out["recall_curve"] = [_json_float(v) for v in self.recall_curve]
            out["threshold_curve"] = [float(v) for v in self.threshold_curve]
            out["tp_curve"] = [int(v) for v in self.tp_curve]
            out["fp_curve"] = [int(v) for v in self.fp_curve]
        return out


@dataclass(frozen=True, eq=False)
class EvalResult:
    """Everything :func:`evaluate` measured.

    config: the configuration; num_frames: frames evaluated;
    metrics: (level, class name, bin name) → :class:`CurveResult`, for every level of
        ``config.levels``, class and ``config.bin_names``;
    calibration: class name → :class:`CalibrationResult` (num_boxes 0 when no matched detection
        had a σ).
    """

    config: EvalConfig
    num_frames: int
    metrics: dict[tuple[str, str, str], CurveResult]
    calibration: dict[str, CalibrationResult] = field(default_factory=dict)

    def get(self, class_name: str, bin_name: str | None = None, level: str = "all") -> CurveResult:
        """The metrics of one class; ``bin_name`` None is the overall 0–70 m column."""
        return self.metrics[(level, class_name, bin_name or self.config.bin_names[0])]

    def to_dict(self, *, curves: bool = True) -> dict:
        """A JSON-ready dict: levels → classes → bins → metrics (PR curves for level "all",
        overall bin, when ``curves``), and the calibration per class. NaN becomes null."""
        levels: dict = {}
        for (level, name, bin_name), metric in self.metrics.items():
            with_curve = curves and level == "all" and bin_name == self.config.bin_names[0]
            levels.setdefault(level, {}).setdefault(name, {})[bin_name] = metric.to_dict(curves=with_curve)
        cfg = self.config
        return {
            "num_frames": self.num_frames,
            "config": {
                "class_names": list(cfg.class_names),
                "iou_thresholds": list(cfg.iou_thresholds),
                "max_range_m": cfg.max_range,
                "half_fov_deg": math.degrees(cfg.half_fov),
                "range_bins_m": [list(b) for b in cfg.range_bins],
                "difficulty": cfg.difficulty,
                "ap": "interpolated precision; ap40 at r = 1/40..1, ap11 at r = 0, 0.1..1",
            },
            "levels": levels,
            "calibration": {name: c.to_dict() for name, c in self.calibration.items()},
            # level "all", 0-70 m: the curve AP is read from
            "operating_points": {
                name: {
                    key: None if point is None else point.to_dict()
                    for key, point in operating_points(self.get(name)).items()
                }
                for name in cfg.class_names
            },
        }

    def to_json(self, *, curves: bool = True) -> str:
        """:meth:`to_dict` as JSON text (strict JSON: no NaN)."""
        return json.dumps(self.to_dict(curves=curves), indent=2, allow_nan=False)


def _json_float(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def in_region(centers: np.ndarray, config: EvalConfig) -> np.ndarray:
    """bool[N]: box centres (float[N, 2] metres, LiDAR frame) inside the evaluation region (the front
    ``half_fov`` up to ``max_range``)."""
    distance = np.hypot(centers[:, 0], centers[:, 1])
    azimuth = np.arctan2(centers[:, 1], centers[:, 0])
    return (distance <= config.max_range) & (np.abs(azimuth) <= config.half_fov)


def _region_and_bins(centers: np.ndarray, config: EvalConfig) -> np.ndarray:
    """bool[N, 1 + B]: inside the region (overall column), and inside the region and bin b."""
    distance = np.hypot(centers[:, 0], centers[:, 1])
    inside = in_region(centers, config)
    columns = [inside]
    for k, (lo, hi) in enumerate(config.range_bins):
        upper = distance <= hi if k == len(config.range_bins) - 1 else distance < hi
        columns.append(inside & (distance >= lo) & upper)
    return np.stack(columns, axis=1) if centers.shape[0] else np.zeros((0, len(columns)), dtype=bool)


@dataclass
class _Accumulator:
    scores: list[np.ndarray] = field(default_factory=list)
    status: list[np.ndarray] = field(default_factory=list)  # int8[D, L, B]: 1 TP, 0 FP, −1 not counted
    num_gt: np.ndarray | None = None
    calib_pred: list[np.ndarray] = field(default_factory=list)
    calib_sigma: list[np.ndarray] = field(default_factory=list)
    calib_gt: list[np.ndarray] = field(default_factory=list)


@dataclass(frozen=True)
class ClassMatch:
    """Class c's detections of one frame matched to its ground truth, as :func:`evaluate` counts them
    (the module docstring's rules).

    detections: int64[D] indices of the frame's detections of class c, in their order.
    pool: int64[G] indices of the ground truth they compete for: class c's objects and the ignored
        objects of no class.
    match: int64[D] the matched index into ``pool`` per detection, −1 when unmatched.
    care: bool[G, L] per level of ``config.levels``: the object counts (found or missed).
    gt_member: bool[G, 1 + B] and det_member: bool[D, 1 + B]: the box centre inside the region
        (column 0) and inside each range bin.
    tp, fp: bool[D, L, 1 + B]; a detection that is neither is not counted there.
    """

    detections: np.ndarray
    pool: np.ndarray
    match: np.ndarray
    care: np.ndarray
    gt_member: np.ndarray
    det_member: np.ndarray
    tp: np.ndarray
    fp: np.ndarray


def match_class(gt: GroundTruth, det: FrameDetections, c: int, config: EvalConfig) -> ClassMatch:
    """Match class ``c``'s detections of one frame (:class:`ClassMatch`; no detections: D = 0)."""
    levels = config.levels
    pool = np.flatnonzero((gt.label == c) | ((gt.label == -1) & gt.ignored))
    gt_corners = gt.corners[pool]
    gt_member = _region_and_bins(box_centers(gt_corners), config)  # [G, B]
    care_base = (gt.label[pool] == c) & ~gt.ignored[pool] & (gt.num_points[pool] > 0) & gt_member[:, 0]
    difficulty = gt.difficulty[pool]
    care = np.stack(
        [
            care_base
            if level == "all"
            else care_base & (difficulty >= 0) & (difficulty <= int(_LEVEL_DIFFICULTY[level]))
            for level in levels
        ],
        axis=1,
    )  # [G, L]

    mine = np.flatnonzero(det.label == c)
    corners = det.corners[mine]
    d = corners.shape[0]
    if d == 0:
        none = np.zeros((0, len(levels), gt_member.shape[1]), dtype=bool)
        return ClassMatch(
            mine,
            pool,
            np.zeros(0, np.int64),
            care,
            gt_member,
            np.zeros((0, gt_member.shape[1]), bool),
            none,
            none,
        )
    score = det.score[mine]
    match = greedy_match(rotated_iou_bev(corners, gt_corners), score, config.iou_thresholds[c])
    matched = match >= 0
    safe = np.where(matched, match, 0)
    centers = box_centers(corners)
    det_member = _region_and_bins(centers, config)  # [D, B]
    in_dontcare = np.zeros(d, dtype=bool)
    if gt.regions is not None and not gt.regions.covers_nothing:
        z = det.center_z[mine] if det.center_z is not None else np.full(d, config.default_center_z)
        in_dontcare = gt.regions.contains_points(np.column_stack([centers, z]))
    if gt_corners.shape[0]:
        matched_care = matched[:, None] & care[safe]  # [D, L]
        tp = matched_care[:, :, None] & gt_member[safe][:, None, :]
    else:
        tp = np.zeros((d, len(levels), gt_member.shape[1]), dtype=bool)
    fp = (~matched & ~in_dontcare)[:, None, None] & det_member[:, None, :]
    return ClassMatch(mine, pool, match, care, gt_member, det_member, tp, np.broadcast_to(fp, tp.shape))


def _frame_class(
    gt: GroundTruth, det: FrameDetections, c: int, config: EvalConfig, acc: _Accumulator
) -> None:
    m = match_class(gt, det, c, config)
    acc.num_gt = acc.num_gt + (m.care[:, :, None] & m.gt_member[:, None, :]).sum(axis=0)  # type: ignore[operator]
    if m.detections.size == 0:
        return
    acc.scores.append(det.score[m.detections])
    acc.status.append(np.where(m.tp, 1, np.where(m.fp, 0, -1)).astype(np.int8))
    if det.sigma is not None and m.pool.size:
        matched = m.match >= 0
        used = matched & m.care[np.where(matched, m.match, 0), 0]  # column 0 is level "all"
        acc.calib_pred.append(det.corners[m.detections[used]])
        acc.calib_sigma.append(det.sigma[m.detections[used]])
        acc.calib_gt.append(gt.corners[m.pool[m.match[used]]])


def evaluate(
    frames_gt: Sequence[GroundTruth],
    frames_det: Sequence[FrameDetections],
    config: EvalConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Score detections against ground truth, frame by frame (the i-th of each sequence pair up).

    Returns AP@40/AP@11, final recall, counts and PR curves per (level, class, range bin), and the
    Laplace calibration per class; see the module docstring for the rules. ``progress(done,
    total)`` is called after every frame. No frames gives NaN everywhere.
    """
    config = config or EvalConfig()
    if len(frames_gt) != len(frames_det):
        raise ValueError(f"{len(frames_gt)} ground-truth frames but {len(frames_det)} detection frames")
    num_classes = len(config.class_names)
    shape = (len(config.levels), len(config.bin_names))
    accs = [_Accumulator(num_gt=np.zeros(shape, dtype=np.int64)) for _ in range(num_classes)]
    for index, (gt, det) in enumerate(zip(frames_gt, frames_det, strict=True)):
        bad = (det.label < 0) | (det.label >= num_classes)
        if np.any(bad):
            raise ValueError(
                f"frame {index}: detection labels must lie in [0, {num_classes}), got {det.label[bad][:5]}"
            )
        for c in range(num_classes):
            _frame_class(gt, det, c, config, accs[c])
        if progress is not None:
            progress(index + 1, len(frames_gt))

    metrics: dict[tuple[str, str, str], CurveResult] = {}
    calibration: dict[str, CalibrationResult] = {}
    for c, name in enumerate(config.class_names):
        acc = accs[c]
        scores = np.concatenate(acc.scores) if acc.scores else np.zeros(0)
        status = np.concatenate(acc.status) if acc.status else np.zeros((0, *shape), dtype=np.int8)
        for li, level in enumerate(config.levels):
            for bi, bin_name in enumerate(config.bin_names):
                counted = status[:, li, bi] >= 0
                is_tp = status[counted, li, bi] == 1
                num_gt = int(acc.num_gt[li, bi])  # type: ignore[index]
                metrics[(level, name, bin_name)] = CurveResult.from_scores(scores[counted], is_tp, num_gt)
        if acc.calib_pred:
            calibration[name] = laplace_calibration(
                np.concatenate(acc.calib_pred),
                np.concatenate(acc.calib_sigma),
                np.concatenate(acc.calib_gt),
                turns=config.calibration_turns[c],
            )
        else:
            calibration[name] = laplace_calibration(np.zeros((0, 4, 2)), np.zeros(0), np.zeros((0, 4, 2)))
    return EvalResult(config=config, num_frames=len(frames_gt), metrics=metrics, calibration=calibration)


# --------------------------------------------------------------------------------------------------
# Reporting


def _percent(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{100.0 * value:.2f}"


def format_table(result: EvalResult, *, metric: str = "ap40", level: str = "all") -> str:
    """The paper's Table 2 layout as markdown: one row per class, columns 0–70, 0–30, 30–50, 50–70 m,
    AP in percent (``metric`` "ap40" or "ap11"); "—" where a class has no ground truth in a range."""
    if metric not in ("ap40", "ap11"):
        raise ValueError(f"metric must be 'ap40' or 'ap11', got {metric!r}")
    cfg = result.config
    header = "| class (IoU) | " + " | ".join(f"{b.replace('-', '–')} m" for b in cfg.bin_names) + " |"
    lines = [
        f"{metric.upper()}, level {level}, {result.num_frames} frames",
        "",
        header,
        "|---|" + "---:|" * len(cfg.bin_names),
    ]
    for name, threshold in zip(cfg.class_names, cfg.iou_thresholds, strict=True):
        cells = [_percent(getattr(result.metrics[(level, name, b)], metric)) for b in cfg.bin_names]
        lines.append(f"| {name} ({threshold:g}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_calibration(result: EvalResult) -> str:
    """The Laplace calibration per class as markdown: matched boxes, calibration error and σ scale
    (:class:`CalibrationResult`); "—" for a class without matched boxes."""
    lines = [
        f"σ calibration, {result.num_frames} frames (error: 0 is calibrated; σ scale < 1: σ too large)",
        "",
        "| class | matched boxes | error | σ scale |",
        "|---|---:|---:|---:|",
    ]
    for name in result.config.class_names:
        c = result.calibration.get(name)
        if c is None or c.num_boxes == 0:
            lines.append(f"| {name} | 0 | — | — |")
        else:
            lines.append(f"| {name} | {c.num_boxes} | {c.error:.3f} | {c.scale:.2f} |")
    return "\n".join(lines)


def _threshold_text(value: float, digits: int = 4, below: float = -math.inf) -> str:
    """``value`` in ``digits`` significant digits (more where needed), rounded down (towards −∞): a floor
    written from it keeps the detection whose score the threshold is, and no score the curve has at or
    below ``below`` (its next lower one: over many frames the scores are dense, and 1.183 for 1.1836 also
    kept a detection at 1.18331, so the floor gave another precision than the one printed beside it).
    Result files from elsewhere may score below 0."""
    for places in range(digits, 18):
        text = _round_down(value, places)
        if float(text) > below:
            return text
    return repr(value)


def _round_down(value: float, digits: int) -> str:
    """``value`` in ``digits`` significant digits, rounded towards −∞."""
    if value == 0:
        return "0"
    if not math.isfinite(value):
        return f"{value:g}"
    magnitude = abs(value)
    step = 10.0 ** (math.floor(math.log10(magnitude)) - digits + 1)
    if step == 0.0:  # a subnormal score: its step underflowed (a division by zero); its own repr is exact
        return repr(value)
    if value < 0:  # the magnitude rounded up
        k = math.ceil(magnitude / step) - 1
        while float(f"{k * step:.{digits}g}") < magnitude:
            k += 1
        return f"-{k * step:.{digits}g}"
    # one above the floor, then down: 0.3 / 1e-4 is 2999.99..., whose floor printed 0.2999 for 0.3
    k = math.floor(magnitude / step) + 1
    while k > 0 and float(f"{k * step:.{digits}g}") > magnitude:  # value / step rounded up to an integer
        k -= 1
    return f"{k * step:.{digits}g}"


def format_operating_points(result: EvalResult) -> str:
    """Per class, the score thresholds of :func:`operating_points` as markdown (level "all", 0–70 m), and
    the best-F1 thresholds as the runtime's per-class score floors (a ``--postprocess`` item)."""
    cfg = result.config
    targets = [f"precision ≥ {p:g}" for p in OPERATING_PRECISIONS]
    lines = [
        f"Score thresholds, level all, 0–70 m, {result.num_frames} frames: keeping the detections whose "
        "score ≥ the threshold (1/m) gives this precision P and recall R",
        "",
        "| class (IoU) | best F1 | " + " | ".join(targets) + " |",
        "|---|" + "---|" * (1 + len(targets)),
    ]
    bests = []
    for name, iou in zip(cfg.class_names, cfg.iou_thresholds, strict=True):
        points = operating_points(result.get(name))
        cells = [
            "—"
            if point is None
            else f"score ≥ {_threshold_text(point.threshold, below=point.below)}: P {point.precision:.2f}, "
            f"R {point.recall:.2f}"
            for point in points.values()
        ]
        lines.append(f"| {name} ({iou:g}) | " + " | ".join(cells) + " |")
        bests.append(points["best_f1"])
    if all(best is None for best in bests):
        lines += ["", "no class has a true positive at any threshold: no floor to suggest"]
    else:
        # the runtime's scores are ≥ 0: a threshold at or below 0 is no floor
        texts = [
            "0" if best is None else _threshold_text(max(best.threshold, 0.0), below=best.below)
            for best in bests
        ]
        lines += ["", f"best-F1 floors as a post-processing override: class_min_scores=[{','.join(texts)}]"]
    return "\n".join(lines)


_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14))


def _plot(
    path: str | Path,
    series: list[tuple[str, np.ndarray, np.ndarray]],
    *,
    title: str,
    x_label: str,
    y_label: str,
    diagonal: bool,
    size: int = 480,
) -> Path:
    from PIL import Image, ImageDraw  # Pillow only for plots: not needed to compute metrics

    margin = 50
    image = Image.new("RGB", (size, size), "white")
    draw = ImageDraw.Draw(image)
    span = size - 2 * margin

    def xy(x: float, y: float) -> tuple[float, float]:
        return margin + x * span, size - margin - y * span

    draw.rectangle([xy(0, 1), xy(1, 0)], outline="black")
    for t in np.linspace(0, 1, 6):
        draw.line([xy(t, 0), (xy(t, 0)[0], xy(t, 0)[1] + 4)], fill="black")
        draw.text((xy(t, 0)[0] - 8, xy(t, 0)[1] + 6), f"{t:.1f}", fill="black")
        draw.line([xy(0, t), (xy(0, t)[0] - 4, xy(0, t)[1])], fill="black")
        draw.text((xy(0, t)[0] - 28, xy(0, t)[1] - 5), f"{t:.1f}", fill="black")
    if diagonal:
        for k in range(0, 20, 2):  # dashed: the perfectly calibrated line
            draw.line([xy(k / 20, k / 20), xy((k + 1) / 20, (k + 1) / 20)], fill=(120, 120, 120))
    for k, (name, xs, ys) in enumerate(series):
        colour = _COLOURS[k % len(_COLOURS)]
        keep = np.isfinite(xs) & np.isfinite(ys)
        points = [xy(float(a), float(b)) for a, b in zip(xs[keep], ys[keep], strict=True)]
        if len(points) >= 2:
            draw.line(points, fill=colour, width=2)
        elif points:
            draw.ellipse(
                [points[0][0] - 2, points[0][1] - 2, points[0][0] + 2, points[0][1] + 2], fill=colour
            )
        draw.text((margin + 8, margin + 8 + 14 * k), name, fill=colour)
    draw.text((margin, 15), title, fill="black")
    draw.text((size // 2 - 30, size - 20), x_label, fill="black")
    draw.text((4, 28), y_label, fill="black")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out) as temporary:  # whole or not at all: a Ctrl-C left half a picture
        image.save(temporary, format="PNG")
    return out


def plot_calibration(result: EvalResult, path: str | Path) -> Path:
    """PNG: observed vs expected frequency per class (classes without σ-matched boxes are left
    out), with the diagonal of perfect calibration (the paper's Figure 5)."""
    series = [
        (f"{name} (err {c.error:.3f}, n={c.num_boxes})", c.expected, c.observed)
        for name, c in result.calibration.items()
        if c.num_boxes
    ]
    return _plot(
        path,
        series,
        title="Calibration (Laplace, central intervals)",
        x_label="expected",
        y_label="observed",
        diagonal=True,
    )


def interpolated_steps(recall: np.ndarray, precision: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The step curve of interpolated precision that AP averages: float[N] recall (ascending) and precision
    after each detection in score order → float[2N] points (x, y) to draw joined: at recall r the best
    precision reached at any recall ≥ r, constant between the recalls of the curve (the raw precision,
    drawn joined, dipped below it and ran diagonally). Empty in, empty out."""
    recall = np.asarray(recall, dtype=np.float64)
    if recall.size == 0:
        return np.zeros(0), np.zeros(0)
    envelope = np.maximum.accumulate(np.asarray(precision, dtype=np.float64)[::-1])[::-1]
    starts = np.concatenate([[0.0], recall[:-1]])
    x = np.column_stack([starts, recall]).ravel()
    y = np.repeat(envelope, 2)
    return x, y


def plot_pr_curves(result: EvalResult, path: str | Path, *, level: str = "all") -> Path:
    """PNG: precision vs recall per class, overall range (a step curve of interpolated precision)."""
    series = []
    for name in result.config.class_names:
        metric = result.metrics[(level, name, result.config.bin_names[0])]
        if metric.num_gt == 0 or metric.recall_curve.size == 0:
            continue
        recall, precision = interpolated_steps(metric.recall_curve, metric.precision_curve)
        series.append((f"{name} AP40 {_percent(metric.ap40)}", recall, precision))
    return _plot(
        path,
        series,
        title=f"Precision/recall, level {level}",
        x_label="recall",
        y_label="precision",
        diagonal=False,
    )
