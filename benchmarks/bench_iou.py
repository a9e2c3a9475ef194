"""Rotated BEV IoU: ``service.boxes.rotated_iou_bev`` against shapely.

Scenarios (random, seeded):
- ``scene``: boxes spread over the KITTI evaluation area (x 0–70 m, y −40–40 m) with KITTI-like
  sizes (70 % cars, 20 % pedestrians, 10 % cyclists), so almost every pair is far apart -- what
  NMS and evaluation see;
- ``dense``: boxes in a 6 m × 6 m square, so most pairs overlap -- the clipping kernel's worst case.

Baselines: ``iou_shapely`` (the test reference: Python loops, GEOS fixed-precision overlay on a
1e-9 m grid, which is what makes it robust and also what makes it slow) and shapely 2's array
functions (GEOS floating overlay looped in C: the fastest shapely, but not robust on shared edges).

Pinned to one core (the IoU is single-threaded numpy either way; pinning keeps the other tenant's
load from skewing the medians). Usage: ``python benchmarks/bench_iou.py [--repeats 5] [--quick]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402

import numpy as np  # noqa: E402
from _harness import count, median_ms, pin_to_one_core  # noqa: E402

from service.boxes import box_corners, rotated_iou_bev  # noqa: E402
from service.reference.geometry import iou_shapely  # noqa: E402

# (share, length range m, width range m): KITTI Car, Pedestrian, Cyclist label statistics, roughly.
_CLASSES = ((0.7, (3.2, 5.0), (1.4, 2.0)), (0.2, (0.4, 1.1), (0.4, 0.9)), (0.1, (1.4, 2.0), (0.4, 0.9)))


def _sizes(rng: np.random.Generator, n: int) -> np.ndarray:
    share = np.array([c[0] for c in _CLASSES])
    label = rng.choice(len(_CLASSES), size=n, p=share / share.sum())
    lo = np.array([[c[1][0], c[2][0]] for c in _CLASSES])[label]
    hi = np.array([[c[1][1], c[2][1]] for c in _CLASSES])[label]
    return rng.uniform(lo, hi)


def scene_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """float64[n, 4, 2] boxes over x 0–70 m, y −40–40 m."""
    center = np.stack([rng.uniform(0.0, 70.0, n), rng.uniform(-40.0, 40.0, n)], axis=-1)
    return box_corners(center, _sizes(rng, n), rng.uniform(-math.pi, math.pi, n))


def dense_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """float64[n, 4, 2] boxes with centres in a 6 m × 6 m square."""
    center = rng.uniform(-3.0, 3.0, size=(n, 2))
    return box_corners(center, _sizes(rng, n), rng.uniform(-math.pi, math.pi, n))


def _shapely_vectorised(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import shapely

    pa, pb = shapely.polygons(a), shapely.polygons(b)
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return inter / union


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=count, default=5, help="timed runs per cell (median reported)")
    parser.add_argument("--scene-n", type=count, default=300, help="boxes per side in the scene case")
    parser.add_argument("--dense-n", type=count, default=150, help="boxes per side in the dense case")
    parser.add_argument("--large-n", type=int, default=2000, help="boxes per side, ours only (0 skips)")
    parser.add_argument("--quick", action="store_true", help="small sizes and 2 repeats (smoke test)")
    args = parser.parse_args(argv)
    if args.large_n < 0:  # numpy's "negative dimensions" after the other cells were timed
        parser.error(f"--large-n must be ≥ 0 (0 skips it), got {args.large_n}")
    if args.quick:
        args.repeats, args.scene_n, args.dense_n, args.large_n = 2, 60, 30, 200
    pinned = pin_to_one_core()
    rng = np.random.default_rng(2019)

    cases = [
        ("scene", scene_boxes(rng, args.scene_n), scene_boxes(rng, args.scene_n), True),
        ("dense", dense_boxes(rng, args.dense_n), dense_boxes(rng, args.dense_n), True),
    ]
    if args.large_n:
        cases.append(("scene (large)", scene_boxes(rng, args.large_n), scene_boxes(rng, args.large_n), False))

    print(
        f"# rotated BEV IoU — {platform.node()}, {platform.processor() or platform.machine()}, "
        f"{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}"
    )
    print(f"numpy {np.__version__}, {pinned}, median of {args.repeats} runs\n")
    print(
        "| case | N×M | overlapping pairs | rotated_iou_bev ms | iou_shapely ms | shapely 2 arrays ms "
        "| speed-up vs iou_shapely | speed-up vs shapely 2 arrays | max abs diff |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, a, b, with_shapely in cases:
        ours = rotated_iou_bev(a, b)
        overlapping = int(np.count_nonzero(ours))
        ours_ms = median_ms(lambda a=a, b=b: rotated_iou_bev(a, b), args.repeats)
        shape = f"{len(a)}×{len(b)}"
        if not with_shapely:
            print(f"| {name} | {shape} | {overlapping} | {ours_ms:.1f} | — | — | — | — | — |")
            continue
        reference = iou_shapely(a, b)
        diff = float(np.max(np.abs(ours - reference)))
        ref_ms = median_ms(lambda a=a, b=b: iou_shapely(a, b), max(1, min(args.repeats, 3)))
        vec_ms = median_ms(lambda a=a, b=b: _shapely_vectorised(a, b), args.repeats)
        print(
            f"| {name} | {shape} | {overlapping} | {ours_ms:.1f} | {ref_ms:.1f} | {vec_ms:.1f} "
            f"| {ref_ms / ours_ms:.0f}× | {vec_ms / ours_ms:.1f}× | {diff:.1e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
