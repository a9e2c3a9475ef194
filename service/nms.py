"""Likelihood score and non-maximum suppression: adaptive (hard and soft, paper §3.6) and fixed.

Adaptive NMS. Two boxes of one class, each a Gaussian over its corners with standard deviation σ,
may overlap by up to the worst case of two side-by-side objects of the class's mean width w
displaced by their σs towards each other::

    t(σ₁, σ₂) = (σ₁ + σ₂) / (2w − σ₁ − σ₂)   if σ₁ + σ₂ < w,   else 1.

Greedy: take the remaining box with the highest likelihood α/(2σ) (ties: the lower index); every
other remaining box whose IoU u with it *exceeds* t(σ_taken, σ_other) is

- removed (hard NMS: the less likely box is wrong), or
- (soft NMS: its σ is wrong) given the σ' that makes t equal u, σ' = 2wu/(1 + u) − σ_taken (always
  larger than its σ, since u > t), and rescored α/(2σ'); it stays in the race, so the order of the
  remaining boxes follows the new scores;

and the process repeats until no box remains. A taken box never changes again, so the taken
order is the order of the final scores.

Edge cases, all of them consequences of the strict "exceeds":

- boxes that do not overlap (IoU 0) never interact, whatever their σ;
- when σ₁ + σ₂ ≥ w, t = 1 and nothing is suppressed: IoU is clipped to [0, 1], so it never exceeds
  1. Two identical boxes with large σ are therefore both kept — their variances say they may be two
  objects side by side; with small σ the less likely one goes (hard) or gets σ' = w − σ_taken (soft,
  u = 1);
- soft NMS never removes a box; its score only falls.

Fixed NMS (the paper's baseline for the ablation): the same greedy loop with a constant threshold,
IoU > threshold removes the lower-scored box.

Soft-NMS (Bodla et al., ICCV 2017; the ablation's "Soft" row, no threshold): the same greedy order,
but every remaining box overlapping the taken one has its score multiplied by exp(−u²/τ) (Gaussian
decay, τ = 0.5 as in that paper) instead of being removed. The paper notes it breaks the probabilistic
reading of the score; it is here to reproduce the comparison.

Cost. The IoU of every pair that can overlap (axis-aligned bounds intersect; found with a sweep
over the boxes sorted by their lower x bound, never an N × N mask) is computed in one vectorised
call when there are at most ``_PRECOMPUTE_MAX_PAIRS`` such pairs — the normal case after mean shift,
a few hundred boxes. Beyond that (every point its own box, the no-mean-shift ablation) each step
computes only the row of the box it takes, against the remaining boxes whose bounds meet it, so hard
NMS does not pay for the pairs among boxes that an earlier step removed (soft NMS, which removes
nothing, pays one such call per box: seconds for tens of thousands of boxes). Both give the same
result. The greedy loop itself is scalar Python over each taken box's few overlapping neighbours,
with a heap for the most likely remaining box.

Adaptive NMS skips the IoU of every pair whose σs already sum to w or more: their tolerated IoU is
1, which no IoU exceeds, and σ only grows (soft NMS raises it, hard NMS never changes it), so such a
pair can never interact — the result is the same. A weak classifier's many low-score clusters have
σ of metres, so this removes most of the pairs (measured on a real KITTI sweep with the shipped
model: 21,477 pairs with overlapping bounds, 426 of them with σ₁ + σ₂ < w).

``max_keep`` stops the loop once that many boxes are taken: since the taken order is the order of
the final scores, the result is the first ``max_keep`` entries of the unbounded one.
"""

from __future__ import annotations

import enum
import heapq
import math
from dataclasses import dataclass

import numpy as np

from service.boxes import rotated_iou_bev, rotated_iou_bev_paired

# Candidate pairs (bounds overlapping in x) up to which all IoUs are computed at once; the clipping
# kernel takes ~2 µs a pair and ~0.3 ms a call, so this bounds that step to about half a second.
_PRECOMPUTE_MAX_PAIRS = 200_000

# Pairs are skipped when σᵢ + σⱼ ≥ w·(1 + this). Exactly, σ only grows; a soft update's rounding can
# lower it by an ulp or so of w, so the margin keeps a pair whose σ-sum sits on w within reach.
_SIGMA_SUM_MARGIN = 1e-9


class NmsMode(enum.Enum):
    """Which suppression the pipeline runs (paper §3.6 and its ablation study, §4.2)."""

    ADAPTIVE_HARD = "adaptive_hard"
    ADAPTIVE_SOFT = "adaptive_soft"
    FIXED = "fixed"
    #: Soft-NMS of Bodla et al. (2017), Gaussian decay of the score: the ablation's "Soft, N/A" row.
    SOFT = "soft"


@dataclass(frozen=True)
class NmsResult:
    """Outcome of :func:`adaptive_nms`.

    keep: int64[K], indices into the input boxes, in descending order of final score (the order taken).
    sigma: float64[K], the kept boxes' σ in metres (raised by soft NMS, else the input σ).
    score: float64[K], the kept boxes' likelihood α/(2σ) with that σ, in 1/m.
    """

    keep: np.ndarray
    sigma: np.ndarray
    score: np.ndarray


def likelihood_score(alpha: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Likelihood of a box at its own mixture mean, α/(2σ) (paper §3.6).

    alpha: float[...], mixture weight; sigma: float[...], metres, positive. Broadcasts.
    Returns float64[...] in 1/m (the density of a Laplace of scale σ at its mode, times α).
    """
    return np.asarray(alpha, dtype=np.float64) / (2.0 * np.asarray(sigma, dtype=np.float64))


def tolerated_iou(sigma_i: np.ndarray, sigma_j: np.ndarray, mean_width: float) -> np.ndarray:
    """Maximum IoU tolerated between two boxes, t = (σᵢ+σⱼ)/(2w−σᵢ−σⱼ) if σᵢ+σⱼ < w else 1.

    sigma_i, sigma_j: float[...] metres (broadcast); mean_width: w, metres. Returns float64[...] in [0, 1].
    """
    total = np.asarray(sigma_i, dtype=np.float64) + np.asarray(sigma_j, dtype=np.float64)
    below = total < mean_width
    # 2w − s > w > 0 wherever s < w; elsewhere the denominator is replaced so nothing divides by ≤ 0.
    denominator = np.where(below, 2.0 * mean_width - total, 1.0)
    return np.where(below, total / denominator, 1.0)


def raised_sigma(iou: np.ndarray, sigma_kept: np.ndarray, mean_width: float) -> np.ndarray:
    """The σⱼ that makes t(σ_kept, σⱼ) equal an observed IoU u: σⱼ = 2wu/(1+u) − σ_kept (soft NMS).

    iou: float[...] in [0, 1]; sigma_kept: float[...] metres; mean_width: w, metres. Returns
    float64[...] metres. At u = 1 this is w − σ_kept, the smallest σⱼ with t = 1.
    """
    u = np.asarray(iou, dtype=np.float64)
    return 2.0 * mean_width * u / (1.0 + u) - np.asarray(sigma_kept, dtype=np.float64)


def _as_boxes(corners: np.ndarray) -> np.ndarray:
    boxes = np.asarray(corners, dtype=np.float64)
    if boxes.ndim != 3 or boxes.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape [N, 4, 2], got {boxes.shape}")
    if not np.all(np.isfinite(boxes)):
        raise ValueError("corners must be finite (found NaN or inf)")
    return boxes


def _as_per_box(values: np.ndarray, n: int, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return array


class _PairIou:
    """IoU of box pairs for the greedy loop: all overlapping pairs at once, or one row per step.

    ``sigma_limit`` (adaptive NMS: w·(1 + margin), with the boxes' ``sigma``): pairs whose σs sum to
    at least it are left out, as if they did not overlap (module docstring).
    """

    def __init__(
        self, boxes: np.ndarray, sigma: np.ndarray | None = None, sigma_limit: float | None = None
    ) -> None:
        n = boxes.shape[0]
        self._boxes = boxes
        self._lo = boxes.min(axis=1)
        self._hi = boxes.max(axis=1)
        self._sigma = sigma if sigma_limit is not None else None
        self._sigma_limit = sigma_limit
        # Only boxes that can pair with some box take part in the sweep: with σ-pruning, a box whose
        # σ plus the smallest σ reaches the limit pairs with none.
        if self._sigma is not None and n:
            (active,) = np.nonzero(self._sigma + self._sigma.min() < sigma_limit)
        else:
            active = np.arange(n)
        order = active[np.argsort(self._lo[active, 0], kind="stable")]
        lo_x = self._lo[order, 0]
        # For the k-th box in x order, the boxes after it whose lower x bound is below its upper one.
        end = np.searchsorted(lo_x, self._hi[order, 0], side="left")
        count = np.maximum(end - np.arange(order.size) - 1, 0)
        total = int(count.sum())
        self._neighbours: list[list[tuple[int, float]]] | None = None
        self._remaining = np.ones(n, dtype=bool)
        if total > _PRECOMPUTE_MAX_PAIRS:
            return
        first = np.repeat(np.arange(order.size), count)
        second = first + 1 + (np.arange(total) - np.repeat(np.cumsum(count) - count, count))
        a, b = order[first], order[second]
        meets = (self._lo[a, 1] < self._hi[b, 1]) & (self._lo[b, 1] < self._hi[a, 1])
        if self._sigma is not None:
            meets &= self._sigma[a] + self._sigma[b] < sigma_limit
        a, b = a[meets], b[meets]
        iou = rotated_iou_bev_paired(boxes[a], boxes[b]) if a.size else np.zeros(0)
        overlapping = iou > 0.0
        self._neighbours = [[] for _ in range(n)]
        triples = zip(
            a[overlapping].tolist(), b[overlapping].tolist(), iou[overlapping].tolist(), strict=True
        )
        for i, j, u in triples:
            self._neighbours[i].append((j, u))
            self._neighbours[j].append((i, u))

    def gone(self, i: int) -> None:
        """Box i was taken or removed: later rows need not include it."""
        self._remaining[i] = False

    def row(self, i: int) -> list[tuple[int, float]]:
        """(j, IoU) for the boxes j overlapping box i (IoU > 0); may include boxes already gone."""
        if self._neighbours is not None:
            return self._neighbours[i]
        meets = (
            self._remaining
            & (self._lo[:, 0] < self._hi[i, 0])
            & (self._lo[i, 0] < self._hi[:, 0])
            & (self._lo[:, 1] < self._hi[i, 1])
            & (self._lo[i, 1] < self._hi[:, 1])
        )
        if self._sigma is not None:
            meets &= self._sigma[i] + self._sigma < self._sigma_limit
        (cols,) = np.nonzero(meets)
        if cols.size == 0:
            return []
        vals = rotated_iou_bev(self._boxes[i : i + 1], self._boxes[cols])[0]
        overlapping = vals > 0.0
        return list(zip(cols[overlapping].tolist(), vals[overlapping].tolist(), strict=True))


def _greedy(
    boxes: np.ndarray,
    score: np.ndarray,
    sigma: np.ndarray,
    alpha: np.ndarray,
    *,
    mean_width: float,
    soft: bool,
    fixed_threshold: float | None,
    decay_tau: float | None = None,
    max_keep: int | None = None,
) -> np.ndarray:
    """The greedy loop shared by the adaptive, fixed and Soft-NMS; updates ``score`` and ``sigma`` in place.

    With ``decay_tau`` (Soft-NMS) every overlapping remaining box has its score multiplied by
    exp(−IoU²/τ) instead of being tested against a threshold. With ``max_keep`` the loop stops once
    that many boxes are taken (the boxes not taken keep whatever score and σ they had then).

    Scalar Python over each taken box's few overlapping neighbours (a box overlaps a handful of
    others), with a heap for "the most likely remaining box": per-step numpy calls on arrays of a
    few elements would cost more than the arithmetic. The formulas are those of
    :func:`tolerated_iou`, :func:`raised_sigma` and :func:`likelihood_score`, in the same order of
    floating-point operations.
    """
    n = boxes.shape[0]
    limit = n if max_keep is None else min(n, max_keep)
    adaptive = decay_tau is None and fixed_threshold is None
    pairs = _PairIou(boxes, sigma, mean_width * (1.0 + _SIGMA_SUM_MARGIN)) if adaptive else _PairIou(boxes)
    current_sigma = sigma.tolist()
    current_score = score.tolist()
    weights = alpha.tolist()
    remaining = [True] * n
    # (−score, index): the most likely box first, ties to the lower index. A soft update pushes
    # the box again with its new score; the stale entry is recognised by its score and skipped.
    heap = [(-value, i) for i, value in enumerate(current_score)]
    heapq.heapify(heap)
    keep: list[int] = []
    while heap and len(keep) < limit:
        negative, i = heapq.heappop(heap)
        if not remaining[i] or -negative != current_score[i]:
            continue
        keep.append(i)
        remaining[i] = False
        pairs.gone(i)
        sigma_i = current_sigma[i]
        for j, iou in pairs.row(i):
            if not remaining[j]:
                continue
            if decay_tau is not None:
                current_score[j] *= math.exp(-iou * iou / decay_tau)
                heapq.heappush(heap, (-current_score[j], j))
                continue
            if fixed_threshold is not None:
                threshold = fixed_threshold
            else:
                total = sigma_i + current_sigma[j]
                threshold = total / (2.0 * mean_width - total) if total < mean_width else 1.0
            if iou <= threshold:
                continue
            if soft:
                # Mathematically above σ_j whenever the IoU passed the threshold; at the threshold itself
                # rounding can put it an ulp below, and a score must never rise.
                current_sigma[j] = max(current_sigma[j], 2.0 * mean_width * iou / (1.0 + iou) - sigma_i)
                current_score[j] = weights[j] / (2.0 * current_sigma[j])
                heapq.heappush(heap, (-current_score[j], j))
            else:
                remaining[j] = False
                pairs.gone(j)
    score[:] = current_score
    sigma[:] = current_sigma
    return np.array(keep, dtype=np.int64)


def _check_max_keep(max_keep: int | None) -> None:
    if max_keep is not None and (isinstance(max_keep, bool) or int(max_keep) != max_keep or max_keep < 0):
        raise ValueError(f"max_keep must be a non-negative integer or None, got {max_keep!r}")


def adaptive_nms(
    corners: np.ndarray,
    sigma: np.ndarray,
    alpha: np.ndarray,
    *,
    mean_width: float,
    soft: bool,
    max_keep: int | None = None,
) -> NmsResult:
    """Adaptive NMS of one class's boxes (module docstring), hard or soft.

    Args:
        corners: float[N, 4, 2], BEV corners in metres (any vertex order tracing the boundary).
        sigma: float[N], corner standard deviation in metres, positive.
        alpha: float[N], mixture weight of each box's component.
        mean_width: w, the class's mean box width in metres.
        soft: raise the σ of offending boxes instead of removing them.
        max_keep: stop after this many boxes are kept (None: no limit). The result is the first
            ``max_keep`` entries of the unbounded result.

    Returns:
        :class:`NmsResult` with the kept boxes in descending order of final score. Empty input gives
        empty arrays.

    Raises:
        ValueError: on mismatched shapes, non-finite values, σ ≤ 0, w ≤ 0 or a negative ``max_keep``.
    """
    _check_max_keep(max_keep)
    boxes = _as_boxes(corners)
    n = boxes.shape[0]
    std = _as_per_box(sigma, n, "sigma").copy()
    weight = _as_per_box(alpha, n, "alpha")
    if not (np.isfinite(mean_width) and mean_width > 0):
        raise ValueError(f"mean_width must be a positive number of metres, got {mean_width}")
    if n and std.min() <= 0:
        raise ValueError("sigma must be positive")
    score = likelihood_score(weight, std)
    keep = _greedy(
        boxes,
        score,
        std,
        weight,
        mean_width=float(mean_width),
        soft=soft,
        fixed_threshold=None,
        max_keep=max_keep,
    )
    return NmsResult(keep=keep, sigma=std[keep], score=score[keep])


def nms(
    corners: np.ndarray, scores: np.ndarray, *, iou_threshold: float, max_keep: int | None = None
) -> np.ndarray:
    """Plain greedy NMS with a fixed IoU threshold (the paper's baseline, e.g. 0.1).

    Args:
        corners: float[N, 4, 2], BEV corners in metres.
        scores: float[N], finite; higher wins (ties: the lower index).
        iou_threshold: a box whose IoU with a kept box exceeds this is removed; in [0, 1].
        max_keep: stop after this many boxes are kept (None: no limit); the unbounded result's prefix.

    Returns:
        int64[K], kept indices in descending score order. Empty input gives an empty array.
    """
    _check_max_keep(max_keep)
    boxes = _as_boxes(corners)
    n = boxes.shape[0]
    score = _as_per_box(scores, n, "scores").copy()
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must lie in [0, 1], got {iou_threshold}")
    unused = np.zeros(n)
    return _greedy(
        boxes,
        score,
        unused,
        unused,
        mean_width=1.0,
        soft=False,
        fixed_threshold=float(iou_threshold),
        max_keep=max_keep,
    )


def soft_nms(
    corners: np.ndarray, scores: np.ndarray, *, tau: float = 0.5, max_keep: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian Soft-NMS (module docstring): no box is removed, overlapped scores decay.

    Args:
        corners: float[N, 4, 2], BEV corners in metres.
        scores: float[N], finite and ≥ 0; higher wins (ties: the lower index).
        tau: τ of the decay exp(−IoU²/τ), > 0.
        max_keep: stop after this many boxes are taken (None: all N); the unbounded result's prefix.

    Returns:
        (keep int64[N] in descending order of final score, the final scores float64[N] in that order;
        N = min(N, max_keep) with ``max_keep``).
        Empty input gives empty arrays.
    """
    _check_max_keep(max_keep)
    boxes = _as_boxes(corners)
    n = boxes.shape[0]
    score = _as_per_box(scores, n, "scores").astype(np.float64)
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be positive, got {tau}")
    unused = np.zeros(n)
    keep = _greedy(
        boxes,
        score,
        unused,
        unused,
        mean_width=1.0,
        soft=False,
        fixed_threshold=None,
        decay_tau=float(tau),
        max_keep=max_keep,
    )
    return keep, score[keep]
