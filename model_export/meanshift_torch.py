"""Torch port of :mod:`service.meanshift`: the binned mean shift (discrete) and the fusion (differentiable).

:func:`mean_shift_clusters_torch` follows the step-by-step algorithm of ``service.meanshift``'s module
docstring exactly (keys, entities sorted by (group, x index, y index), three update-and-merge
iterations over the nine neighbour offsets, keys clipped to each group's initial key range, dense
labels in key order), in float64, with sorted keys and binary search for the neighbours. It returns the same
partition AND the same cluster numbering as :func:`service.meanshift.mean_shift_clusters`. The update's
sums over the nine neighbours run in numpy's order (row by row). What may still round differently:
the bins' first means (numpy sums them over 8 lanes, torch with ``index_add_``), the merges' sums
(``index_add_`` against ``np.bincount``; on CUDA ``index_add_`` adds in no fixed order) and ``exp``
(torch's and numpy's can differ in the last bit). Each can decide a bin only for a mean within an ulp
of a bin edge.

:func:`fuse_clusters_torch` is equation (5); gradients flow to every member's corners and σ. The
clustering has no gradient (its inputs are detached), as in the paper, where only the fusion and the
decoding are differentiated.
"""

from __future__ import annotations

import math

import torch

__all__ = ["fuse_clusters_torch", "mean_shift_clusters_torch"]

# Same limit as service.meanshift: keeps the int64 linear keys from overflowing.
_MAX_BINS_PER_AXIS = 2**31
_OFFSETS = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


def mean_shift_clusters_torch(
    centers: torch.Tensor,
    *,
    bin_size: float = 0.5,
    iterations: int = 3,
    groups: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cluster 2D box centres (the algorithm of ``service.meanshift``, steps 1–4).

    Args:
        centers: float[N, 2] metres (x, y), any float dtype and device; detached and computed in float64.
        bin_size: Δ metres (paper 0.5); iterations: T (paper 3; 0 returns the occupied bins).
        groups: optional int[N] ≥ 0 (e.g. (image · C + class) · K + component); groups never interact
            and clusters are numbered group after group.

    Returns:
        int64[N] on ``centers``'s device: dense cluster ids 0 … M−1 in ascending (group, final key) order,
        identical to :func:`service.meanshift.mean_shift_clusters`. Empty input → empty.

    Raises:
        ValueError: bad shapes, non-finite centres, bin_size ≤ 0, negative iterations or groups, or
            centres beyond ±2³¹ bins.
    """
    if centers.ndim != 2 or centers.shape[1] != 2:
        raise ValueError(f"centers must have shape [N, 2], got {list(centers.shape)}")
    if not (math.isfinite(bin_size) and bin_size > 0):
        raise ValueError(f"bin_size must be a positive finite number of metres, got {bin_size}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations}")
    n = centers.shape[0]
    device = centers.device
    if groups is not None:
        if groups.shape != (n,) or groups.dtype.is_floating_point or groups.dtype == torch.bool:
            raise ValueError(
                f"groups must be integers of shape ({n},), got {groups.dtype} {list(groups.shape)}"
            )
        if n and int(groups.min()) < 0:
            raise ValueError("groups must be non-negative")
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    if groups is not None and int(groups.max()) >= n:
        # sparse ids, numbered 0.. in their order as the numpy twin does (a row per id to the largest:
        # ids to 10**12 asked for terabytes); the labels' order is the same
        groups = torch.unique(groups, return_inverse=True)[1]

    points = centers.detach().to(torch.float64)
    x = points[:, 0] / bin_size
    y = points[:, 1] / bin_size
    lo_x, hi_x, lo_y, hi_y = (float(v) for v in (x.min(), x.max(), y.min(), y.max()))
    extremes = (lo_x, hi_x, lo_y, hi_y)
    # NaN compares False, so `not all(... < limit)` also rejects non-finite centres.
    if not all(abs(v) < _MAX_BINS_PER_AXIS for v in extremes):
        raise ValueError(
            f"centers must be finite and within {_MAX_BINS_PER_AXIS} bins of {bin_size} m of the origin"
        )
    ix = torch.floor(x).to(torch.int64)
    iy = torch.floor(y).to(torch.int64)
    ix_lo, ix_hi = math.floor(lo_x), math.floor(hi_x)
    iy_lo, iy_hi = math.floor(lo_y), math.floor(hi_y)
    # Linear key (group, x, y) with a one-bin margin, so neighbour keys never alias another row/group.
    stride = iy_hi - iy_lo + 3
    block = (ix_hi - ix_lo + 3) * stride
    n_groups = 1 if groups is None else int(groups.max()) + 1
    if n_groups * block >= 2**62:
        raise ValueError(f"{n_groups} groups over this extent exceed the int64 bin keys")
    origin = (ix_lo - 1) * stride + (iy_lo - 1)
    point_key = ix * stride + iy - origin
    if groups is not None:
        point_key = point_key + groups.to(device=device, dtype=torch.int64) * block

    entity_key, point_bin = torch.unique(point_key, sorted=True, return_inverse=True)
    n_bins = entity_key.numel()
    # Each group's own range of initial bin indices (as the numpy reference: see its docstring).
    entity_group = entity_key // block
    rest = entity_key % block
    initial = (rest // stride + (ix_lo - 1), rest % stride + (iy_lo - 1))
    clip = [
        torch.zeros(n_groups, dtype=torch.int64, device=device).scatter_reduce(
            0, entity_group, index, reduce, include_self=False
        )
        for index in initial
        for reduce in ("amin", "amax")
    ]
    count = torch.bincount(point_bin, minlength=n_bins).to(torch.float64)
    mean_x = (
        torch.zeros(n_bins, dtype=torch.float64, device=device).index_add_(0, point_bin, points[:, 0]) / count
    )
    mean_y = (
        torch.zeros(n_bins, dtype=torch.float64, device=device).index_add_(0, point_bin, points[:, 1]) / count
    )

    bandwidth_sq = 2.0 * bin_size * bin_size
    offsets = torch.tensor([dx * stride + dy for dx, dy in _OFFSETS], dtype=torch.int64, device=device)[
        :, None
    ]
    bin_to_entity = torch.arange(n_bins, dtype=torch.int64, device=device)
    for _ in range(int(iterations)):
        query = offsets + entity_key  # [9, E]
        slot = torch.clamp(torch.searchsorted(entity_key, query), max=entity_key.numel() - 1)
        present = entity_key[slot] == query
        other_x, other_y = mean_x[slot], mean_y[slot]
        dx = other_x - mean_x
        dy = other_y - mean_y
        distance_sq = torch.where(present, dx * dx + dy * dy, torch.zeros_like(dx))
        weight = torch.exp(-distance_sq / bandwidth_sq) * torch.where(
            present, count[slot], torch.zeros_like(dx)
        )
        # The nine offsets added row by row, as numpy's sum over axis 0 does: torch's own reduction
        # rounds a column differently depending on how many columns there are, so a mean within an ulp
        # of a bin edge could land in another bin than numpy's.
        total = _rows_sum(weight)
        # The step from the mean, as service.meanshift takes it (equal neighbours: exactly no step).
        new_x = mean_x + _rows_sum(weight * dx) / total
        new_y = mean_y + _rows_sum(weight * dy) / total

        group = entity_key // block
        new_ix = torch.clamp(torch.floor(new_x / bin_size).to(torch.int64), clip[0][group], clip[1][group])
        new_iy = torch.clamp(torch.floor(new_y / bin_size).to(torch.int64), clip[2][group], clip[3][group])
        new_key = entity_key - entity_key % block + new_ix * stride + new_iy - origin
        entity_key, merged = torch.unique(new_key, sorted=True, return_inverse=True)
        size = entity_key.numel()
        merged_count = torch.zeros(size, dtype=torch.float64, device=device).index_add_(0, merged, count)
        mean_x = torch.zeros(size, dtype=torch.float64, device=device).index_add_(0, merged, count * new_x)
        mean_y = torch.zeros(size, dtype=torch.float64, device=device).index_add_(0, merged, count * new_y)
        mean_x = mean_x / merged_count
        mean_y = mean_y / merged_count
        count = merged_count
        bin_to_entity = merged[bin_to_entity]
    return bin_to_entity[point_bin]


def _rows_sum(values: torch.Tensor) -> torch.Tensor:
    """float64[9, E] → [E]: ((row 0 + row 1) + row 2) + …, in that order for every column."""
    total = values[0].clone()
    for row in values[1:]:
        total += row
    return total


def fuse_clusters_torch(
    labels: torch.Tensor, corners: torch.Tensor, sigma: torch.Tensor, num_clusters: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Product-of-Gaussians fusion of every cluster's boxes (paper eq. 5), differentiable.

    Args:
        labels: int[N] cluster ids in [0, M).
        corners: float[N, 4, 2] or float[N, 8] metres (one shared corner order).
        sigma: float[N] metres, positive (the caller floors it; see ``network.LOG_SIGMA_MIN``).
        num_clusters: M; None means ``labels.max() + 1`` (0 for empty labels).

    Returns:
        ``(corners [M, ...same trailing shape], sigma [M])`` in the inputs' dtype:
        b̂ = Σ w b / Σ w with w = 1/σ², σ̂ = (Σ 1/σ²)^(−1/2). A cluster without members gets NaN
        corners and σ̂ = inf (as :func:`service.meanshift.fuse_clusters`).

    Raises:
        ValueError: mismatched shapes or labels out of range.
    """
    n = labels.shape[0] if labels.ndim == 1 else -1
    if labels.ndim != 1 or labels.dtype.is_floating_point:
        raise ValueError(f"labels must be integers of shape [N], got {labels.dtype} {list(labels.shape)}")
    if corners.shape[0] != n or corners.shape[1:] not in ((4, 2), (8,)):
        raise ValueError(f"corners must have shape [{n}, 4, 2] or [{n}, 8], got {list(corners.shape)}")
    if sigma.shape != (n,):
        raise ValueError(f"sigma must have shape [{n}], got {list(sigma.shape)}")
    if num_clusters is None:
        num_clusters = int(labels.max()) + 1 if n else 0
    if n and (int(labels.min()) < 0 or int(labels.max()) >= num_clusters):
        raise ValueError(f"labels must lie in [0, {num_clusters})")
    labels = labels.to(torch.int64)
    weight = 1.0 / (sigma * sigma)
    weight_sum = torch.zeros(num_clusters, dtype=sigma.dtype, device=sigma.device).index_add(
        0, labels, weight
    )
    flat = corners.reshape(n, 8)
    corner_sum = torch.zeros(num_clusters, 8, dtype=corners.dtype, device=corners.device).index_add(
        0, labels, flat * weight[:, None].to(corners.dtype)
    )
    fused = corner_sum / weight_sum[:, None].to(corners.dtype)
    fused_sigma = torch.rsqrt(weight_sum)
    return fused.reshape(num_clusters, *corners.shape[1:]), fused_sigma
