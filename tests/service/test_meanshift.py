"""Binned mean shift and product-of-Gaussians fusion against slow references (paper §3.4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import service.meanshift as meanshift
from service.meanshift import (
    cluster_means,
    cluster_sizes,
    fuse_clusters,
    fuse_clusters_planes,
    mean_shift_clusters,
)
from service.reference.postprocess import (
    binned_mean_shift_reference,
    exact_mean_shift,
    fuse_clusters_reference,
)

BIN = 0.5


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when the two labelings group the points identically (up to renaming the clusters)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def separated_blobs(rng: np.random.Generator, *, std: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """2–6 Gaussian blobs at least 5 m apart (≫ the 0.71 m bandwidth), 1–200 points each."""
    count = int(rng.integers(2, 7))
    centres: list[np.ndarray] = []
    while len(centres) < count:
        candidate = rng.uniform(-40.0, 40.0, 2)
        if all(np.linalg.norm(candidate - c) > 5.0 for c in centres):
            centres.append(candidate)
    points, truth = [], []
    for blob, centre in enumerate(centres):
        n = int(rng.integers(1, 201))
        points.append(centre + rng.normal(0.0, std, (n, 2)))
        truth += [blob] * n
    return np.concatenate(points), np.array(truth)


@pytest.mark.parametrize("seed", range(6))
def test_matches_exact_mean_shift_on_separated_blobs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points, truth = separated_blobs(rng)
    labels = mean_shift_clusters(points, bin_size=BIN, iterations=3)
    exact = exact_mean_shift(points, bandwidth_sq=2 * BIN**2)
    assert same_partition(labels, exact)
    assert same_partition(labels, truth)


def quarter_metre_grid_scenes() -> list[np.ndarray]:
    """float64[N, 2] centres on a quarter-metre grid (float64 holds their means exactly): the scene where
    three equal y values once came out an ulp into the bin below, and 40 random ones (the same every call,
    so the numpy and torch tests cluster the same scenes)."""
    rng = np.random.default_rng(5)
    scenes = [np.array([[41.25, -732.0], [40.5, -732.25], [41.5, -732.0]])]
    scenes += [
        np.round(rng.normal(0, 2, (int(rng.integers(20, 80)), 2)) * 4) / 4 + rng.integers(-50, 50, 2)
        for _ in range(40)
    ]
    return scenes


def test_centres_on_a_grid_are_clustered_as_exact_arithmetic_clusters_them() -> None:
    """Centres on a quarter-metre grid, where float64 holds the means exactly: no rounding may decide a
    bin. The weighted mean of the neighbours' positions did (equal y values of three centres at y = -732
    came out -732.0000000000001, an ulp into the bin below); in 15 of 150 such scenes the clusters were
    not exact arithmetic's."""
    for points in quarter_metre_grid_scenes():
        for iterations in (1, 3):
            exact = binned_mean_shift_reference(points, bin_size=BIN, iterations=iterations, exact=True)
            np.testing.assert_array_equal(
                mean_shift_clusters(points, bin_size=BIN, iterations=iterations), exact
            )


@pytest.mark.parametrize("iterations", [0, 1, 3, 5])
def test_matches_the_documented_binned_algorithm_exactly(rng: np.random.Generator, iterations: int) -> None:
    # Dense, overlapping data: bins move, several merge at once, means cross into empty bins.
    for _ in range(15):
        n = int(rng.integers(1, 300))
        points = rng.normal(0.0, rng.uniform(0.1, 3.0), (n, 2)) + rng.uniform(-5.0, 5.0, 2)
        labels = mean_shift_clusters(points, bin_size=BIN, iterations=iterations)
        expected = binned_mean_shift_reference(points, bin_size=BIN, iterations=iterations)
        np.testing.assert_array_equal(labels, expected)


def test_labels_are_dense_int64_in_key_order(rng: np.random.Generator) -> None:
    points, _ = separated_blobs(rng)
    labels = mean_shift_clusters(points)
    assert labels.dtype == np.int64 and labels.shape == (len(points),)
    assert set(labels.tolist()) == set(range(labels.max() + 1))
    # Ascending final bin key (x index, then y): blobs ≥ 5 m apart are ordered by their bins.
    firsts = [points[labels == c].mean(axis=0) for c in range(labels.max() + 1)]
    keys = [(math.floor(x / BIN), math.floor(y / BIN)) for x, y in firsts]
    assert keys == sorted(keys)


def test_iterations_zero_gives_the_occupied_bins_with_floor_on_edges() -> None:
    # Points exactly on edges (multiples of Δ) belong to the bin above: floor(x/Δ).
    points = np.array(
        [[0.0, 0.0], [0.5, 0.0], [0.49, 0.0], [0.5, 0.5], [1.0, -0.5], [-0.5, -0.5], [0.5, 0.2]]
    )
    labels = mean_shift_clusters(points, bin_size=BIN, iterations=0)
    keys = [(math.floor(x / BIN), math.floor(y / BIN)) for x, y in points]
    order = sorted(set(keys))
    np.testing.assert_array_equal(labels, [order.index(k) for k in keys])
    assert labels[1] == labels[6] and labels[1] != labels[2]


def test_single_bin_is_one_cluster(rng: np.random.Generator) -> None:
    points = rng.uniform(10.0, 10.5, (50, 2))
    for iterations in (0, 3):
        np.testing.assert_array_equal(mean_shift_clusters(points, iterations=iterations), np.zeros(50))


def test_identical_points_on_a_bin_corner_are_one_cluster() -> None:
    points = np.full((7, 2), 1.5)
    np.testing.assert_array_equal(mean_shift_clusters(points), np.zeros(7))


@pytest.mark.parametrize("seed", range(5))
def test_blob_straddling_four_bins_merges(seed: int) -> None:
    rng = np.random.default_rng(seed)
    corner = np.array([12.0, -3.5])  # a corner shared by four 0.5 m bins
    points = corner + rng.normal(0.0, 0.06, (120, 2))
    assert len(set(mean_shift_clusters(points, iterations=0).tolist())) == 4
    np.testing.assert_array_equal(mean_shift_clusters(points, iterations=3), np.zeros(120))


def test_small_bin_merges_into_its_heavy_neighbour() -> None:
    # 10 centres at x = 0.45 (bin 0) and one at x = 0.55 (bin 1): after one update the lone mean
    # lies at ≈ 0.459, inside bin 0, and merges there.
    points = np.array([[0.45, 0.25]] * 10 + [[0.55, 0.25]])
    assert len(set(mean_shift_clusters(points, iterations=0).tolist())) == 2
    np.testing.assert_array_equal(mean_shift_clusters(points, iterations=1), np.zeros(11))


def test_partition_is_invariant_to_point_order(rng: np.random.Generator) -> None:
    for _ in range(5):
        points = np.concatenate([separated_blobs(rng, std=0.4)[0], rng.uniform(-40, 40, (30, 2))])
        permutation = rng.permutation(len(points))
        labels = mean_shift_clusters(points)
        permuted = mean_shift_clusters(points[permutation])
        assert same_partition(labels[permutation], permuted)


def test_huge_extent_uses_sorted_keys_and_agrees(rng: np.random.Generator) -> None:
    points, _ = separated_blobs(rng, std=0.3)
    far = np.concatenate([points, [[1.0e7, -3.0e6]]])
    labels = mean_shift_clusters(points)
    far_labels = mean_shift_clusters(far)
    assert same_partition(far_labels[:-1], labels)
    assert np.sum(far_labels == far_labels[-1]) == 1


def test_sorted_and_dense_binning_give_identical_labels(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    points = rng.normal(0.0, 2.0, (400, 2))
    dense = mean_shift_clusters(points)
    monkeypatch.setattr(meanshift, "_DENSE_CELLS_PER_POINT", 0)
    monkeypatch.setattr(meanshift, "_DENSE_CELLS_FLOOR", 0)
    np.testing.assert_array_equal(mean_shift_clusters(points), dense)


def test_groups_equal_one_call_per_group(rng: np.random.Generator) -> None:
    # Overlapping groups (same area, different data) must not see each other; group ids may skip.
    parts = [rng.normal(0.0, rng.uniform(0.3, 2.0), (int(rng.integers(1, 150)), 2)) for _ in range(4)]
    ids = [0, 2, 3, 7]
    points = np.concatenate(parts)
    groups = np.concatenate([np.full(len(p), g) for p, g in zip(parts, ids, strict=True)])
    permutation = rng.permutation(len(points))
    labels = mean_shift_clusters(points[permutation], groups=groups[permutation])
    expected, offset = [], 0
    for part in parts:
        separate = mean_shift_clusters(part)
        expected.append(separate + offset)
        offset += separate.max() + 1
    np.testing.assert_array_equal(labels, np.concatenate(expected)[permutation])
    # ids far past the number of centres (an object's hash) give the same clusters: a table row per id up
    # to the largest asked for terabytes
    sparse = np.array([0, 10**6, 10**9, 10**12])[np.searchsorted(ids, groups)]
    np.testing.assert_array_equal(
        mean_shift_clusters(points[permutation], groups=sparse[permutation]), labels
    )


# Two groups with centres within 1e-12 m or 1e-9 m of bin edges (Δ = 0.5 m), found by a random search:
# clipped to one range for both groups, a merged mean of group 1 rounds past its own outermost bin (group
# 0 reaches further) and group 1 splits in two; a call of its own clips the mean back.
ON_EDGES = [
    np.array([[1.500000000001, 2.25], [1.499999999, 1.5], [2.000000000001, 1.999999999], [1.25, 2.25],
              [1.500000000001, 1.0], [2.499999999, 1.0]]),
    np.array([[1.5, -0.499999999999], [1.5, -1.5], [1.5, -0.999999999999], [2.500000000001, -1.25],
              [1.5, -0.999999999999]]),
]  # fmt: skip


def one_call_per_group(parts: list[np.ndarray], **kwargs) -> np.ndarray:
    expected, offset = [], 0
    for part in parts:
        separate = mean_shift_clusters(part, **kwargs)
        expected.append(separate + offset)
        offset += separate.max() + 1
    return np.concatenate(expected)


def test_groups_on_bin_edges_equal_one_call_per_group(rng: np.random.Generator) -> None:
    """Each group keeps its own clip range, so a grouped call equals separate calls even where a
    rounding error takes a mean past the group's outermost bin: the partition and the numbering."""
    cases = [ON_EDGES]
    for _ in range(300):  # grid-aligned centres, exactly on edges or within 1e-12 m / 1e-9 m of them
        cases.append([
            (rng.integers(-4, 4, 2) + rng.integers(0, 3, (int(rng.integers(2, 8)), 2))) * 0.5
            + rng.choice([0.0, 0.25, 0.5 - 1e-9, 1e-12], (1, 2))
            for _ in range(int(rng.integers(2, 4)))
        ])  # fmt: skip
    for parts in cases:
        groups = np.concatenate([np.full(len(p), g) for g, p in enumerate(parts)])
        labels = mean_shift_clusters(np.concatenate(parts), bin_size=0.5, groups=groups)
        np.testing.assert_array_equal(labels, one_call_per_group(parts, bin_size=0.5))
    group_one = mean_shift_clusters(ON_EDGES[1], bin_size=0.5)
    assert group_one.tolist() == [0, 0, 0, 1, 0]  # the case above: one cluster at x ≈ 1.5, one at 2.5


@pytest.mark.parametrize(
    "groups", [np.array([0, -1]), np.array([0, 1, 2]), np.array([0.0, 1.0]), np.zeros((2, 1), dtype=int)]
)
def test_bad_groups_raise(groups: np.ndarray) -> None:
    with pytest.raises(ValueError):
        mean_shift_clusters(np.zeros((2, 2)), groups=groups)


def test_float32_input_is_accepted(rng: np.random.Generator) -> None:
    points, truth = separated_blobs(rng)
    assert same_partition(mean_shift_clusters(points.astype(np.float32)), truth)


def test_empty_input() -> None:
    labels = mean_shift_clusters(np.zeros((0, 2)))
    assert labels.dtype == np.int64 and labels.shape == (0,)


@pytest.mark.parametrize(
    ("centers", "kwargs"),
    [
        (np.zeros((3, 3)), {}),
        (np.zeros(4), {}),
        (np.array([[0.0, np.nan]]), {}),
        (np.array([[np.inf, 0.0]]), {}),
        (np.array([[1e15, 0.0]]), {}),
        (np.zeros((2, 2)), {"bin_size": 0.0}),
        (np.zeros((2, 2)), {"bin_size": float("nan")}),
        (np.zeros((2, 2)), {"iterations": -1}),
        (np.zeros((2, 2)), {"iterations": 1.5}),
    ],
)
def test_bad_input_raises(centers: np.ndarray, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        mean_shift_clusters(centers, **kwargs)


# --- fusion -------------------------------------------------------------------------------------


def random_members(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    labels = np.concatenate([np.arange(m), rng.integers(0, m, n - m)])  # every cluster non-empty
    rng.shuffle(labels)
    corners = rng.uniform(-50.0, 50.0, (m, 4, 2))[labels] + rng.normal(0.0, 0.3, (n, 4, 2))
    sigma = np.exp(rng.uniform(-3.0, 1.0, n))
    return labels, corners, sigma


def test_fusion_matches_loop_reference(rng: np.random.Generator) -> None:
    for _ in range(10):
        m = int(rng.integers(1, 12))
        labels, corners, sigma = random_members(rng, int(rng.integers(m, 80)), m)
        fused, fused_sigma = fuse_clusters(labels, corners, sigma)
        expected, expected_sigma = fuse_clusters_reference(labels, corners, sigma)
        assert fused.shape == (m, 4, 2) and fused.dtype == np.float64
        np.testing.assert_allclose(fused, expected, rtol=1e-9)
        np.testing.assert_allclose(fused_sigma, expected_sigma, rtol=1e-9)


def test_plane_layout_fuses_the_same(rng: np.random.Generator) -> None:
    labels, corners, sigma = random_members(rng, 300, 9)
    expected, expected_sigma = fuse_clusters_reference(labels, corners, sigma)
    for planes in (corners.reshape(-1, 8).T, np.ascontiguousarray(corners.reshape(-1, 8).T)):
        fused, fused_sigma = fuse_clusters_planes(labels, planes, sigma)
        np.testing.assert_allclose(fused, expected, rtol=1e-9)
        np.testing.assert_allclose(fused_sigma, expected_sigma, rtol=1e-9)
    # float32 planes (the network's dtype) are fused in float64 from their exact values.
    planes32 = corners.reshape(-1, 8).T.astype(np.float32)
    fused, _ = fuse_clusters_planes(labels, planes32, sigma)
    expected32, _ = fuse_clusters_reference(labels, planes32.T.reshape(-1, 4, 2).astype(np.float64), sigma)
    assert fused.dtype == np.float64
    np.testing.assert_allclose(fused, expected32, rtol=1e-9)
    with pytest.raises(ValueError):
        fuse_clusters_planes(labels, corners.reshape(-1, 8), sigma)


def test_fused_sigma_is_at_most_the_smallest_member_sigma(rng: np.random.Generator) -> None:
    labels, corners, sigma = random_members(rng, 200, 15)
    _, fused_sigma = fuse_clusters(labels, corners, sigma)
    smallest = np.array([sigma[labels == c].min() for c in range(15)])
    assert np.all(fused_sigma <= smallest)
    multi = cluster_sizes(labels) > 1
    assert np.all(fused_sigma[multi] < smallest[multi])


def test_single_member_cluster_is_unchanged(rng: np.random.Generator) -> None:
    corners = rng.uniform(-30.0, 30.0, (5, 4, 2))
    sigma = rng.uniform(0.01, 2.0, 5)
    fused, fused_sigma = fuse_clusters(np.array([3, 0, 4, 1, 2]), corners, sigma)
    np.testing.assert_allclose(fused[[3, 0, 4, 1, 2]], corners, rtol=1e-12)
    np.testing.assert_allclose(fused_sigma[[3, 0, 4, 1, 2]], sigma, rtol=1e-12)


def test_equal_sigmas_give_the_plain_mean_and_sigma_over_sqrt_n(rng: np.random.Generator) -> None:
    corners = rng.uniform(-5.0, 5.0, (9, 4, 2))
    fused, fused_sigma = fuse_clusters(np.zeros(9, dtype=np.int64), corners, np.full(9, 0.3))
    np.testing.assert_allclose(fused[0], corners.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(fused_sigma, [0.3 / 3.0], rtol=1e-12)


def test_sigmas_so_small_that_their_weights_overflow_fuse_as_their_scaled_up_selves(
    rng: np.random.Generator,
) -> None:
    """The fusion is the same for σ·s at any scale s, σ̂ scaled with it: also where 1/σ² or the sums of
    the weights overflow (σ near 1e-154 m gave inf or NaN corners, silently; under 1e-154, a ValueError)."""
    for scale in (1e-154, 1e-160, 1e-200, 1e-300):
        m = int(rng.integers(1, 8))
        labels, corners, sigma = random_members(rng, int(rng.integers(m, 60)), m)
        fused, fused_sigma = fuse_clusters(labels, corners, sigma * scale, num_clusters=m + 1)
        expected, expected_sigma = fuse_clusters_reference(labels, corners, sigma)
        np.testing.assert_allclose(fused[:m], expected, rtol=1e-9)
        np.testing.assert_allclose(fused_sigma[:m], expected_sigma * scale, rtol=1e-9)
        assert np.all(np.isnan(fused[m])) and fused_sigma[m] == np.inf  # the cluster without members
    # one box, and one box twice: itself, σ and σ/√2
    box = rng.uniform(-30.0, 30.0, (1, 4, 2))
    fused, fused_sigma = fuse_clusters(np.array([0]), box, np.array([1e-154]))
    np.testing.assert_allclose(fused, box, rtol=1e-12)
    np.testing.assert_allclose(fused_sigma, [1e-154], rtol=1e-12)
    fused, fused_sigma = fuse_clusters(np.array([0, 0]), np.concatenate([box, box]), np.full(2, 1e-154))
    np.testing.assert_allclose(fused, box, rtol=1e-12)
    np.testing.assert_allclose(fused_sigma, [1e-154 / np.sqrt(2)], rtol=1e-12)


def test_fusion_empty_and_memberless_clusters() -> None:
    fused, fused_sigma = fuse_clusters(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2)), np.zeros(0))
    assert fused.shape == (0, 4, 2) and fused_sigma.shape == (0,)
    fused, fused_sigma = fuse_clusters(np.array([0]), np.ones((1, 4, 2)), np.array([0.5]), num_clusters=2)
    np.testing.assert_allclose(fused[0], np.ones((4, 2)))
    assert np.all(np.isnan(fused[1])) and fused_sigma[1] == np.inf


@pytest.mark.parametrize(
    ("labels", "corners", "sigma", "num_clusters"),
    [
        (np.array([0, 2]), np.zeros((2, 4, 2)), np.ones(2), 2),  # label out of range
        (np.array([0, -1]), np.zeros((2, 4, 2)), np.ones(2), None),
        (np.array([0.0, 1.0]), np.zeros((2, 4, 2)), np.ones(2), None),  # float labels
        (np.array([0, 1]), np.zeros((2, 8)), np.ones(2), None),
        (np.array([0, 1]), np.zeros((2, 4, 2)), np.ones(3), None),
        (np.array([0, 1]), np.zeros((2, 4, 2)), np.array([1.0, 0.0]), None),
        (np.array([0, 1]), np.zeros((2, 4, 2)), np.array([1.0, -1.0]), None),
        (np.array([0, 1]), np.zeros((2, 4, 2)), np.array([1.0, np.nan]), None),
        (np.array([0, 1]), np.zeros((2, 4, 2)), np.array([1.0, np.inf]), None),  # NaN corners, no error
    ],
)
def test_fusion_bad_input_raises(labels, corners, sigma, num_clusters) -> None:
    with pytest.raises(ValueError):
        fuse_clusters(labels, corners, sigma, num_clusters)


@pytest.mark.parametrize(("n", "m"), [(100, 9), (100, 60), (5000, 20)])
def test_cluster_sizes_and_means_match_loops(rng: np.random.Generator, n: int, m: int) -> None:
    # Long runs of one label (as mean shift produces for pixels in image order) and random labels.
    labels = np.sort(rng.integers(0, m - 2, n)) if n > 1000 else rng.integers(0, m - 2, n)
    values = rng.normal(size=(2, n))
    sizes = cluster_sizes(labels, num_clusters=m)
    means = cluster_means(labels, values, num_clusters=m)
    assert sizes.dtype == np.int64 and means.shape == (2, m)
    np.testing.assert_allclose(cluster_means(labels, values[1], num_clusters=m), means[1], rtol=1e-15)
    for c in range(m):
        members = [i for i, label in enumerate(labels) if label == c]
        assert sizes[c] == len(members)
        for row in range(2):
            if members:
                expected = sum(values[row, i] for i in members) / len(members)
                assert means[row, c] == pytest.approx(expected, rel=1e-9, abs=1e-12)
            else:
                assert np.isnan(means[row, c])
    assert cluster_sizes(np.zeros(0, dtype=np.int64)).shape == (0,)
    assert cluster_means(np.zeros(0, dtype=np.int64), np.zeros(0)).shape == (0,)
    with pytest.raises(ValueError):
        cluster_means(labels, values[0, :-1])
