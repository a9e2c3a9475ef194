"""How differently a checkpoint classifies a scene and its mirror image, pixel by pixel, against a shift.

Training flips half its samples (or, with ``augment.paired_flip``, every frame comes with its mirror), so
a trained network should classify a pixel of a scene as it classifies the same pixel of the scene
mirrored. It need not exactly: its width convolutions of stride 2 see the columns of a mirrored image in
the other phase, and the same is true of an image shifted by one column. This script measures both, on
simulated training-split frames no run here trained on (data seed ``--seed``, default 7; the runs in
models/README.md and BENCHMARKS.md used seeds 0 to 5 and 8, the shipped model's 0, 2 and 3), with the
checkpoint's own range image and in eval mode:

- for each frame and each transform T (the mirror, the mirror then a one-column shift either way, and
  shifts of ``--shifts`` columns), the network's class probabilities on T(image), taken back through
  T⁻¹, against those on the image: the symmetrised KL divergence (Jeffreys) ``Σ_c (p_c − q_c)(log p_c −
  log q_c)`` per pixel (what ``loss.mirror_consistency`` trains, for the mirror), averaged over the
  frame's pixels valid in both (a shift clears the columns that wrap round), and the share of those
  pixels whose most probable class changes;
- per ground-truth label (background and each class) the divergence of that label's pixels;
- the mean over frames.

A shift by 4 or more columns is (near) exact for the network's translation invariance; the gap between
the mirror and the best shift is what the weights themselves contribute. A pixel-level figure, not AP:
``ap_bootstrap.py --mirror`` says what a gap costs in detections.

Usage: ``python benchmarks/mirror_consistency.py --checkpoint A.pt [--checkpoint B.pt ...] [--frames 50]
[--seed 7] [--shifts 1 2 4 8]``
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, frames_header


def transforms(shifts: Sequence[int]) -> list[tuple[str, bool, int]]:
    """(name, mirrored, shift) of every transform compared: the image mirrored (then shifted by ``shift``
    columns) or shifted alone."""
    mirrors = [("mirror", True, 0), ("mirror, shift +1", True, 1), ("mirror, shift −1", True, -1)]
    return mirrors + [(f"shift {s:+d}", False, s) for s in shifts]


def transformed(sample, mirrored: bool, shift: int):
    from model_export.dataset import flip_sample, shift_sample

    return shift_sample(flip_sample(sample) if mirrored else sample, shift, wrap=False)


def taken_back(planes, valid, mirrored: bool, shift: int):
    """The planes ``[..., H, W]`` (and valid mask ``[H, W]``) of a transformed image back in the image's
    own columns. The columns a shift cleared are invalid in the transformed image's mask, so they stay
    invalid."""
    import torch

    planes, valid = torch.roll(planes, -shift, dims=-1), torch.roll(valid, -shift, dims=-1)
    if mirrored:
        planes, valid = planes.flip(-1), valid.flip(-1)
    return planes, valid


def measure(
    path: Path, frames: int, seed: int, shifts: Sequence[int]
) -> tuple[tuple[str, ...], dict[str, np.ndarray]]:
    """The checkpoint's class names and per transform float[frames, 3 + classes] of (divergence, argmax
    changed share, divergence per label: background first, NaN where a frame has no pixel of the label)."""
    import torch
    import torch.nn.functional as F

    from model_export.checkpoint import load_checkpoint
    from model_export.dataset import collate, image_spec, simulated_sample
    from model_export.export import training_image
    from model_export.loss import jeffreys_divergence
    from model_export.train_config import DataConfig

    model, state = load_checkpoint(path)
    image = training_image(state.extra)
    data = DataConfig(fov=image.fov, columns=image.columns, rows=image.rows)
    spec = image_spec(data, model.config.class_names)
    names = transforms(shifts)
    out = {name: np.full((frames, 3 + model.config.num_classes), np.nan) for name, _, _ in names}
    for f in range(frames):
        sample = simulated_sample(spec, seed, f)
        batch = collate([sample, *(transformed(sample, m, s) for _, m, s in names)])
        with torch.no_grad():
            log_p = F.log_softmax(model.forward_raw(batch.images).class_logits, dim=1)
        labels = batch.targets.labels[0]
        for i, (name, mirrored, shift) in enumerate(names, start=1):
            back, valid = taken_back(log_p[i], batch.targets.valid[i], mirrored, shift)
            valid = valid & batch.targets.valid[0]
            divergence = jeffreys_divergence(log_p[0], back, dim=0)
            row = out[name][f]
            row[0] = float(divergence[valid].mean())
            row[1] = float((log_p[0].argmax(0) != back.argmax(0))[valid].float().mean())
            for label in range(model.config.num_classes + 1):
                chosen = valid & (labels == label)
                if chosen.any():
                    row[2 + label] = float(divergence[chosen].mean())
    return tuple(model.config.class_names), out


def table(results: dict[str, dict[str, np.ndarray]], class_names: Sequence[str]) -> str:
    columns = ["divergence (nats)", "argmax changed", "background", *class_names]
    lines = ["| checkpoint | transform | " + " | ".join(columns) + " |", "|---|---|" + "---:|" * len(columns)]
    for checkpoint, per_transform in results.items():
        for name, rows in per_transform.items():
            means = np.nanmean(rows, axis=0)
            cells = [f"{means[0]:.4f}", f"{100 * means[1]:.2f} %", *(f"{m:.4f}" for m in means[2:])]
            lines.append(f"| {checkpoint} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", type=Path, action="append", required=True, help="a LaserNet checkpoint (repeatable)"
    )
    parser.add_argument("--frames", type=count, default=50, help="simulated frames (default 50)")
    parser.add_argument("--seed", type=int, default=7, help="the simulator's data seed (default 7)")
    parser.add_argument(
        "--shifts",
        type=int,
        nargs="+",
        default=[1, 2, 4, 8],
        help="column shifts to compare (default 1 2 4 8)",
    )
    args = parser.parse_args(argv)
    for path in args.checkpoint:
        if not path.is_file():
            parser.error(f"{path} is not a file")
    import torch

    torch.set_num_threads(1)
    results, class_names = {}, None
    for path in args.checkpoint:
        try:
            names, per_transform = measure(path, args.frames, args.seed, args.shifts)
        except ValueError as exc:  # not a LaserNet checkpoint
            parser.error(str(exc))
        if class_names is not None and names != class_names:
            parser.error(f"{path} detects {names}, the first checkpoint {class_names}")
        class_names = names
        name = path.name if [p.name for p in args.checkpoint].count(path.name) == 1 else str(path)
        results[name] = per_transform
        print(f"measured {path}", file=sys.stderr, flush=True)
    what = "Class probabilities of an image against its mirror image and its shifts"
    print(frames_header(what, args.frames, f"the simulator's training split, data seed {args.seed}"))
    print("mean over frames of each frame's mean over its pixels (valid in both images)\n")
    print(table(results, class_names))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
