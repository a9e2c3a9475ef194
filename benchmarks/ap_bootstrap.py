"""How much of an AP difference between two models is the frames' luck: a paired bootstrap over frames.

The shipping rule compares two models' sim-val AP on the same 500 frames. Pedestrian AP rests on 286
objects and moves by 1–3 points between checkpoints 500 steps apart, so one point of difference may be
the frames' draw rather than the models. This script runs each ``--model`` over the same frames, keeps
every frame's matched detections per class (:func:`model_export.evaluation.match_class`, level "all",
0–70 m, the front 90°: what ``lasernet evaluate`` reports), and draws ``--resamples`` resamples of the
frames with replacement. A resample is scored for every model alike (paired: the same frames), so a
frame that is hard for both models moves both. AP of a resample is exact: a frame drawn k times counts
its detections and objects k times, which :func:`weighted_ap40` computes with weights instead of copies.

Reported per class and for the mean of the classes: each model's AP on all frames, its 90 % bootstrap
interval, and, for every model after the first, the difference to the first with its 90 % interval and
the share of resamples in which it is above the first (and, where any, the share in which the two tie).
With ``--against previous`` each model is compared with the one listed before it instead: the steps of a
trajectory (checkpoints or released versions in order), each paired on the same resamples.

``--variant "NAME=VALUE ..."`` adds a row: the first model with its post-processing changed
(:func:`service.postprocess.with_overrides`, e.g. ``--variant "bin_size=0.25 probability_threshold=0.3"``),
post-processing the same network outputs as the first model's row, so a post-processing setting is
compared on the same frames and the same network run. SPEC's items are split as a shell would (``shlex``):
quote a JSON value that holds spaces. Rows come in the order first model, its variants, the other models,
which is what ``--against previous`` pairs.

``--flip-average`` adds rows after the variants: the first model with flip averaging
(``DetectorSettings.flip_average``, :mod:`service.flip`: the network on each range image and on its mirror
image, the class probabilities and the single-component classes' boxes averaged), with its own
post-processing and then with each variant's, from one flip-averaged network run per frame.

``--mirror`` adds a row after those (so with ``--against previous`` the next model is compared with
it): the first model on every sweep mirrored in y (y → −y, the flip of training's augmentation), its
detections mirrored back and scored against the same objects. A detector trained with flips should score
the same on both (within the frames' luck); a gap says its weights are not mirror-symmetric, i.e. it finds
objects in a scene better than in its mirror image.

``--both-orientations`` scores every row (each model and each variant) on every sweep and on its mirror
image together: a frame's detections in both orientations (the mirrored ones mirrored back) count against
its objects counted twice, and a resample draws a frame with its mirror image. This is the AP to choose
a model or a setting by, where one orientation alone favours what suits it (BENCHMARKS.md "Mirror
symmetry"). The network runs twice per frame. It excludes ``--mirror`` (whose row is one orientation's).

Usage: ``python benchmarks/ap_bootstrap.py --model A.onnx [--model B.onnx] [--variant SPEC ...]
[--flip-average] [--mirror | --both-orientations] [--data sim-val] [--frames 500] [--resamples 2000]
[--seed 0] [--against first|previous]``
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import add_model_data_frames, frames_header, load_first_frames, mirrored_back, mirrored_sweep

from model_export.evaluation import (
    EvalConfig,
    FrameDetections,
    GroundTruth,
    interpolated_ap,
    match_class,
)

_GRID = np.arange(1, 41) / 40.0


@dataclass(frozen=True)
class ClassRecords:
    """One model's class-c detections over F frames, level "all", the region (0–70 m, front 90°).

    frame: int64[D] the frame of each counted detection; score: float64[D]; tp: bool[D] (False: a false
    positive); num_gt: int64[F] the counted objects of each frame.
    """

    frame: np.ndarray
    score: np.ndarray
    tp: np.ndarray
    num_gt: np.ndarray


def records(
    gts: Sequence[GroundTruth], dets: Sequence[FrameDetections], c: int, config: EvalConfig
) -> ClassRecords:
    """Class ``c``'s counted detections of every frame, as ``evaluate`` counts them at level "all"."""
    level = config.levels.index("all")
    frames, scores, tps, num_gt = [], [], [], []
    for f, (gt, det) in enumerate(zip(gts, dets, strict=True)):
        m = match_class(gt, det, c, config)
        num_gt.append(int((m.care[:, level] & m.gt_member[:, 0]).sum()))
        if m.detections.size == 0:
            continue
        tp, fp = m.tp[:, level, 0], m.fp[:, level, 0]
        counted = tp | fp
        frames.append(np.full(int(counted.sum()), f, dtype=np.int64))
        scores.append(det.score[m.detections][counted])
        tps.append(tp[counted])
    cat = lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype)  # noqa: E731
    return ClassRecords(
        cat(frames, np.int64), cat(scores, np.float64), cat(tps, bool), np.asarray(num_gt, dtype=np.int64)
    )


def weighted_ap40(score: np.ndarray, tp: np.ndarray, weight: np.ndarray, num_gt: float) -> float:
    """AP@40 of detections counted ``weight`` times each (float[D]); equal to ``interpolated_ap`` of
    ``precision_recall_curve`` over the detections repeated (ties grouped as there). NaN if num_gt is 0.

    score, tp, weight: [D], sorted by descending score (:func:`sorted_records`).
    """
    if num_gt <= 0:
        return float("nan")
    keep = weight > 0
    if not keep.any():
        return 0.0
    score, tp, weight = score[keep], tp[keep], weight[keep]
    cum_tp = np.cumsum(weight * tp)
    cum_fp = np.cumsum(weight * ~tp)
    last = np.append(score[1:] != score[:-1], True)
    cum_tp, cum_fp = cum_tp[last], cum_fp[last]
    return interpolated_ap(cum_tp / (cum_tp + cum_fp), cum_tp / num_gt, 40)


def joined_records(a: ClassRecords, b: ClassRecords) -> ClassRecords:
    """The records of two scorings of the same F frames (a sweep and its mirror image) as one: frame f's
    detections of both, against its objects of both (``--both-orientations``)."""
    return ClassRecords(
        np.concatenate([a.frame, b.frame]),
        np.concatenate([a.score, b.score]),
        np.concatenate([a.tp, b.tp]),
        a.num_gt + b.num_gt,
    )


def sorted_records(r: ClassRecords) -> ClassRecords:
    order = np.argsort(-r.score, kind="stable")
    return ClassRecords(r.frame[order], r.score[order], r.tp[order], r.num_gt)


def resampled_ap(r: ClassRecords, counts: np.ndarray) -> float:
    """AP@40 when frame f is drawn ``counts[f]`` times (``r`` sorted by :func:`sorted_records`)."""
    return weighted_ap40(r.score, r.tp, counts[r.frame].astype(np.float64), float(counts @ r.num_gt))


def bootstrap(
    per_model: Sequence[Sequence[ClassRecords]], frames: int, resamples: int, seed: int
) -> np.ndarray:
    """float64[resamples, M, C] AP@40 of each model and class on the same frame resamples."""
    rng = np.random.default_rng(seed)
    sorted_models = [[sorted_records(r) for r in classes] for classes in per_model]
    out = np.empty((resamples, len(per_model), len(per_model[0])))
    for s in range(resamples):
        counts = np.bincount(rng.integers(0, frames, frames), minlength=frames)
        for m, classes in enumerate(sorted_models):
            for c, r in enumerate(classes):
                out[s, m, c] = resampled_ap(r, counts)
    return out


def _interval(values: np.ndarray) -> tuple[float, float]:
    """The 5th and 95th percentiles of the resamples that have a value (NaN: a class without objects)."""
    kept = values[~np.isnan(values)]
    return (float("nan"), float("nan")) if kept.size == 0 else tuple(np.percentile(kept, [5, 95]))


def table(
    names: Sequence[str],
    classes: Sequence[str],
    full: np.ndarray,
    boot: np.ndarray,
    against: Literal["first", "previous"] = "first",
) -> str:
    """full: [M, C] AP on all frames; boot: [S, M, C]. Figures in AP points (×100). Each model after the
    first gets its Δ to the first model, or with ``against="previous"`` to the model before it. A resample
    in which a class has no object (AP NaN) is left out of that class's intervals and of the mean's, and
    counted under the table. A class without an object in all the frames (AP NaN for every model) is left
    out of the mean, and said so."""
    columns = [*classes, "mean"]
    present = ~np.isnan(full).all(axis=0)  # the same frames for every model: all NaN or none
    absent = [c for c, p in zip(classes, present, strict=True) if not p]
    mean_full = full[:, present].mean(axis=1, keepdims=True) if present.any() else full[:, :1] * np.nan
    mean_boot = boot[:, :, present].mean(axis=2, keepdims=True) if present.any() else boot[:, :, :1] * np.nan
    full = np.concatenate([full, mean_full], axis=1) * 100
    boot = np.concatenate([boot, mean_boot], axis=2) * 100
    lines = [
        "| model | " + " | ".join(f"{c}: AP@40 [90 % interval]" for c in columns) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for m, name in enumerate(names):
        cells = []
        for c in range(len(columns)):
            low, high = _interval(boot[:, m, c])
            cell = f"{full[m, c]:.2f} [{low:.2f}, {high:.2f}]"
            if m > 0:
                ref = 0 if against == "first" else m - 1
                diff = boot[:, m, c] - boot[:, ref, c]
                d_low, d_high = _interval(diff)
                kept = diff[~np.isnan(diff)]
                above = float(np.mean(kept > 0)) if kept.size else float("nan")
                delta = full[m, c] - full[ref, c]
                cell += f"; Δ {delta:+.2f} [{d_low:+.2f}, {d_high:+.2f}], above in {share(above)}"
                # A tie is not "above", but neither is it below: said apart, so that two rows that score
                # alike (a variant that changes nothing) do not read as one always worse.
                tied = float(np.mean(kept == 0)) if kept.size else 0.0
                if tied > 0:
                    cell += f", tied in {share(tied)}"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    empty = np.isnan(boot[:, 0, : len(classes)]).sum(axis=0)
    if empty.any():
        counts = ", ".join(f"{c} {n}" for c, n in zip(classes, empty, strict=True) if n)
        lines.append(f"\nresamples without an object of a class, left out of its intervals: {counts}")
    if absent:
        kept_classes = ", ".join(c for c, p in zip(classes, present, strict=True) if p) or "no class"
        lines.append(f"\nno {', '.join(absent)} in these frames: the mean is over {kept_classes}")
    return "\n".join(lines)


def share(fraction: float) -> str:
    """A share of resamples as a percentage that never rounds to all or none when it is not: 0.3 % is
    "<1%", 99.7 % is ">99%" (NaN: "n/a")."""
    if math.isnan(fraction):
        return "n/a"
    text = f"{fraction:.0%}"  # rounded half to even: 0.5 %, 10 of the default 2000 resamples, is "0%"
    if text == "0%" and fraction > 0:
        return "<1%"
    if text == "100%" and fraction < 1:
        return ">99%"
    return text


def frame_detections(
    detector, sweep, configs: Sequence, classes: Sequence[str], *, mirrored: bool = False
) -> list[FrameDetections]:
    """One frame's detections under each post-processing config (None: the model's own), from one network
    run on ``sweep`` or, ``mirrored``, on its :func:`mirrored_sweep` with the detections mirrored back."""
    seen = mirrored_sweep(sweep, detector.metadata.sensor) if mirrored else sweep
    image, outputs = detector.network_outputs(seen)
    found = [detector.detections_from_outputs(outputs, image, seen, config=c) for c in configs]
    found = [FrameDetections.from_detections(d, classes) for d in found]
    return [mirrored_back(d) for d in found] if mirrored else found


def detection_rows(
    detector, frames: Sequence, configs: Sequence, classes: Sequence[str], *, mirrored: bool = False
) -> list[list[FrameDetections]]:
    """Per post-processing config, the detections of every frame (:func:`frame_detections`: one network run
    per frame for all the configs)."""
    rows: list[list[FrameDetections]] = [[] for _ in configs]
    for f in frames:
        found = frame_detections(detector, f.sweep, configs, classes, mirrored=mirrored)
        for row, one in zip(rows, found, strict=True):
            row.append(one)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_data_frames(parser, frames=500)
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="the resamples' seed")
    parser.add_argument(
        "--against",
        choices=("first", "previous"),
        default="first",
        help="each model's Δ: to the first model (default) or to the one listed before it (a trajectory)",
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="SPEC",
        help='one more row: the first model with post-processing overrides, e.g. "bin_size=0.25 nms=fixed" '
        "(repeatable; PostprocessConfig's fields, JSON values)",
    )
    parser.add_argument(
        "--flip-average",
        action="store_true",
        help="more rows: the first model with flip averaging (the network on each image and its mirror), "
        "with its own post-processing and each variant's",
    )
    parser.add_argument(
        "--mirror",
        action="store_true",
        help="one more row: the first model on the sweeps mirrored in y, its detections mirrored back",
    )
    parser.add_argument(
        "--both-orientations",
        action="store_true",
        help="score every row on each sweep and its mirror image together (the network runs twice)",
    )
    args = parser.parse_args(argv)
    if args.resamples < 1:
        parser.error("--resamples must be ≥ 1")
    if args.seed < 0:  # numpy's refusal came after every model had run over every frame
        parser.error("--seed must be ≥ 0")
    if args.mirror and args.both_orientations:
        parser.error("--mirror adds one orientation's row; --both-orientations scores every row on both")
    from service.detector import Detector, DetectorSettings, ModelError
    from service.postprocess import with_overrides

    # Loaded before the frames (which may be simulated first), so that a bad --variant fails at once.
    try:
        first = Detector(args.model[0])
    except ModelError as exc:
        parser.error(str(exc))
    variants = []
    for spec in args.variant:
        try:
            variants.append((spec, with_overrides(first.postprocess_config, shlex.split(spec))))
        except ValueError as exc:
            parser.error(f"--variant {spec!r}: {exc}")
    averaged = (
        Detector(args.model[0], settings=DetectorSettings(flip_average=True)) if args.flip_average else None
    )
    frames = load_first_frames(parser, args)

    per_model, full, names = [], [], []
    classes: tuple[str, ...] | None = None
    for index, model in enumerate(args.model):
        detector = first if index == 0 else Detector(model)
        model_classes = tuple(detector.metadata.class_names)
        if classes is not None and model_classes != classes:
            parser.error(f"{model} detects {model_classes}, the first model {classes}")
        classes = model_classes
        config = EvalConfig.for_classes(classes, difficulty=False)
        gts = [GroundTruth.from_kitti_frame(frame, classes) for frame in frames]
        # The first model's network runs once per frame for its own row and every variant's.
        configs = [None, *(c for _, c in variants)] if index == 0 else [None]
        mirror = index == 0 and args.mirror
        # Each row's detections on the sweeps (dets) and, with --both-orientations, on their mirror images,
        # mirrored back (flipped): the model's own and its variants', then the same flip-averaged.
        sources = [detector] + ([averaged] if index == 0 and averaged is not None else [])
        dets: list[list[FrameDetections]] = []
        flipped: list[list[FrameDetections]] = []
        for source in sources:
            dets += detection_rows(source, frames, configs, classes)
            if args.both_orientations:
                flipped += detection_rows(source, frames, configs, classes, mirrored=True)
        if mirror:  # --mirror's row: the first model's own, on the mirrored sweeps
            dets += detection_rows(detector, frames, configs[:1], classes, mirrored=True)
        name = model.name if [m.name for m in args.model].count(model.name) == 1 else str(model)
        labels = [name] + ([f"{name} [{spec}]" for spec, _ in variants] if index == 0 else [])
        if index == 0 and averaged is not None:
            labels += [f"{name} [flip-averaged]"]
            labels += [f"{name} [flip-averaged] [{spec}]" for spec, _ in variants]
        labels += [f"{name} [mirrored]"] if mirror else []
        if args.both_orientations:
            labels = [f"{label} [both orientations]" for label in labels]
        everything = np.ones(len(frames), dtype=np.int64)
        for r, (label, row) in enumerate(zip(labels, dets, strict=True)):
            class_records = [records(gts, row, c, config) for c in range(len(classes))]
            if args.both_orientations:
                class_records = [
                    joined_records(one, records(gts, flipped[r], c, config))
                    for c, one in enumerate(class_records)
                ]
            per_model.append(class_records)
            full.append([resampled_ap(sorted_records(r), everything) for r in class_records])
            names.append(label)
        print(
            f"ran {model}"
            + (f" and {len(variants)} variant(s)" if index == 0 and variants else "")
            + (", flip-averaged too" if index == 0 and averaged is not None else "")
            + (" and its mirrored sweeps" if mirror else "")
            + (", each on the sweeps and their mirror images" if args.both_orientations else ""),
            file=sys.stderr,
            flush=True,
        )
    assert classes is not None
    boot = bootstrap(per_model, len(frames), args.resamples, args.seed)
    print(frames_header("AP@40 (level all, 0–70 m) with a paired bootstrap", len(frames), args.data))
    versus = "the first model" if args.against == "first" else "the model in the row above"
    print(f"{args.resamples} resamples of the frames, seed {args.seed}; Δ: against {versus}\n")
    print(table(names, classes, np.asarray(full), boot, args.against))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
