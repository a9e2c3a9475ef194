"""LaserNet loss: focal loss, k* selection, per-object normalisation, end-to-end fusion, training signal."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.loss import (  # noqa: E402
    LaserNetLoss,
    LossConfig,
    focal_loss,
    jeffreys_divergence,
    mirror_divergence,
    turned_corners,
)
from model_export.network import LaserNet, LaserNetConfig, LaserNetRawOutputs  # noqa: E402
from model_export.targets import BatchTargets, build_targets, collate_targets  # noqa: E402
from service.boxes import box_corners  # noqa: E402

NET = LaserNetConfig(channels=(8, 8, 16), extraction_blocks=1, aggregation_blocks=1)
C, K = 3, 3


def flat_box(
    cx: float, cy: float, length: float = 4.0, width: float = 2.0, heading: float = 0.0
) -> torch.Tensor:
    return torch.tensor(box_corners([cx, cy], [length, width], heading).reshape(8), dtype=torch.float64)


def raw_outputs(w: int) -> LaserNetRawOutputs:
    """Hand-filled raw outputs of a 1 × w image (float64, every plane a box at the origin)."""
    corners = flat_box(0.0, 0.0).view(1, 1, 1, 8, 1, 1).repeat(1, C, K, 1, 1, w).clone()
    return LaserNetRawOutputs(
        class_logits=torch.zeros(1, C + 1, 1, w, dtype=torch.float64),
        corners=corners,
        log_sigma=torch.zeros(1, C, K, 1, w, dtype=torch.float64),
        mixture_logits=torch.zeros(1, C, K, 1, w, dtype=torch.float64),
        params=torch.zeros(1, C, K, 6, 1, w, dtype=torch.float64),
    )


def targets_for(objects: list[int], gt: list[torch.Tensor], cls: int = 0) -> BatchTargets:
    """1 × w targets: pixel i belongs to object objects[i] (−1: background) of class ``cls``."""
    w = len(objects)
    index = torch.tensor(objects).view(1, 1, w)
    corners = torch.zeros(1, 8, 1, w, dtype=torch.float32)
    for i, o in enumerate(objects):
        if o >= 0:
            corners[0, :, 0, i] = gt[o].float()
    return BatchTargets(
        labels=torch.where(index >= 0, cls + 1, 0),
        object_index=index,
        corners=corners,
        valid=torch.ones(1, 1, w, dtype=torch.bool),
        ignore=torch.zeros(1, 1, w, dtype=torch.bool),
    )


def test_focal_loss_matches_the_formula(rng: np.random.Generator) -> None:
    logits = rng.normal(0, 2, (50, 4))
    target = rng.integers(0, 4, 50)
    for alpha in (None, 0.25):
        got = focal_loss(torch.tensor(logits), torch.tensor(target), gamma=2.0, alpha=alpha).numpy()
        for i in range(50):
            p = math.exp(logits[i, target[i]]) / sum(math.exp(v) for v in logits[i])
            a = 1.0 if alpha is None else (1 - alpha if target[i] == 0 else alpha)
            assert got[i] == pytest.approx(-a * (1 - p) ** 2 * math.log(p), rel=1e-9)
    weights = (0.5, 1.0, 4.0, 9.0)
    got = focal_loss(torch.tensor(logits), torch.tensor(target), gamma=2.0, class_weights=weights).numpy()
    for i in range(50):
        p = math.exp(logits[i, target[i]]) / sum(math.exp(v) for v in logits[i])
        assert got[i] == pytest.approx(-weights[target[i]] * (1 - p) ** 2 * math.log(p), rel=1e-9)
    empty = focal_loss(torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64), class_weights=weights)
    assert empty.shape == (0,)
    # γ = 0 without α is the plain cross entropy.
    ce = torch.nn.functional.cross_entropy(torch.tensor(logits), torch.tensor(target), reduction="none")
    torch.testing.assert_close(focal_loss(torch.tensor(logits), torch.tensor(target), gamma=0.0), ce)


def test_classification_is_averaged_over_used_points() -> None:
    raw = raw_outputs(4)
    raw.class_logits[0, :, 0, 0] = torch.tensor([3.0, 0.0, -1.0, 0.5], dtype=torch.float64)
    targets = targets_for([-1, -1, -1, -1], [])
    ignore = targets.ignore.clone()
    ignore[0, 0, 3] = True
    targets = BatchTargets(targets.labels, targets.object_index, targets.corners, targets.valid, ignore)
    parts = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets)
    logits = raw.class_logits[0, :, 0, :3].T
    expected = focal_loss(logits, torch.zeros(3, dtype=torch.int64)).mean()
    torch.testing.assert_close(parts.classification, expected)
    assert float(parts.regression) == 0.0


def test_best_component_gets_the_box_loss_and_the_mixture_target() -> None:
    gt = flat_box(10.0, 5.0)
    raw = raw_outputs(1)
    raw.corners[0, 0, 0, :, 0, 0] = flat_box(10.0, 8.0)  # 3 m off
    raw.corners[0, 0, 1, :, 0, 0] = flat_box(10.3, 5.0)  # best: 0.3 m off
    raw.corners[0, 0, 2, :, 0, 0] = flat_box(13.0, 5.0)
    raw.log_sigma[0, 0, :, 0, 0] = torch.tensor([0.0, math.log(0.5), 0.0], dtype=torch.float64)
    raw.mixture_logits[0, 0, :, 0, 0] = torch.tensor([0.2, -0.4, 1.0], dtype=torch.float64)
    parts = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets_for([0], [gt]))
    # x off by 0.3 m at each of the 4 corners, y exact: Σ|Δ| = 1.2 m, σ = 0.5 m.
    expected_box = 4 * 0.3 / 0.5 + 8 * math.log(0.5)  # one log σ per corner coordinate
    logits = torch.tensor([0.2, -0.4, 1.0], dtype=torch.float64)
    expected_mix = -torch.log_softmax(logits, 0)[1]
    assert float(parts.box) == pytest.approx(expected_box, rel=1e-6)
    assert float(parts.mixture) == pytest.approx(float(expected_mix), rel=1e-9)


def test_unimodal_class_ignores_padding_planes() -> None:
    gt = flat_box(0.0, 0.0)
    raw = raw_outputs(1)
    raw.corners[0, 1, 0, :, 0, 0] = flat_box(1.0, 0.0)
    raw.corners[0, 1, 1, :, 0, 0] = gt  # padding plane would win if it were read
    parts = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets_for([0], [gt], cls=1))
    assert float(parts.box) == pytest.approx(4.0, rel=1e-6)
    assert float(parts.mixture) == 0.0


def test_each_object_counts_once_whatever_its_point_count() -> None:
    """Per-point boxes (mean shift off): with fusion on, duplicates legitimately shrink the fused σ̂."""
    gt = [flat_box(10.0, 0.0), flat_box(30.0, 0.0, 0.8, 0.6)]

    def loss(objects: list[int]) -> float:
        raw = raw_outputs(len(objects))
        for i, o in enumerate(objects):
            if o == 0:
                raw.corners[0, 0, :, :, 0, i] = flat_box(10.5, 0.0)
            elif o == 1:
                raw.corners[0, 0, :, :, 0, i] = flat_box(31.0, 0.2, 0.8, 0.6)
        return float(
            LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets_for(objects, gt)).regression
        )

    base = loss([0, 1])
    assert loss([0, 0, 0, 1]) == pytest.approx(base, rel=1e-9)
    assert loss([0, 1, 1, 1, 1]) == pytest.approx(base, rel=1e-9)
    # Mean over the N objects: object 0 alone has its own loss, not half of it.
    alone = loss([0])
    assert alone != pytest.approx(base)


def test_mean_shift_replaces_each_box_by_its_fused_cluster() -> None:
    """Two pixels of one object whose centres share a bin: both get b̂ = Σ w b / Σ w, σ̂ = (Σ 1/σ²)^(−1/2)."""
    gt = flat_box(10.0, 0.0)
    raw = raw_outputs(2)
    box_a, box_b = flat_box(10.1, 0.1), flat_box(10.3, 0.2)
    raw.corners[0, 0, :, :, 0, 0] = box_a
    raw.corners[0, 0, :, :, 0, 1] = box_b
    sig_a, sig_b = 0.5, 1.0
    raw.log_sigma[0, 0, :, 0, 0] = math.log(sig_a)
    raw.log_sigma[0, 0, :, 0, 1] = math.log(sig_b)
    targets = targets_for([0, 0], [gt])
    wa, wb = 1 / sig_a**2, 1 / sig_b**2
    fused = (wa * box_a + wb * box_b) / (wa + wb)
    fused_sigma = (wa + wb) ** -0.5
    expected = float((fused - gt).abs().sum() / fused_sigma + 8 * math.log(fused_sigma))
    on = LaserNetLoss(NET, LossConfig(mean_shift=True))(raw, targets)
    off = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets)
    per_point = [
        float((b - gt).abs().sum() / s + 8 * math.log(s)) for b, s in ((box_a, sig_a), (box_b, sig_b))
    ]
    assert float(on.box) == pytest.approx(expected, rel=1e-9)
    assert float(off.box) == pytest.approx(sum(per_point) / 2, rel=1e-9)
    # End to end: the fused box's loss reaches both members' corners and σ.
    corners = raw.corners.clone().requires_grad_(True)
    log_sigma = raw.log_sigma.clone().requires_grad_(True)
    loss = LaserNetLoss(NET, LossConfig(mean_shift=True))(
        raw._replace(corners=corners, log_sigma=log_sigma), targets
    )
    loss.box.backward()
    for pixel in (0, 1):
        assert corners.grad[0, 0, 0, :, 0, pixel].abs().sum() > 0
        assert log_sigma.grad[0, 0, 0, 0, pixel] != 0


def test_mean_only_ablation_is_plain_l1() -> None:
    net = LaserNetConfig(channels=(8, 8, 16), extraction_blocks=1, aggregation_blocks=1, predict_sigma=False)
    gt = flat_box(0.0, 0.0)
    raw = raw_outputs(1)
    raw.corners[0, 0, :, :, 0, 0] = flat_box(0.25, 0.0)
    parts = LaserNetLoss(net, LossConfig(mean_shift=False))(raw, targets_for([0], [gt]))
    assert float(parts.box) == pytest.approx(1.0, rel=1e-6)


def test_turned_corners_match_a_corner_by_corner_reference(rng: np.random.Generator) -> None:
    corners = rng.normal(0, 5, (40, 8))
    symmetry = rng.choice([1, 2, 4], 40)
    turned, allowed = turned_corners(torch.tensor(corners), torch.tensor(symmetry))
    for p in range(40):
        for j in range(4):
            expected = [corners[p, 2 * ((i + j) % 4) + d] for i in range(4) for d in range(2)]
            np.testing.assert_array_equal(turned[p, j].numpy(), expected)
            assert bool(allowed[p, j]) == (j % (4 // symmetry[p]) == 0)
    empty, none_allowed = turned_corners(torch.zeros(0, 8), torch.zeros(0, dtype=torch.int64))
    assert empty.shape == (0, 4, 8) and none_allowed.shape == (0, 4)


def box_loss_of(prediction: torch.Tensor, gt: torch.Tensor, symmetry: tuple[int, ...], cls: int = 1) -> float:
    raw = raw_outputs(1)
    raw.corners[0, cls, :, :, 0, 0] = prediction
    config = LossConfig(mean_shift=False, corner_symmetry=symmetry)
    return float(LaserNetLoss(NET, config)(raw, targets_for([0], [gt], cls=cls)).box)


def test_corner_symmetry_counts_a_turned_box_as_the_same_box() -> None:
    heading = 0.4
    gt = flat_box(12.0, -3.0, 0.9, 0.7, heading)
    quarter = flat_box(12.0, -3.0, 0.7, 0.9, heading + math.pi / 2)  # the same rectangle
    half = flat_box(12.0, -3.0, 0.9, 0.7, heading - math.pi)
    # σ = 1: a box on the target costs 0, anything else the sum of its corner errors
    for symmetry, quarter_free, half_free in (
        ((1, 1, 1), False, False),
        ((1, 2, 1), False, True),
        ((1, 4, 1), True, True),
    ):
        assert box_loss_of(gt, gt, symmetry) == pytest.approx(0.0, abs=1e-5)
        assert (box_loss_of(quarter, gt, symmetry) == pytest.approx(0.0, abs=1e-5)) == quarter_free
        assert (box_loss_of(half, gt, symmetry) == pytest.approx(0.0, abs=1e-5)) == half_free
    # another class's symmetry does not apply: the pedestrian entry leaves vehicles (class 0) alone
    assert box_loss_of(half, gt, (1, 4, 4), cls=0) > 1.0


def test_corner_symmetry_picks_the_component_with_its_closest_turn() -> None:
    gt = flat_box(10.0, 5.0, heading=0.2)
    raw = raw_outputs(1)
    raw.corners[0, 0, 0, :, 0, 0] = flat_box(10.0, 5.0, heading=0.2 + math.pi)  # exact, turned 180°
    raw.corners[0, 0, 1, :, 0, 0] = flat_box(10.2, 5.0, heading=0.2)  # 0.2 m off, not turned
    raw.corners[0, 0, 2, :, 0, 0] = flat_box(14.0, 5.0, heading=0.2)
    raw.mixture_logits[0, 0, :, 0, 0] = torch.tensor([0.5, -0.3, 0.1], dtype=torch.float64)
    log_softmax = torch.log_softmax(raw.mixture_logits[0, 0, :, 0, 0], 0)
    for symmetry, best, box in (((1, 1, 1), 1, 4 * 0.2), ((2, 1, 1), 0, 0.0)):
        config = LossConfig(mean_shift=False, corner_symmetry=symmetry)
        parts = LaserNetLoss(NET, config)(raw, targets_for([0], [gt]))
        assert float(parts.box) == pytest.approx(box, abs=1e-5)
        assert float(parts.mixture) == pytest.approx(-float(log_softmax[best]), rel=1e-9)


@pytest.mark.parametrize("symmetry, size_range", [((1, 1, 1), (0.0, 0.35)), ((1, 4, 1), (0.8, 1.1))])
def test_a_heading_the_network_cannot_see_shrinks_the_box_unless_turns_are_allowed(
    symmetry, size_range
) -> None:
    """The failure the setting exists for: one prediction (fixed heading, learnt l and w) for objects of
    one size whose headings are uniform over 360°. With the paper's loss the best box collapses towards
    its centre; with quarter turns allowed it keeps ≈ the objects' size."""
    n = 64
    headings = torch.linspace(0.0, 2 * math.pi, n + 1, dtype=torch.float64)[:-1]
    gts = [flat_box(0.0, 0.0, 0.9, 0.7, float(h)) for h in headings]
    targets = targets_for(list(range(n)), gts, cls=1)
    log_size = torch.zeros(2, dtype=torch.float64, requires_grad=True)  # starts at 1 m × 1 m
    loss_fn = LaserNetLoss(NET, LossConfig(mean_shift=False, corner_symmetry=symmetry))
    optimizer = torch.optim.Adam([log_size], lr=0.05)
    signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
    for _ in range(300):
        optimizer.zero_grad()
        box = (0.5 * torch.exp(log_size) * signs).reshape(8)  # heading 0, at the objects' centre
        raw = raw_outputs(n)
        raw = raw._replace(corners=raw.corners.detach().clone())
        raw.corners[0, 1, 0, :, 0, :] = box[:, None].expand(8, n)
        loss_fn(raw, targets).box.backward()
        optimizer.step()
    ratio = torch.exp(log_size).detach() / torch.tensor([0.9, 0.7], dtype=torch.float64)
    assert size_range[0] <= float(ratio.mean()) <= size_range[1], ratio


def test_class_weights_raise_a_rare_class_probability() -> None:
    """One softmax learnt on pixels of which 1 in 100 is class 2: a weight lifts that class's p."""
    target = torch.zeros(1000, dtype=torch.int64)
    target[:10] = 2
    probs = []
    for weights in (None, (1.0, 1.0, 20.0, 1.0)):
        bias = torch.zeros(4, requires_grad=True)
        optimizer = torch.optim.Adam([bias], lr=0.05)
        for _ in range(400):
            optimizer.zero_grad()
            focal_loss(bias.expand(1000, 4), target, class_weights=weights).mean().backward()
            optimizer.step()
        probs.append(float(torch.softmax(bias.detach(), 0)[2]))
    assert probs[0] < 0.2 < probs[1], probs


def test_class_weights_validation() -> None:
    with pytest.raises(ValueError, match="> 0"):
        LossConfig(class_weights=(1.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="exclude each other"):
        LossConfig(class_weights=(1.0, 1.0, 1.0, 1.0), focal_alpha=0.25)
    with pytest.raises(ValueError, match="needs 4: the background, then vehicle, pedestrian, bike"):
        LaserNetLoss(NET, LossConfig(class_weights=(1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="3 entries for 4 logits"):
        focal_loss(torch.zeros(2, 4), torch.zeros(2, dtype=torch.int64), class_weights=(1.0, 1.0, 1.0))


def test_class_weights_of_one_are_the_unweighted_loss(rng: np.random.Generator) -> None:
    raw = raw_outputs(4)
    raw.class_logits.copy_(torch.tensor(rng.normal(0, 1, raw.class_logits.shape)))
    targets = targets_for([-1, -1, -1, -1], [])
    plain = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets).classification
    ones = LaserNetLoss(NET, LossConfig(mean_shift=False, class_weights=(1.0,) * 4))(raw, targets)
    background_twice = LossConfig(mean_shift=False, class_weights=(2.0, 1.0, 1.0, 1.0))
    doubled = LaserNetLoss(NET, background_twice)(raw, targets)
    torch.testing.assert_close(ones.classification, plain)
    torch.testing.assert_close(doubled.classification, 2 * plain)  # every pixel is background here


def test_corner_symmetry_validation() -> None:
    with pytest.raises(ValueError, match="1, 2 or 4"):
        LossConfig(corner_symmetry=(1, 3, 1))
    with pytest.raises(ValueError, match="3 classes"):
        LaserNetLoss(NET, LossConfig(corner_symmetry=(1, 4)))
    assert LaserNetLoss(NET, LossConfig()).symmetry == (1, 1, 1)  # unset: the paper's loss


def synthetic_sample(w: int = 32) -> tuple[torch.Tensor, BatchTargets]:
    """A 4 × w image: a wall at 20 m and a car-sized box in front of part of it."""
    rng = np.random.default_rng(0)
    h = 4
    theta = np.linspace(0.3, -0.3, w)[None, :].repeat(h, 0)
    z = np.linspace(0.2, -1.2, h)[:, None].repeat(w, 1)
    rho = np.full((h, w), 20.0)
    rho[:, 10:18] = 10.0 + rng.uniform(0, 0.5, (h, 8))
    r = np.sqrt(rho**2 + z**2)
    image = np.stack([r, z, theta, np.full((h, w), 0.3), np.ones((h, w))]).astype(np.float32)
    car = np.array([[12.0, 10.0 * math.sin(0.0), -0.5, 4.0, 6.0, 2.0, 0.3]])
    car[0, 0], car[0, 1] = 10.0 * math.cos(0.0) + 1.5, 0.0
    targets = build_targets(image, car, [0])
    assert targets.num_objects == 1
    return torch.from_numpy(image)[None], collate_targets([targets])


def test_gradients_reach_the_network() -> None:
    torch.manual_seed(0)
    model = LaserNet(NET)
    image, targets = synthetic_sample()
    parts = LaserNetLoss(NET)(model.forward_raw(image), targets)
    parts.total.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
    assert model.head.weight.grad.abs().sum() > 0
    assert model.extract1.blocks[0].conv1.weight.grad.abs().sum() > 0


def test_image_without_objects_backpropagates() -> None:
    model = LaserNet(NET)
    image = torch.zeros(1, 5, 2, 8)
    targets = collate_targets([build_targets(image[0].numpy(), np.zeros((0, 7)), [])])
    parts = LaserNetLoss(NET)(model.forward_raw(image), targets)
    parts.total.backward()
    assert float(parts.regression.detach()) == 0.0


def test_overfitting_one_sample_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = LaserNet(NET)
    image, targets = synthetic_sample()
    loss_fn = LaserNetLoss(NET)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(30):
        optimizer.zero_grad()
        parts = loss_fn(model.forward_raw(image), targets)
        parts.total.backward()
        optimizer.step()
        history.append(float(parts.total.detach()))
    assert all(math.isfinite(v) for v in history)
    assert history[-1] < 0.5 * history[0]


# --- targets -------------------------------------------------------------------------------------


def reference_targets(image: np.ndarray, boxes: np.ndarray, classes: np.ndarray, ignore_points: np.ndarray):
    """Pixel by pixel: the first box containing the point, then the rules of model_export.targets."""
    _, h, w = image.shape
    labels = np.zeros((h, w), dtype=np.int64)
    index = np.full((h, w), -1, dtype=np.int64)
    ignore = np.zeros((h, w), dtype=bool)
    corners = np.zeros((8, h, w))
    for i in range(h):
        for j in range(w):
            if image[4, i, j] == 0:
                continue
            r, z, theta = (float(v) for v in image[:3, i, j])
            rho = math.sqrt(max(r * r - z * z, 0.0))
            x, y = rho * math.cos(theta), rho * math.sin(theta)
            hit = -1
            for m, (cx, cy, cz, length, width, height, heading) in enumerate(boxes):
                along = math.cos(heading) * (x - cx) + math.sin(heading) * (y - cy)
                across = -math.sin(heading) * (x - cx) + math.cos(heading) * (y - cy)
                if abs(along) <= length / 2 and abs(across) <= width / 2 and abs(z - cz) <= height / 2:
                    hit = m
                    break
            if hit >= 0 and classes[hit] >= 0:
                labels[i, j], index[i, j] = classes[hit] + 1, hit
                b = boxes[hit]
                corners[:, i, j] = box_corners(b[:2], b[3:5], b[6]).reshape(8)
            elif hit >= 0 or ignore_points[i, j]:
                ignore[i, j] = True
    return labels, index, ignore, corners


def test_targets_match_a_pixel_by_pixel_reference(rng: np.random.Generator) -> None:
    h, w = 8, 64
    theta = rng.uniform(-0.7, 0.7, (h, w))
    rho = rng.uniform(3, 30, (h, w))
    z = rng.uniform(-2, 1, (h, w))
    mask = rng.random((h, w)) < 0.8
    image = np.stack([np.sqrt(rho**2 + z**2), z, theta, rng.random((h, w)), np.ones((h, w))]) * mask
    image = image.astype(np.float32)
    # Boxes placed on some points so that every rule fires.
    picks = rng.choice(np.flatnonzero(mask), 6, replace=False)
    centres = np.stack(
        [rho.flat[picks] * np.cos(theta.flat[picks]), rho.flat[picks] * np.sin(theta.flat[picks])], 1
    )
    boxes = np.column_stack(
        [
            centres,
            np.full(6, -0.5),
            rng.uniform(2, 6, 6),
            rng.uniform(1, 3, 6),
            np.full(6, 3.0),
            rng.uniform(-3, 3, 6),
        ]
    )
    classes = np.array([0, 1, 2, -1, 0, 0])
    ignore_points = rng.random((h, w)) < 0.1
    got = build_targets(image, boxes, classes, ignore_points)
    labels, index, ignore, corners = reference_targets(image, boxes, classes, ignore_points)
    np.testing.assert_array_equal(got.labels, labels)
    np.testing.assert_array_equal(got.object_index, index)
    np.testing.assert_array_equal(got.ignore, ignore & mask)
    np.testing.assert_allclose(got.corners, corners, atol=1e-5)
    np.testing.assert_array_equal(got.valid, mask)
    assert (got.labels > 0).sum() > 0 and got.ignore.sum() > 0


def test_targets_without_boxes_or_points() -> None:
    image = np.zeros((5, 2, 8), dtype=np.float32)
    t = build_targets(image, np.zeros((0, 7)), np.zeros(0, dtype=np.int64))
    assert t.num_objects == 0 and not t.valid.any() and (t.object_index == -1).all()
    with pytest.raises(ValueError, match="one entry per box"):
        build_targets(image, np.zeros((1, 7)), np.zeros(0, dtype=np.int64))
    with pytest.raises(ValueError, match="shape"):
        build_targets(np.zeros((4, 2, 8)), np.zeros((0, 7)), [])
    batch = collate_targets([t, t])
    assert batch.labels.shape == (2, 2, 8) and batch.corners.shape == (2, 8, 2, 8)


@pytest.mark.kitti
def test_targets_of_a_real_frame_agree_with_the_sweep_points(kitti_dir) -> None:
    """The pixel's point recomputed from the image channels lands in the same box as the sweep's own point."""
    from model_export.data.kitti import KittiDataset, points_in_boxes
    from model_export.targets import targets_from_frame
    from service.range_image import build_range_image
    from service.sensor import default_sensor_model

    frame = next(f for f in KittiDataset(kitti_dir) if any(o.cls == "vehicle" for o in f.objects))
    built = build_range_image(frame.sweep, default_sensor_model())
    targets = targets_from_frame(built.image, frame, NET.class_names)
    assert targets.num_objects >= 1 and (targets.labels == 1).sum() > 10
    valid = built.point_index >= 0
    exact = np.full(valid.shape, -1)
    exact[valid] = points_in_boxes(frame.sweep.points[built.point_index[valid], :3], frame.boxes())
    in_box = targets.object_index >= 0
    agree = (exact[in_box] == targets.object_index[in_box]).mean()
    assert agree > 0.98


@pytest.mark.kitti
def test_real_frames_leave_what_the_camera_does_not_see_unlabelled_not_background(kitti_dir) -> None:
    """KITTI labels only camera 2's view (about ±41°), the front image spans ±45°: beyond the camera's
    edges a pixel outside every box is ignored, as an object there has no label; inside them, and in a
    box anywhere, the targets are unchanged."""
    from model_export.data.kitti import KittiDataset
    from model_export.targets import range_image_xyz, targets_from_frame
    from service.range_image import build_range_image
    from service.sensor import default_sensor_model

    real = KittiDataset(kitti_dir)
    assert real.camera_labels  # no meta.json: not the simulator's
    for frame, whole in zip(real, KittiDataset(kitti_dir, camera_labels=False), strict=True):
        image = build_range_image(frame.sweep, default_sensor_model()).image
        plain = targets_from_frame(image, whole, NET.class_names)
        camera = targets_from_frame(image, frame, NET.class_names)
        seen = frame.calib.in_view(range_image_xyz(image).reshape(-1, 3)).reshape(plain.valid.shape)
        np.testing.assert_array_equal(camera.labels, plain.labels)
        np.testing.assert_array_equal(camera.corners, plain.corners)
        # (an ignored-type box's points were ignored already; a labelled box's never are)
        expected = plain.ignore | (plain.valid & ~seen & (plain.object_index < 0))
        np.testing.assert_array_equal(camera.ignore, expected)
        assert (camera.ignore & ~plain.ignore).sum() > 0.05 * plain.valid.sum()
        assert not (camera.ignore & (camera.labels > 0)).any()


def test_batch_loss_is_the_mean_of_the_images_losses() -> None:
    torch.manual_seed(0)
    model = LaserNet(NET).eval()
    image, targets = synthetic_sample()
    other = image.clone()
    other[:, 0] += 3.0  # the same scene 3 m farther: a different image, the same labels
    loss_fn = LaserNetLoss(NET)
    with torch.no_grad():
        single = [loss_fn(model.forward_raw(x), targets) for x in (image, other)]
        both = loss_fn(model.forward_raw(torch.cat([image, other])), collate_targets_twice(targets))
    for name in ("total", "classification", "box", "mixture"):
        expected = (getattr(single[0], name) + getattr(single[1], name)) / 2
        torch.testing.assert_close(getattr(both, name), expected)


def collate_targets_twice(t: BatchTargets) -> BatchTargets:
    return BatchTargets(
        *(torch.cat([v, v]) for v in (t.labels, t.object_index, t.corners, t.valid, t.ignore))
    )


def test_box_loss_is_minimised_at_the_per_coordinate_laplace_scale() -> None:
    """With the default weight, the σ that minimises L_box is the mean absolute corner error (the Laplace
    maximum-likelihood scale of each coordinate), which is what calibration, scoring and NMS assume."""
    gt = flat_box(10.0, 0.0)
    shifted = flat_box(10.3, -0.2)  # every corner off by (0.3, −0.2): mean |error| per coordinate 0.25 m
    mean_abs = float((shifted - gt).abs().mean())

    def box_loss(log_sigma: float) -> float:
        raw = raw_outputs(1)
        raw.corners[0, 0, :, :, 0, 0] = shifted
        raw.log_sigma[0, 0, :, 0, 0] = log_sigma
        return float(LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets_for([0], [gt])).box)

    grid = np.linspace(math.log(0.05), math.log(2.0), 301)
    best = grid[int(np.argmin([box_loss(v) for v in grid]))]
    assert math.exp(best) == pytest.approx(mean_abs, rel=0.02)


# ------------------------------------------------------------------------------------------ L_mirror


def _slow_mirror_divergence(logits: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Pixel by pixel: image 2i's pixel (r, c) against image 2i + 1's pixel (r, W − 1 − c)."""
    pairs, _, h, w = logits.shape[0] // 2, *logits.shape[1:]
    out = np.zeros(pairs)
    for i in range(pairs):
        total, count = 0.0, 0
        for r in range(h):
            for c in range(w):
                if not (valid[2 * i, r, c] and valid[2 * i + 1, r, w - 1 - c]):
                    continue
                a, b = logits[2 * i, :, r, c], logits[2 * i + 1, :, r, w - 1 - c]
                p, q = np.exp(a - a.max()), np.exp(b - b.max())
                p, q = p / p.sum(), q / q.sum()
                total += float(np.sum((p - q) * (np.log(p) - np.log(q))))
                count += 1
        out[i] = total / count if count else 0.0
    return out


def test_jeffreys_is_zero_for_the_same_distribution_and_symmetric(rng) -> None:
    a = torch.log_softmax(torch.from_numpy(rng.normal(size=(4, 2, 3))), dim=0)
    b = torch.log_softmax(torch.from_numpy(rng.normal(size=(4, 2, 3))), dim=0)
    assert float(jeffreys_divergence(a, a, dim=0).abs().max()) == 0.0
    torch.testing.assert_close(jeffreys_divergence(a, b, dim=0), jeffreys_divergence(b, a, dim=0))
    p, q = a.exp().numpy(), b.exp().numpy()
    expected = (p * np.log(p / q)).sum(0) + (q * np.log(q / p)).sum(0)  # KL(p‖q) + KL(q‖p)
    np.testing.assert_allclose(jeffreys_divergence(a, b, dim=0).numpy(), expected, rtol=1e-10)


def test_mirror_divergence_matches_a_pixel_by_pixel_reference(rng: np.random.Generator) -> None:
    logits = rng.normal(scale=3.0, size=(4, 4, 3, 7))
    valid = rng.random((4, 3, 7)) < 0.7
    got = mirror_divergence(torch.from_numpy(logits), torch.from_numpy(valid))
    np.testing.assert_allclose(got.numpy(), _slow_mirror_divergence(logits, valid), rtol=1e-10)
    assert got.shape == (2,) and bool((got > 0).all())


def test_mirror_divergence_is_zero_for_mirror_images_and_without_valid_pixels(rng) -> None:
    first = torch.from_numpy(rng.normal(size=(1, 4, 3, 6)))
    pair = torch.cat([first, first.flip(-1) + 5.0])  # a constant shift leaves the softmax unchanged
    valid = torch.ones(2, 3, 6, dtype=torch.bool)
    assert float(mirror_divergence(pair, valid)[0]) == pytest.approx(0.0, abs=1e-12)
    unflipped = torch.cat([first, first])  # the same image twice is not a mirror pair
    assert float(mirror_divergence(unflipped, valid)[0]) > 0
    assert float(mirror_divergence(torch.cat([first, first]), torch.zeros_like(valid))[0]) == 0.0
    assert mirror_divergence(torch.zeros(0, 4, 3, 6), torch.zeros(0, 3, 6, dtype=torch.bool)).shape == (0,)
    with pytest.raises(ValueError, match="even batch"):
        mirror_divergence(first, valid[:1])


def test_the_loss_measures_l_mirror_on_pairs_and_trains_it_only_with_a_weight(rng) -> None:
    raw = raw_outputs(5)
    logits = torch.from_numpy(rng.normal(size=(2, C + 1, 1, 5))).requires_grad_(True)
    raw = raw._replace(
        class_logits=logits,
        **{f: getattr(raw, f).repeat(2, *([1] * (getattr(raw, f).dim() - 1))) for f in raw._fields[1:]},
    )
    one = targets_for([-1, 0, 0, -1, -1], [flat_box(0.0, 0.0)])
    targets = BatchTargets(
        **{f.name: torch.cat([getattr(one, f.name), getattr(one, f.name).flip(-1)]) for f in fields(one)}
    )
    expected = float(mirror_divergence(logits.detach(), targets.valid).mean())
    plain = LaserNetLoss(NET, LossConfig(mean_shift=False))(raw, targets)
    assert float(plain.consistency) == 0.0
    measured = LaserNetLoss(NET, LossConfig(mean_shift=False), mirror_pairs=True)(raw, targets)
    assert float(measured.consistency) == pytest.approx(expected) and expected > 0
    assert measured.total.item() == pytest.approx(plain.total.item())
    assert not measured.consistency.requires_grad
    weighted = LaserNetLoss(NET, LossConfig(mean_shift=False, mirror_consistency=0.5), mirror_pairs=True)
    parts = weighted(raw, targets)
    assert parts.total.item() == pytest.approx(plain.total.item() + 0.5 * expected)
    (grad,) = torch.autograd.grad(parts.total - plain.total, logits)
    assert float(grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="mirror pairs"):
        LaserNetLoss(NET, LossConfig(mirror_consistency=0.5))
