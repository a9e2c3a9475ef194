"""Simulator: speed on one core, and realism side by side with the real KITTI sweeps.

Speed: ``simulate_frame`` (scene generation, ray casting, sensor effects, labels) for ``--frames``
frames each of the front (±45° + margin) and full (360°) fields of view; median seconds per frame and
sweeps per second (targets: ≥ 10 front, ≥ 3 full). Realism: the real sweeps of ``--kitti-dir`` against
``--frames`` simulated 360° sweeps: points per sweep, range-image fill (64 × 2048 full, 64 × 512 front),
ground share (z < −1.5 m), mean intensity and the 10-bin intensity histogram, and points on labelled
objects per class and distance. ``--picture PATH`` writes a PNG: full range images (range channel) of a
simulated and a real sweep, and their top views.

Usage: ``python benchmarks/bench_simulator.py [--frames N] [--kitti-dir DIR] [--stats CSV] [--picture PNG]``;
DIR defaults to ``$LASERNET_KITTI_DIR`` or ``../shared/data/kitti`` next to the repository, CSV to
``$LASERNET_KITTI_STATS`` or ``../shared/data/kitti_train_labels_lidar.csv`` when present.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import itertools  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _harness import count, pin_to_one_core  # noqa: E402

from model_export.data.kitti import KittiDataset  # noqa: E402
from model_export.data.kitti_stats import load_object_stats  # noqa: E402
from model_export.data.simulator import (  # noqa: E402
    DISTANCE_BINS,
    frame_seed,
    points_per_object,
    simulate_frame,
    sweep_stats,
)
from service.range_image import RangeImageConfig, build_range_image  # noqa: E402
from service.sensor import default_sensor_model  # noqa: E402
from service.sweep import Sweep  # noqa: E402

_REPO = Path(__file__).resolve().parent.parent
_CLASSES = ("Car", "Pedestrian", "Cyclist", "Van", "Truck")


def _range_strip(sweep: Sweep, sensor, ring_method: str) -> np.ndarray:
    image = build_range_image(sweep, sensor, RangeImageConfig(fov="full"), ring_method=ring_method).image
    rng = image[0]
    # log range, near = bright; empty cells black; each row drawn 3 pixels tall so the 64 rows read
    value = np.where(
        image[4] > 0, 255.0 * (1.0 - np.clip(np.log1p(rng) / math.log1p(80.0), 0, 1)) * 0.9 + 25, 0
    )
    # the image's column 0 is azimuth −π (behind): roll so straight ahead sits in the middle
    return np.repeat(value.astype(np.uint8), 3, axis=0)


def _top_view(points: np.ndarray, boxes, size: int = 640, extent: float = 50.0) -> np.ndarray:
    canvas = np.zeros((size, size, 3), dtype=np.uint8)
    scale = size / (2 * extent)
    col = ((-points[:, 1] + extent) * scale).astype(int)
    row = ((-points[:, 0] + extent) * scale).astype(int)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    z = np.clip((points[ok, 2] + 2.0) / 4.0, 0, 1)
    canvas[row[ok], col[ok]] = np.stack([80 + 175 * z, 200 - 100 * z, 255 - 200 * z], axis=1).astype(np.uint8)
    for box in boxes:
        corners = box.corners_bev()
        for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
            for t in np.linspace(0, 1, 40):
                x, y = a + t * (b - a)
                r, c = int((-x + extent) * scale), int((-y + extent) * scale)
                if 0 <= r < size and 0 <= c < size:
                    canvas[r, c] = (255, 60, 60)
    return canvas


def _write_picture(path: Path, sim_frame, real_frame, sensor) -> None:
    from PIL import Image, ImageDraw

    strips = [
        (
            "simulated, full range image (64 x 2048, near = bright)",
            _range_strip(sim_frame.sweep, sensor, "field"),
        ),
        ("real KITTI", _range_strip(real_frame.sweep, sensor, "order")),
    ]
    width = strips[0][1].shape[1]
    tops = [
        _top_view(sim_frame.points, sim_frame.boxes),
        _top_view(real_frame.sweep.points, [o.box for o in real_frame.objects]),
    ]
    height = sum(s.shape[0] + 18 for _, s in strips) + tops[0].shape[0] + 18
    picture = Image.new("RGB", (width, height), (0, 0, 0))
    draw = ImageDraw.Draw(picture)
    y = 0
    for label, strip in strips:
        draw.text((4, y + 2), label, fill=(255, 255, 255))
        picture.paste(Image.fromarray(strip).convert("RGB"), (0, y + 18))
        y += strip.shape[0] + 18
    draw.text(
        (4, y + 2),
        "top views, 100 m x 100 m, x up (simulated left, real right; labelled boxes red)",
        fill=(255, 255, 255),
    )
    for i, top in enumerate(tops):
        picture.paste(Image.fromarray(top), (i * (top.shape[1] + 20), y + 18))
    path.parent.mkdir(parents=True, exist_ok=True)
    picture.save(path)


def _object_table(real_rows, sim_rows) -> list[str]:
    edges = DISTANCE_BINS
    header = "| class | distance (m) | real: objects, median points | sim: objects, median points |"
    lines = [header, "|---|---|---|---|"]
    for kind in _CLASSES:
        for lo, hi in itertools.pairwise(edges):
            real = [c for k, d, c in real_rows if k == kind and lo <= d < hi]
            sim = [c for k, d, c in sim_rows if k == kind and lo <= d < hi]
            if not real and not sim:
                continue
            fmt = lambda v: f"{len(v)}, {int(np.median(v))}" if v else "0, –"  # noqa: E731
            lines.append(f"| {kind} | {lo:.0f}–{hi:.0f} | {fmt(real)} | {fmt(sim)} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_dir = os.environ.get("LASERNET_KITTI_DIR") or str(_REPO.parent / "shared" / "data" / "kitti")
    default_stats = os.environ.get("LASERNET_KITTI_STATS") or str(
        _REPO.parent / "shared" / "data" / "kitti_train_labels_lidar.csv"
    )
    parser.add_argument(
        "--frames", type=count, default=20, help="simulated frames per case (median reported)"
    )
    parser.add_argument("--kitti-dir", default=default_dir, help="KITTI layout root (training/velodyne)")
    parser.add_argument(
        "--stats", default=default_stats, help="statistics CSV (built-in summary when missing)"
    )
    parser.add_argument("--seed", type=int, default=1, help="data set seed of the simulated frames")
    parser.add_argument("--picture", type=Path, default=None, help="write a PNG comparison here")
    args = parser.parse_args(argv)
    pinned = pin_to_one_core()
    sensor = default_sensor_model()
    stats = load_object_stats(args.stats if Path(args.stats).is_file() else None)

    print(f"# Simulator benchmark — {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC")
    machine = f"{platform.node()}, {platform.processor() or platform.machine()}"
    print(f"\n{machine}, Python {platform.python_version()}, numpy {np.__version__}, {pinned}")
    print(f"statistics: {stats.source}\n")
    print("| fov | frames | median s/frame | sweeps/s | median points | target |")
    print("|---|---|---|---|---|---|")
    frames_by_fov = {}
    simulate_frame(frame_seed(args.seed, 10_000), fov="front", stats=stats)  # warm-up (caches)
    for fov, target in (("front", 10.0), ("full", 3.0)):
        times, frames = [], []
        for index in range(args.frames):
            start = time.perf_counter()
            frames.append(simulate_frame(frame_seed(args.seed, index), fov=fov, stats=stats))
            times.append(time.perf_counter() - start)
        median = statistics.median(times)
        points = int(statistics.median(f.points.shape[0] for f in frames))
        print(f"| {fov} | {args.frames} | {median:.4f} | {1 / median:.1f} | {points} | ≥ {target:g}/s |")
        frames_by_fov[fov] = frames

    dataset_root = Path(args.kitti_dir)
    if not (dataset_root / "training" / "velodyne").is_dir():
        print(f"\n(no real frames under {dataset_root}: realism table skipped)")
        return 0
    real = list(KittiDataset(dataset_root))
    real_stats = [sweep_stats(f.sweep, sensor, ring_method="order") for f in real]
    sims = frames_by_fov["full"]
    sim_stats = [sweep_stats(f.sweep, sensor, ring_method="field") for f in sims]

    def span(values, fmt="{:.3f}") -> str:
        return (
            f"{fmt.format(statistics.median(values))} ({fmt.format(min(values))}–{fmt.format(max(values))})"
        )

    title = f"{len(real)} real KITTI sweeps vs {len(sims)} simulated 360° sweeps"
    print(f"\n## Realism: {title} (median (min–max))\n")
    print("| figure | real | simulated |")
    print("|---|---|---|")

    def figures(stats_list, frames) -> dict[str, tuple[list[float], str]]:
        return {
            "points per sweep": ([s.num_points for s in stats_list], "{:.0f}"),
            "fill 64×2048 (full)": ([s.fill_full for s in stats_list], "{:.3f}"),
            "fill 64×512 (front)": ([s.fill_front for s in stats_list], "{:.3f}"),
            "ground share (z < −1.5 m)": ([s.ground_fraction for s in stats_list], "{:.3f}"),
            "mean intensity": ([float(p[:, 3].mean()) for p in frames], "{:.3f}"),
        }

    real_figures = figures(real_stats, [f.sweep.points for f in real])
    sim_figures = figures(sim_stats, [f.points for f in sims])
    rows = [
        (name, real_figures[name][0], sim_figures[name][0], fmt) for name, (_, fmt) in real_figures.items()
    ]
    for name, a, b, fmt in rows:
        print(f"| {name} | {span(a, fmt)} | {span(b, fmt)} |")
    real_hist = np.mean([s.intensity_hist for s in real_stats], axis=0)
    sim_hist = np.mean([s.intensity_hist for s in sim_stats], axis=0)
    print("\nIntensity histogram (share of points per 0.1 bin, mean over sweeps):\n")
    print("| | " + " | ".join(f"{i / 10:.1f}–{(i + 1) / 10:.1f}" for i in range(10)) + " | L1 |")
    print("|---" * 12 + "|")
    print("| real | " + " | ".join(f"{v:.3f}" for v in real_hist) + " | |")
    l1 = float(np.abs(real_hist - sim_hist).sum())
    print("| sim | " + " | ".join(f"{v:.3f}" for v in sim_hist) + f" | {l1:.3f} |")

    real_rows, sim_rows = [], []
    for f in real:
        d, c = points_per_object(f.sweep.points, [o.box for o in f.objects])
        real_rows += list(zip([o.label.type for o in f.objects], d, c, strict=True))
    for f in sims:
        d, c = points_per_object(f.points, f.boxes)
        sim_rows += list(zip(f.types, d, c, strict=True))
    print("\nPoints on labelled objects (sim: all labelled objects around the sensor):\n")
    print("\n".join(_object_table(real_rows, sim_rows)))
    if args.picture is not None:
        _write_picture(args.picture, sims[0], real[0], sensor)
        print(f"\npicture written to {args.picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
