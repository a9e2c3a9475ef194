"""Range image: ``service.range_image.build_range_image`` on a real KITTI sweep, one core.

Cases: front 90° (64 × 512) and full 360° (64 × 2048); laser ids recovered from the point order
(``auto`` on the file as stored: the production path for KITTI ``.bin``), given as a ring field, or
recovered from the sensor geometry (``auto`` on the shuffled sweep); the uniform-row ablation; and ring
recovery alone. The sweep is the frame whose point count is nearest 120k; the sensor is the shipped
default model. Each figure is the median of ``--repeat`` runs after one warm-up.

Usage: ``python benchmarks/bench_range_image.py [--kitti-dir DIR] [--repeat N]``; DIR defaults to
``$LASERNET_KITTI_DIR`` or ``../shared/data/kitti`` next to the repository.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _harness import count, median_ms, pin_to_one_core  # noqa: E402

from service.range_image import RangeImageConfig, RowMode, build_range_image  # noqa: E402
from service.rings import recover_rings  # noqa: E402
from service.sensor import default_sensor_model  # noqa: E402
from service.sweep import Sweep, read_sweep  # noqa: E402

_REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_dir = os.environ.get("LASERNET_KITTI_DIR") or str(_REPO.parent / "shared" / "data" / "kitti")
    parser.add_argument("--kitti-dir", default=default_dir, help="KITTI layout root (training/velodyne)")
    parser.add_argument("--repeat", type=count, default=50, help="timed runs per case (median reported)")
    args = parser.parse_args(argv)
    bins = sorted((Path(args.kitti_dir) / "training" / "velodyne").glob("*.bin"))
    if not bins:
        parser.error(f"no .bin sweeps under {args.kitti_dir}/training/velodyne")
    pinned = pin_to_one_core()

    sweeps = [read_sweep(p) for p in bins]
    chosen = min(range(len(sweeps)), key=lambda i: abs(sweeps[i].num_points - 120_000))
    ordered = sweeps[chosen]
    sensor = default_sensor_model()
    ring, method = recover_rings(ordered.xyz, sensor=sensor)
    assert method == "order"
    with_ring = Sweep(ordered.points, ring)
    perm = np.random.default_rng(0).permutation(ordered.num_points)
    shuffled = Sweep(np.ascontiguousarray(ordered.points[perm]))
    front, full = RangeImageConfig(), RangeImageConfig(fov="full")
    uniform = RangeImageConfig(row_mode=RowMode.UNIFORM)

    cases: list[tuple[str, str, Callable[[], object]]] = [
        ("front 64×512", "order (auto, as stored)", lambda: build_range_image(ordered, sensor, front)),
        ("front 64×512", "ring field given", lambda: build_range_image(with_ring, sensor, front)),
        ("front 64×512", "geometry (auto, shuffled)", lambda: build_range_image(shuffled, sensor, front)),
        ("front 64×512", "none (uniform rows)", lambda: build_range_image(ordered, sensor, uniform)),
        ("full 64×2048", "order (auto, as stored)", lambda: build_range_image(ordered, sensor, full)),
        ("full 64×2048", "ring field given", lambda: build_range_image(with_ring, sensor, full)),
        ("full 64×2048", "geometry (auto, shuffled)", lambda: build_range_image(shuffled, sensor, full)),
        ("rings only", "order (auto)", lambda: recover_rings(ordered.xyz, sensor=sensor)),
        ("rings only", "geometry", lambda: recover_rings(ordered.xyz, method="geometry", sensor=sensor)),
    ]
    print(
        f"# range image — {platform.node()}, {platform.processor() or platform.machine()}, "
        f"{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}"
    )
    print(
        f"numpy {np.__version__}, {pinned}, {bins[chosen].name} ({ordered.num_points} points), "
        f"sensor {sensor.name}, median of {args.repeat} runs\n"
    )
    print("| image | laser ids | median ms |")
    print("|---|---|---|")
    for image, rings, fn in cases:
        print(f"| {image} | {rings} | {median_ms(fn, args.repeat):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
