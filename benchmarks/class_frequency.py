"""How rare each class is in the training data: the used pixels and the objects per class.

Over the first ``--frames`` simulated training frames of data seed ``--seed`` (the frames ``lasernet
train`` sees, before augmentation), it counts the pixels that enter the classification loss (valid, not
ignored) by their target class, and the objects of each class that have at least one such pixel. The
ratios to the most frequent object class are what ``loss.class_weights`` balances (BENCHMARKS.md
"Class weights").

``--vulnerable-draws K`` simulates the frames as a run with ``data.vulnerable_draws = K`` sees them
(K extra draws of pedestrians and cyclists per direction), ``--turns p`` as a run with ``data.turns = p``
(a share p of the frames facing the scene's left, back or right quarter, turned to face forward).

Usage: ``python benchmarks/class_frequency.py [--frames 60] [--seed 0] [--fov front] [--vulnerable-draws 0]
[--turns 0]``
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name

from model_export.dataset import image_spec, simulated_sample, simulator_config, view_quarter
from model_export.network import LaserNetConfig
from model_export.targets import Targets
from model_export.train_config import ConfigError, DataConfig

CLASS_NAMES = LaserNetConfig().class_names  # the network's classes, those every shipped config names


def class_counts(targets: Iterable[Targets], num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Used pixels per label (int64[C+1], background first) and objects with a used pixel per class
    (int64[C+1], 0 for the background), summed over the images' targets."""
    pixels = np.zeros(num_classes + 1, np.int64)
    objects = np.zeros(num_classes + 1, np.int64)
    for t in targets:
        used = t.valid & ~t.ignore
        pixels += np.bincount(t.labels[used], minlength=num_classes + 1)
        for c in range(1, num_classes + 1):
            objects[c] += np.unique(t.object_index[used & (t.labels == c)]).size
    return pixels, objects


def table(pixels: np.ndarray, objects: np.ndarray, names: Sequence[str]) -> str:
    """The markdown table: per label its pixels, their share, the ratio to the most frequent class."""
    share = pixels / max(int(pixels.sum()), 1)
    most = max(int(pixels[1:].max()), 1)
    lines = [
        "| class | used pixels | share | objects | pixels per object | most frequent class ÷ this |",
        "|---|---:|---:|---:|---:|---:|",
        f"| background | {pixels[0]} | {100 * share[0]:.2f} % | — | — | — |",
    ]
    for c, name in enumerate(names, start=1):
        per = f"{pixels[c] / objects[c]:.0f}" if objects[c] else "—"
        ratio = f"{most / pixels[c]:.0f}" if pixels[c] else "—"
        lines.append(f"| {name} | {pixels[c]} | {100 * share[c]:.2f} % | {objects[c]} | {per} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=count, default=60, help="simulated training frames (default 60)")
    parser.add_argument("--seed", type=int, default=0, help="data seed (default 0, the shipped run's)")
    parser.add_argument("--fov", default="front", choices=("front", "full"), help="default front")
    parser.add_argument("--columns", type=int, default=None, help="range-image width (default the sensor's)")
    parser.add_argument(
        "--vulnerable-draws", type=int, default=0, help="as data.vulnerable_draws (default 0, as sim-val)"
    )
    parser.add_argument("--turns", type=float, default=0.0, help="as data.turns (default 0, as sim-val)")
    args = parser.parse_args(argv)
    if args.vulnerable_draws < 0:
        parser.error("--vulnerable-draws must be ≥ 0")
    try:
        data = DataConfig(
            fov=args.fov, columns=args.columns, vulnerable_draws=args.vulnerable_draws, turns=args.turns
        )
    except ConfigError as exc:
        parser.error(str(exc))
    spec = image_spec(data, CLASS_NAMES)
    sim = simulator_config(data)
    started = datetime.datetime.now(datetime.UTC)
    samples = (
        simulated_sample(spec, args.seed, i, sim, quarter=view_quarter(args.seed, i, data.turns)).targets
        for i in range(args.frames)
    )
    pixels, objects = class_counts(samples, len(CLASS_NAMES))
    print(
        f"class frequency in the first {args.frames} simulated training frames of data seed {args.seed} "
        f"({args.fov}, vulnerable_draws {args.vulnerable_draws}, turns {data.turns:g}); "
        f"{platform.node()}, {cpu_name()}, "
        f"{started:%Y-%m-%d %H:%M} UTC\n"
    )
    print(table(pixels, objects, CLASS_NAMES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
