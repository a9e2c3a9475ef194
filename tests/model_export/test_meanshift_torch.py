"""The torch mean shift and fusion agree with service.meanshift (partition, numbering, fused boxes)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.meanshift_torch import fuse_clusters_torch, mean_shift_clusters_torch  # noqa: E402
from service.meanshift import fuse_clusters, mean_shift_clusters  # noqa: E402

BIN = 0.5


def clustered(rng: np.random.Generator, n_blobs: int = 8) -> np.ndarray:
    """Blobs of box centres with spreads from tight to wider than a bin, so merges happen."""
    centres = rng.uniform(-30, 30, (n_blobs, 2))
    parts = [c + rng.normal(0, rng.uniform(0.05, 0.8), (int(rng.integers(1, 60)), 2)) for c in centres]
    return np.concatenate(parts)


def near_edges(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """Centres within a few ulps / 1e-9 m of bin edges (and exactly on them)."""
    edges = rng.integers(-20, 20, (n, 2)) * BIN
    jitter = rng.choice([0.0, 1e-12, -1e-12, 1e-9, -1e-9, 0.01, -0.01], (n, 2))
    return edges + jitter


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("kind", ["clustered", "near_edges"])
def test_labels_equal_numpy_with_groups(seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    points = clustered(rng) if kind == "clustered" else near_edges(rng)
    groups = rng.integers(0, 6, points.shape[0])
    for g in (None, groups):
        expected = mean_shift_clusters(points, bin_size=BIN, iterations=3, groups=g)
        got = mean_shift_clusters_torch(
            torch.tensor(points), bin_size=BIN, iterations=3, groups=None if g is None else torch.tensor(g)
        )
        np.testing.assert_array_equal(got.numpy(), expected)
    # sparse ids (an object's hash): renumbered as numpy renumbers them (a table per id to 10**12 asked
    # for 8 TB)
    ids = np.array([0, 10**6, 10**9, 10**12])[groups % 4]
    got = mean_shift_clusters_torch(
        torch.tensor(points), bin_size=BIN, iterations=3, groups=torch.tensor(ids)
    )
    np.testing.assert_array_equal(
        got.numpy(), mean_shift_clusters(points, bin_size=BIN, iterations=3, groups=ids)
    )


# Two groups with centres within 1e-12 m or 1e-9 m of bin edges (Δ = 0.5 m), found by a random search:
# clipped to one range for both groups, this port took a merged mean of group 1 past its own outermost
# bin and split the group. (The merges' sums, index_add_ against np.bincount, may round differently from
# numpy's, so numpy has its own case: tests/service/test_meanshift.py ON_EDGES.)
TORCH_ON_EDGES = [
    np.array([[-0.999999999999, 2.500000000001], [-1.499999999999, 1.500000000001],
              [-1.499999999999, 1.500000000001]]),
    np.array([[2.5, -0.499999999999], [1.5, -0.999999999999], [1.5, -0.499999999999], [1.5, -0.499999999999],
              [1.5, 1e-12], [1.5, -0.499999999999]]),
]  # fmt: skip


def torch_one_call_per_group(parts: list[np.ndarray]) -> np.ndarray:
    expected, offset = [], 0
    for part in parts:
        separate = mean_shift_clusters_torch(torch.tensor(part), bin_size=BIN).numpy()
        expected.append(separate + offset)
        offset += separate.max() + 1
    return np.concatenate(expected)


@pytest.mark.parametrize("parts", ["torch", "numpy"])
def test_groups_on_bin_edges_keep_their_own_clip_range(parts: str) -> None:
    """A grouped call equals one call per group, partition and numbering, also where rounding takes a
    mean past its group's outermost bin; and it equals numpy."""
    from tests.service.test_meanshift import ON_EDGES

    cases = TORCH_ON_EDGES if parts == "torch" else ON_EDGES
    groups = np.concatenate([np.full(len(p), g) for g, p in enumerate(cases)])
    points = np.concatenate(cases)
    got = mean_shift_clusters_torch(torch.tensor(points), bin_size=BIN, groups=torch.tensor(groups)).numpy()
    np.testing.assert_array_equal(got, torch_one_call_per_group(cases))
    np.testing.assert_array_equal(got, mean_shift_clusters(points, bin_size=BIN, groups=groups))


def test_the_update_sums_the_neighbours_in_numpys_order() -> None:
    """Three centres 1e-12 m past bin edges along a diagonal: torch's own sum over the nine neighbours
    rounded one merged mean across an edge (clusters [0, 0, 1]) where numpy's row-by-row sum does not."""
    centers = np.array([[-1.0, 2.500000000001], [-0.5, 2.000000000001], [0.0, 1.500000000001]])
    expected = mean_shift_clusters(centers, bin_size=BIN)
    assert expected.tolist() == [0, 2, 1]
    np.testing.assert_array_equal(
        mean_shift_clusters_torch(torch.tensor(centers), bin_size=BIN).numpy(), expected
    )


def test_centres_on_a_grid_are_clustered_as_exact_arithmetic_and_numpy_cluster_them() -> None:
    """Centres on a quarter-metre grid (float64 holds the means exactly): torch's exp and numpy's differ
    by an ulp, and with the weighted mean of the neighbours' positions that decided bins (5 of 150
    scenes apart); stepping from the mean leaves no rounding to decide one."""
    from service.reference.postprocess import binned_mean_shift_reference
    from tests.service.test_meanshift import quarter_metre_grid_scenes

    for points in quarter_metre_grid_scenes():
        got = mean_shift_clusters_torch(torch.tensor(points), bin_size=BIN, iterations=3).numpy()
        exact = binned_mean_shift_reference(points, bin_size=BIN, iterations=3, exact=True)
        np.testing.assert_array_equal(got, exact)
        np.testing.assert_array_equal(got, mean_shift_clusters(points, bin_size=BIN, iterations=3))


@pytest.mark.parametrize("seed", range(3))
def test_grouped_calls_on_bin_edges_equal_one_call_per_group(seed: int) -> None:
    """Grid-aligned centres in 2–3 groups: a grouped call = one call per group, every case. (Not
    compared with numpy here: exp may differ by an ulp between the two libraries on some CPUs, which on
    exact edges can decide a bin; the fixed cases above compare.)"""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        parts = [
            (rng.integers(-4, 4, 2) + rng.integers(0, 3, (int(rng.integers(2, 8)), 2))) * BIN
            + rng.choice([0.0, 0.25, BIN - 1e-9, 1e-12], (1, 2))
            for _ in range(int(rng.integers(2, 4)))
        ]
        groups = np.concatenate([np.full(len(p), g) for g, p in enumerate(parts)])
        points = np.concatenate(parts)
        got = mean_shift_clusters_torch(
            torch.tensor(points), bin_size=BIN, groups=torch.tensor(groups)
        ).numpy()
        np.testing.assert_array_equal(got, torch_one_call_per_group(parts))


@pytest.mark.parametrize("iterations", [0, 1, 5])
def test_iteration_counts_and_bin_sizes_match(rng: np.random.Generator, iterations: int) -> None:
    points = clustered(rng)
    for bin_size in (0.25, 1.0):
        expected = mean_shift_clusters(points, bin_size=bin_size, iterations=iterations)
        got = mean_shift_clusters_torch(torch.tensor(points), bin_size=bin_size, iterations=iterations)
        np.testing.assert_array_equal(got.numpy(), expected)


def test_float32_input_is_clustered_in_float64(rng: np.random.Generator) -> None:
    points = clustered(rng).astype(np.float32)
    expected = mean_shift_clusters(points, bin_size=BIN)
    got = mean_shift_clusters_torch(torch.tensor(points, requires_grad=True), bin_size=BIN)
    np.testing.assert_array_equal(got.numpy(), expected)


def test_empty_and_bad_input() -> None:
    assert mean_shift_clusters_torch(torch.zeros(0, 2)).shape == (0,)
    with pytest.raises(ValueError, match="shape"):
        mean_shift_clusters_torch(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="finite"):
        mean_shift_clusters_torch(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValueError, match="bin_size"):
        mean_shift_clusters_torch(torch.zeros(2, 2), bin_size=0.0)
    with pytest.raises(ValueError, match="non-negative"):
        mean_shift_clusters_torch(torch.zeros(2, 2), groups=torch.tensor([0, -1]))


@pytest.mark.parametrize("seed", range(3))
def test_fusion_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    centres = clustered(rng)
    n = centres.shape[0]
    corners = centres[:, None, :] + rng.normal(0, 1.0, (n, 4, 2))
    sigma = rng.uniform(0.05, 2.0, n)
    groups = rng.integers(0, 3, n)
    labels = mean_shift_clusters(centres, bin_size=BIN, groups=groups)
    expected_corners, expected_sigma = fuse_clusters(labels, corners, sigma)
    got_corners, got_sigma = fuse_clusters_torch(
        torch.tensor(labels), torch.tensor(corners), torch.tensor(sigma)
    )
    np.testing.assert_allclose(got_corners.numpy(), expected_corners, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_sigma.numpy(), expected_sigma, rtol=1e-9)
    flat, _ = fuse_clusters_torch(
        torch.tensor(labels), torch.tensor(corners.reshape(n, 8)), torch.tensor(sigma)
    )
    np.testing.assert_allclose(flat.numpy().reshape(-1, 4, 2), expected_corners, rtol=0, atol=1e-9)


def test_fusion_of_a_hand_made_cluster() -> None:
    """Two boxes with σ = 1 and σ = 2: weights 1 and 1/4, so b̂ = (4 b₁ + b₂) / 5 and σ̂² = 1 / (1 + 1/4)."""
    b1 = torch.zeros(1, 4, 2, dtype=torch.float64)
    b2 = torch.full((1, 4, 2), 5.0, dtype=torch.float64)
    fused, sigma = fuse_clusters_torch(
        torch.tensor([0, 0]), torch.cat([b1, b2]), torch.tensor([1.0, 2.0], dtype=torch.float64)
    )
    torch.testing.assert_close(fused, torch.full((1, 4, 2), 1.0, dtype=torch.float64))
    torch.testing.assert_close(sigma, torch.tensor([(1 / 1.25) ** 0.5], dtype=torch.float64))


def test_fusion_empty_cluster_and_bad_input() -> None:
    fused, sigma = fuse_clusters_torch(
        torch.zeros(0, dtype=torch.int64), torch.zeros(0, 4, 2), torch.zeros(0), num_clusters=2
    )
    assert fused.shape == (2, 4, 2) and torch.isnan(fused).all() and torch.isinf(sigma).all()
    with pytest.raises(ValueError, match="labels must lie"):
        fuse_clusters_torch(torch.tensor([0, 3]), torch.zeros(2, 8), torch.ones(2), num_clusters=2)
    with pytest.raises(ValueError, match="corners"):
        fuse_clusters_torch(torch.tensor([0, 1]), torch.zeros(2, 7), torch.ones(2))


def test_fusion_gradients_reach_every_member(rng: np.random.Generator) -> None:
    labels = torch.tensor([0, 1, 0, 0, 1])
    corners = torch.tensor(rng.normal(0, 1, (5, 8)), requires_grad=True)
    sigma = torch.tensor(rng.uniform(0.5, 2.0, 5), requires_grad=True)
    assert torch.autograd.gradcheck(lambda c, s: fuse_clusters_torch(labels, c, s), (corners, sigma))
    fused, fused_sigma = fuse_clusters_torch(labels, corners, sigma)
    (fused.sum() + fused_sigma.sum()).backward()
    assert torch.all(corners.grad != 0) and torch.all(sigma.grad != 0)
