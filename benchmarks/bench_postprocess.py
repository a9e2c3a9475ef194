"""Post-processing of one frame: mean shift + fusion + adaptive NMS (``service.postprocess``).

The frame: 64 × 2048 output planes (``--width 512`` for the front-90° image) with 20,000 foreground
pixels on 30 objects, each a block of pixels as in a range image, in the KITTI training labels'
class mix (80.6 % vehicles, 11.6 % pedestrians, 4.0 % cyclists of the three classes → 24 vehicles,
4 pedestrians, 2 bikes) with KITTI-like sizes,
spread over x 5–70 m, y ±35 m. Vehicles have K = 3 components (the truth, a box shifted 1 m along
the heading, a box turned 90°; α ≈ 0.6 / 0.3 / 0.1), the other classes K = 1. Every pixel's box is
its object's box plus noise (centre σ 0.25 m for vehicles, 0.1 m otherwise; size 0.1 m; heading
0.05 rad) with σ ∈ [0.2, 0.6] m; padding planes hold garbage. So mean shift sees ≈ 56,000 centres.

Reported (median of ``--repeats`` runs, pinned to one core): the whole ``postprocess`` call (hard
and soft NMS), its parts on the same data as the pipeline gives them (one grouped mean shift over
every class and component, one fusion, NMS per class; the rest of the call is gathering the
foreground pixels out of the planes), and side by side the slow references: exact mean shift
(``exact_mean_shift``, per point to convergence, O(N²)) on the pedestrian and bike centres, and the
shapely NMS on all candidates.

With ``--model MODEL.onnx --sweep FILE.bin`` the frame is instead that model's outputs on a real sweep
(one network run; the shipped model 0.9.3 on KITTI 000000 leaves ~1300 clusters, 0.9.2 ~960 vehicle ones), and
the table adds building the detections from the raw output (``service.detection.detections_from_raw``: each
detection's z and h from its member points), the rest of ``Detector``'s post-processing time.

The ``postprocess`` rows run unbounded (``max_candidates``, ``max_detections``, the score floors None) and
with the default bounds; the parts run on every fused cluster, and NMS also on the default
``max_candidates`` best of each class (what the bounded call gives it).

Usage: ``python benchmarks/bench_postprocess.py [--repeats 21] [--width 2048] [--quick]
[--model MODEL.onnx --sweep FILE.bin]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from _harness import count, cpu_name, median_ms, pin_to_one_core  # noqa: E402

from service.boxes import box_corners  # noqa: E402
from service.detection import detections_from_raw  # noqa: E402
from service.meanshift import cluster_means, fuse_clusters_planes, mean_shift_clusters  # noqa: E402
from service.nms import adaptive_nms, likelihood_score  # noqa: E402
from service.postprocess import (  # noqa: E402
    NmsMode,
    PostprocessConfig,
    RawDetections,
    cluster_stages,
    foreground_pixels,
    postprocess,
)
from service.reference.postprocess import adaptive_nms_shapely_reference, exact_mean_shift  # noqa: E402

H = 64
C, K = 3, 3
# Per class: objects of the 30, (length, width) mean and spread in metres, relative point count.
_CLASSES = (
    (24, (4.2, 1.7), (0.4, 0.1), 1.0),
    (4, (0.84, 0.66), (0.1, 0.05), 0.25),
    (2, (1.76, 0.6), (0.15, 0.05), 0.35),
)


@dataclass(frozen=True)
class Frame:
    class_probs: np.ndarray
    corners: np.ndarray
    log_sigma: np.ndarray
    mixture_weights: np.ndarray
    valid: np.ndarray


def make_frame(rng: np.random.Generator, width: int, foreground: int) -> Frame:
    pixels = H * width
    probs = np.empty((C + 1, pixels), dtype=np.float32)
    probs[0], probs[1:] = 0.94, 0.02
    corners = rng.uniform(-100.0, 100.0, (C, K, 8, pixels)).astype(np.float32)
    log_sigma = rng.uniform(-3.0, 1.0, (C, K, pixels)).astype(np.float32)
    weights = rng.dirichlet(np.ones(K), (C, pixels)).transpose(0, 2, 1).astype(np.float32)
    valid = rng.uniform(size=pixels) < 0.6

    objects = [(c, spec) for c, spec in enumerate(_CLASSES) for _ in range(spec[0])]
    rng.shuffle(objects)
    share = np.array([spec[3] for _, spec in objects]) * rng.uniform(0.3, 1.7, len(objects))
    counts = np.floor(share / share.sum() * foreground).astype(int)
    counts[0] += foreground - counts.sum()
    # As in a real range image, an object's pixels form a block: a span of columns (its azimuth
    # extent; the spans tile 90 % of the width in proportion to the point counts) times the rows
    # it needs, at a random height.
    spans = np.maximum(1, np.floor(counts / foreground * 0.9 * width)).astype(int)
    first_column = np.concatenate([[0], np.cumsum(spans)[:-1]]) + rng.integers(0, max(1, width // 20))
    centres: list[np.ndarray] = []
    for (c, (_, size_mean, size_std, _)), n, span, col in zip(
        objects, counts, spans, first_column, strict=True
    ):
        while True:
            centre = np.array([rng.uniform(5.0, 70.0), rng.uniform(-35.0, 35.0)])
            if all(np.linalg.norm(centre - other) > 6.0 for other in centres):
                break
        centres.append(centre)
        rows = -(-n // span)
        if rows > H:
            raise ValueError(f"{foreground} points do not fit a {H}×{width} image as blocks")
        top = int(rng.integers(0, H - rows + 1))
        block = (np.arange(top, top + rows)[:, None] * width + np.arange(col, col + span)[None, :]).reshape(
            -1
        )
        pix = block[:n]
        valid[pix] = True
        size = np.asarray(size_mean) + rng.normal(0.0, 1.0, 2) * np.asarray(size_std)
        heading = rng.uniform(-np.pi, np.pi)
        probs[:, pix] = 0.05
        probs[1 + c, pix] = 0.8
        noise = 0.25 if c == 0 else 0.1
        direction = np.array([np.cos(heading), np.sin(heading)])
        hypotheses = [
            (centre, heading, 0.6),
            (centre + direction, heading, 0.3),
            (centre, heading + 1.57, 0.1),
        ]
        for k, (mu, phi, alpha) in enumerate(hypotheses if c == 0 else hypotheses[:1]):
            box = box_corners(
                mu + rng.normal(0.0, noise, (n, 2)),
                size + rng.normal(0.0, 0.1, (n, 2)),
                phi + rng.normal(0.0, 0.05, n),
            )
            corners[c, k][:, pix] = box.reshape(n, 8).T
            log_sigma[c, k, pix] = np.log(rng.uniform(0.2, 0.6, n))
            weights[c, k, pix] = alpha if c == 0 else 1.0
    return Frame(
        class_probs=probs.reshape(C + 1, H, width),
        corners=corners.reshape(C, K, 8, H, width),
        log_sigma=log_sigma.reshape(C, K, H, width),
        mixture_weights=weights.reshape(C, K, H, width),
        valid=valid.reshape(H, width),
    )


@dataclass(frozen=True)
class Extracted:
    """The pipeline's inputs to mean shift and fusion: every (class, component) stage's foreground
    pixels, stage after stage, as ``postprocess`` gathers them."""

    planes: np.ndarray  # float64[8, N], the boxes' flat corner vectors as rows
    centers: np.ndarray  # float64[N, 2]
    sigma: np.ndarray  # float64[N]
    alpha: np.ndarray  # float64[N]
    prob: np.ndarray  # float64[N]: p_c of the stage's class (the score's weight with ``probability_score``)
    stage: np.ndarray  # int64[N]
    stage_class: np.ndarray  # int64[S]


def extract(frame: Frame, config: PostprocessConfig) -> Extracted:
    pixels = frame.valid.size
    planes, sigma, alpha, prob, stage, stage_class = [], [], [], [], [], []
    for c, fg in enumerate(foreground_pixels(frame.class_probs, frame.valid, config.thresholds)):
        for k in range(config.components_per_class[c] if fg.size else 0):
            planes.append(np.take(frame.corners[c, k].reshape(8, pixels), fg, axis=1).astype(np.float64))
            sigma.append(np.exp(frame.log_sigma[c, k].reshape(-1)[fg].astype(np.float64)))
            alpha.append(frame.mixture_weights[c, k].reshape(-1)[fg].astype(np.float64))
            prob.append(frame.class_probs[c + 1].reshape(-1)[fg].astype(np.float64))
            stage.append(np.full(fg.size, len(stage_class)))
            stage_class.append(c)
    joined = np.concatenate(planes, axis=1)
    centers = np.stack([joined[0::2].mean(axis=0), joined[1::2].mean(axis=0)], axis=1)
    return Extracted(
        joined,
        centers,
        np.concatenate(sigma),
        np.concatenate(alpha),
        np.concatenate(prob),
        np.concatenate(stage),
        np.array(stage_class),
    )


def real_frame(model: Path, sweep_path: Path) -> tuple[Frame, object, object, object]:
    """The model's outputs on a real sweep as a :class:`Frame`, with the sweep, its range image and the
    :class:`service.detector.Detector`. One network run (before pinning: onnxruntime uses its threads)."""
    from service.detector import Detector
    from service.sweep import read_sweep

    detector = Detector(model)
    sweep = read_sweep(sweep_path)
    image, outputs = detector.network_outputs(sweep)
    probs, corners, log_sigma, weights = (o[0] for o in outputs)
    frame = Frame(probs, corners, log_sigma, weights, image.mask > 0)
    return frame, sweep, image, detector


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=count, default=21, help="timed runs per row (median reported)")
    parser.add_argument("--width", type=int, default=2048, help="output plane width (2048 or 512)")
    parser.add_argument("--points", type=count, default=20_000, help="foreground pixels")
    parser.add_argument("--quick", action="store_true", help="3 repeats, 4,000 points (smoke test)")
    parser.add_argument("--model", type=Path, help="with --sweep: post-process this model's outputs")
    parser.add_argument("--sweep", type=Path, help="with --model: a real sweep (.bin, .npy, .pcd)")
    args = parser.parse_args(argv)
    if (args.model is None) != (args.sweep is None):
        parser.error("--model and --sweep go together")
    if args.quick:
        args.repeats, args.points = 3, 4000
    detector = None
    if args.model is not None:
        frame, sweep, image, detector = real_frame(args.model, args.sweep)
        base = detector.postprocess_config
        what = f"{args.model.name} on {args.sweep.name}, {frame.valid.shape[0]}×{frame.valid.shape[1]} planes"
    else:
        frame = make_frame(np.random.default_rng(2019), args.width, args.points)
        base = PostprocessConfig()
        what = f"{H}×{args.width} planes, {args.points} foreground pixels on 30 objects"
    pinned = pin_to_one_core()
    unbounded = replace(base, max_candidates=None, max_detections=None, min_score=None, class_min_scores=None)
    hard = replace(unbounded, nms=NmsMode.ADAPTIVE_HARD)
    soft = replace(unbounded, nms=NmsMode.ADAPTIVE_SOFT)
    bounded = replace(base, nms=NmsMode.ADAPTIVE_SOFT)

    def run(config: PostprocessConfig) -> RawDetections:
        return postprocess(
            frame.class_probs, frame.corners, frame.log_sigma, frame.mixture_weights, frame.valid, config
        )

    # The parts, on the inputs the pipeline gives them: one grouped mean shift over every class and
    # component, one fusion, then NMS per class over that class's fused clusters.
    if not hard.mean_shift:
        parser.error("the parts time mean shift and fusion; this post-processing has mean_shift = false")
    if not any(fg.size for fg in foreground_pixels(frame.class_probs, frame.valid, hard.thresholds)):
        parser.error("no pixel of this frame is foreground for any class: there is nothing to post-process")
    data = extract(frame, hard)
    xy = np.ascontiguousarray(data.centers.T)
    labels = cluster_stages(xy, data.stage, data.stage_class, hard)
    m = int(labels.max()) + 1
    fused, fused_sigma = fuse_clusters_planes(labels, data.planes, data.sigma, m)
    # what the score weighs by, as postprocess: the mean α, times the mean p_c with probability_score
    cluster_alpha = cluster_means(labels, data.alpha, m)
    if hard.probability_score:
        cluster_alpha = cluster_alpha * cluster_means(labels, data.prob, m)
    cluster_stage = np.empty(m, dtype=np.int64)
    cluster_stage[labels] = data.stage
    cluster_class = data.stage_class[cluster_stage]
    # Unbounded soft NMS drops nothing: the pipeline has as many detections as the parts have clusters,
    # unless the parts cluster otherwise than the pipeline (its per-class Δ, say).
    if len(run(soft)) != m:
        parser.error(f"the parts found {m} clusters where postprocess keeps {len(run(soft))}: they disagree")
    per_class = [
        (fused[cluster_class == c], fused_sigma[cluster_class == c], cluster_alpha[cluster_class == c], w)
        for c, w in enumerate(hard.mean_widths)
    ]
    # What the bounded call hands NMS: each class's max_candidates best by its score, in cluster order.
    top = bounded.max_candidates
    per_class_top = []
    for (boxes, sigma, alpha, width), min_score in zip(per_class, bounded.min_scores, strict=True):
        score = likelihood_score(alpha, sigma)
        floor = np.flatnonzero(score >= min_score) if min_score is not None else np.arange(len(score))
        best = floor[np.sort(np.argsort(-score[floor], kind="stable")[:top])]
        per_class_top.append((boxes[best], sigma[best], alpha[best], width))

    def all_nms(classes: list, soft_nms: bool) -> None:
        for boxes, sigma, alpha, width in classes:
            adaptive_nms(boxes, sigma, alpha, mean_width=width, soft=soft_nms)

    def all_shapely_nms() -> None:
        for boxes, sigma, alpha, width in per_class:
            adaptive_nms_shapely_reference(boxes, sigma, alpha, mean_width=width, soft=False)

    bins = hard.bin_sizes
    bounds = f"max_candidates {bounded.max_candidates}, max_detections {bounded.max_detections}"
    if bounded.class_min_scores is not None:
        bounds += ", class_min_scores " + "/".join(f"{v:g}" for v in bounded.class_min_scores)
    elif bounded.min_score is not None:
        bounds += f", min_score {bounded.min_score:g}"
    rows = [
        (
            "postprocess, adaptive hard NMS, unbounded",
            median_ms(lambda: run(hard), args.repeats),
            f"{len(run(hard))} detections",
        ),
        (
            "postprocess, adaptive soft NMS, unbounded",
            median_ms(lambda: run(soft), args.repeats),
            f"{len(run(soft))} detections",
        ),
        (
            "postprocess, adaptive soft NMS, default bounds",
            median_ms(lambda: run(bounded), args.repeats),
            f"{len(run(bounded))} detections ({bounds})",
        ),
        (
            f"part: mean shift, all classes × components, grouped (Δ {', '.join(f'{b:g}' for b in bins)} m)",
            median_ms(lambda: cluster_stages(xy, data.stage, data.stage_class, hard), args.repeats),
            f"{len(labels)} centres → {m} clusters",
        ),
        (
            "part: fusion",
            median_ms(lambda: fuse_clusters_planes(labels, data.planes, data.sigma, m), args.repeats),
            "",
        ),
        (
            "part: adaptive NMS, hard",
            median_ms(lambda: all_nms(per_class, False), args.repeats),
            f"{m} candidates",
        ),
        (
            "part: adaptive NMS, soft",
            median_ms(lambda: all_nms(per_class, True), args.repeats),
            f"{m} candidates",
        ),
        (
            "part: adaptive NMS, soft, max_candidates per class",
            median_ms(lambda: all_nms(per_class_top, True), args.repeats),
            f"{sum(len(c[1]) for c in per_class_top)} candidates",
        ),
    ]
    if detector is not None:
        meta = detector.metadata
        for name, config in (("unbounded", soft), ("default bounds", bounded)):
            raw = run(config)
            rows.append(
                (
                    f"detections from the raw output (z and h from the points), {name}",
                    median_ms(
                        lambda raw=raw: detections_from_raw(
                            raw, image.point_index, sweep.points, meta.class_names, meta.heights
                        ),
                        args.repeats,
                    ),
                    f"{len(raw)} detections",
                )
            )
    nms_ms = rows[5][1]
    shapely_ms = median_ms(all_shapely_nms, max(1, min(args.repeats, 3)))
    rows.append(("shapely adaptive NMS, hard (reference)", shapely_ms, f"{shapely_ms / nms_ms:.0f}× ours"))

    small = data.centers[data.stage_class[data.stage] > 0]
    small_bins = set(bins[1:])
    if len(small) and len(small_bins) == 1:  # one Δ for the small classes: one set of centres
        delta = small_bins.pop()
        ours_small = median_ms(
            lambda: mean_shift_clusters(small, bin_size=delta, iterations=hard.iterations), args.repeats
        )
        exact_small = median_ms(lambda: exact_mean_shift(small, 2 * delta**2), 1, warmup=0)
        label = f"mean shift, pedestrian + bike centres (Δ {delta:g} m)"
        rows.append((label, ours_small, f"{len(small)} centres"))
        rows.append(
            (
                "exact mean shift, same centres (reference)",
                exact_small,
                f"{exact_small / ours_small:.0f}× ours",
            )
        )

    print(
        f"# post-processing of one frame — {platform.node()}, {cpu_name()}, "
        f"{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}"
    )
    print(f"numpy {np.__version__}, {pinned}, {what}, median of {args.repeats} runs (references: 1–3)\n")
    print("| step | median ms | notes |")
    print("|---|---|---|")
    for name, ms, note in rows:
        print(f"| {name} | {ms:.2f} | {note} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
