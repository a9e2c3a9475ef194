"""Slow references for the post-processing: exact mean shift, loop fusion and shapely NMS.

Each follows the paper's text with plain Python loops so that it can be read against it; the tests
and ``benchmarks/bench_postprocess.py`` compare ``service.meanshift`` and ``service.nms`` with them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from typing import Any

import numpy as np

from service.reference.geometry import iou_shapely_paired


def binned_mean_shift_reference(
    centers: np.ndarray, *, bin_size: float, iterations: int, exact: bool = False
) -> np.ndarray:
    """The steps of ``service.meanshift``'s module docstring, one bin at a time with a dict.

    Keys are (floor(x/Δ), floor(y/Δ)); each occupied bin starts with its mean and count; every
    iteration updates all means at once from the previous ones over the bin and its eight grid
    neighbours with K = exp(−d²/(2Δ²)), then every entity takes the key of its new mean and entities
    sharing a key merge (count-weighted mean). Cluster ids follow the sorted final keys.

    exact: positions and sums in exact rational arithmetic (fractions.Fraction, the kernel's float
    value taken exactly): no rounding decides a bin, as none should where float64 can hold the means
    exactly (centres on a grid of the bin size).

    Returns:
        int64[N] cluster id per centre.
    """
    points = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    number: Callable[[float], Any] = Fraction if exact else float
    bin_size = number(bin_size)

    def key(x: float, y: float) -> tuple[int, int]:
        return math.floor(x / bin_size), math.floor(y / bin_size)

    points = [(number(x), number(y)) for x, y in points.tolist()]  # type: ignore[assignment]
    keys = [key(x, y) for x, y in points]
    lo_x, hi_x = min(k[0] for k in keys), max(k[0] for k in keys)
    lo_y, hi_y = min(k[1] for k in keys), max(k[1] for k in keys)
    # entity key -> [sum of x, sum of y, count, set of point indices]
    entities: dict[tuple[int, int], list] = {}
    for index, k in enumerate(keys):
        entity = entities.setdefault(k, [0, 0, 0, set()])
        entity[0] += points[index][0]
        entity[1] += points[index][1]
        entity[2] += 1
        entity[3].add(index)
    means = {k: (e[0] / e[2], e[1] / e[2], e[2], e[3]) for k, e in entities.items()}
    for _ in range(iterations):
        updated = {}
        for (kx, ky), (mx, my, count, members) in means.items():
            num_x = num_y = den = number(0.0)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    other = means.get((kx + dx, ky + dy))
                    if other is None:
                        continue
                    ox, oy, ocount, _ = other
                    kernel = math.exp(-float((mx - ox) ** 2 + (my - oy) ** 2) / float(2 * bin_size**2))
                    weight = number(kernel) * ocount
                    num_x += weight * (ox - mx)
                    num_y += weight * (oy - my)
                    den += weight
            # the weighted mean of the neighbours, as the mean plus the weighted mean of the steps to them
            updated[(kx, ky)] = (mx + num_x / den, my + num_y / den, count, members)
        merged: dict[tuple[int, int], list] = {}
        for mx, my, count, members in updated.values():
            new_x, new_y = key(mx, my)
            # Means stay inside the centres' bounding box; the clip only absorbs rounding.
            new_key = (min(max(new_x, lo_x), hi_x), min(max(new_y, lo_y), hi_y))
            entity = merged.setdefault(new_key, [0, 0, 0, set()])
            entity[0] += count * mx
            entity[1] += count * my
            entity[2] += count
            entity[3] |= members
        means = {k: (e[0] / e[2], e[1] / e[2], e[2], e[3]) for k, e in merged.items()}
    labels = np.zeros(len(points), dtype=np.int64)
    for cluster, k in enumerate(sorted(means)):
        for index in means[k][3]:
            labels[index] = cluster
    return labels


def exact_mean_shift(
    centers: np.ndarray,
    bandwidth_sq: float,
    *,
    tolerance: float = 1e-7,
    max_iterations: int = 1000,
    mode_tolerance: float | None = None,
) -> np.ndarray:
    """Exact Gaussian-kernel mean shift of every centre to its mode, then modes grouped.

    Every point y starts at its own centre and moves to y ← Σ_j K(y, c_j) c_j / Σ_j K(y, c_j) with
    K(y, c) = exp(−‖y − c‖² / bandwidth_sq) over all centres, until it moves less than ``tolerance``
    (metres). Points whose modes lie within ``mode_tolerance`` of each other, directly or through a
    chain of such modes, share a cluster.

    Args:
        centers: float[N, 2], metres.
        bandwidth_sq: the kernel's squared bandwidth in m² (Δx² + Δy² for the binned version).
        tolerance: convergence threshold on a step, metres.
        max_iterations: cap on the steps of one point.
        mode_tolerance: metres; default √bandwidth_sq / 10.

    Returns:
        int64[N], cluster ids numbered by first appearance.
    """
    points = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    if mode_tolerance is None:
        mode_tolerance = math.sqrt(bandwidth_sq) / 10.0
    modes = []
    for start in points:
        y = start.copy()
        for _ in range(max_iterations):
            kernel = np.exp(-((points - y) ** 2).sum(axis=1) / bandwidth_sq)
            moved = (kernel[:, None] * points).sum(axis=0) / kernel.sum()
            step = float(np.hypot(*(moved - y)))
            y = moved
            if step < tolerance:
                break
        modes.append(y)

    labels = [-1] * len(modes)
    next_label = 0
    for i in range(len(modes)):
        if labels[i] != -1:
            continue
        labels[i] = next_label
        stack = [i]
        while stack:
            a = stack.pop()
            for b in range(len(modes)):
                if labels[b] == -1 and math.dist(modes[a], modes[b]) <= mode_tolerance:
                    labels[b] = next_label
                    stack.append(b)
        next_label += 1
    return np.array(labels, dtype=np.int64)


def fuse_clusters_reference(
    labels: np.ndarray, corners: np.ndarray, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. 5 with loops: b̂ = Σ w b / Σ w, w = 1/σ², σ̂² = 1 / Σ 1/σ². Clusters 0 … max(labels)."""
    labels = [int(v) for v in labels]
    m = max(labels) + 1 if labels else 0
    fused = np.zeros((m, 4, 2))
    fused_sigma = np.zeros(m)
    for cluster in range(m):
        weight_sum = 0.0
        box_sum = np.zeros((4, 2))
        for j, label in enumerate(labels):
            if label == cluster:
                w = 1.0 / float(sigma[j]) ** 2
                weight_sum += w
                box_sum += w * np.asarray(corners[j], dtype=np.float64)
        fused[cluster] = box_sum / weight_sum
        fused_sigma[cluster] = math.sqrt(1.0 / weight_sum)
    return fused, fused_sigma


def _shapely_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boxes by the geometry reference (GEOS on its 1e-9 m grid: the plain overlay is not
    reliable for nearly coincident edges), at most 1 as the runtime's is (a box against itself came out
    1.0000000000000004, past an iou_threshold of 1)."""
    return min(float(iou_shapely_paired(a[None], b[None])[0]), 1.0)


def _tolerated(sigma_1: float, sigma_2: float, width: float) -> float:
    if sigma_1 + sigma_2 < width:
        return (sigma_1 + sigma_2) / (2 * width - sigma_1 - sigma_2)
    return 1.0


def adaptive_nms_shapely_reference(
    corners: np.ndarray, sigma: np.ndarray, alpha: np.ndarray, *, mean_width: float, soft: bool
) -> tuple[list[int], list[float], list[float]]:
    """Adaptive NMS (paper §3.6) with one shapely IoU per pair.

    Repeatedly takes the remaining box with the highest likelihood α/(2σ) (ties: lower index). Every
    other remaining box whose IoU with it exceeds t(σ_taken, σ_other) is removed (hard) or (soft) has
    its σ raised to the value that makes t equal the IoU, σ = 2wu/(1+u) − σ_taken, and is rescored.

    Returns:
        (kept indices in the order taken, their final σ, their final scores).
    """
    n = len(corners)
    sigma = [float(s) for s in sigma]
    score = [float(alpha[i]) / (2.0 * sigma[i]) for i in range(n)]
    remaining = list(range(n))
    kept = []
    while remaining:
        best = max(remaining, key=lambda j: (score[j], -j))
        remaining.remove(best)
        kept.append(best)
        survivors = []
        for j in remaining:
            iou = _shapely_iou(corners[best], corners[j])
            if iou > _tolerated(sigma[best], sigma[j], mean_width):
                if not soft:
                    continue
                sigma[j] = 2 * mean_width * iou / (1 + iou) - sigma[best]
                score[j] = float(alpha[j]) / (2.0 * sigma[j])
            survivors.append(j)
        remaining = survivors
    return kept, [sigma[i] for i in kept], [score[i] for i in kept]


def nms_shapely_reference(corners: np.ndarray, scores: np.ndarray, *, iou_threshold: float) -> list[int]:
    """Plain greedy NMS with a fixed IoU threshold: the highest score wins, IoU > threshold is removed."""
    remaining = list(range(len(corners)))
    kept = []
    while remaining:
        best = max(remaining, key=lambda j: (float(scores[j]), -j))
        remaining.remove(best)
        kept.append(best)
        remaining = [j for j in remaining if _shapely_iou(corners[best], corners[j]) <= iou_threshold]
    return kept


def soft_nms_shapely_reference(
    corners: np.ndarray, scores: np.ndarray, *, tau: float = 0.5
) -> list[tuple[int, float]]:
    """Gaussian Soft-NMS with shapely IoU: (index, final score) in the order taken."""
    current = {j: float(scores[j]) for j in range(len(corners))}
    out = []
    while current:
        best = max(current, key=lambda j: (current[j], -j))
        out.append((best, current.pop(best)))
        for j in current:
            current[j] *= math.exp(-(_shapely_iou(corners[best], corners[j]) ** 2) / tau)
    return out
