"""The LaserNet network (paper §3.2–3.3): deep layer aggregation over the range image, decoded in-graph.

Input: ``range_image`` float32[B, 5, H, W] with the RAW channels of :mod:`service.range_image`
(range m, height z m, azimuth θ rad, intensity, mask). The normalisation lives in the model:
channel i becomes ``(v − mean_i) / std_i`` and is then multiplied by the mask, so empty cells stay 0.

The graph (Fig. 3 / Fig. 4 of the paper): three levels (= resolutions W, W/2, W/4; all H rows are
kept at every level), a feature extraction module E per level and the aggregation modules A of
deep layer aggregation's tree, one row per aggregation stage::

    level 1 (W,   64 ch)     level 2 (W/2, 64 ch)     level 3 (W/4, 128 ch)
    E1 = extract(x)     ──►  E2 = extract(E1)    ──►  E3 = extract(E2)          stage 0
    A1b = agg(E1, E2)   ◄──  A2b = agg(E2, E3)   ◄──┘                           stage 1
    A1c = agg(A1b, A2b) ◄──┘                                                    stage 2
    head = conv1×1(A1c)

- feature extraction module E (Fig. 4 left): ``extraction_blocks`` residual blocks; the first one
  downsamples along the width only (3×3 conv with stride (1, 2)) at levels 2 and 3 and its shortcut
  is the dashed 1×1 conv (stride (1, 2)) whenever the channels or the resolution change.
- feature aggregation module A (Fig. 4 right): the deeper input is upsampled along the width by a
  ConvTranspose2d with kernel = stride = (1, 2) (to the shallower input's channels), concatenated with
  the shallower input, reshaped by the dashed 1×1 conv (2c → c) and passed through
  ``aggregation_blocks`` residual blocks.
- residual block: conv3×3 → BN → ReLU → conv3×3 → BN, plus the shortcut, → ReLU (ResNet basic block).
- head: one 1×1 conv to the encoded predictions (below).

E1 keeps the full width; its first block's shortcut is the 1×1 conv 5 → 64. The paper gives no
block counts; 2 per module (the default) makes 1.30 M parameters and 23.75 GMAC per 5 × 64 × 512
image (hook count, ``benchmarks/bench_network.py``), next to the 22.8 GMAC of the reference
LaserNet-sized network in ``shared/notes/machine.md``.

Widths must be divisible by 4 (two downsamplings). Encoded predictions, channels in this order:
class logits (C+1, channel 0 background), then for every class c and each of its K_c REAL components
8 channels ``(d_x, d_y, ω_x, ω_y, log l, log w, log σ, mixture logit)``. Sizes are log-scale:
``l = exp(clamp(log l, LOG_SIZE_MIN, LOG_SIZE_MAX))`` (the bias starts at the log of the class's prior
size, so an untrained network predicts plausible boxes); likewise log σ is clamped to
[LOG_SIGMA_MIN, LOG_SIGMA_MAX] so that 1/σ² stays finite in the fusion. With ``predict_sigma=False``
(the paper's mean-only ablation) the head has no σ channel and log σ = 0 (σ = 1 m for every box,
so the fusion is a plain mean).

Decoding (equations 1–2, ONNX-exportable: no atan2): the point's ρ = √max(r² − z², 0),
x = ρ cos θ, y = ρ sin θ; b_c = (x, y) + R_θ (d_x, d_y); (cos φ, sin φ) = R_θ · normalise(ω_x, ω_y)
(ω = 0 gives φ = θ, as :func:`service.boxes.decode_relative`), and the corners of
:func:`service.boxes.box_corners`. Planes k ≥ K_c are padding: corners 0, log σ 0, weight 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from service.postprocess import check_class_names

__all__ = [
    "LOG_SIGMA_MAX",
    "LOG_SIGMA_MIN",
    "LOG_SIZE_MAX",
    "LOG_SIZE_MIN",
    "LaserNet",
    "LaserNetConfig",
    "LaserNetOutputs",
    "LaserNetRawOutputs",
    "channel_softmax",
    "decode_corners",
    "decode_relative_torch",
    "point_xy",
    "upsample_width_as_conv",
]

# Box sizes between 5 cm and 90 m: exp of anything wider is no object, and a clamp keeps exp finite.
LOG_SIZE_MIN = math.log(0.05)
LOG_SIZE_MAX = math.log(90.0)
# σ between 1 mm and 400 m: matches service's clamp floor (1e-3) and keeps 1/σ² finite in float32.
LOG_SIGMA_MIN = math.log(1e-3)
LOG_SIGMA_MAX = 6.0

#: Parameters per (class, real component) in the encoded predictions.
BOX_PARAMS = 8


@dataclass(frozen=True)
class LaserNetConfig:
    """What network to build (the defaults are the paper's).

    channels: feature channels of levels 1, 2, 3 (paper: 64, 64, 128).
    extraction_blocks / aggregation_blocks: residual blocks per feature extraction / aggregation module.
    class_names: the C object classes (background is implicit, channel 0 of the class logits).
    components_per_class: K_c mixture components per class (paper: 3 for vehicles, 1 otherwise).
    size_priors: per class (l, w) metres, the initial bias of the log-size outputs (KITTI label means).
    input_mean / input_std: per raw channel (range, height, azimuth, intensity, mask), applied inside
        the model; the mask channel keeps mean 0, std 1. Defaults are rough KITTI front-view figures
        (range ≈ 17 ± 13 m, z ≈ −1 ± 0.7 m, azimuth uniform on ±45°: std 0.45, intensity 0.27 ± 0.15).
    predict_sigma: False is the mean-only ablation (no σ channel; log σ ≡ 0).
    """

    channels: tuple[int, int, int] = (64, 64, 128)
    extraction_blocks: int = 2
    aggregation_blocks: int = 2
    class_names: tuple[str, ...] = ("vehicle", "pedestrian", "bike")
    components_per_class: tuple[int, ...] = (3, 1, 1)
    size_priors: tuple[tuple[float, float], ...] = ((4.0, 1.7), (0.8, 0.66), (1.76, 0.6))
    input_mean: tuple[float, float, float, float, float] = (17.0, -1.0, 0.0, 0.27, 0.0)
    input_std: tuple[float, float, float, float, float] = (13.0, 0.7, 0.45, 0.15, 1.0)
    predict_sigma: bool = True

    def __post_init__(self) -> None:
        c = len(self.class_names)
        if c == 0:
            raise ValueError("class_names must name at least one class")
        # the runtime's rule, checked here so that a run fails at its config, not at its first validation
        check_class_names(self.class_names)
        if len(self.channels) != 3 or any(int(v) != v or v < 1 for v in self.channels):
            raise ValueError(f"channels must be 3 positive integers, got {self.channels}")
        for name in ("extraction_blocks", "aggregation_blocks"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if len(self.components_per_class) != c or any(
            int(k) != k or k < 1 for k in self.components_per_class
        ):
            raise ValueError(
                f"components_per_class needs one positive integer per class, got {self.components_per_class}"
            )
        if len(self.size_priors) != c or any(len(s) != 2 or min(s) <= 0 for s in self.size_priors):
            raise ValueError(f"size_priors needs one positive (l, w) per class, got {self.size_priors}")
        if len(self.input_mean) != 5 or len(self.input_std) != 5 or min(self.input_std) <= 0:
            raise ValueError("input_mean / input_std need 5 values each and positive std")
        # Tuples from JSON arrive as lists: normalise so that equality and hashing work.
        object.__setattr__(self, "channels", tuple(int(v) for v in self.channels))
        object.__setattr__(self, "class_names", tuple(self.class_names))
        object.__setattr__(self, "components_per_class", tuple(int(k) for k in self.components_per_class))
        object.__setattr__(self, "size_priors", tuple(tuple(float(v) for v in s) for s in self.size_priors))
        object.__setattr__(self, "input_mean", tuple(float(v) for v in self.input_mean))
        object.__setattr__(self, "input_std", tuple(float(v) for v in self.input_std))

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def max_components(self) -> int:
        return max(self.components_per_class)

    @property
    def params_per_component(self) -> int:
        return BOX_PARAMS if self.predict_sigma else BOX_PARAMS - 1

    @property
    def head_channels(self) -> int:
        return self.num_classes + 1 + self.params_per_component * sum(self.components_per_class)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists); :meth:`from_dict` inverts it."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LaserNetConfig:
        """Inverse of :meth:`to_dict` (lists accepted for tuples). Raises ValueError on unknown keys."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown LaserNetConfig keys: {sorted(unknown)}")
        return cls(**data)


class LaserNetOutputs(NamedTuple):
    """The ONNX contract (DESIGN.md), for C classes and K = max K_c planes.

    class_probs float[B, C+1, H, W]; corners float[B, C, K, 8, H, W] metres (LiDAR frame,
    ``service.boxes`` order); log_sigma float[B, C, K, H, W]; mixture_weights float[B, C, K, H, W].
    """

    class_probs: torch.Tensor
    corners: torch.Tensor
    log_sigma: torch.Tensor
    mixture_weights: torch.Tensor


class LaserNetRawOutputs(NamedTuple):
    """What the loss needs, besides the contract outputs.

    class_logits float[B, C+1, H, W]; corners, log_sigma as in :class:`LaserNetOutputs`;
    mixture_logits float[B, C, K, H, W] (planes k ≥ K_c are 0 and must be masked);
    params float[B, C, K, 6, H, W], the raw box parameters (d_x, d_y, ω_x, ω_y, log l, log w).
    """

    class_logits: torch.Tensor
    corners: torch.Tensor
    log_sigma: torch.Tensor
    mixture_logits: torch.Tensor
    params: torch.Tensor


def point_xy(range_image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The points' (x, y) from raw channels: float[B, 5, H, W] → two float[B, H, W] metres.

    ρ = √max(r² − z², 0) (the horizontal distance), x = ρ cos θ, y = ρ sin θ.
    """
    r, z, theta = range_image[:, 0], range_image[:, 1], range_image[:, 2]
    rho = torch.sqrt(torch.clamp(r * r - z * z, min=0.0))
    return rho * torch.cos(theta), rho * torch.sin(theta)


def decode_corners(
    x: torch.Tensor,
    y: torch.Tensor,
    cos_t: torch.Tensor,
    sin_t: torch.Tensor,
    dx: torch.Tensor,
    dy: torch.Tensor,
    wx: torch.Tensor,
    wy: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    dim: int,
) -> torch.Tensor:
    """Equations (1)–(2) element-wise; every input broadcasts. Returns the 8 flat corner coordinates
    ``[b1x, b1y, …, b4x, b4y]`` stacked along ``dim`` of the broadcast shape.

    x, y: the point (metres); cos_t, sin_t: cos θ, sin θ of its azimuth; dx, dy: offset in the azimuth
    frame (metres); wx, wy: orientation, any length (0 → φ = θ); length, width: metres.
    """
    # ω's direction through ω / max(|ω_x|, |ω_y|), whose length is in [1, √2]: no clamp, so a tiny ω keeps
    # its direction and unit length (ω² underflows in float32 below |ω| ≈ 1e-23, and a clamp on it shrank
    # the box), and the scale is detached, which changes no gradient (the direction does not depend on
    # it) but keeps d(1/m)/dm ≈ 1/m², infinite for |ω| below ≈ 1e-19, out of them (rsqrt's derivative
    # gave NaN from |ω| ≈ 1e-13). ω = 0 takes φ = θ through where, whose unused branches see 1s (sqrt's
    # derivative at 0 times where's 0 would be NaN).
    scale = torch.maximum(wx.abs(), wy.abs()).detach()
    nonzero = scale > 0
    safe = torch.where(nonzero, scale, torch.ones_like(scale))
    ux, uy = wx / safe, wy / safe
    norm = torch.sqrt(torch.where(nonzero, ux * ux + uy * uy, torch.ones_like(ux)))
    cos_rel = torch.where(nonzero, ux / norm, torch.ones_like(wx))
    sin_rel = torch.where(nonzero, uy / norm, torch.zeros_like(wy))
    cos_p = cos_t * cos_rel - sin_t * sin_rel
    sin_p = sin_t * cos_rel + cos_t * sin_rel
    cx = x + cos_t * dx - sin_t * dy
    cy = y + sin_t * dx + cos_t * dy
    half_l = 0.5 * length
    half_w = 0.5 * width
    coords = []
    for along_sign, across_sign in ((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)):
        along = along_sign * half_l
        across = across_sign * half_w
        coords.append(cx + cos_p * along - sin_p * across)
        coords.append(cy + sin_p * along + cos_p * across)
    return torch.stack(torch.broadcast_tensors(*coords), dim=dim)


def decode_relative_torch(
    xy: torch.Tensor,
    azimuth: torch.Tensor,
    offset: torch.Tensor,
    orientation: torch.Tensor,
    size: torch.Tensor,
) -> torch.Tensor:
    """Torch twin of :func:`service.boxes.decode_relative` (same arguments and shapes): float[..., 4, 2]."""
    flat = decode_corners(
        xy[..., 0],
        xy[..., 1],
        torch.cos(azimuth),
        torch.sin(azimuth),
        offset[..., 0],
        offset[..., 1],
        orientation[..., 0],
        orientation[..., 1],
        size[..., 0],
        size[..., 1],
        dim=-1,
    )
    return flat.unflatten(-1, (4, 2))


def channel_softmax(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over dim 1 of float[B, N, ...] (numerically stable: the maximum is subtracted first).

    Written out rather than ``torch.softmax(x, 1)`` for the exported graph: onnxruntime's Softmax over a
    non-last axis transposes to the last axis and back (≈ 3 ms for [1, 4, 64, 512] on 2 cores), while
    ReduceMax, Exp, ReduceSum and Div over the channel axis cost a fraction of it.
    """
    exp = torch.exp(logits - logits.amax(dim=1, keepdim=True))
    return exp / exp.sum(dim=1, keepdim=True)


class ResidualBlock(nn.Module):
    """ResNet basic block; stride (1, s) along the width only, 1×1 shortcut conv when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=(1, stride), padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=(1, stride), bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class FeatureExtraction(nn.Module):
    """Fig. 4 left: residual blocks, the first downsampling the width by ``stride``."""

    def __init__(self, in_channels: int, out_channels: int, blocks: int, stride: int) -> None:
        super().__init__()
        layers = [ResidualBlock(in_channels, out_channels, stride)]
        layers += [ResidualBlock(out_channels, out_channels) for _ in range(blocks - 1)]
        self.blocks = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x)


class FeatureAggregation(nn.Module):
    """Fig. 4 right: upsample the deeper input ×2 along the width, concatenate, 1×1 conv, residual blocks."""

    def __init__(self, shallow_channels: int, deep_channels: int, blocks: int) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(deep_channels, shallow_channels, kernel_size=(1, 2), stride=(1, 2))
        self.reshape = nn.Sequential(
            nn.Conv2d(2 * shallow_channels, shallow_channels, 1, bias=False),
            nn.BatchNorm2d(shallow_channels),
            nn.ReLU(),
        )
        self.blocks = nn.Sequential(
            *[ResidualBlock(shallow_channels, shallow_channels) for _ in range(blocks)]
        )

    def forward(self, shallow: torch.Tensor, deep: torch.Tensor) -> torch.Tensor:
        up = upsample_width_as_conv(deep, self.up) if torch.onnx.is_in_onnx_export() else self.up(deep)
        return self.blocks(self.reshape(torch.cat([shallow, up], dim=1)))


def upsample_width_as_conv(x: torch.Tensor, up: nn.ConvTranspose2d) -> torch.Tensor:
    """``up(x)`` for a ConvTranspose2d with kernel = stride = (1, 2), as a 1×1 conv and a width interleave.

    x: float[B, C_in, H, W] → float[B, C_out, H, 2W]. With kernel = stride the output columns 2w and
    2w + 1 are two 1×1 convolutions of input column w, so the layer is one 1×1 conv to 2·C_out channels
    followed by a reshape. The exported graph uses this form: onnxruntime runs ConvTranspose in float32
    through col2im (≈ 2.6 ms per full-width layer on 2 cores), while a 1×1 Conv quantizes to QLinearConv.
    """
    if up.kernel_size != (1, 2) or up.stride != (1, 2) or up.padding != (0, 0) or up.groups != 1:
        raise ValueError("upsample_width_as_conv needs a ConvTranspose2d with kernel = stride = (1, 2)")
    c_out = up.out_channels
    # ConvTranspose2d weight [C_in, C_out, 1, 2] → conv weight [C_out·2, C_in, 1, 1], channel o·2 + k
    # computing output column 2w + k of channel o.
    weight = up.weight.permute(1, 3, 0, 2).reshape(c_out * 2, up.in_channels, 1, 1)
    bias = None if up.bias is None else up.bias.repeat_interleave(2)
    y = F.conv2d(x, weight, bias)
    batch, _, height, width = y.shape
    return (
        y.reshape(batch, c_out, 2, height, width)
        .permute(0, 1, 3, 4, 2)
        .reshape(batch, c_out, height, 2 * width)
    )


class LaserNet(nn.Module):
    """LaserNet (module docstring for the graph, the encoding and the decoding)."""

    def __init__(self, config: LaserNetConfig | None = None) -> None:
        super().__init__()
        self.config = LaserNetConfig() if config is None else config
        cfg = self.config
        c1, c2, c3 = cfg.channels
        self.register_buffer("input_mean", torch.tensor(cfg.input_mean).view(1, 5, 1, 1), persistent=False)
        self.register_buffer("input_std", torch.tensor(cfg.input_std).view(1, 5, 1, 1), persistent=False)
        self.extract1 = FeatureExtraction(5, c1, cfg.extraction_blocks, stride=1)
        self.extract2 = FeatureExtraction(c1, c2, cfg.extraction_blocks, stride=2)
        self.extract3 = FeatureExtraction(c2, c3, cfg.extraction_blocks, stride=2)
        self.aggregate1b = FeatureAggregation(c1, c2, cfg.aggregation_blocks)
        self.aggregate2b = FeatureAggregation(c2, c3, cfg.aggregation_blocks)
        self.aggregate1c = FeatureAggregation(c1, c2, cfg.aggregation_blocks)
        self.head = nn.Conv2d(c1, cfg.head_channels, 1)
        self._init_head()

    def _init_head(self) -> None:
        cfg = self.config
        nn.init.normal_(self.head.weight, std=1e-3)
        bias = torch.zeros(cfg.head_channels)
        # A background prior of 0.99 (RetinaNet's π = 0.01): the focal loss starts stable.
        bias[0] = math.log(99.0 * cfg.num_classes)
        start = cfg.num_classes + 1
        for c, k_c in enumerate(cfg.components_per_class):
            for _ in range(k_c):
                bias[start + 2] = 1.0  # ω = (1, 0): heading along the point's azimuth
                bias[start + 4] = math.log(cfg.size_priors[c][0])
                bias[start + 5] = math.log(cfg.size_priors[c][1])
                start += cfg.params_per_component
        with torch.no_grad():
            self.head.bias.copy_(bias)

    def features(self, range_image: torch.Tensor) -> torch.Tensor:
        """float[B, 5, H, W] raw channels → float[B, channels[0], H, W] final features."""
        mask = range_image[:, 4:5]
        x = (range_image - self.input_mean) / self.input_std * mask
        e1 = self.extract1(x)
        e2 = self.extract2(e1)
        e3 = self.extract3(e2)
        a1b = self.aggregate1b(e1, e2)
        a2b = self.aggregate2b(e2, e3)
        return self.aggregate1c(a1b, a2b)

    def forward(self, range_image: torch.Tensor) -> LaserNetOutputs:
        """range_image float[B, 5, H, W] raw channels (W divisible by 4) → the ONNX contract outputs."""
        raw = self.forward_raw(range_image)
        return LaserNetOutputs(
            channel_softmax(raw.class_logits), raw.corners, raw.log_sigma, self._mixture_weights(raw)
        )

    def _mixture_weights(self, raw: LaserNetRawOutputs) -> torch.Tensor:
        """Softmax of the mixture logits over each class's K_c real planes; padding planes get 0."""
        weights = []
        for c, k_c in enumerate(self.config.components_per_class):
            logits = raw.mixture_logits[:, c, :k_c]
            # The softmax over one component is 1; writing it so keeps a node out of the graph.
            weights.append(torch.ones_like(logits) if k_c == 1 else channel_softmax(logits))
        return self._stack_classes(weights)

    def forward_raw(self, range_image: torch.Tensor) -> LaserNetRawOutputs:
        """range_image float[B, 5, H, W] raw channels → :class:`LaserNetRawOutputs` (what the loss needs)."""
        cfg = self.config
        if not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):
            if range_image.ndim != 4 or range_image.shape[1] != 5 or range_image.shape[-1] % 4:
                raise ValueError(
                    f"range_image must be [B, 5, H, W] with W divisible by 4, got {list(range_image.shape)}"
                )
        # Decoding in float32 even under bf16 autocast: bf16 has 8 significant bits, ±0.25 m at 70 m.
        out = self.head(self.features(range_image)).float()
        range_image = range_image.float()
        c_count, p = cfg.num_classes, cfg.params_per_component
        class_logits = out[:, : c_count + 1]
        batch, _, height, width = out.shape
        x, y = point_xy(range_image)
        theta = range_image[:, 2]
        # [B, 1, H, W]: broadcast over the components.
        x, y = x[:, None], y[:, None]
        cos_t, sin_t = torch.cos(theta)[:, None], torch.sin(theta)[:, None]

        # The real components of all classes are contiguous in the head: decode them in one pass, then
        # pad each class to K_max (padding planes are 0), rather than decoding padding planes too.
        block = out[:, c_count + 1 :].reshape(batch, sum(cfg.components_per_class), p, height, width)
        params = block[:, :, : p - 1]  # [B, ΣK_c, p−1, H, W]
        size = torch.exp(torch.clamp(params[:, :, 4:6], LOG_SIZE_MIN, LOG_SIZE_MAX))
        corners = decode_corners(
            x,
            y,
            cos_t,
            sin_t,
            params[:, :, 0],
            params[:, :, 1],
            params[:, :, 2],
            params[:, :, 3],
            size[:, :, 0],
            size[:, :, 1],
            dim=2,
        )
        if cfg.predict_sigma:
            log_sigma = torch.clamp(params[:, :, 6], LOG_SIGMA_MIN, LOG_SIGMA_MAX)
        else:
            log_sigma = torch.zeros_like(params[:, :, 0])
        by_class = self._by_class
        return LaserNetRawOutputs(
            class_logits,
            by_class(corners),
            by_class(log_sigma),
            by_class(block[:, :, p - 1]),
            by_class(params[:, :, :6]),
        )

    def _by_class(self, planes: torch.Tensor) -> torch.Tensor:
        """float[B, ΣK_c, ...] (each class's real components in turn) → float[B, C, K_max, ...], the
        planes k ≥ K_c of class c zero."""
        cfg = self.config
        k_max = cfg.max_components
        if all(k_c == k_max for k_c in cfg.components_per_class):
            return planes.reshape(planes.shape[0], cfg.num_classes, k_max, *planes.shape[2:])
        return self._stack_classes(torch.split(planes, list(cfg.components_per_class), dim=1))

    def _stack_classes(self, per_class: Sequence[torch.Tensor]) -> torch.Tensor:
        """One float[B, K_c, ...] per class → float[B, C, K_max, ...], zero-padded to K_max planes."""
        k_max = self.config.max_components
        padded = []
        for chunk, k_c in zip(per_class, self.config.components_per_class, strict=True):
            if k_c < k_max:
                # F.pad's tuple runs from the last dimension back; only the component axis (1) grows.
                chunk = F.pad(chunk, (0, 0) * (chunk.ndim - 2) + (0, k_max - k_c))
            padded.append(chunk)
        return torch.stack(padded, dim=1)
