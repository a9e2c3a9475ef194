"""Tiny randomly initialised LaserNet models for the export, detector and CLI tests (needs torch).

A freshly initialised LaserNet predicts background everywhere (its head starts at a 0.99 background
prior), which would leave the detector tests with nothing to detect. :func:`tiny_model` instead
spreads the class logits and sets each class's bias so that roughly ``foreground`` of a simulated
sweep's points exceed it: a few clusters of every class, few enough that post-processing stays fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TINY_CHANNELS = (4, 4, 8)


def tiny_model(seed: int = 0, *, foreground: float = 0.003, predict_sigma: bool = True):  # -> LaserNet
    """A LaserNet with channels (4, 4, 8), one block per module and random (seeded) weights, in eval mode."""
    import torch

    from model_export.data.simulator import simulate_frame
    from model_export.network import LaserNet, LaserNetConfig
    from service.range_image import build_range_image
    from service.sensor import default_sensor_model

    torch.manual_seed(seed)
    config = LaserNetConfig(
        channels=TINY_CHANNELS, extraction_blocks=1, aggregation_blocks=1, predict_sigma=predict_sigma
    )
    model = LaserNet(config).eval()
    frame = simulate_frame(seed)
    image = torch.from_numpy(build_range_image(frame.sweep, default_sensor_model()).image[None])
    classes = config.num_classes + 1
    with torch.no_grad():
        head = model.head
        head.weight[:classes].normal_(std=30.0)
        head.bias[:classes] = 0.0
        logits = head(model.features(image))[0, :classes]  # with zero bias
        values = logits[:, image[0, 4] > 0]
        # Each class's top `foreground` share of pixels rises to 0; then the background bias is raised
        # (bisection) until no more than `foreground` of the pixels pass the runtime's 1/(C+1) threshold.
        bias = torch.zeros(classes)
        for c in range(1, classes):
            bias[c] = -float(torch.quantile(values[c], 1.0 - foreground))
        threshold = 1.0 / classes
        low, high = -100.0, 100.0
        for _ in range(40):
            bias[0] = 0.5 * (low + high)
            probs = torch.softmax(values + bias[:, None], dim=0)
            share = float((probs[1:] > threshold).any(dim=0).float().mean())
            low, high = (bias[0].item(), high) if share > foreground else (low, bias[0].item())
        bias[0] = high
        head.bias[:classes] = bias
    return model


def export_tiny(path: Path, seed: int = 0, **kwargs) -> Path:
    """Export :func:`tiny_model` (front 90°, the default sensor) to ``path``; returns ``path``."""
    from model_export.export import export_onnx

    export_onnx(tiny_model(seed), path, **kwargs)
    return path


def random_range_images(rng: np.random.Generator, batch: int, height: int, width: int) -> np.ndarray:
    """float32[B, 5, H, W] plausible raw channels: ranges 2–80 m, z below the range, azimuths of the
    front 90°, intensities in [0, 1], about 70 % of the cells filled (empty cells all 0)."""
    r = rng.uniform(2.0, 80.0, (batch, height, width))
    z = rng.uniform(-0.5, 0.5, (batch, height, width)) * np.minimum(r, 4.0)
    az = np.broadcast_to(np.linspace(np.pi / 4, -np.pi / 4, width), (batch, height, width))
    intensity = rng.uniform(0.0, 1.0, (batch, height, width))
    mask = (rng.uniform(size=(batch, height, width)) < 0.7).astype(np.float64)
    image = np.stack([r, z, az, intensity, np.ones_like(r)], axis=1) * mask[:, None]
    return image.astype(np.float32)


def with_image_width(path: Path, width: int) -> bytes:
    """The ONNX file at ``path`` with the image width its metadata declares set to ``width`` (the graph
    unchanged): a model that loads, but whose network cannot run that image when it does not halve evenly."""
    import json

    import onnx

    graph = onnx.load(str(path))
    for prop in graph.metadata_props:
        if prop.key == "lasernet.image":
            prop.value = json.dumps({**json.loads(prop.value), "width": width})
    return graph.SerializeToString()


def int8_weight_range(path: Path) -> int:
    """The largest |value| among an ONNX model's int8 initializers (its quantized weights; needs onnx)."""
    import onnx
    from onnx import numpy_helper

    weights = [numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer]
    return max(int(np.abs(w.astype(np.int32)).max()) for w in weights if w.dtype == np.int8 and w.size)


def median_floors(detections) -> dict[str, float]:
    """Per class of the tiny model, a score floor in the middle of ``detections``' scores of that class (0
    for a class without any): floors that keep some of a class's boxes and drop others."""
    floors = {}
    for name in ("vehicle", "pedestrian", "bike"):
        scores = sorted(d.score for d in detections if d.label == name)
        floors[name] = scores[len(scores) // 2] if scores else 0.0
    return floors
