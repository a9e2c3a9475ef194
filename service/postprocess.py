"""One image's network outputs → detections: threshold, mean shift, fusion, score, NMS (paper §3.4–3.6).

Inputs follow the ONNX contract of DESIGN.md with the batch dimension removed, for C classes, K
mixture planes and an H × W range image:

- ``class_probs`` float[C+1, H, W]: channel 0 is background, channel 1+c is class c;
- ``corners`` float[C, K, 8, H, W]: each pixel's box for class c and component k, absolute BEV corners
  in the LiDAR frame (metres), flat ``[b1x, b1y, …, b4x, b4y]`` in the order of ``service.boxes``;
- ``log_sigma`` float[C, K, H, W]: log of σ (metres), the Laplace scale of a corner coordinate (its
  standard deviation is √2·σ);
- ``mixture_weights`` float[C, K, H, W]: α, probabilities over the K planes;
- ``valid`` bool[H, W]: the range image's mask (pixels that hold a LiDAR point).

Steps, per class c:

1. foreground = ``valid`` and p_c > the class's threshold (strictly; NaN probabilities are never foreground);
2. for each real component k < K_c (planes beyond K_c are never read): σ = exp(log σ) clamped to
   [min_sigma, max_sigma]; the foreground pixels' k-th box centres are clustered by
   :func:`service.meanshift.mean_shift_clusters` with the class's Δ (or each pixel is its own cluster when
   ``mean_shift=False``, the paper's ablation); each cluster becomes one candidate: the
   product-of-Gaussians fusion of its boxes (b̂, σ̂), the mean class probability and mean α of its
   members, the likelihood score α/(2σ̂) (with ``probability_score``, p̄·α/(2σ̂), p̄ that mean class
   probability);
3. the bounds (all optional): candidates scoring below the class's floor (``class_min_scores``, else
   ``min_score``) are dropped, and of the rest
   only the ``max_candidates`` best-scoring (ties: the lower cluster number) enter NMS;
4. NMS over the class's candidates, every component together: adaptive hard or soft with the
   class's mean width, or fixed-threshold (ranked by the same likelihood score, so that the ablation
   changes the threshold alone).

The detections of all classes are then sorted by score, descending (ties keep class order, then the
NMS order); those whose score after NMS fell below their class's floor are dropped, and the first
``max_detections`` are kept. Non-finite network outputs at foreground pixels raise ValueError.

What the bounds change. Every NMS here takes boxes in descending score order and a score never rises,
so a candidate can only affect boxes that end with a lower score than its own. Hence:

- ``min_score`` gives exactly the unbounded detections that score at least ``min_score``, and
  ``class_min_scores`` those of each class c that score at least its floor (NMS never mixes classes);
- ``max_detections`` gives exactly the first ``max_detections`` unbounded detections (NMS stops once
  each class has that many);
- ``max_candidates`` leaves every detection that scores above the best discarded candidate of its
  class exactly as it is unbounded; with hard NMS (adaptive hard, fixed) the kept set is exactly the
  unbounded one restricted to the candidates that entered. Below that score soft NMS may keep a box
  with a higher score than unbounded (a discarded candidate would have raised its σ).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.errors import quoted
from service.meanshift import cluster_means, cluster_sizes, fuse_clusters_planes, mean_shift_clusters
from service.nms import NmsMode, adaptive_nms, likelihood_score, nms, soft_nms
from service.sensor import MAX_COLUMNS, MAX_ROWS
from service.sweep import DECIMAL_NUMBER, MAX_COORDINATE

#: The bounds' defaults, chosen on the shipped model (``benchmarks/bench_inference_ablation.py --bounds``):
#: see :class:`PostprocessConfig`.
DEFAULT_MAX_CANDIDATES = 100
DEFAULT_MAX_DETECTIONS = 200
#: The most max_candidates and max_detections may be: no image has more pixels (hence clusters), and
#: the bound fits the answers' uint32 (GetModel failed INTERNAL on every call for 2**32).
MAX_COUNT = MAX_COLUMNS * MAX_ROWS

__all__ = [
    "NmsMode",
    "PostprocessConfig",
    "RawDetections",
    "check_class_names",
    "cluster_stages",
    "parse_score_floors",
    "postprocess",
    "split_override",
    "with_overrides",
    "with_score_floors",
]


#: the most mean shift iterations a config may ask for (the paper uses 3; merging has stopped long before)
MAX_ITERATIONS = 100
#: the longest class name
MAX_CLASS_NAME = 64
#: the smallest mean shift Δ (metres): a finer one puts centres a sweep apart more than 2^31 bins apart,
#: which mean shift refuses at every request
MIN_BIN_SIZE = 1e-3
#: where min_sigma and max_sigma may lie (metres): 1/σ² of each pixel, and summed over a cluster of
#: every pixel of an image, stays finite and non-zero in float64
SIGMA_RANGE = (1e-100, 1e100)


@dataclass(frozen=True)
class PostprocessConfig:
    """How network outputs become detections.

    class_names: the C object classes, in the order of the network's class planes.
    components_per_class: K_c, how many of the K mixture planes are real for class c (the rest are
        padding and are ignored whatever they hold).
    mean_widths: w per class in metres, the width of adaptive NMS's worst case. The defaults are the
        mean ``w`` of the KITTI training labels (``shared/data/kitti_train_labels_lidar.csv``, every
        non-DontCare label of 7,474 frames) with Car/Van/Truck → vehicle (32,731 boxes: 1.685 m),
        Pedestrian/Person_sitting → pedestrian (4,708: 0.657 m), Cyclist → bike (1,626: 0.597 m).
    probability_threshold: a pixel is foreground for class c when p_c exceeds this. ``None`` means
        1/(C+1), the paper's 1/C with its C counting the background class: the probability a pixel
        would have with no preference among the C+1 outcomes.
    bin_size, iterations: mean shift's Δ (metres) and number of iterations (paper: 0.5 m, 3).
    mean_shift: False makes every foreground pixel its own cluster (the paper's "no mean shift").
    nms: adaptive hard, adaptive soft (the best row of the paper's ablation study) or fixed-threshold NMS.
    fixed_iou_threshold: the threshold of ``NmsMode.FIXED`` (the paper's baseline: 0.1).
    min_sigma, max_sigma: σ = exp(log σ) is clamped to this range (metres), so that an underflow to
        0 or an overflow to inf cannot make 1/σ² infinite or zero for every member of a cluster; both
        within :data:`SIGMA_RANGE`.
    max_candidates: per class, how many fused clusters (the best by the score: α/(2σ̂), or p̄·α/(2σ̂)) enter
        NMS; the rest are discarded. None: all. NMS is the step whose cost grows with the square of
        the candidates, and a weakly trained classifier leaves hundreds of low-score clusters.
    max_detections: the most detections one image returns (the best by final score, all classes
        together). None: all. Building a detection (its height from its points) costs per
        detection, and the tail of a long list scores too low to matter to a user.
    min_score: a floor on the score (α/(2σ̂), or p̄·α/(2σ̂)) in 1/m: a candidate below it never enters
        NMS and a detection whose score NMS lowered below it is dropped. None: no floor.
    class_thresholds, class_bin_sizes: per class, in ``class_names`` order, the foreground threshold
        and mean shift's Δ (metres), in place of ``probability_threshold`` and ``bin_size`` for every
        class; None (the default) applies those to all. Small objects may want a smaller Δ than cars,
        and a rare class a lower threshold (``benchmarks/ap_bootstrap.py --variant``, BENCHMARKS.md).
    class_min_scores: per class, a floor on the score (1/m) in place of ``min_score``; None (the
        default) applies ``min_score`` to all. The classes' scores have different scales, so an
        operating point (``lasernet evaluate``'s score thresholds) is a floor per class.
    probability_score: False (the paper): a cluster's score is its likelihood α/(2σ̂). True: p̄·α/(2σ̂),
        p̄ the mean class probability of its members, everywhere the score is used (the candidate
        bound, NMS's order, ``min_score``, the reported score). The product of Gaussians shrinks σ̂ as
        a cluster grows, so under the likelihood alone a large cluster of weakly classified pixels
        outranks a small confident one (BENCHMARKS.md "False positives").
    mean_only: the network predicts no σ (``LaserNetConfig.predict_sigma`` false, the paper's "mean only"
        ablation; its σ is 1 m everywhere): a cluster's score is p̄, its members' mean class probability
        (paper §4: "the score of the bounding box is the class probability in this case"), where the
        likelihood α/(2σ̂) would be √n/2, the cluster's size. Needs a NMS without σ (fixed or soft), and
        ``probability_score`` false. A detection's σ then says nothing about its box.
    The module docstring says exactly what each bound changes; the defaults come from
    ``benchmarks/bench_inference_ablation.py --bounds`` (BENCHMARKS.md).
    """

    class_names: tuple[str, ...] = ("vehicle", "pedestrian", "bike")
    components_per_class: tuple[int, ...] = (3, 1, 1)
    mean_widths: tuple[float, ...] = (1.685, 0.657, 0.597)
    probability_threshold: float | None = None
    bin_size: float = 0.5
    iterations: int = 3
    mean_shift: bool = True
    nms: NmsMode = NmsMode.ADAPTIVE_SOFT
    fixed_iou_threshold: float = 0.1
    min_sigma: float = 1e-3
    max_sigma: float = 1e3
    max_candidates: int | None = DEFAULT_MAX_CANDIDATES
    max_detections: int | None = DEFAULT_MAX_DETECTIONS
    min_score: float | None = None
    class_thresholds: tuple[float, ...] | None = None
    class_bin_sizes: tuple[float, ...] | None = None
    class_min_scores: tuple[float, ...] | None = None
    probability_score: bool = False
    mean_only: bool = False

    def __post_init__(self) -> None:
        c = len(self.class_names)
        if c == 0:
            raise ValueError("class_names must name at least one class")
        check_class_names(self.class_names)
        # The kinds first: a list where a number belongs (``min_score=[1, 2, 3]`` for class_min_scores) or
        # null for a field that has no None failed below as a TypeError traceback, and True passed as 1.
        for name in _NUMBER_FIELDS:
            value = getattr(self, name)
            if not (value is None and _DEFAULTS[name] is None) and not _is_number(value):
                kind = "a number or None" if _DEFAULTS[name] is None else "a number"
                raise ValueError(f"{name} must be {kind}, got {quoted(value)}")
        for name in ("components_per_class", "mean_widths"):
            values = getattr(self, name)
            if (
                not isinstance(values, Sequence)
                or isinstance(values, str | bytes)
                or not all(_is_number(v) for v in values)
            ):
                raise ValueError(f"{name} must be a list of numbers, one per class, got {quoted(values)}")
        if len(self.components_per_class) != c or len(self.mean_widths) != c:
            raise ValueError(
                f"components_per_class ({len(self.components_per_class)}) and mean_widths "
                f"({len(self.mean_widths)}) must have one entry per class ({c})"
            )
        if any(int(k) != k or k < 1 for k in self.components_per_class):
            raise ValueError(
                f"components_per_class must be positive integers, got {self.components_per_class}"
            )
        # bounded as a sweep's coordinates are: adaptive NMS raises σ towards the mean width, and a width
        # of 1e200 m made σ² an infinite variance in the answers
        if not all(math.isfinite(w) and 0 < w <= MAX_COORDINATE for w in self.mean_widths):
            raise ValueError(
                f"mean_widths must be positive metres, at most {MAX_COORDINATE:g}, got {self.mean_widths}"
            )
        if self.probability_threshold is not None and not 0.0 <= self.probability_threshold < 1.0:
            raise ValueError(f"probability_threshold must lie in [0, 1), got {self.probability_threshold}")
        if not (math.isfinite(self.bin_size) and self.bin_size >= MIN_BIN_SIZE):
            raise ValueError(f"bin_size must be at least {MIN_BIN_SIZE:g} m, got {self.bin_size}")
        if (
            isinstance(self.iterations, bool)
            or not isinstance(self.iterations, numbers.Integral)
            or not 0 <= self.iterations <= MAX_ITERATIONS
        ):
            # bounded: each iteration is a pass over every occupied bin, and a model file is not trusted
            raise ValueError(
                f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {quoted(self.iterations)}"
            )
        for name in ("mean_shift", "probability_score", "mean_only"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {quoted(getattr(self, name))}")
        if not isinstance(self.nms, NmsMode):
            raise ValueError(f"nms must be an NmsMode, got {self.nms!r}")
        if self.mean_only and (
            self.nms in (NmsMode.ADAPTIVE_HARD, NmsMode.ADAPTIVE_SOFT) or self.probability_score
        ):
            raise ValueError(
                "mean_only (a network without σ) needs nms fixed or soft (adaptive NMS reads σ) and "
                f"probability_score false, got nms {self.nms.value}, "
                f"probability_score {self.probability_score}"
            )
        if not 0.0 <= self.fixed_iou_threshold <= 1.0:
            raise ValueError(f"fixed_iou_threshold must lie in [0, 1], got {self.fixed_iou_threshold}")
        # Far inside float64: 1/σ² stays finite and non-zero, also summed over a cluster of every pixel.
        if not (SIGMA_RANGE[0] <= self.min_sigma <= self.max_sigma <= SIGMA_RANGE[1]):
            raise ValueError(
                f"need {SIGMA_RANGE[0]:g} <= min_sigma <= max_sigma <= {SIGMA_RANGE[1]:g} (metres), got "
                f"{self.min_sigma}, {self.max_sigma}"
            )
        for name in ("max_candidates", "max_detections"):
            value = getattr(self, name)
            if value is not None and (
                isinstance(value, bool)
                or not isinstance(value, numbers.Integral)
                or not 1 <= value <= MAX_COUNT
            ):
                raise ValueError(
                    f"{name} must be a positive integer (at most {MAX_COUNT}) or None, got {quoted(value)}"
                )
        if self.min_score is not None and not (math.isfinite(self.min_score) and self.min_score >= 0):
            raise ValueError(f"min_score must be a non-negative number (1/m) or None, got {self.min_score!r}")
        for name, ok, what in (
            ("class_thresholds", lambda v: 0.0 <= v < 1.0, "probabilities in [0, 1)"),
            (
                "class_bin_sizes",
                lambda v: math.isfinite(v) and v >= MIN_BIN_SIZE,
                f"at least {MIN_BIN_SIZE:g} m",
            ),
            ("class_min_scores", lambda v: math.isfinite(v) and v >= 0, "non-negative scores (1/m)"),
        ):
            values = getattr(self, name)
            if values is None:
                continue
            if (
                not isinstance(values, Sequence)
                or isinstance(values, str | bytes)
                or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in values)
                or len(values) != c
                or not all(ok(float(v)) for v in values)
            ):
                raise ValueError(f"{name} must be None or {c} {what}, one per class, got {quoted(values)}")
            object.__setattr__(self, name, tuple(float(v) for v in values))

    @property
    def threshold(self) -> float:
        """The foreground threshold of every class without its own: ``probability_threshold`` or 1/(C+1)."""
        if self.probability_threshold is not None:
            return self.probability_threshold
        return 1.0 / (len(self.class_names) + 1)

    @property
    def score_formula(self) -> str:
        """What a detection's ``score`` is, as every answer states it (REST ``model.score``, gRPC
        ``ModelInfo.score``)."""
        if self.mean_only:
            return "probability"
        return "probability * alpha / (2 sigma)" if self.probability_score else "alpha / (2 sigma)"

    @property
    def thresholds(self) -> tuple[float, ...]:
        """The foreground threshold in effect per class: ``class_thresholds``, else :attr:`threshold`."""
        if self.class_thresholds is not None:
            return self.class_thresholds
        return (self.threshold,) * len(self.class_names)

    @property
    def bin_sizes(self) -> tuple[float, ...]:
        """Mean shift's Δ in effect per class (metres): ``class_bin_sizes``, else ``bin_size``."""
        if self.class_bin_sizes is not None:
            return self.class_bin_sizes
        return (self.bin_size,) * len(self.class_names)

    @property
    def score_floors(self) -> dict[str, float]:
        """The classes that have a score floor, name → floor (1/m): what every answer reports. A floor of 0
        keeps every box (scores are never negative), so it is no floor and is left out."""
        return {n: f for n, f in zip(self.class_names, self.min_scores, strict=True) if f}

    @property
    def min_scores(self) -> tuple[float | None, ...]:
        """The score floor in effect per class (1/m; None: none): ``class_min_scores``, else ``min_score``."""
        if self.class_min_scores is not None:
            return self.class_min_scores
        return (self.min_score,) * len(self.class_names)


def check_class_names(names: Sequence[object]) -> None:
    """Class names label every box and name the score floors (``CLASS:SCORE,...``): each a non-empty
    printable string of at most ``MAX_CLASS_NAME`` characters, without ``,`` or ``:`` and without
    spaces at its ends, none twice (ignoring case).

    Raises:
        ValueError: the first name that breaks a rule, quoted short.
    """
    seen: set[str] = set()
    for name in names:
        if (
            not isinstance(name, str)
            or not 0 < len(name) <= MAX_CLASS_NAME
            or not name.isprintable()
            or name != name.strip()
            or any(ch in ",:" for ch in name)
        ):
            raise ValueError(
                f"class_names must be printable names of 1 to {MAX_CLASS_NAME} characters, without ',' or "
                f"':' and without spaces at their ends, got {quoted(name)}"
            )
        if name.casefold() in seen:
            raise ValueError(f"class_names must differ (ignoring case); {quoted(name)} is there twice")
        seen.add(name.casefold())


#: The fields :func:`with_overrides` may not change: the classes, and whether σ is predicted, belong to the
#: network.
_FIXED_FIELDS = ("class_names", "components_per_class", "mean_only")
#: Each field's default: a field whose default is None may be set back to it with ``NAME=null``.
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PostprocessConfig)}
#: the fields that hold one real number (or None where their default is None)
_NUMBER_FIELDS = (
    "probability_threshold", "bin_size", "fixed_iou_threshold", "min_sigma", "max_sigma", "min_score",
)  # fmt: skip


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def split_override(item: str) -> tuple[str, str]:
    """A ``NAME=VALUE`` override item → (NAME stripped, VALUE's text). Raises ValueError for an item without
    ``=`` or without a name."""
    name, sep, text = item.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"a post-processing override is NAME=VALUE, got {item!r}")
    return name, text


def with_overrides(base: PostprocessConfig, overrides: Sequence[str]) -> PostprocessConfig:
    """``base`` with fields changed by ``NAME=VALUE`` strings (``bin_size=0.25``, ``nms=fixed``,
    ``max_candidates=null``, ``mean_widths=[1.7,0.6,0.6]``); VALUE is JSON, or an NmsMode value for ``nms``.

    ``probability_threshold``, ``bin_size`` and ``min_score`` set the value of every class: they clear
    ``base``'s ``class_thresholds`` / ``class_bin_sizes`` / ``class_min_scores`` unless the same overrides
    set those too (otherwise the per-class values would silently win over what was asked).

    Raises:
        ValueError: a malformed item, an unknown or fixed field (the classes and components are the
            network's), a value of the wrong kind, or a config :class:`PostprocessConfig` refuses.
    """
    changes: dict[str, object] = {}
    for item in overrides:
        name, text = split_override(item)
        if name in _FIXED_FIELDS:
            raise ValueError(f"{name} is the network's and cannot be overridden")
        if name not in _DEFAULTS:
            choices = ", ".join(n for n in _DEFAULTS if n not in _FIXED_FIELDS)
            raise ValueError(f"unknown post-processing field {name!r}; one of {choices}")
        if name == "nms":
            try:
                changes[name] = NmsMode(text.strip())
            except ValueError:
                choices = ", ".join(m.value for m in NmsMode)
                raise ValueError(f"nms must be one of {choices}, got {text.strip()!r}") from None
            continue
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            raise ValueError(f"{name}: {text!r} is not a JSON value") from None
        current = getattr(base, name)
        if value is None and _DEFAULTS[name] is None:
            changes[name] = None
            continue
        if isinstance(value, list):
            value = tuple(value)
        if isinstance(current, bool) != isinstance(value, bool):
            kind = "true or false" if isinstance(current, bool) else "a number"
            raise ValueError(f"{name} takes {kind}, got {text!r}")
        if isinstance(current, tuple) and not (
            isinstance(value, tuple) and all(isinstance(v, numbers.Real) for v in value)
        ):
            raise ValueError(f"{name} takes a list of {len(current)} numbers, got {text!r}")
        if isinstance(value, str | dict):
            raise ValueError(f"{name} takes a number, got {text!r}")
        changes[name] = value
    for single, per_class in (
        ("probability_threshold", "class_thresholds"),
        ("bin_size", "class_bin_sizes"),
        ("min_score", "class_min_scores"),
    ):
        if single in changes and per_class not in changes:
            changes[per_class] = None
    return dataclasses.replace(base, **changes)


def _check_score_floor(name: str, value: object) -> None:
    """ValueError naming the class unless ``value`` is a finite score ≥ 0 (1/m): what every floor must be,
    whatever the model."""
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"the floor of {name!r} must be a finite score ≥ 0 (1/m), got {value!r}")


def parse_score_floors(text: str) -> dict[str, float]:
    """Per-class score floors written ``"vehicle:0.4,pedestrian:1"`` (a query-string value, a CLI
    argument) → ``{"vehicle": 0.4, "pedestrian": 1.0}``. Whitespace around the parts is ignored; an empty
    text is no floor. Which class names a model has is :func:`with_score_floors`' business.

    Raises:
        ValueError: an item without ``:``, an empty name, a value that is not a number or not a finite
            score ≥ 0, or a class named twice (the message quotes the item or names the class).
    """
    floors: dict[str, float] = {}
    if not text.strip():
        return floors
    for item in text.split(","):
        name, sep, value = item.partition(":")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"{item.strip()!r} is not CLASS:SCORE (e.g. 'vehicle:0.4,pedestrian:1')")
        if name in floors:
            raise ValueError(f"{name!r} has two floors")
        # a decimal number as written in a query or a flag: float() also reads "0_5" as 5 and
        # Arabic-Indic digits, which no one means as a floor
        if not DECIMAL_NUMBER.fullmatch(value.strip()):
            raise ValueError(f"{item.strip()!r}: {value.strip()!r} is not a number") from None
        floors[name] = float(value)
        _check_score_floor(name, floors[name])
    return floors


def with_score_floors(base: PostprocessConfig, floors: Mapping[str, float]) -> PostprocessConfig:
    """``base`` with per-class score floors raised to ``floors`` (class name → floor, 1/m): each class keeps
    the higher of its own floor and the one given, so a caller can ask for fewer boxes than ``base``
    answers, never for more. Classes not named keep theirs. An empty mapping returns ``base`` itself.

    Raises:
        ValueError: a name that is not one of ``base.class_names``, or a floor that is not a finite number
            ≥ 0 (the message names it).
    """
    if not floors:
        return base
    if len(floors) > len(base.class_names):
        # before any name is listed: a request of millions of them made a message of megabytes
        raise ValueError(
            f"{len(floors)} floors for a model of {len(base.class_names)} classes "
            f"({', '.join(base.class_names)}): at most one each"
        )
    unknown = sorted(set(floors) - set(base.class_names))
    if unknown:
        # a name is the client's and any size: the message stays short (it goes into logs and answers)
        more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
        raise ValueError(
            f"no class {', '.join(quoted(n) for n in unknown[:3])}{more}; "
            f"the model's classes are {', '.join(base.class_names)}"
        )
    for name, value in floors.items():
        _check_score_floor(name, value)
    merged = tuple(
        max(own or 0.0, float(floors.get(name, 0.0)))
        for name, own in zip(base.class_names, base.min_scores, strict=True)
    )
    return dataclasses.replace(base, class_min_scores=merged)


@dataclass(frozen=True)
class RawDetections:
    """Detections of one image before they are mapped back to points, sorted by score, descending.

    label: int64[M], class index into ``PostprocessConfig.class_names``.
    probability: float64[M], mean class probability p_c of the cluster's pixels.
    alpha: float64[M], mean mixture weight α_k of the cluster's pixels.
    sigma: float64[M], the fused σ̂ in metres (the corners' Laplace scale, fused as Gaussians fuse: 1/σ̂² is
        the sum of the members' 1/σ²), after NMS (soft NMS raises it).
    score: float64[M], the likelihood α/(2σ) with that σ (p̄·α/(2σ) with ``probability_score``; with
        Soft-NMS after its decay), in 1/m.
    corners: float64[M, 4, 2], the fused BEV corners (metres, LiDAR frame, ``service.boxes`` order).
    component: int64[M], the mixture component k the detection came from.
    num_points: int64[M], the number of pixels in the cluster.
    member_indptr: int64[M+1], member_pixels: int64[sum(num_points)]: the cluster's pixels as flat
        indices into H·W (row-major); detection i's are
        ``member_pixels[member_indptr[i]:member_indptr[i+1]]``, in ascending order.
    truncated: post-processing stopped at ``max_detections``: more boxes were kept than it allows, or a
        class's NMS stopped there with candidates left, so a box beyond the answer may have passed too.
        (``max_candidates`` bounds what enters NMS; it is not counted here: its boxes score below the
        candidates kept, and only those at the very bottom of a full list would have been answered.)
    """

    label: np.ndarray
    probability: np.ndarray
    alpha: np.ndarray
    sigma: np.ndarray
    score: np.ndarray
    corners: np.ndarray
    component: np.ndarray
    num_points: np.ndarray
    member_indptr: np.ndarray
    member_pixels: np.ndarray
    truncated: bool = False

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def members(self, i: int) -> np.ndarray:
        """int64[num_points[i]], the flat pixel indices of detection i."""
        return self.member_pixels[self.member_indptr[i] : self.member_indptr[i + 1]]

    @staticmethod
    def empty() -> RawDetections:
        """No detections: every array of length 0 (``member_indptr`` is ``[0]``)."""
        floats = np.zeros(0)
        ints = np.zeros(0, dtype=np.int64)
        return RawDetections(
            label=ints,
            probability=floats,
            alpha=floats,
            sigma=floats,
            score=floats,
            corners=np.zeros((0, 4, 2)),
            component=ints,
            num_points=ints,
            member_indptr=np.zeros(1, dtype=np.int64),
            member_pixels=ints,
        )


def _check_shapes(
    class_probs: np.ndarray,
    corners: np.ndarray,
    log_sigma: np.ndarray,
    mixture_weights: np.ndarray,
    valid: np.ndarray,
    config: PostprocessConfig,
) -> tuple[int, int, int]:
    c = len(config.class_names)
    if valid.ndim != 2:
        raise ValueError(f"valid must have shape [H, W], got {valid.shape}")
    h, w = valid.shape
    if class_probs.shape != (c + 1, h, w):
        raise ValueError(f"class_probs must have shape {(c + 1, h, w)} (C+1, H, W), got {class_probs.shape}")
    if corners.ndim != 5 or corners.shape[0] != c or corners.shape[2:] != (8, h, w):
        raise ValueError(f"corners must have shape ({c}, K, 8, {h}, {w}), got {corners.shape}")
    k = corners.shape[1]
    if k < max(config.components_per_class):
        raise ValueError(
            f"corners has K={k} planes, fewer than components_per_class {config.components_per_class}"
        )
    for array, name in ((log_sigma, "log_sigma"), (mixture_weights, "mixture_weights")):
        if array.shape != (c, k, h, w):
            raise ValueError(f"{name} must have shape {(c, k, h, w)}, got {array.shape}")
    return h, w, k


def cluster_stages(
    centers_xy: np.ndarray, stage_of_point: np.ndarray, stage_class: np.ndarray, config: PostprocessConfig
) -> np.ndarray:
    """Mean shift of every (class, component) stage's box centres at once, each stage its own group, with
    its class's Δ (``config.bin_sizes``) and ``config.iterations`` (step 2 of the module docstring).

    Args:
        centers_xy: float64[2, n] box centres (metres), rows x and y; stage_of_point: int64[n] each
            centre's stage, in [0, S), the stages' points in runs ordered by class; stage_class: int64[S]
            each stage's class.

    Returns:
        int64[n] cluster labels, numbered stage after stage as one grouped call would number them; empty
        for n = 0.
    """
    bins = config.bin_sizes
    if stage_of_point.size == 0:
        return np.zeros(0, dtype=np.int64)
    classes = np.unique(stage_class).tolist()
    if len({bins[c] for c in classes}) <= 1:
        return mean_shift_clusters(
            centers_xy.T, bin_size=bins[classes[0]], iterations=config.iterations, groups=stage_of_point
        )
    # Stages are ordered by class, so each class's points form one run; a call per class with its Δ
    # gives what one call gives per group (mean_shift_clusters: groups never interact), offset.
    labels = np.empty(stage_of_point.size, dtype=np.int64)
    point_class = stage_class[stage_of_point]
    offset = 0
    for c in classes:
        run = np.flatnonzero(point_class == c)
        if run.size == 0:
            continue
        groups = stage_of_point[run]
        part = mean_shift_clusters(
            centers_xy[:, run].T, bin_size=bins[c], iterations=config.iterations, groups=groups - groups.min()
        )
        labels[run] = part + offset
        offset += int(part.max()) + 1
    return labels


def foreground_pixels(
    class_probs: np.ndarray, valid: np.ndarray, threshold: float | Sequence[float]
) -> list[np.ndarray]:
    """Per class, the pixels post-processing takes as foreground (step 1 of the module docstring).

    Args:
        class_probs: float[C+1, H, W], the background first; valid: bool[H, W]; threshold: a probability,
            or C of them (one per class).

    Returns:
        C arrays of int64 flat pixel indices (row-major over H × W), ascending: valid and p_c > threshold
        (strictly; a NaN probability is never foreground). Empty arrays when no pixel passes.
    """
    object_probs = class_probs[1:].reshape(class_probs.shape[0] - 1, -1)
    valid_flat = np.asarray(valid, dtype=bool).reshape(-1)
    per_class = [threshold] * len(object_probs) if isinstance(threshold, numbers.Real) else list(threshold)
    if len(per_class) != len(object_probs):
        raise ValueError(f"{len(per_class)} thresholds for {len(object_probs)} classes")
    return [np.flatnonzero(valid_flat & (p > t)) for p, t in zip(object_probs, per_class, strict=True)]


def postprocess(
    class_probs: np.ndarray,
    corners: np.ndarray,
    log_sigma: np.ndarray,
    mixture_weights: np.ndarray,
    valid: np.ndarray,
    config: PostprocessConfig | None = None,
) -> RawDetections:
    """Detections of one image from its network outputs (module docstring for shapes and steps).

    Args:
        class_probs: float[C+1, H, W]; corners: float[C, K, 8, H, W] metres; log_sigma: float[C, K, H, W];
        mixture_weights: float[C, K, H, W]; valid: bool[H, W].
        config: :class:`PostprocessConfig`; ``None`` means the defaults.

    Returns:
        :class:`RawDetections`, sorted by score descending; empty (with the right shapes) when no
        pixel is foreground.

    Raises:
        ValueError: when the shapes disagree with each other or with the config, or a foreground
            pixel's outputs are not finite.
    """
    config = PostprocessConfig() if config is None else config
    class_probs = np.asarray(class_probs)
    corners = np.asarray(corners)
    log_sigma = np.asarray(log_sigma)
    mixture_weights = np.asarray(mixture_weights)
    valid = np.asarray(valid, dtype=bool)
    h, w, _ = _check_shapes(class_probs, corners, log_sigma, mixture_weights, valid, config)
    pixels = h * w

    # Gather every (class, component) stage's foreground pixels into one flat set of boxes, so that
    # mean shift and fusion run once per image (stages as groups) instead of once per stage.
    stages: list[tuple[int, int, np.ndarray]] = []
    for c, foreground in enumerate(foreground_pixels(class_probs, valid, config.thresholds)):
        if foreground.size:
            stages.extend((c, k, foreground) for k in range(config.components_per_class[c]))
    total = sum(fg.size for _, _, fg in stages)
    if total == 0:
        return RawDetections.empty()

    # Boxes as coordinate planes [8, n] (the network's layout): the row-wise work is contiguous.
    # Kept in the network's float (float32 from ONNX): half the memory traffic, and every sum
    # over them below accumulates in float64.
    planes = np.empty((8, total), dtype=corners.dtype if corners.dtype == np.float32 else np.float64)
    log_s = np.empty(total)
    alpha = np.empty(total)
    # A foreground pixel's probability of its stage's class, when it enters the score.
    # Gathered whatever the score, to be checked: a +inf passes the foreground test and would be reported.
    prob = np.empty(total)
    pixel = np.empty(total, dtype=np.int64)
    stage_of_point = np.empty(total, dtype=np.int64)
    start = 0
    for index, (c, k, foreground) in enumerate(stages):
        end = start + foreground.size
        planes[:, start:end] = np.take(corners[c, k].reshape(8, pixels), foreground, axis=1)
        log_s[start:end] = log_sigma[c, k].reshape(pixels)[foreground]
        alpha[start:end] = mixture_weights[c, k].reshape(pixels)[foreground]
        prob[start:end] = class_probs[c + 1].reshape(pixels)[foreground]
        pixel[start:end] = foreground
        stage_of_point[start:end] = index
        start = end
    # Checked where every foreground value is gathered: later, a NaN α would only drop below a score floor
    # and an infinite log σ would be clipped to a bound, both hiding a broken network.
    for name, values in (("log_sigma", log_s), ("mixture_weights", alpha), ("class_probs", prob)):
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name} must be finite at foreground pixels")
    if not (config.probability_score or config.mean_only):
        prob = None  # the paper's score reads no probability beyond the foreground test
    sigma = np.exp(np.clip(log_s, math.log(config.min_sigma), math.log(config.max_sigma)))
    stage_class = np.array([c for c, _, _ in stages], dtype=np.int64)

    if config.mean_shift:
        # Box centre = mean of the four corners (service.boxes.box_centers), in float64. Built as
        # [2, n] rows and passed transposed, so that mean shift reads x and y contiguously.
        xy = np.empty((2, total))
        for axis in (0, 1):
            np.add(planes[axis], planes[axis + 2], out=xy[axis], dtype=np.float64)
            xy[axis] += planes[axis + 4]
            xy[axis] += planes[axis + 6]
            xy[axis] *= 0.25
        # a corner that is not finite makes its centre so (no sum of finite values is): said as what it
        # is, a broken network output, before mean shift refuses the centre for its range
        if not np.all(np.isfinite(xy)):
            raise ValueError("corners must be finite at foreground pixels")
        labels = cluster_stages(xy, stage_of_point, stage_class, config)
    else:
        if not np.all(np.isfinite(planes)):
            raise ValueError("corners must be finite at foreground pixels")
        labels = np.arange(total, dtype=np.int64)
    m = int(labels.max()) + 1
    fused, fused_sigma = fuse_clusters_planes(labels, planes, sigma, m)
    size = cluster_sizes(labels, m)
    if prob is None:
        cluster_alpha, cluster_prob = cluster_means(labels, alpha, m), None
    else:
        cluster_alpha, cluster_prob = cluster_means(labels, np.stack([alpha, prob]), m)
    cluster_stage = np.empty(m, dtype=np.int64)
    cluster_stage[labels] = stage_of_point
    stage_component = np.array([k for _, k, _ in stages], dtype=np.int64)
    cluster_class = stage_class[cluster_stage]
    # Pixels grouped by cluster; stable, so each cluster's pixels stay in ascending order. Labels
    # below 2¹⁶ sort as uint16, which numpy radix-sorts (several times faster).
    keys = labels.astype(np.uint16) if m <= 1 << 16 else labels
    grouped_pixels = pixel[np.argsort(keys, kind="stable")]
    member_start = np.cumsum(size) - size

    # The score is the likelihood α/(2σ̂) of a box of weight `weight`: α, or p̄·α (probability_score);
    # NMS starts from it (adaptive soft NMS lowers it by raising σ, Soft-NMS by its own decay). Without σ
    # (mean_only) it is p̄ itself.
    weight = cluster_alpha if cluster_prob is None or config.mean_only else cluster_alpha * cluster_prob
    # Clusters are numbered stage after stage, so each class's candidates form one run.
    if config.mean_only:
        assert cluster_prob is not None
        cluster_score = cluster_prob
    else:
        cluster_score = likelihood_score(weight, fused_sigma)
    kept, kept_sigma, kept_score = [], [], []
    limit = config.max_detections
    truncated = False
    for c in np.unique(cluster_class).tolist():
        candidates = _bounded_candidates(np.flatnonzero(cluster_class == c), cluster_score, c, config)
        keep, nms_sigma, score = _suppress(
            fused[candidates],
            fused_sigma[candidates],
            weight[candidates],
            cluster_score[candidates],
            config.mean_widths[c],
            config,
        )
        # NMS stops once it has kept `limit`: with candidates left, one of them might have been kept too,
        # unless a kept box falls below the class's floor: those left score no higher (NMS takes them in
        # the order of their final scores, which it only lowers), so none of them would pass it either.
        floor = config.min_scores[c]
        truncated |= (
            limit is not None
            and keep.size >= limit
            and candidates.size > limit
            and (floor is None or float(score.min()) >= floor)
        )
        kept.append(candidates[keep])
        kept_sigma.append(nms_sigma)
        kept_score.append(score)
    score = np.concatenate(kept_score)
    order = np.argsort(-score, kind="stable")
    all_kept = np.concatenate(kept)
    floors = config.min_scores
    if any(f is not None for f in floors):
        # Soft NMS lowers scores: what fell below its class's floor goes too.
        floor = np.array([-np.inf if f is None else f for f in floors])
        order = order[score[order] >= floor[cluster_class[all_kept[order]]]]
    if limit is not None and order.size > limit:
        truncated, order = True, order[:limit]
    if order.size == 0:
        return RawDetections.empty()
    chosen = all_kept[order]
    num_points = size[chosen].astype(np.int64)
    indptr = np.concatenate([[0], np.cumsum(num_points)]).astype(np.int64)
    # Flat positions of every kept member: its cluster's run start plus 0 … num_points−1.
    within = np.arange(int(indptr[-1]), dtype=np.int64) - np.repeat(indptr[:-1], num_points)
    member_pixels = grouped_pixels[np.repeat(member_start[chosen], num_points) + within]
    label = cluster_class[chosen]
    if cluster_prob is not None:
        probability = cluster_prob[chosen]
    else:
        # Without probability_score the class probability is only reported, so it is averaged over
        # the kept clusters alone.
        object_probs = class_probs[1:].reshape(len(config.class_names), pixels)
        member_probability = object_probs[np.repeat(label, num_points), member_pixels].astype(np.float64)
        probability = np.add.reduceat(member_probability, indptr[:-1]) / num_points
    return RawDetections(
        label=label,
        probability=probability,
        alpha=cluster_alpha[chosen],
        sigma=np.concatenate(kept_sigma)[order],
        score=score[order],
        corners=fused[chosen],
        component=stage_component[cluster_stage[chosen]],
        num_points=num_points,
        member_indptr=indptr,
        member_pixels=member_pixels,
        truncated=bool(truncated),
    )


def _bounded_candidates(
    candidates: np.ndarray, score: np.ndarray, c: int, config: PostprocessConfig
) -> np.ndarray:
    """Class ``c``'s clusters that enter NMS: its score floor and ``max_candidates`` applied, in cluster
    order.

    Kept in ascending cluster order, so NMS breaks score ties by the same index order as unbounded.
    """
    floor = config.min_scores[c]
    if floor is not None:
        candidates = candidates[score[candidates] >= floor]
    if config.max_candidates is not None and candidates.size > config.max_candidates:
        best = np.argsort(-score[candidates], kind="stable")[: config.max_candidates]
        candidates = candidates[np.sort(best)]
    return candidates


def _suppress(
    corners: np.ndarray,
    sigma: np.ndarray,
    weight: np.ndarray,
    score: np.ndarray,
    mean_width: float,
    config: PostprocessConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NMS over one class's candidates: (kept indices in score order, their σ, their scores). ``score``
    is the candidates' score, the likelihood weight/(2σ) (weight: α, or p̄·α) or p̄ (``mean_only``); the
    adaptive NMS recomputes it from ``weight`` and the σ it raises.

    At most ``config.max_detections`` are kept: the image keeps no more, and the taken order is the
    order of the final scores, so the loop can stop there.
    """
    limit = config.max_detections
    if config.nms is NmsMode.FIXED:
        keep = nms(corners, score, iou_threshold=config.fixed_iou_threshold, max_keep=limit)
        return keep, sigma[keep], score[keep]
    if config.nms is NmsMode.SOFT:
        keep, soft_score = soft_nms(corners, score, max_keep=limit)
        return keep, sigma[keep], soft_score
    result = adaptive_nms(
        corners,
        sigma,
        weight,
        mean_width=mean_width,
        soft=config.nms is NmsMode.ADAPTIVE_SOFT,
        max_keep=limit,
    )
    return result.keep, result.sigma, result.score
