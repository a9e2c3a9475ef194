"""Approximate mean shift over box centres and product-of-Gaussians fusion (paper §3.4).

``mean_shift_clusters`` — the algorithm, step by step
=====================================================

The paper's fast two-dimensional approximation of mean shift. The torch port used in training must
reproduce these steps exactly (a test compares the two). Notation: Δ = ``bin_size`` (square bins,
Δx = Δy = Δ), T = ``iterations``, all arithmetic in float64.

1. **Keys.** A point (x, y) lies in the bin ``key(x, y) = (floor(x / Δ), floor(y / Δ))``. A centre exactly
   on a bin edge therefore belongs to the bin above it (x = 0.5 with Δ = 0.5 is in bin 1).
2. **Entities.** One entity per occupied bin, with its key, its count n = |S| (the number of centres in
   the bin) and its mean m (the average of those centres). Entities are always kept sorted by key,
   lexicographically: by the x index, then the y index.
3. **Iterations.** Repeat T times:

   a. *Neighbours.* For entity i and each of the nine offsets (dx, dy) ∈ {−1, 0, 1}², the neighbour is the
      entity whose key is ``key_i + (dx, dy)``, if there is one. Neighbourhoods are by the entities'
      current keys (their position on the grid), not by distance between means. After step c no two
      entities share a key, so each offset finds at most one entity.
   b. *Update* (paper eq. 3), every entity at once from the means of the previous step::

          m_i ← Σ_j K_ij n_j m_j / Σ_j K_ij n_j,   K_ij = exp(−‖m_i − m_j‖² / (Δx² + Δy²))

      over i itself (K_ii = 1, so the denominator is never zero) and its present neighbours.
   c. *Re-key and merge.* Every entity takes the key of the bin its new mean lies in. Entities that now
      share a key merge into one: counts add up, the mean is the count-weighted mean of their (updated)
      means, Σ n m / Σ n, and the member sets are united. This one rule covers the paper's "merge i into
      j" (i moves into j's bin, j stays), several entities moving into one bin at once, a mean moving
      into an empty bin (the entity takes that key, nothing merges) and two entities swapping bins
      (both move, neither merges). The entities are sorted by key again.

4. **Labels.** Cluster id = the position of the final entity in key order (0 … M−1, dense); every
   centre gets the id of the entity that absorbed its initial bin.

Keys in step c are clipped to the range of the initial keys on each axis. In exact arithmetic this
changes nothing (a mean is a convex combination of centres, so it stays inside their bounding box);
it only stops a rounding error from moving a mean one ulp past the outermost bin.

**Groups.** With ``groups`` (one id per centre, e.g. per class and mixture component), the key gets
the group as its leading part: (group, x index, y index). Neighbours (step a) and merges (step c)
only ever pair entities of one group, so the result is that of one call per group, the clusters
numbered group after group; the clip above uses each group's own range of initial keys (one range for
all groups would let a rounding error that a separate call clips move a mean past its group's
outermost bin, changing the clusters). The pipeline
clusters every class and component of an image in one call this way, the torch port a whole batch.

Sums (means, counts, the update) may be accumulated in any order: implementations agree to
rounding, which decides a bin only for a mean within an ulp of a bin edge.

Cost: one pass over the points to bin them, then T iterations over the occupied bins alone, and one
gather to map the bins back to points. When the bounding grid of the occupied bins (times the number
of groups) has at most a few cells per point, an occupancy table over it gives the bins without a
sort and a key → entity table finds the neighbours; otherwise (centres spread over a huge extent)
the keys are sorted and the neighbours found by binary search. Both give identical entities.

``fuse_clusters`` — the product of the members' Gaussians (paper eq. 5)
=======================================================================

b̂ = Σ w_j b_j / Σ w_j with w = 1/σ², σ̂² = (Σ 1/σ_j²)⁻¹. The box vectors are averaged corner by corner,
so the members must share the corner order (``service.boxes``: front-left, front-right, rear-right,
rear-left); the fused σ̂ is never larger than the smallest member σ.
"""

from __future__ import annotations

import math

import numpy as np

# Beyond this many bins along an axis the int64 linear keys (x index × row stride + y index) would
# overflow; it allows centres up to ±2·10¹² m at Δ = 0.5 m, far past any sensor.
_MAX_BINS_PER_AXIS = 2**31

# The bounding grid of the occupied bins gets dense tables (occupancy, key → entity; no sort) when
# it has at most this many cells per point, plus a floor so that small inputs always go dense.
# Beyond it (centres spread over a huge extent) the tables would cost more than sorting the keys.
_DENSE_CELLS_PER_POINT = 8
_DENSE_CELLS_FLOOR = 1 << 16

# The nine neighbour offsets (dx, dy), the bin itself included.
_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)

# Sums per cluster are bincounts. Consecutive points mostly share a cluster, and adding into the
# same output slot back to back serialises on the store → load latency (≈2.5× slower than random
# ids). Spreading consecutive points over this many lanes per cluster, summed at the end, hides it.
_LANES = 8


def _spread(index: np.ndarray, size: int) -> tuple[np.ndarray, int]:
    """int64[N] ids in [0, size) spread over lanes (id·lanes + position mod lanes), and the lane count.

    Only when there are at least ``_LANES`` points per id on average; otherwise one lane.
    """
    if size * _LANES > index.shape[0]:
        return index, 1
    return index * _LANES + (np.arange(index.shape[0], dtype=np.int64) & (_LANES - 1)), _LANES


def _sum_by(spread: np.ndarray, lanes: int, size: int, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-id sums (counts when ``weights`` is None) from :func:`_spread` ids: [size]."""
    total = np.bincount(spread, weights=weights, minlength=size * lanes)
    return total.reshape(size, lanes).sum(axis=1) if lanes > 1 else total


def _as_centers(centers: np.ndarray) -> np.ndarray:
    array = np.asarray(centers, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"centers must have shape [N, 2], got {array.shape}")
    return array


def mean_shift_clusters(
    centers: np.ndarray,
    *,
    bin_size: float = 0.5,
    iterations: int = 3,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """Cluster 2D box centres with the paper's binned mean shift (module docstring, steps 1–4).

    Args:
        centers: float[N, 2], box centres (x, y) in metres; converted to float64.
        bin_size: Δ in metres, the side of the square bins (the paper's 0.5 m). The kernel's squared
            bandwidth is Δx² + Δy² = 2Δ².
        iterations: number of update-and-merge steps (the paper's 3); 0 returns the occupied bins.
        groups: optional int[N] ≥ 0, e.g. one id per (class, mixture component). Centres of different
            groups never interact: the result is that of a separate call per group, with the labels
            numbered group after group (group 0's clusters first). One call for all groups costs
            less than one call each.

    Returns:
        int64[N], the cluster id of every centre: 0 … M−1, dense, numbered in ascending order of
        (group, final bin key (x index, then y index)). Empty input gives an empty array.

    Raises:
        ValueError: on a wrong shape, non-finite centres, a non-positive or non-finite ``bin_size``, a
            negative ``iterations``, negative or mis-shaped ``groups``, or centres beyond ±2³¹ bins
            from the origin.
    """
    points = _as_centers(centers)
    n = points.shape[0]
    if not (np.isfinite(bin_size) and bin_size > 0):
        raise ValueError(f"bin_size must be a positive finite number of metres, got {bin_size}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations}")
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != (n,) or (n and not np.issubdtype(groups.dtype, np.integer)):
            raise ValueError(f"groups must be integers of shape ({n},), got {groups.dtype} {groups.shape}")
        if n and groups.min() < 0:
            raise ValueError("groups must be non-negative")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if groups is not None and groups.max() >= n:
        # sparse ids (an object's hash): numbered 0.. in their order, since tables here have a row per
        # id up to the largest (ids to 10**12 asked for terabytes); the labels' order is the same
        groups = np.unique(groups, return_inverse=True)[1]

    x = points[:, 0] / bin_size
    y = points[:, 1] / bin_size
    lo_x, hi_x, lo_y, hi_y = x.min(), x.max(), y.min(), y.max()
    # min/max propagate NaN, so this one test also rejects non-finite centres.
    if not np.max(np.abs([lo_x, hi_x, lo_y, hi_y])) < _MAX_BINS_PER_AXIS:
        raise ValueError(
            f"centers must be finite and within {_MAX_BINS_PER_AXIS} bins of {bin_size} m of the origin "
            f"(x in [{lo_x * bin_size:.3g}, {hi_x * bin_size:.3g}], y in [{lo_y * bin_size:.3g}, "
            f"{hi_y * bin_size:.3g}] m)"
        )
    ix = np.floor(x).astype(np.int64)
    iy = np.floor(y).astype(np.int64)
    # floor is monotonic: these are the extreme bin indices.
    ix_lo, ix_hi = math.floor(lo_x), math.floor(hi_x)
    iy_lo, iy_hi = math.floor(lo_y), math.floor(hi_y)
    # Linear key: group block, then x row, then y, with a one-bin margin on every side of every
    # block, so that the neighbour key of any bin, key + dx·stride + dy, stays in its own row and
    # its own group's block.
    stride = iy_hi - iy_lo + 3
    block = (ix_hi - ix_lo + 3) * stride
    n_groups = 1 if groups is None else int(groups.max()) + 1
    if n_groups * block >= 2**62:
        raise ValueError(f"{n_groups} groups over this extent exceed the int64 bin keys")
    origin = (ix_lo - 1) * stride + (iy_lo - 1)
    point_key = ix * stride
    point_key += iy
    point_key -= origin
    if groups is not None:
        point_key += groups.astype(np.int64) * block

    cells = n_groups * block
    # Dense: a key → entity table over the bounding grid (no sort of the points). Otherwise the
    # keys are sorted and neighbours found by binary search; both give identical entities.
    lookup: np.ndarray | None = None
    if cells <= _DENSE_CELLS_PER_POINT * n + _DENSE_CELLS_FLOOR:
        occupied = np.zeros(cells, dtype=bool)
        occupied[point_key] = True
        entity_key = np.flatnonzero(occupied)
        lookup = np.full(cells, -1, dtype=np.int64)
        lookup[entity_key] = np.arange(entity_key.size, dtype=np.int64)
        point_bin = lookup[point_key]
    else:
        entity_key, point_bin = np.unique(point_key, return_inverse=True)
        point_bin = point_bin.reshape(-1)
    n_bins = entity_key.size
    clip_x, clip_y = _clip_ranges(entity_key, block, stride, ix_lo - 1, iy_lo - 1, n_groups)
    spread, lanes = _spread(point_bin, n_bins)
    count = _sum_by(spread, lanes, n_bins).astype(np.float64)
    mean_x = _sum_by(spread, lanes, n_bins, points[:, 0]) / count
    mean_y = _sum_by(spread, lanes, n_bins, points[:, 1]) / count

    bandwidth_sq = 2.0 * bin_size * bin_size
    # [9, 1]: neighbour offsets in key space, in the order (dx, dy) = (−1, −1), (−1, 0), …, (1, 1).
    offsets = (_OFFSETS[:, 0] * stride + _OFFSETS[:, 1])[:, None]
    bin_to_entity = np.arange(n_bins, dtype=np.int64)
    for _ in range(int(iterations)):
        # [9, E] arrays: row = neighbour offset, column = entity.
        query = offsets + entity_key
        if lookup is not None:
            slot = lookup[query]
            present = slot >= 0  # absent slots are −1: they gather the last entity, weighted 0
        else:
            slot = np.minimum(np.searchsorted(entity_key, query), entity_key.size - 1)
            present = entity_key[slot] == query
        other_x, other_y = mean_x[slot], mean_y[slot]
        dx = other_x - mean_x
        dy = other_y - mean_y
        # Absent neighbours get distance 0 and count 0: a far-away stand-in would make exp
        # underflow into subnormals, which is many times slower, for a weight that is 0 anyway.
        distance_sq = np.where(present, dx * dx + dy * dy, 0.0)
        weight = np.exp(-distance_sq / bandwidth_sq) * np.where(present, count[slot], 0.0)
        total = weight.sum(axis=0)
        # The step from the mean, not the weighted mean of the neighbours' positions: equal neighbours
        # give a step of exactly 0 (the weighted mean of equal values is not always that value, and an
        # ulp below a bin edge is the next bin), as exact arithmetic has it and the torch twin computes.
        new_x = mean_x + (weight * dx).sum(axis=0) / total
        new_y = mean_y + (weight * dy).sum(axis=0) / total

        group = entity_key // block
        new_ix = np.clip(np.floor(new_x / bin_size).astype(np.int64), clip_x[0][group], clip_x[1][group])
        new_iy = np.clip(np.floor(new_y / bin_size).astype(np.int64), clip_y[0][group], clip_y[1][group])
        # An entity never leaves its group: keep the block part of its key.
        new_key = entity_key - entity_key % block + new_ix * stride + new_iy - origin
        if lookup is not None:
            lookup[entity_key] = -1
        entity_key, merged = np.unique(new_key, return_inverse=True)
        merged = merged.reshape(-1)
        if lookup is not None:
            lookup[entity_key] = np.arange(entity_key.size, dtype=np.int64)
        merged_count = np.bincount(merged, weights=count, minlength=entity_key.size)
        mean_x = np.bincount(merged, weights=count * new_x, minlength=entity_key.size) / merged_count
        mean_y = np.bincount(merged, weights=count * new_y, minlength=entity_key.size) / merged_count
        count = merged_count
        bin_to_entity = merged[bin_to_entity]
    return bin_to_entity[point_bin]


def _clip_ranges(
    entity_key: np.ndarray, block: int, stride: int, ix_origin: int, iy_origin: int, n_groups: int
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Each group's range of initial bin indices, ((x lo, x hi), (y lo, y hi)), each int64[n_groups].

    From the sorted initial entity keys (group, x, y): a group's entities are one contiguous run, its
    x extremes the run's ends. Groups without centres get [0, 0]; no entity ever reads it.
    """
    group = entity_key // block
    rest = entity_key % block
    ix = rest // stride + ix_origin
    iy = rest % stride + iy_origin
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    ends = np.r_[starts[1:], group.size] - 1
    present = group[starts]
    ranges = []
    for lo, hi in (
        (ix[starts], ix[ends]),
        (np.minimum.reduceat(iy, starts), np.maximum.reduceat(iy, starts)),
    ):
        full_lo = np.zeros(n_groups, dtype=np.int64)
        full_hi = np.zeros(n_groups, dtype=np.int64)
        full_lo[present], full_hi[present] = lo, hi
        ranges.append((full_lo, full_hi))
    return ranges[0], ranges[1]


def _as_labels(labels: np.ndarray, num_clusters: int | None) -> tuple[np.ndarray, int]:
    array = np.asarray(labels)
    if array.ndim != 1:
        raise ValueError(f"labels must have shape [N], got {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"labels must be integers, got dtype {array.dtype}")
    array = array.astype(np.int64, copy=False)
    if num_clusters is None:
        num_clusters = int(array.max()) + 1 if array.size else 0
    elif num_clusters < 0:
        raise ValueError(f"num_clusters must be non-negative, got {num_clusters}")
    if array.size and (array.min() < 0 or array.max() >= num_clusters):
        raise ValueError(f"labels must lie in [0, {num_clusters}), got [{array.min()}, {array.max()}]")
    return array, int(num_clusters)


def cluster_sizes(labels: np.ndarray, num_clusters: int | None = None) -> np.ndarray:
    """Member count of every cluster.

    Args:
        labels: int[N], cluster id per point, in [0, M).
        num_clusters: M; ``None`` means ``labels.max() + 1`` (0 for empty labels).

    Returns:
        int64[M]; a cluster without members counts 0.
    """
    array, m = _as_labels(labels, num_clusters)
    spread, lanes = _spread(array, m)
    return _sum_by(spread, lanes, m).astype(np.int64)


def cluster_means(labels: np.ndarray, values: np.ndarray, num_clusters: int | None = None) -> np.ndarray:
    """Per-cluster mean of per-point values (class probability, mixture weight, …).

    Args:
        labels: int[N], cluster id per point, in [0, M).
        values: float[N], or float[V, N] for V values per point at once.
        num_clusters: M; ``None`` means ``labels.max() + 1``.

    Returns:
        float64[M] (or [V, M]); NaN for a cluster without members.
    """
    array, m = _as_labels(labels, num_clusters)
    data = np.asarray(values, dtype=np.float64)
    if data.shape[-1:] != array.shape or data.ndim > 2:
        raise ValueError(
            f"values must have shape [{array.shape[0]}] or [V, {array.shape[0]}], got {data.shape}"
        )
    spread, lanes = _spread(array, m)
    sizes = _sum_by(spread, lanes, m)
    rows = data if data.ndim == 2 else data[None]
    sums = np.array([_sum_by(spread, lanes, m, row) for row in rows]).reshape(*data.shape[:-1], m)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / sizes


def fuse_clusters(
    labels: np.ndarray, corners: np.ndarray, sigma: np.ndarray, num_clusters: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse every cluster's member boxes into one Gaussian: the product of the members' (paper eq. 5).

    Args:
        labels: int[N], cluster id per box, in [0, M).
        corners: float[N, 4, 2], the member boxes' BEV corners in metres (one shared corner order).
        sigma: float[N], each box's corner standard deviation σ in metres; positive and finite (one
            so small that 1/σ² overflows fuses as well: the weights are then taken relative to each
            cluster's smallest σ).
        num_clusters: M; ``None`` means ``labels.max() + 1``.

    Returns:
        ``(corners float64[M, 4, 2], sigma float64[M])``: b̂ = Σ w_j b_j / Σ w_j with w = 1/σ², and
        σ̂ = (Σ 1/σ_j²)^(-1/2). A cluster without members gets NaN corners and σ̂ = inf.

    Raises:
        ValueError: on mismatched shapes, labels out of range or a σ that is not positive and finite.
    """
    array, m = _as_labels(labels, num_clusters)
    boxes = np.asarray(corners, dtype=np.float64)
    n = array.shape[0]
    if boxes.shape != (n, 4, 2):
        raise ValueError(f"corners must have shape ({n}, 4, 2), got {boxes.shape}")
    return fuse_clusters_planes(array, boxes.reshape(n, 8).T, sigma, m)


def fuse_clusters_planes(
    labels: np.ndarray, planes: np.ndarray, sigma: np.ndarray, num_clusters: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fuse_clusters` for boxes stored as the network stores them: coordinate planes.

    Args:
        labels: int[N], cluster id per box, in [0, M).
        planes: float[8, N], row r = coordinate r of the flat corner vector
            ``[b1x, b1y, b2x, b2y, b3x, b3y, b4x, b4y]`` (metres) of every box. Row-wise sums are
            contiguous here, which is why the pipeline fuses in this layout.
        sigma: float[N], metres (as for :func:`fuse_clusters`).
        num_clusters: M; ``None`` means ``labels.max() + 1``.

    Returns:
        ``(corners float64[M, 4, 2], sigma float64[M])``, the same as :func:`fuse_clusters`.
    """
    array, m = _as_labels(labels, num_clusters)
    # Row-contiguous, so that each coordinate's multiply-and-sum streams through memory; float32
    # stays float32 (each product with the float64 weights is formed in float64).
    coords = np.asarray(planes)
    coords = np.ascontiguousarray(coords, dtype=coords.dtype if coords.dtype == np.float32 else np.float64)
    std = np.asarray(sigma, dtype=np.float64)
    n = array.shape[0]
    if coords.shape != (8, n):
        raise ValueError(f"planes must have shape (8, {n}), got {coords.shape}")
    if std.shape != (n,):
        raise ValueError(f"sigma must have shape ({n},), got {std.shape}")
    if n == 0:
        return np.full((m, 4, 2), np.nan), np.full(m, np.inf)
    if not (np.all(std > 0) and np.all(np.isfinite(std))):
        raise ValueError("sigma must be positive and finite")
    spread, lanes = _spread(array, m)

    def sums(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per cluster, Σ w and Σ w·b (each coordinate)."""
        corner_sum = np.stack([_sum_by(spread, lanes, m, row * weight) for row in coords], axis=1)
        return _sum_by(spread, lanes, m, weight), corner_sum

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        weight_sum, corner_sum = sums(1.0 / (std * std))
    scale = np.ones(m)  # σ̂'s unit: 1, or each cluster's smallest σ where the weights are relative to it
    if not (np.all(np.isfinite(weight_sum)) and np.all(np.isfinite(corner_sum))):
        # 1/σ², or a sum of them or of their products with corners, overflowed (σ under ~1e-154 m): the
        # weights relative to each cluster's smallest σ, at most 1, give the same fusion (inf and NaN
        # corners before). Apart, so that every other call's sums are the plain ones, bit for bit.
        smallest = np.full(m, np.inf)
        np.minimum.at(smallest, array, std)
        weight_sum, corner_sum = sums((smallest[array] / std) ** 2)
        scale = np.where(np.isfinite(smallest), smallest, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fused = corner_sum / weight_sum[:, None]
        fused_sigma = scale / np.sqrt(weight_sum)
    return fused.reshape(m, 4, 2), fused_sigma
