"""Likelihood score, tolerated IoU and NMS (adaptive hard/soft, fixed) against shapely references."""

from __future__ import annotations

import numpy as np
import pytest

import service.nms as nms_module
from service.boxes import box_corners, rotated_iou_bev
from service.nms import (
    NmsResult,
    adaptive_nms,
    likelihood_score,
    nms,
    raised_sigma,
    soft_nms,
    tolerated_iou,
)
from service.reference.postprocess import (
    adaptive_nms_shapely_reference,
    nms_shapely_reference,
    soft_nms_shapely_reference,
)

WIDTH = 1.7


def shapely_iou(a: np.ndarray, b: np.ndarray) -> float:
    from shapely.geometry import Polygon

    pa, pb = Polygon(a), Polygon(b)
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def test_likelihood_score() -> None:
    np.testing.assert_allclose(likelihood_score(np.array([0.5, 1.0]), np.array([0.25, 2.0])), [1.0, 0.25])


def test_tolerated_iou_both_branches() -> None:
    # σ₁ + σ₂ = 0.6 < w = 2: t = 0.6 / (4 − 0.6).
    assert tolerated_iou(0.2, 0.4, 2.0) == pytest.approx(0.6 / 3.4)
    # At σ₁ + σ₂ = w the two branches meet at 1; beyond it t stays 1.
    t = tolerated_iou(np.array([1.0, 1.5, 0.1]), np.array([1.0, 1.0, 0.1]), 2.0)
    np.testing.assert_allclose(t, [1.0, 1.0, 0.2 / 3.8])
    assert tolerated_iou(0.9999, 1.0, 2.0) == pytest.approx(1.0, abs=1e-4)  # continuous at s = w
    assert tolerated_iou(0.0, 0.0, 2.0) == 0.0


def test_tolerated_iou_is_the_side_by_side_worst_case() -> None:
    # Paper Fig. 4: two touching objects of width w, each predicted displaced sideways by its σ
    # towards the other, overlap in a strip σ₁+σ₂ wide; the IoU of that pair is t.
    length, width = 4.0, 1.8
    for s1, s2 in [(0.1, 0.2), (0.3, 0.3), (0.05, 0.6)]:
        a = box_corners(np.array([0.0, s1]), np.array([length, width]), 0.0)
        b = box_corners(np.array([0.0, width - s2]), np.array([length, width]), 0.0)
        assert tolerated_iou(s1, s2, width) == pytest.approx(shapely_iou(a, b), rel=1e-9)


def test_raised_sigma_inverts_tolerated_iou(rng: np.random.Generator) -> None:
    iou = rng.uniform(0.01, 0.99, 50)
    kept = rng.uniform(0.0, 0.3, 50)
    sigma = raised_sigma(iou, kept, WIDTH)
    np.testing.assert_allclose(tolerated_iou(kept, sigma, WIDTH), iou, rtol=1e-12)
    assert raised_sigma(1.0, 0.3, WIDTH) == pytest.approx(WIDTH - 0.3)
    for op in (tolerated_iou, raised_sigma):  # empty in, empty out (float64)
        out = op(np.zeros(0), np.zeros(0), WIDTH)
        assert out.shape == (0,) and out.dtype == np.float64


def random_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1–5 vehicle-sized objects, each predicted 1–7 times with noise: duplicates overlap a lot."""
    boxes = []
    for _ in range(int(rng.integers(1, 6))):
        centre = rng.uniform(-10.0, 10.0, 2)
        heading = rng.uniform(-np.pi, np.pi)
        size = np.array([rng.uniform(3.0, 5.0), rng.uniform(1.5, 2.0)])
        m = int(rng.integers(1, 8))
        boxes.append(
            box_corners(
                centre + rng.normal(0.0, 0.5, (m, 2)),
                size * rng.uniform(0.8, 1.2, (m, 2)),
                heading + rng.normal(0.0, 0.2, m),
            )
        )
    corners = np.concatenate(boxes)
    n = len(corners)
    return corners, rng.uniform(0.05, 1.2, n), rng.uniform(0.05, 1.0, n)


@pytest.fixture(params=["precomputed", "per_step"])
def iou_strategy(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with all pair IoUs precomputed, and again with one IoU row per greedy step."""
    if request.param == "per_step":
        monkeypatch.setattr(nms_module, "_PRECOMPUTE_MAX_PAIRS", -1)
    return request.param


@pytest.mark.parametrize("soft", [False, True])
def test_adaptive_nms_matches_shapely_reference(iou_strategy: str, soft: bool) -> None:
    rng = np.random.default_rng(7)
    changed = 0
    for _ in range(25):
        corners, sigma, alpha = random_scene(rng)
        result = adaptive_nms(corners, sigma, alpha, mean_width=WIDTH, soft=soft)
        keep, ref_sigma, ref_score = adaptive_nms_shapely_reference(
            corners, sigma, alpha, mean_width=WIDTH, soft=soft
        )
        assert result.keep.dtype == np.int64
        assert result.keep.tolist() == keep
        np.testing.assert_allclose(result.sigma, ref_sigma, rtol=1e-6)
        np.testing.assert_allclose(result.score, ref_score, rtol=1e-6)
        assert np.all(np.diff(result.score) <= 0)
        changed += len(corners) - len(keep) if not soft else int(np.sum(result.sigma != sigma[result.keep]))
    assert changed > 10  # the scenes really exercise suppression / σ raising


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.5])
def test_fixed_nms_matches_shapely_reference(iou_strategy: str, threshold: float) -> None:
    rng = np.random.default_rng(11)
    removed = 0
    for _ in range(25):
        corners, _, _ = random_scene(rng)
        scores = rng.uniform(0.0, 1.0, len(corners))
        keep = nms(corners, scores, iou_threshold=threshold)
        expected = nms_shapely_reference(corners, scores, iou_threshold=threshold)
        assert keep.tolist() == expected
        removed += len(corners) - len(keep)
    assert removed > 10
    # at threshold 1 nothing is removed: an IoU is at most 1, the reference's too (a box against itself
    # came out 1.0000000000000004 in its plain floating-point overlay)
    for _ in range(25):
        corners, _, _ = random_scene(rng)
        twins = np.concatenate([corners, corners])
        scores = rng.uniform(0.0, 1.0, len(twins))
        expected = nms_shapely_reference(twins, scores, iou_threshold=1.0)
        assert nms(twins, scores, iou_threshold=1.0).tolist() == expected == np.argsort(-scores).tolist()


def test_soft_nms_matches_shapely_reference(iou_strategy: str) -> None:
    rng = np.random.default_rng(12)
    decayed = 0
    for _ in range(25):
        corners, _, _ = random_scene(rng)
        scores = rng.uniform(0.0, 1.0, len(corners))
        keep, final = soft_nms(corners, scores)
        expected = soft_nms_shapely_reference(corners, scores)
        assert keep.tolist() == [j for j, _ in expected]
        np.testing.assert_allclose(final, [v for _, v in expected], rtol=1e-6, atol=1e-12)
        assert len(keep) == len(corners)  # soft NMS removes nothing
        decayed += int(np.count_nonzero(final < scores[keep] * (1 - 1e-9)))
    assert decayed > 10


def test_adaptive_soft_nms_never_lowers_a_sigma_even_at_the_threshold() -> None:
    """A box whose IoU is a hair above its tolerated overlap: the new σ, 2w·u/(1+u) − σ_i, is σ_j itself
    in exact arithmetic and came out an ulp below it in 11 of 400 such pairs, raising the score."""
    w, sigma_i = 1.685, 0.05
    a = box_corners([0.0, 0.0], [4.0, 1.8], 0.0)
    for dx in np.linspace(0.5, 3.0, 400):
        b = box_corners([dx, 0.3], [4.0, 1.8], 0.1)
        u = float(rotated_iou_bev(a[None], b[None])[0, 0])
        sigma_j = 2 * w * u / (1 + u) - sigma_i
        for _ in range(6):
            sigma_j = float(np.nextafter(sigma_j, 1.0))
            result = adaptive_nms(np.stack([a, b]), [sigma_i, sigma_j], [1.0, 1.0], mean_width=w, soft=True)
            assert result.sigma[1] >= sigma_j and result.score[1] <= 1.0 / (2 * sigma_j)


def test_soft_nms_empty_and_bad_input() -> None:
    keep, final = soft_nms(np.zeros((0, 4, 2)), np.zeros(0))
    assert keep.shape == (0,) and final.shape == (0,)
    with pytest.raises(ValueError, match="tau"):
        soft_nms(car(0, 0)[None], np.ones(1), tau=0.0)


def car(x: float, y: float, heading: float = 0.0) -> np.ndarray:
    return box_corners(np.array([x, y]), np.array([4.2, 1.8]), heading)


def test_side_by_side_cars_with_small_sigma_are_both_kept(iou_strategy: str) -> None:
    # Paper Fig. 4: the predictions of two adjacent cars overlap by a 0.6 m strip (IoU 0.2). Their
    # σ = 0.3 tolerates up to t = 0.6 / (3.4 − 0.6) ≈ 0.214, so adaptive NMS keeps both; the
    # fixed 0.1 baseline removes one.
    corners = np.stack([car(10.0, 0.0), car(10.0, 1.2)])
    sigma, alpha = np.array([0.3, 0.3]), np.array([0.9, 0.8])
    for soft in (False, True):
        result = adaptive_nms(corners, sigma, alpha, mean_width=1.7, soft=soft)
        assert result.keep.tolist() == [0, 1]
        np.testing.assert_allclose(result.sigma, sigma)
    assert nms(corners, likelihood_score(alpha, sigma), iou_threshold=0.1).tolist() == [0]


def test_duplicate_with_lower_likelihood_is_removed_or_inflated(iou_strategy: str) -> None:
    corners = np.stack([car(10.0, 0.0), car(10.1, 0.05), car(30.0, 5.0)])
    sigma = np.array([0.5, 0.3, 0.4])
    alpha = np.array([0.9, 0.9, 0.9])  # box 1 is the most likely (smallest σ)
    hard = adaptive_nms(corners, sigma, alpha, mean_width=1.7, soft=False)
    assert hard.keep.tolist() == [1, 2]
    soft = adaptive_nms(corners, sigma, alpha, mean_width=1.7, soft=True)
    assert soft.keep.tolist() == [1, 2, 0]
    iou = shapely_iou(corners[0], corners[1])
    expected_sigma = 2 * 1.7 * iou / (1 + iou) - 0.3
    assert soft.sigma[2] == pytest.approx(expected_sigma, rel=1e-9)
    assert soft.score[2] == pytest.approx(0.9 / (2 * expected_sigma), rel=1e-9)


def test_identical_boxes_with_large_sigma_are_both_kept(iou_strategy: str) -> None:
    corners = np.stack([car(5.0, 5.0), car(5.0, 5.0)])
    kept = adaptive_nms(corners, np.array([0.9, 1.0]), np.array([1.0, 1.0]), mean_width=1.7, soft=False)
    assert kept.keep.tolist() == [0, 1]  # σ₁ + σ₂ ≥ w: t = 1, and IoU never exceeds 1
    small = adaptive_nms(corners, np.array([0.2, 0.3]), np.array([1.0, 1.0]), mean_width=1.7, soft=True)
    assert small.keep.tolist() == [0, 1]
    assert small.sigma[1] == pytest.approx(1.7 - 0.2)  # u = 1 ⇒ σ' = w − σ_kept


def test_disjoint_boxes_never_interact(iou_strategy: str) -> None:
    corners = np.stack([car(x, 0.0) for x in (0.0, 4.2, 8.4, 20.0)])  # touching or apart
    sigma = np.full(4, 0.01)
    result = adaptive_nms(corners, sigma, np.array([0.1, 0.2, 0.3, 0.4]), mean_width=1.7, soft=False)
    assert result.keep.tolist() == [3, 2, 1, 0]
    assert nms(corners, np.array([0.1, 0.2, 0.3, 0.4]), iou_threshold=0.0).tolist() == [3, 2, 1, 0]


def test_ties_go_to_the_lower_index() -> None:
    corners = np.stack([car(0.0, 0.0), car(0.05, 0.0)])
    result = adaptive_nms(corners, np.array([0.2, 0.2]), np.array([0.5, 0.5]), mean_width=1.7, soft=False)
    assert result.keep.tolist() == [0]
    assert nms(corners, np.array([1.0, 1.0]), iou_threshold=0.5).tolist() == [0]


def test_empty_input() -> None:
    result = adaptive_nms(np.zeros((0, 4, 2)), np.zeros(0), np.zeros(0), mean_width=1.7, soft=True)
    assert isinstance(result, NmsResult)
    assert result.keep.shape == result.sigma.shape == result.score.shape == (0,)
    assert result.keep.dtype == np.int64
    assert nms(np.zeros((0, 4, 2)), np.zeros(0), iou_threshold=0.1).shape == (0,)


@pytest.mark.parametrize(
    ("corners", "sigma", "alpha", "width"),
    [
        (np.zeros((2, 8)), np.ones(2), np.ones(2), 1.7),
        (np.full((1, 4, 2), np.nan), np.ones(1), np.ones(1), 1.7),
        (np.zeros((2, 4, 2)), np.ones(3), np.ones(2), 1.7),
        (np.zeros((2, 4, 2)), np.array([1.0, 0.0]), np.ones(2), 1.7),
        (np.zeros((2, 4, 2)), np.ones(2), np.array([1.0, np.nan]), 1.7),
        (np.zeros((2, 4, 2)), np.ones(2), np.ones(2), 0.0),
    ],
)
def test_adaptive_nms_bad_input_raises(corners, sigma, alpha, width) -> None:
    with pytest.raises(ValueError):
        adaptive_nms(corners, sigma, alpha, mean_width=width, soft=False)


def test_fixed_nms_bad_input_raises() -> None:
    with pytest.raises(ValueError):
        nms(np.zeros((2, 4, 2)), np.array([1.0, np.inf]), iou_threshold=0.1)
    with pytest.raises(ValueError):
        nms(np.zeros((2, 4, 2)), np.ones(2), iou_threshold=1.5)


@pytest.mark.parametrize("kind", ["adaptive_hard", "adaptive_soft", "fixed", "soft"])
def test_max_keep_gives_the_unbounded_prefix(iou_strategy: str, kind: str) -> None:
    rng = np.random.default_rng(21)

    def run(corners, sigma, alpha, max_keep):
        if kind == "fixed":
            keep = nms(corners, likelihood_score(alpha, sigma), iou_threshold=0.1, max_keep=max_keep)
            return keep, likelihood_score(alpha, sigma)[keep]
        if kind == "soft":
            return soft_nms(corners, likelihood_score(alpha, sigma), max_keep=max_keep)
        result = adaptive_nms(
            corners, sigma, alpha, mean_width=WIDTH, soft=kind == "adaptive_soft", max_keep=max_keep
        )
        return result.keep, result.score

    for _ in range(15):
        corners, sigma, alpha = random_scene(rng)
        keep, score = run(corners, sigma, alpha, None)
        for m in (0, 1, len(keep) // 2, len(keep), len(keep) + 5):
            bounded_keep, bounded_score = run(corners, sigma, alpha, m)
            assert bounded_keep.tolist() == keep[:m].tolist()
            np.testing.assert_array_equal(bounded_score, score[:m])


def test_bad_max_keep_raises() -> None:
    corners, sigma, alpha = np.stack([car(0.0, 0.0)]), np.ones(1), np.ones(1)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="max_keep"):
            adaptive_nms(corners, sigma, alpha, mean_width=WIDTH, soft=False, max_keep=bad)
        with pytest.raises(ValueError, match="max_keep"):
            nms(corners, np.ones(1), iou_threshold=0.1, max_keep=bad)
        with pytest.raises(ValueError, match="max_keep"):
            soft_nms(corners, np.ones(1), max_keep=bad)


def test_adaptive_nms_skips_the_iou_of_pairs_that_cannot_interact(
    iou_strategy: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Pairs whose σs sum to w or more tolerate any IoU (t = 1), and σ only grows: their IoU is never
    # needed. A crowd of such duplicates must cost no IoU at all, and a crowd with small σ must.
    computed = []
    for name in ("rotated_iou_bev", "rotated_iou_bev_paired"):
        original = getattr(nms_module, name)

        def counting(a, b, _original=original):
            computed.append(len(b))
            return _original(a, b)

        monkeypatch.setattr(nms_module, name, counting)
    corners = np.stack([car(0.1 * i, 0.05 * i) for i in range(30)])
    alpha = np.linspace(1.0, 0.5, 30)
    for soft in (False, True):
        result = adaptive_nms(corners, np.full(30, 0.6 * WIDTH), alpha, mean_width=WIDTH, soft=soft)
        assert result.keep.tolist() == list(range(30))  # t = 1: all kept, σ unchanged
        np.testing.assert_array_equal(result.sigma, np.full(30, 0.6 * WIDTH))
    assert sum(computed) == 0
    small = adaptive_nms(corners, np.full(30, 0.1), alpha, mean_width=WIDTH, soft=False)
    assert sum(computed) > 0 and len(small.keep) < 30


def test_identical_boxes_are_kept_at_a_threshold_of_one() -> None:
    """ "IoU > threshold removes": at threshold 1 nothing goes, exact duplicates included (IoU 1.0); adaptive
    NMS' threshold is 1 when σ₁ + σ₂ reaches the class's mean width, and there too both stay."""
    box = box_corners(np.array([10.0, 2.0]), np.array([4.0, 1.7]), 0.3)
    pair = np.stack([box, box])
    assert rotated_iou_bev(pair[:1], pair[1:])[0, 0] == 1.0
    assert nms(pair, np.array([1.0, 0.9]), iou_threshold=1.0).tolist() == [0, 1]
    kept = adaptive_nms(pair, np.array([0.85, 0.85]), np.array([1.0, 0.9]), mean_width=1.7, soft=False)
    assert kept.keep.tolist() == [0, 1]
