"""LaserNet's end-to-end loss (paper §3.5): focal classification + best-of-K Laplace NLL on fused boxes.

Per image, with P the valid, non-ignored pixels and the object pixels those with a labelled object:

- ``L_cls = (1/P) Σ_i FL_i``: softmax focal loss over the C+1 classes,
  ``FL = −α_t (1 − p_t)^γ log p_t`` with γ = 2. α: the paper does not give one; RetinaNet's α = 0.25 is
  for its sigmoid formulation (it balances γ there). Here ``focal_alpha=None`` (the default) means
  α_t = 1 for every class; a float α weights object classes by α and the background by 1 − α.
  ``class_weights`` (C+1 floats, background first) sets α_t per class instead, for classes far rarer
  than the others (in the simulator a pedestrian has 1/26 of the vehicles' pixels, a bike 1/181): the
  sum stays divided by P, not by the weights, so a weight of 1 for the background keeps its scale.
- End-to-end fusion (§3.5, "each point's predicted bounding box and variance is replaced by the bounding
  box and variance of its cluster"): for every object pixel, every real component k of the pixel's
  GROUND-TRUTH class c (in training the predicted class is not yet reliable, and the loss is about that
  class's boxes) takes part in a mean shift over predicted box centres (detached) per (image, c, k)
  (:func:`model_export.meanshift_torch.mean_shift_clusters_torch`, groups = (b · C + c) · K + k); each
  pixel's k-th box and σ are replaced by its cluster's product-of-Gaussians fusion (eq. 5). Gradients
  flow through the fusion to every member. ``mean_shift=False`` (the ablation) keeps per-pixel boxes.
- ``(k*, j*) = argmin_{k, j} ‖b̂_k − R^j b_gt‖`` over the real components k and the turns j of the
  ground-truth corners allowed for class c, the plain Euclidean distance of the 8 corner coordinates on
  the fused boxes, detached. ``R`` renumbers the corners one place on (the same rectangle, its heading
  turned 90° with l and w swapped); class c allows ``j ∈ {0, …, s_c − 1}`` turns of ``4 / s_c`` places,
  ``s_c = corner_symmetry[c]``: 1 (the paper: the GT heading is the target), 2 (heading modulo 180°) or
  4 (modulo 90°). Why: where the heading cannot be seen, the L1-optimal corners for a heading that is
  uniform over 360° lie at the box centre, so the predicted box shrinks to a point. This project's
  simulated pedestrians collapsed to 0.1 of their size that way (BENCHMARKS.md "Corner symmetry").
- ``L_box = Σ_n |b̂_{n,k*} − (R^{j*} b_gt)_n| / σ̂_{k*} + log_sigma_weight · log σ̂_{k*}``. Eq. 6 is the sum over
  the 8 corner coordinates of Laplace negative log-likelihoods with one shared scale σ̂, so the default
  weight is 8 (one log σ̂ per coordinate): σ̂ is then the per-coordinate Laplace scale, which is what the
  calibration check (Fig. 5), the α/2σ̂ score and adaptive NMS read it as. Weight 1 (log σ̂ outside the
  sum, the other reading of the typesetting) would train σ̂ towards the SUM of the 8 errors.
  Mean-only ablation (``predict_sigma=False``): ``L_box = Σ_n |b̂_n − b_gt,n|`` (σ ≡ 1, no log term).
- ``L_mix``: cross entropy of the mixture logits over the K_c real components towards k* (0 for K_c = 1).
- ``L_reg = (1/N) Σ_i (L_box,i + λ L_mix,i) / n_i``, λ = 0.25, n_i the object pixels of i's object, N
  the objects with pixels in the image (0 when there are none).

- ``L_mirror`` (not the paper's; ``mirror_consistency`` > 0, batches of mirror pairs, images 2i and 2i + 1
  a frame and its mirror image, ``augment.paired_flip``): the symmetrised KL divergence (Jeffreys)
  ``Σ_c (p_c − q_c)(log p_c − log q_c)`` between each valid pixel's class distribution p and q, that of
  the same pixel in the mirror image (its column reversed), averaged over the pair's valid pixels, and
  counted for both images of the pair. Training on random flips makes the objective symmetric only in
  expectation, and a fine-tune of the shipped model drifted to one orientation for pedestrians
  (BENCHMARKS.md "Mirror symmetry"); this term asks each step for the same classification of a scene
  in both orientations. The class probabilities only: they pick the foreground and weigh the score,
  and need no geometry to compare (a mirrored box's components need not keep their order).

The batch loss is the mean over images of ``L_cls + L_reg + mirror_consistency · L_mirror``; the parts
are returned the same way (``consistency`` is L_mirror unweighted, 0 unless the batches are pairs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from model_export.meanshift_torch import fuse_clusters_torch, mean_shift_clusters_torch
from model_export.network import LaserNetConfig, LaserNetRawOutputs
from model_export.targets import BatchTargets
from service.model_metadata import HEADING_SYMMETRIES
from service.postprocess import MAX_ITERATIONS, MIN_BIN_SIZE

__all__ = [
    "CORNER_SYMMETRIES",
    "LaserNetLoss",
    "LossConfig",
    "LossParts",
    "focal_loss",
    "jeffreys_divergence",
    "mirror_divergence",
    "turned_corners",
]

#: The runtime's word for the same choice: export writes the corner symmetry as the heading symmetry.
CORNER_SYMMETRIES = HEADING_SYMMETRIES


@dataclass(frozen=True)
class LossConfig:
    """Loss settings (the paper's defaults).

    lambda_mix: λ of the mixture cross entropy. focal_gamma: γ. focal_alpha: None or α (module docstring).
    class_weights: None or α_t per class, C+1 positive floats, the background first, then the classes
        in the network's order (module docstring); excludes focal_alpha.
    mean_shift: fuse clusters before the box loss (False: the "no mean shift" ablation).
    bin_size, iterations: mean shift's Δ (m) and iteration count.
    log_sigma_weight: the weight of log σ̂ in L_box (8: one per corner coordinate; see the module docstring).
    corner_symmetry: per class, the turns of its ground-truth box that count as the same box: 1 (the
        heading is learnt modulo 360°, the paper), 2 (modulo 180°) or 4 (modulo 90°, l and w may swap);
        None: 1 for every class (the paper's loss). A class whose heading the sensor cannot see needs
        2 or 4, else its boxes shrink (module docstring).
    mirror_consistency: the weight of L_mirror (module docstring; 0: the paper's loss). Needs batches of
        mirror pairs.
    """

    lambda_mix: float = 0.25
    focal_gamma: float = 2.0
    focal_alpha: float | None = None
    class_weights: tuple[float, ...] | None = None
    mean_shift: bool = True
    bin_size: float = 0.5
    iterations: int = 3
    log_sigma_weight: float = 8.0
    corner_symmetry: tuple[int, ...] | None = None
    mirror_consistency: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mirror_consistency) and self.mirror_consistency >= 0):
            raise ValueError(f"mirror_consistency must be finite and ≥ 0, got {self.mirror_consistency}")
        if self.corner_symmetry is not None:
            object.__setattr__(self, "corner_symmetry", tuple(int(v) for v in self.corner_symmetry))
            if any(v not in CORNER_SYMMETRIES for v in self.corner_symmetry):
                raise ValueError(
                    f"corner_symmetry entries must be 1, 2 or 4, got {list(self.corner_symmetry)}"
                )
        if self.class_weights is not None:
            object.__setattr__(self, "class_weights", tuple(float(v) for v in self.class_weights))
            if not all(math.isfinite(v) and v > 0 for v in self.class_weights):
                raise ValueError(f"class_weights must be finite and > 0, got {list(self.class_weights)}")
            if self.focal_alpha is not None:
                raise ValueError("focal_alpha and class_weights exclude each other: set one")
        if self.focal_alpha is not None and not 0.0 < self.focal_alpha < 1.0:
            raise ValueError(f"focal_alpha must lie in (0, 1) or be None, got {self.focal_alpha}")
        if (
            self.focal_gamma < 0
            or self.lambda_mix < 0
            or self.log_sigma_weight < 0  # negative: σ runs to its clamp and the box loss loses its weight
        ):
            raise ValueError("focal_gamma, lambda_mix and log_sigma_weight must be ≥ 0")
        # The runtime's bounds: validation and the export score the model with this mean shift (a run
        # with 500 iterations failed at its first validation, its folder written).
        if not (math.isfinite(self.bin_size) and self.bin_size >= MIN_BIN_SIZE):
            raise ValueError(f"bin_size must be a finite ≥ {MIN_BIN_SIZE:g} m, got {self.bin_size}")
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= MAX_ITERATIONS):
            raise ValueError(f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {self.iterations}")


class LossParts(NamedTuple):
    """The total and its parts, each a scalar tensor (batch means of the per-image values)."""

    total: torch.Tensor
    classification: torch.Tensor
    regression: torch.Tensor
    box: torch.Tensor
    mixture: torch.Tensor
    consistency: torch.Tensor


def focal_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    gamma: float = 2.0,
    alpha: float | None = None,
    class_weights: Sequence[float] | None = None,
) -> torch.Tensor:
    """Softmax focal loss per sample: logits float[N, C+1], target int64[N] in [0, C+1) → float[N].

    ``−α_t (1 − p_t)^γ log p_t``; α_t = 1 when ``alpha`` and ``class_weights`` are None; with
    ``alpha``, 1 − α for class 0 (background) and α for the others; with ``class_weights`` (C+1
    floats), ``class_weights[t]``. At most one of the two may be given.
    """
    if alpha is not None and class_weights is not None:
        raise ValueError("focal_alpha and class_weights exclude each other: set one")
    log_p = F.log_softmax(logits, dim=1).gather(1, target[:, None])[:, 0]
    p = log_p.exp()
    loss = -((1.0 - p) ** gamma) * log_p
    if alpha is not None:
        loss = loss * torch.where(target == 0, 1.0 - alpha, alpha)
    if class_weights is not None:
        if len(class_weights) != logits.shape[1]:
            raise ValueError(
                f"class_weights has {len(class_weights)} entries for {logits.shape[1]} logits per sample"
            )
        loss = loss * torch.as_tensor(class_weights, dtype=loss.dtype, device=loss.device)[target]
    return loss


def jeffreys_divergence(log_p: torch.Tensor, log_q: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """The symmetrised KL divergence ``Σ_c (p_c − q_c)(log p_c − log q_c)`` (KL(p‖q) + KL(q‖p)) of two
    log-probability tensors of one shape, summed over ``dim`` (the classes): ≥ 0, 0 where p = q."""
    return ((log_p.exp() - log_q.exp()) * (log_p - log_q)).sum(dim=dim)


def mirror_divergence(class_logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L_mirror per pair (module docstring): class_logits float[2P, C+1, H, W], images 2i and 2i + 1 a
    frame and its mirror image; valid bool[2P, H, W]. Returns float[P], ≥ 0, 0 for a pair whose
    classifications are mirror images of each other and for one without a valid pixel.

    A pixel counts where it is valid in both images (the mirror image's column reversed): by
    construction the two masks are mirror images, so that is every valid pixel of the frame.
    """
    if class_logits.shape[0] % 2:
        raise ValueError(f"mirror pairs need an even batch, got {class_logits.shape[0]} images")
    log_p = F.log_softmax(class_logits, dim=1)
    first, mirrored = log_p[0::2], log_p[1::2].flip(-1)
    divergence = jeffreys_divergence(first, mirrored)  # [P, H, W]
    used = (valid[0::2] & valid[1::2].flip(-1)).to(divergence.dtype)
    return (divergence * used).sum(dim=(1, 2)) / used.sum(dim=(1, 2)).clamp(min=1.0)


def turned_corners(corners: torch.Tensor, symmetry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every allowed renumbering of each box's corners.

    corners: float[P, 8] (4 BEV corners in cyclic order, x/y interleaved, metres); symmetry: int64[P],
    each 1, 2 or 4. Returns (turned float[P, 4, 8], allowed bool[P, 4]): ``turned[:, j]`` is the box
    with its corners renumbered ``j`` places back (its corner i is corner i + j of the box), the same
    rectangle with its heading turned by −j · 90° (headings turn counter-clockwise); the set of allowed
    turns is the same either way. ``allowed[p, j]`` is whether j is a multiple of ``4 / symmetry[p]``.
    """
    quad = corners.reshape(-1, 4, 2)
    turned = torch.stack([torch.roll(quad, -j, dims=1).reshape(-1, 8) for j in range(4)], dim=1)
    j = torch.arange(4, device=corners.device)
    allowed = (j[None, :] % torch.div(4, symmetry, rounding_mode="floor")[:, None]) == 0
    return turned, allowed


class LaserNetLoss(nn.Module):
    """The loss of the module docstring; call with the model's raw outputs and the batch targets."""

    def __init__(
        self, network: LaserNetConfig, config: LossConfig | None = None, *, mirror_pairs: bool = False
    ) -> None:
        """``mirror_pairs``: the batches are mirror pairs (``augment.paired_flip``), so L_mirror is
        measured (and trained with ``config.mirror_consistency`` > 0, which needs them)."""
        super().__init__()
        self.network = network
        self.config = LossConfig() if config is None else config
        if self.config.mirror_consistency > 0 and not mirror_pairs:
            raise ValueError("mirror_consistency > 0 needs batches of mirror pairs (mirror_pairs=True)")
        self.mirror_pairs = mirror_pairs
        symmetry = self.config.corner_symmetry or (1,) * network.num_classes
        if len(symmetry) != network.num_classes:
            raise ValueError(
                f"corner_symmetry has {len(symmetry)} entries for the network's {network.num_classes} "
                f"classes ({', '.join(network.class_names)})"
            )
        self.symmetry = tuple(symmetry)
        weights = self.config.class_weights
        if weights is not None and len(weights) != network.num_classes + 1:
            raise ValueError(
                f"class_weights has {len(weights)} entries; it needs {network.num_classes + 1}: the "
                f"background, then {', '.join(network.class_names)}"
            )

    def forward(self, raw: LaserNetRawOutputs, targets: BatchTargets) -> LossParts:
        """The batch loss: ``LaserNet.forward_raw`` outputs and collated targets of one H × W."""
        cfg = self.config
        class_logits = raw.class_logits
        b, _, h, w = class_logits.shape
        device, dtype = class_logits.device, class_logits.dtype

        # --- classification over valid, non-ignored pixels.
        used = targets.valid & ~targets.ignore  # [B, H, W]
        logits = class_logits.permute(0, 2, 3, 1).reshape(-1, class_logits.shape[1])
        flat_used = used.reshape(-1)
        per_pixel = focal_loss(
            logits[flat_used],
            targets.labels.reshape(-1)[flat_used],
            cfg.focal_gamma,
            cfg.focal_alpha,
            cfg.class_weights,
        )
        image_of_used = torch.arange(b, device=device).repeat_interleave(h * w)[flat_used]
        points = torch.bincount(image_of_used, minlength=b).to(dtype)
        cls_sum = torch.zeros(b, dtype=dtype, device=device).index_add(0, image_of_used, per_pixel)
        classification = cls_sum / points.clamp(min=1.0)

        box, mixture = self._regression(raw, targets, used)
        regression = box + cfg.lambda_mix * mixture
        total = classification + regression
        if self.mirror_pairs and cfg.mirror_consistency > 0:
            consistency = mirror_divergence(class_logits, targets.valid).repeat_interleave(2)
            total = total + cfg.mirror_consistency * consistency
        elif self.mirror_pairs:
            with torch.no_grad():  # measured, not trained: no graph for it
                consistency = mirror_divergence(class_logits, targets.valid).repeat_interleave(2)
        else:
            consistency = torch.zeros(b, dtype=dtype, device=device)
        return LossParts(
            total.mean(),
            classification.mean(),
            regression.mean(),
            box.mean(),
            mixture.mean(),
            consistency.mean(),
        )

    def _regression(
        self, raw: LaserNetRawOutputs, targets: BatchTargets, used: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-image (L_box, L_mix), each already normalised by n_i and N: float[B] twice."""
        cfg, net = self.config, self.network
        b = raw.corners.shape[0]
        k_max = raw.corners.shape[2]
        device, dtype = raw.corners.device, raw.corners.dtype
        fg = used & (targets.object_index >= 0) & (targets.labels > 0)
        zero = torch.zeros(b, dtype=dtype, device=device)
        if not bool(fg.any()):
            # Keep the graph connected so that backward() works on an image without objects.
            return zero + 0.0 * raw.corners.sum(), zero
        bi, hi, wi = fg.nonzero(as_tuple=True)
        cls = targets.labels[bi, hi, wi] - 1  # [P]
        corners = raw.corners[bi, cls, :, :, hi, wi]  # [P, K, 8]
        log_sigma = raw.log_sigma[bi, cls, :, hi, wi]  # [P, K]
        mix_logits = raw.mixture_logits[bi, cls, :, hi, wi]  # [P, K]
        gt = targets.corners[bi, :, hi, wi].to(dtype)  # [P, 8]
        k_of_class = torch.tensor(net.components_per_class, device=device)
        real = torch.arange(k_max, device=device)[None, :] < k_of_class[cls][:, None]  # [P, K]
        sigma = torch.exp(log_sigma)

        if cfg.mean_shift:
            point, comp = real.nonzero(as_tuple=True)
            member_corners = corners[point, comp]  # [E, 8]
            centres = member_corners.detach().reshape(-1, 4, 2).mean(dim=1)
            groups = (bi[point] * net.num_classes + cls[point]) * k_max + comp
            labels = mean_shift_clusters_torch(
                centres, bin_size=cfg.bin_size, iterations=cfg.iterations, groups=groups
            )
            fused, fused_sigma = fuse_clusters_torch(labels, member_corners, sigma[point, comp])
            corners = corners.index_put((point, comp), fused[labels])
            sigma = sigma.index_put((point, comp), fused_sigma[labels])

        symmetry = torch.tensor(self.symmetry, device=device)[cls]
        turned, allowed = turned_corners(gt, symmetry)  # [P, 4, 8], [P, 4]
        distance = torch.linalg.vector_norm(
            corners.detach()[:, :, None, :] - turned[:, None, :, :], dim=-1
        )  # [P, K, 4]
        usable = real[:, :, None] & allowed[:, None, :]
        distance = torch.where(usable, distance, torch.full_like(distance, float("inf")))
        best_turn = distance.argmin(dim=2)  # [P, K]: the closest allowed turn per component
        best = distance.amin(dim=2).argmin(dim=1)  # k*
        rows = torch.arange(best.shape[0], device=device)
        target = turned[rows, best_turn[rows, best]]  # R^{j*} b_gt: [P, 8]
        error = (corners[rows, best] - target).abs().sum(dim=1)
        if net.predict_sigma:
            s = sigma[rows, best]
            box = error / s + cfg.log_sigma_weight * torch.log(s)
        else:
            box = error
        masked_logits = torch.where(real, mix_logits, torch.full_like(mix_logits, float("-inf")))
        mixture = F.cross_entropy(masked_logits, best, reduction="none")

        # n_i per object and N per image: objects are (image, object index) pairs.
        obj_key = bi * (int(targets.object_index.max()) + 1) + targets.object_index[bi, hi, wi]
        unique_obj, obj = torch.unique(obj_key, return_inverse=True)
        n_i = torch.bincount(obj).to(dtype)[obj]
        objects_per_image = torch.bincount(
            torch.div(unique_obj, int(targets.object_index.max()) + 1, rounding_mode="floor"), minlength=b
        ).to(dtype)
        scale = 1.0 / (n_i * objects_per_image[bi])
        box_img = zero.index_add(0, bi, box * scale)
        mix_img = zero.index_add(0, bi, mixture * scale)
        return box_img, mix_img
