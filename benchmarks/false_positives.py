"""What lies under each false positive: a duplicate, a badly placed box, another class's object, or nothing.

AP ranks detections by score, so what hurts it is the false positives that outrank the true ones. For the
first ``--frames`` frames of ``--data``, each model's detections (the runtime's post-processing with the
model's defaults) are matched as ``lasernet evaluate`` matches them at level "all" over the whole region
(front 90°, 0–70 m; greedy by score at the class's IoU threshold, DontCare and ignored objects neither
true nor false), and every false positive is put in the first of these that applies:

- ``duplicate``: its centre lies inside, or within 1.5 m of the centre of, an object of its class that a
  higher-scoring detection already matched (NMS left two boxes on one object; before 2026-12-25 also when
  the box outranked the detection that matched the object, which is localisation);
- ``localisation``: the same, but the object is unmatched (the box is there but too far off for the IoU);
- ``on <class>``: the same test against an object of another class (the classifier's confusion);
- ``background``: none of these (the classifier fired on the ground, walls, vegetation).

Per class, the counts over all false positives, then over those scoring above the class's median true
positive (the ones that outrank half of what was found, which set most of the AP).

Then, for the true positives and for each category of those above the median, the median member pixels
of a box (the cluster mean shift fused it from) and its fused σ: the likelihood score α/(2σ̂) rises as a
cluster grows (σ̂ of n alike pixels is σ/√n), so a large cluster of wrongly classified pixels outranks a
small true one (a model with ``probability_score`` multiplies that score by the cluster's mean class
probability).

On a simulated folder (sim-val, or one ``lasernet simulate`` wrote) each frame's scene is simulated again
(:func:`model_export.data.simulator.resimulate`), and the background false positives are split by what
they stand on: the nearest footprint within 1 m of the box centre among the scenery (building, wall, pole,
tree, bush) and the scene's objects that the test above left out (an unlabelled object, a Misc or Tram,
the edge of a long truck), else ``nothing`` (road, sidewalk, open ground).

``--mirror`` adds, after each model's tables, the same model's on every sweep mirrored in y (the flip of
training's augmentation), its detections mirrored back: what a gap between a scene and its mirror image
(BENCHMARKS.md "Mirror symmetry") is made of.

Usage: ``python benchmarks/false_positives.py --model models/lasernet-fp32.onnx [--model B.onnx ...]
[--data sim-val] [--frames 200] [--mirror]``
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import mirrored_back, mirrored_sweep, models_on_first_frames

from model_export.data.scene import SCENERY_KINDS, Scene
from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, match_class
from service.boxes import box_centers, corners_to_boxes

NEAR = 1.5  # metres, as benchmarks/train_ablation.py's MATCH_RADIUS
DUPLICATE, LOCALISATION, BACKGROUND = -3, -2, -1  # a category ≥ 0 is the class of the object it lies on
#: what a background false positive stands on (its ``fp_surface`` indexes this)
SURFACES = (*SCENERY_KINDS, "object", "nothing")
SURFACE_NEAR = 1.0  # metres from a footprint's edge
NOT_BACKGROUND = -1  # fp_surface of a false positive that is not background, or of a frame without a scene


def near_or_inside(points: np.ndarray, corners: np.ndarray, radius: float = NEAR) -> np.ndarray:
    """bool[P, G]: point p lies inside box g (edges included) or within ``radius`` of its centre.

    Args:
        points: float[P, 2] metres; corners: float[G, 4, 2] BEV boxes, metres; radius: metres.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    if points.shape[0] == 0 or corners.shape[0] == 0:
        return np.zeros((points.shape[0], corners.shape[0]), dtype=bool)
    centre, size, heading = corners_to_boxes(corners)
    offset, along, across = _in_box_frames(points, centre, heading)
    # a hair of slack, so that a point on an edge stays inside after the rotation's rounding
    inside = (np.abs(along) <= 0.5 * size[None, :, 0] + 1e-9) & (
        np.abs(across) <= 0.5 * size[None, :, 1] + 1e-9
    )
    return inside | (np.hypot(offset[..., 0], offset[..., 1]) < radius)


def _in_box_frames(
    points: np.ndarray, centre: np.ndarray, heading: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point seen from each box: (offset float64[P, G, 2] from the centre in the LiDAR frame, and its
    components along and across the heading, float64[P, G] each), metres."""
    offset = points[:, None, :] - centre[None]
    cos, sin = np.cos(heading)[None], np.sin(heading)[None]
    return offset, offset[..., 0] * cos + offset[..., 1] * sin, -offset[..., 0] * sin + offset[..., 1] * cos


def footprint_distance(
    points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: np.ndarray
) -> np.ndarray:
    """float64[P, G]: distance in metres from point p to rectangle g (0 inside or on its edge).

    Args:
        points: float[P, 2] metres; center: float[G, 2] metres; size: float[G, 2] (l along yaw, w across),
            metres; yaw: float[G] radians, counter-clockwise from +x.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    center = np.asarray(center, dtype=np.float64).reshape(-1, 2)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    if points.shape[0] == 0 or center.shape[0] == 0:
        return np.zeros((points.shape[0], center.shape[0]))
    _, along, across = _in_box_frames(points, center, yaw)
    beyond_length = np.abs(along) - 0.5 * size[None, :, 0]
    beyond_width = np.abs(across) - 0.5 * size[None, :, 1]
    return np.hypot(np.maximum(beyond_length, 0.0), np.maximum(beyond_width, 0.0))


def surfaces_under(points: np.ndarray, scene: Scene, radius: float = SURFACE_NEAR) -> np.ndarray:
    """int64[P]: per point, the index in :data:`SURFACES` of the nearest footprint within ``radius`` metres
    among the scene's scenery and objects (ties: the first, scenery before objects), else ``nothing``.

    Args:
        points: float[P, 2] BEV metres, LiDAR frame; scene: the frame's :class:`Scene`.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    kinds = [SURFACES.index(kind) for kind in scene.scenery_kinds] + [SURFACES.index("object")] * len(
        scene.objects
    )
    if points.shape[0] == 0 or not kinds:
        return np.full(points.shape[0], SURFACES.index("nothing"), dtype=np.int64)
    solids = list(scene.scenery)
    center = [s.center for s in solids] + [o.box.center[:2] for o in scene.objects]
    size = [s.size for s in solids] + [o.box.size[:2] for o in scene.objects]
    yaw = [s.yaw for s in solids] + [o.box.heading for o in scene.objects]
    distance = footprint_distance(points, np.array(center), np.array(size), np.array(yaw))
    nearest = np.argmin(distance, axis=1)
    within = distance[np.arange(points.shape[0]), nearest] <= radius
    return np.where(within, np.array(kinds)[nearest], SURFACES.index("nothing")).astype(np.int64)


@dataclass(frozen=True)
class FrameOutcome:
    """One frame's detections of one class that ``lasernet evaluate`` counts.

    tp_score: float64[T], the true positives' scores. fp_score: float64[F], the false positives'.
    fp_category: int64[F], per false positive :data:`DUPLICATE`, :data:`LOCALISATION`,
    :data:`BACKGROUND`, or the index of the other class whose object it lies on.
    fp_surface: int64[F], per background false positive its index in :data:`SURFACES`
    (:func:`surfaces_under`); :data:`NOT_BACKGROUND` for the others, and for all without a scene.
    tp_points, fp_points: int64[T], int64[F] each box's member pixels (−1 when not given);
    tp_sigma, fp_sigma: float64[T], float64[F] its fused σ in metres (NaN when the detections have none).
    """

    tp_score: np.ndarray
    fp_score: np.ndarray
    fp_category: np.ndarray
    fp_surface: np.ndarray
    tp_points: np.ndarray
    fp_points: np.ndarray
    tp_sigma: np.ndarray
    fp_sigma: np.ndarray


def frame_outcome(
    gt: GroundTruth,
    det: FrameDetections,
    c: int,
    config: EvalConfig,
    scene: Scene | None = None,
    num_points: np.ndarray | None = None,
) -> FrameOutcome:
    """The true and false positives of class ``c`` in one frame, level "all", the whole region
    (:func:`model_export.evaluation.match_class`), with each false positive's category (module docstring)
    and, given the frame's simulated ``scene``, what each background one stands on. ``num_points``:
    int[D], each detection's member pixels, or None."""
    m = match_class(gt, det, c, config)
    tp, fp = m.tp[:, 0, 0], m.fp[:, 0, 0]  # level "all", the whole region
    score = det.score[m.detections]
    centres = box_centers(det.corners[m.detections])

    # The objects a false positive may lie on: every labelled object of an evaluated class, in or out
    # of the region (a box at 69 m may sit on a car at 71 m).
    category = np.full(int(fp.sum()), BACKGROUND, dtype=np.int64)
    fp_centres = centres[fp]
    labelled = np.flatnonzero(gt.label >= 0)
    near = near_or_inside(fp_centres, gt.corners[labelled])  # [F, G']
    own = gt.label[labelled] == c
    # Each object's match by its place in the greedy order (descending score, ties in input order): a
    # false positive is a duplicate when the object was matched before it, by a box ranked higher. One
    # that outranks the box that matched its object is a badly placed box ranked first (localisation);
    # counting any matched object as "taken" called it a duplicate. A match that is no true positive (an
    # object just past 70 m, or without points) takes the object all the same: a second box on it is a
    # duplicate (it was called localisation).
    rank = np.empty(score.size, dtype=np.int64)
    rank[np.argsort(-score, kind="stable")] = np.arange(score.size)
    matched_rank = np.full(gt.label.shape[0], np.iinfo(np.int64).max, dtype=np.int64)
    taken = m.match >= 0
    matched_rank[m.pool[m.match[taken]]] = rank[taken]
    fp_rank = rank[fp]
    for f in range(category.size):
        hits = labelled[near[f]]
        if hits.size == 0:
            continue
        own_hits = hits[own[near[f]]]
        if own_hits.size:
            category[f] = DUPLICATE if (matched_rank[own_hits] < fp_rank[f]).any() else LOCALISATION
        else:
            centre_distance = np.hypot(*(box_centers(gt.corners[hits]) - fp_centres[f]).T)
            category[f] = int(gt.label[hits[np.argmin(centre_distance)]])
    surface = np.full(category.size, NOT_BACKGROUND, dtype=np.int64)
    if scene is not None:
        background = category == BACKGROUND
        surface[background] = surfaces_under(fp_centres[background], scene)
    points = (
        np.full(len(det), -1, dtype=np.int64) if num_points is None else np.asarray(num_points, np.int64)
    )[m.detections]
    sigma = (np.full(len(det), np.nan) if det.sigma is None else det.sigma)[m.detections]
    return FrameOutcome(score[tp], score[fp], category, surface, points[tp], points[fp], sigma[tp], sigma[fp])


@dataclass(frozen=True)
class ClassFalsePositives:
    """One class over all frames: its true positives, and its false positives by category (all of them,
    and those scoring above the median true positive; ``categories`` names the columns). ``surfaces`` and
    ``surfaces_above``: the background ones by :data:`SURFACES`, or None when a frame had no scene.
    ``median_points`` and ``median_sigma``: the median member pixels and fused σ (metres) of the true
    positives, then of each category's false positives above the median true positive (NaN: none, or not
    given)."""

    true_positives: int
    false_positives: int
    counts: tuple[int, ...]
    above_median_tp: int
    counts_above: tuple[int, ...]
    surfaces: tuple[int, ...] | None = None
    surfaces_above: tuple[int, ...] | None = None
    median_points: tuple[float, ...] = ()
    median_sigma: tuple[float, ...] = ()


def categories(class_names: Sequence[str], c: int) -> tuple[tuple[str, int], ...]:
    """The columns of class ``c``'s counts: (name, category value), the other classes in class order."""
    others = tuple((f"on {name}", k) for k, name in enumerate(class_names) if k != c)
    return (("duplicate", DUPLICATE), ("localisation", LOCALISATION), *others, ("background", BACKGROUND))


def summarize(outcomes: Sequence[FrameOutcome], class_names: Sequence[str], c: int) -> ClassFalsePositives:
    """:class:`ClassFalsePositives` of class ``c`` from its frames' :func:`frame_outcome`."""
    tp = np.concatenate([o.tp_score for o in outcomes]) if outcomes else np.zeros(0)
    fp = np.concatenate([o.fp_score for o in outcomes]) if outcomes else np.zeros(0)
    category = np.concatenate([o.fp_category for o in outcomes]) if outcomes else np.zeros(0, np.int64)
    surface = np.concatenate([o.fp_surface for o in outcomes]) if outcomes else np.zeros(0, np.int64)
    traits = {
        name: np.concatenate([getattr(o, name) for o in outcomes]).astype(np.float64)
        if outcomes
        else np.zeros(0)
        for name in ("tp_points", "fp_points", "tp_sigma", "fp_sigma")
    }
    for name in ("tp_points", "fp_points"):
        traits[name][traits[name] < 0] = np.nan  # −1: not given, like a missing σ
    above = fp > np.median(tp) if tp.size else np.zeros(fp.size, dtype=bool)
    columns = [value for _, value in categories(class_names, c)]
    # Without a scene every background false positive has NOT_BACKGROUND: no split to report.
    known = bool(outcomes) and not np.any((category == BACKGROUND) & (surface == NOT_BACKGROUND))

    def medians(kind: str) -> tuple[float, ...]:
        fp_values = traits[f"fp_{kind}"]
        groups = [traits[f"tp_{kind}"]] + [fp_values[above & (category == v)] for v in columns]
        return tuple(float(np.median(g)) if g.size and not np.isnan(g).any() else math.nan for g in groups)

    return ClassFalsePositives(
        true_positives=int(tp.size),
        false_positives=int(fp.size),
        counts=tuple(int((category == v).sum()) for v in columns),
        above_median_tp=int(above.sum()),
        counts_above=tuple(int((category[above] == v).sum()) for v in columns),
        surfaces=tuple(int((surface == k).sum()) for k in range(len(SURFACES))) if known else None,
        surfaces_above=tuple(int((surface[above] == k).sum()) for k in range(len(SURFACES)))
        if known
        else None,
        median_points=medians("points"),
        median_sigma=medians("sigma"),
    )


def table(name: str, class_names: Sequence[str], summaries: Sequence[ClassFalsePositives]) -> str:
    """A markdown table, one row per class: false positives by category (share of the class's), all and
    above the median true positive."""
    lines = [f"#### {name}", ""]
    for c, (class_name, s) in enumerate(zip(class_names, summaries, strict=True)):
        names = [n for n, _ in categories(class_names, c)]
        if not lines[-1] == "":
            lines.append("")
        lines.append(f"{class_name}: {s.true_positives} true positives, {s.false_positives} false positives")
        lines.append("")
        lines.append("| false positives | count | " + " | ".join(names) + " |")
        lines.append("|---|---:|" + "---:|" * len(names))
        for label, total, counts in (
            ("all", s.false_positives, s.counts),
            ("above the median TP", s.above_median_tp, s.counts_above),
        ):
            cells = " | ".join(f"{n} ({100 * n / total:.0f} %)" if total else "0" for n in counts)
            lines.append(f"| {label} | {total} | {cells} |")
        if s.median_points:
            lines.append("")
            lines.append("| median of | true positives | " + " | ".join(f"{n} above" for n in names) + " |")
            lines.append("|---|---:|" + "---:|" * len(names))
            for label, values, form in (
                ("member pixels", s.median_points, "{:.0f}"),
                ("fused σ (m)", s.median_sigma, "{:.3f}"),
            ):
                cells = " | ".join("–" if math.isnan(v) else form.format(v) for v in values)
                lines.append(f"| {label} | {cells} |")
        if s.surfaces is not None and s.surfaces_above is not None:
            lines.append("")
            lines.append(
                f"| background, within {SURFACE_NEAR:g} m of | count | " + " | ".join(SURFACES) + " |"
            )
            lines.append("|---|---:|" + "---:|" * len(SURFACES))
            for label, counts in (("all", s.surfaces), ("above the median TP", s.surfaces_above)):
                total = sum(counts)
                cells = " | ".join(f"{n} ({100 * n / total:.0f} %)" if total else "0" for n in counts)
                lines.append(f"| {label} | {total} | {cells} |")
    return "\n".join(lines)


def scene_of(frame) -> Scene | None:
    """The simulated scene of a KITTI-layout frame, or None when its folder is not a simulated one this
    build can regenerate (a real KITTI folder; a note goes to stderr for a simulated one it cannot)."""
    return _scene(frame.velodyne_path.parent.parent, frame.frame_id)


@functools.cache
def _scene(split: Path, frame_id: str) -> Scene | None:
    # Cached: every model of a run is scored on the same frames, and regenerating a scene is a simulation.
    from model_export.data.kitti import DatasetError
    from model_export.data.simulator import resimulate
    from service.files import simulation_meta

    if simulation_meta(split) is None:  # a real KITTI copy's own meta.json is no scene to regenerate
        return None
    try:
        return resimulate(split, frame_id).scene
    except DatasetError as exc:
        print(f"no scene for frame {frame_id}: {exc}", file=sys.stderr)
        return None


def measure(
    model: Path, frames: list, *, mirrored: bool = False
) -> tuple[tuple[str, ...], list[ClassFalsePositives]]:
    """One model's detections on ``frames``, summarised per class; ``mirrored``: found on each sweep
    mirrored in y (:func:`_harness.mirrored_sweep`) and mirrored back, so they are matched against the
    same objects and stand on the same scenery as the sweep's own."""
    from service.detector import Detector

    detector = Detector(model)
    names = tuple(detector.metadata.class_names)
    config = EvalConfig.for_classes(names, difficulty=False)
    outcomes: list[list[FrameOutcome]] = [[] for _ in names]
    for frame in frames:
        seen = mirrored_sweep(frame.sweep, detector.metadata.sensor) if mirrored else frame.sweep
        detections = detector.detect(seen).detections
        found = FrameDetections.from_detections(detections, names)
        found = mirrored_back(found) if mirrored else found
        points = np.array([d.num_points for d in detections], dtype=np.int64)
        gt = GroundTruth.from_kitti_frame(frame, names)
        scene = scene_of(frame)
        for c in range(len(names)):
            outcomes[c].append(frame_outcome(gt, found, c, config, scene, points))
    return names, [summarize(outcomes[c], names, c) for c in range(len(names))]


def report(model: Path, frames: list, *, mirrored: bool = False) -> str:
    """One model's tables on ``frames`` (``mirrored``: on their mirror images, :func:`measure`)."""
    name = f"{model} [mirrored]" if mirrored else str(model)
    return table(name, *measure(model, frames, mirrored=mirrored))


def _add_mirror(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mirror",
        action="store_true",
        help="after each model's tables, its tables on the sweeps mirrored in y (detections mirrored back)",
    )


def main(argv: list[str] | None = None) -> int:
    args, frames = models_on_first_frames(argv, __doc__.splitlines()[0], "false positives", _add_mirror)
    for model in args.model:
        for mirrored in (False, True) if args.mirror else (False,):
            print(report(model, frames, mirrored=mirrored))
            print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
