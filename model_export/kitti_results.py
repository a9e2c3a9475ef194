"""KITTI result files (label_2 lines with a score) for our detections, and ``lasernet evaluate``.

A result file is ``DIR/NNNNNN.txt`` with one label line per detection (the KITTI format plus a 16th
field, the score), so that the official KITTI devkit and other toolboxes can score our output.
Our classes are written as KITTI types by :data:`model_export.data.kitti.CLASS_TO_KITTI` (vehicle →
Car, pedestrian → Pedestrian, bike → Cyclist) and read back by :data:`KITTI_CLASS_MAP`.

A detection of ours is a BEV box; a label line needs a 3D box. Its bottom and height are given per
detection (``z_bottom``, ``height``); by default the bottom is the road under a KITTI sensor
(z = −:data:`DEFAULT_MOUNTING_HEIGHT`) and the height the class's mean height in the KITTI training
labels (:data:`TYPICAL_HEIGHT`). The 2D box and alpha come from projecting that 3D box with the
frame's calibration (:func:`model_export.data.kitti.box_to_label`); truncated and occluded are 0.
The σ of a detection has no place in the format and is not written.

numpy only (no torch).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from model_export.data.kitti import (
    CLASS_NAMES,
    CLASS_TO_KITTI,
    Box3D,
    Calibration,
    DatasetError,
    KittiDataset,
    KittiFrame,
    box_to_label,
    format_label_line,
    kitti_class,
    label_to_box,
    read_calib,
    read_label_file,
)
from model_export.evaluation import (
    EvalConfig,
    FrameDetections,
    GroundTruth,
    evaluate,
    format_calibration,
    format_operating_points,
    format_table,
    plot_calibration,
    plot_pr_curves,
)
from service.boxes import corners_to_boxes
from service.cli_args import add_detector_options
from service.errors import LaserNetError
from service.files import check_output_file, check_output_folder, replacing, staged_folder
from service.progress import ProgressLine

if TYPE_CHECKING:
    from service.detector import Detector

__all__ = [
    "DEFAULT_MOUNTING_HEIGHT",
    "TYPICAL_HEIGHT",
    "add_evaluate_command",
    "check_labelled",
    "read_kitti_results",
    "write_kitti_results",
]

#: KITTI's Velodyne height above the road, metres (the ground is at z = −1.73 in the LiDAR frame).
DEFAULT_MOUNTING_HEIGHT = 1.73
#: Mean box height h per class in the KITTI training labels (``shared/data/kitti_train_labels_lidar.csv``,
#: Car/Van/Truck → vehicle: 32,731 boxes, Pedestrian/Person_sitting: 4,708, Cyclist: 1,626), metres.
TYPICAL_HEIGHT = {"vehicle": 1.644, "pedestrian": 1.738, "bike": 1.737}


def _per_detection(value: float | npt.ArrayLike | None, n: int, default: np.ndarray, name: str) -> np.ndarray:
    if value is None:
        return default
    array = (
        np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
        if np.ndim(value) == 0
        else np.asarray(value, dtype=np.float64)
    )
    if array.shape != (n,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a finite number or float[{n}], got shape {list(np.shape(value))}")
    return array


def detections_to_boxes(
    detections: FrameDetections,
    class_names: Sequence[str] = CLASS_NAMES,
    *,
    z_bottom: float | npt.ArrayLike | None = None,
    height: float | npt.ArrayLike | None = None,
) -> list[Box3D]:
    """3D boxes of BEV detections: centre, (l, w) and heading from the corners
    (:func:`service.boxes.corners_to_boxes`), bottom ``z_bottom`` (float or float[D], metres;
    default −1.73) and ``height`` (float or float[D], metres; default :data:`TYPICAL_HEIGHT` of
    the class)."""
    n = len(detections)
    if n == 0:
        return []
    names = [class_names[int(k)] for k in detections.label]
    bottom = _per_detection(z_bottom, n, np.full(n, -DEFAULT_MOUNTING_HEIGHT), "z_bottom")
    heights = _per_detection(height, n, np.array([TYPICAL_HEIGHT.get(nm, 1.5) for nm in names]), "height")
    if np.any(heights < 0):
        raise ValueError("height must be >= 0")
    center, size, heading = corners_to_boxes(detections.corners)
    return [
        Box3D(
            center=(center[i, 0], center[i, 1], bottom[i] + 0.5 * heights[i]),
            size=(size[i, 0], size[i, 1], heights[i]),
            heading=float(heading[i]),
        )
        for i in range(n)
    ]


def write_kitti_results(
    out_dir: str | Path,
    frame_id: str,
    detections: FrameDetections,
    calib: Calibration,
    class_names: Sequence[str] = CLASS_NAMES,
    *,
    z_bottom: float | npt.ArrayLike | None = None,
    height: float | npt.ArrayLike | None = None,
) -> Path:
    """Write ``out_dir/frame_id.txt``: one KITTI label line with score per detection (module
    docstring). Detections of a class without a KITTI type raise ValueError. Returns the path
    (no detections: an empty file, as the devkit expects)."""
    unknown = sorted({class_names[int(k)] for k in detections.label} - set(CLASS_TO_KITTI))
    if unknown:
        raise ValueError(f"no KITTI type for class(es) {unknown}; known: {sorted(CLASS_TO_KITTI)}")
    boxes = detections_to_boxes(detections, class_names, z_bottom=z_bottom, height=height)
    lines = [
        format_label_line(box_to_label(box, CLASS_TO_KITTI[class_names[int(k)]], calib, score=float(s)))
        for box, k, s in zip(boxes, detections.label, detections.score, strict=True)
    ]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{frame_id}.txt"
    path.write_text("".join(line + "\n" for line in lines))
    return path


def read_kitti_result_file(
    path: str | Path, calib: Calibration, class_names: Sequence[str] = CLASS_NAMES
) -> FrameDetections:
    """One result file → :class:`FrameDetections` (BEV corners, class, score, centre height; no σ).
    Types are KITTI's in any case (``car`` is ``Car``, as the devkit reads them); lines of types outside
    ``class_names`` (DontCare, Tram, ...) are skipped. A line without a score, of a type KITTI does not
    define, or whose box cannot be (negative dimensions) raises :class:`DatasetError`."""
    names = list(class_names)
    corners, labels, scores, center_z = [], [], [], []
    for number, obj in enumerate(read_label_file(path), start=1):  # types in KITTI's spelling
        cls = kitti_class(obj.type)
        if cls not in names:
            continue
        if obj.score is None:
            raise DatasetError(f"{path}: line {number} has no score (result files need 16 fields)")
        try:
            box = label_to_box(obj, calib)
        except ValueError as error:  # e.g. a 2D-only line's -1 -1 -1 dimensions
            raise DatasetError(f"{path}: line {number}: {error}") from None
        corners.append(box.corners_bev())
        labels.append(names.index(cls))
        scores.append(obj.score)
        center_z.append(box.center[2])
    if not corners:
        return FrameDetections.empty()
    return FrameDetections(
        corners=np.stack(corners), label=np.array(labels), score=np.array(scores), center_z=np.array(center_z)
    )


def read_kitti_results(
    results_dir: str | Path,
    calibs: Mapping[str, Calibration] | str | Path,
    class_names: Sequence[str] = CLASS_NAMES,
) -> dict[str, FrameDetections]:
    """Every ``results_dir/*.txt`` → frame id → :class:`FrameDetections`.

    A label line is in the camera frame, so reading it back needs each frame's calibration:
    ``calibs`` maps frame ids to calibrations, or is a KITTI ``calib/`` folder. Raises
    :class:`DatasetError` for a missing folder or calibration.
    """
    folder = Path(results_dir)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: results folder not found")
    out = {}
    for path in sorted(folder.glob("*.txt")):
        frame_id = path.stem
        if isinstance(calibs, Mapping):
            if frame_id not in calibs:
                raise DatasetError(f"{path}: no calibration given for frame {frame_id!r}")
            calib = calibs[frame_id]
        else:
            calib = read_calib(Path(calibs) / f"{frame_id}.txt")
        out[frame_id] = read_kitti_result_file(path, calib, class_names)
    return out


# --------------------------------------------------------------------------------------------------
# lasernet evaluate


def add_evaluate_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``lasernet evaluate`` to a sub-command parser (handler: :func:`_cmd_evaluate`)."""
    p = subparsers.add_parser(
        "evaluate",
        help="BEV AP by range and difficulty of a model or of KITTI result files "
        "(KITTI layout, sim-val or sim-dev)",
        description=(
            "BEV average precision (rotated IoU 0.7 vehicle, 0.5 pedestrian and bike) in the front 90° (or, "
            "--region around, all around) up to 70 m, also by range (0-30, 30-50, 50-70 m) and KITTI "
            "difficulty, AP@40 and AP@11, of an ONNX model (with the calibration of its σ) or of KITTI "
            "result files (label lines with a score; they carry no σ, so no calibration)."
        ),
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--detections", metavar="DIR", help="folder of NNNNNN.txt KITTI result files")
    source.add_argument(
        "--model", metavar="MODEL.onnx", help="run this ONNX model over the frames' sweeps (σ: calibration)"
    )
    p.add_argument(
        "--data",
        required=True,
        metavar="DIR|sim-val|sim-dev",
        help="KITTI layout (root or split folder with label_2/), or sim-val, the reported split, or sim-dev, "
        "its disjoint twin for choosing checkpoints (both generated on demand)",
    )
    p.add_argument("--frames", type=int, default=None, metavar="N", help="evaluate the first N frames only")
    p.add_argument("--out", required=True, metavar="METRICS.json", help="where to write the metrics")
    p.add_argument(
        "--plots", default=None, metavar="DIR", help="also write pr_curves.png (and calibration.png)"
    )
    p.add_argument("--no-difficulty", action="store_true", help="skip the easy/moderate/hard levels")
    add_detector_options(p, scope="with --model: ")
    p.add_argument(
        "--region",
        choices=("front", "around"),
        default="front",
        help="where objects are scored: the front 90° (KITTI's view; the default) or all around (360°; "
        "sim-val and sim-dev are then cast all around; a model of the front 90° needs --surround)",
    )
    p.add_argument(
        "--labels",
        choices=("camera", "all"),
        default=None,
        help="whose view the folder's labels cover: camera 2's (real KITTI: points beyond it are ignored), "
        "or all around; default: all for a folder lasernet simulate wrote, camera for any other",
    )
    p.add_argument(
        "--kitti-results",
        default=None,
        metavar="DIR",
        help="with --model: also write the detections as KITTI result files (for the official devkit) "
        "into this new or empty folder, once every frame is scored",
    )
    p.set_defaults(handler=_cmd_evaluate)
    return p


#: Where the detections of a frame come from: KITTI result files or a model (None: the frame has none).
DetectionSource = Callable[[KittiFrame], FrameDetections | None]


def _result_file_source(results_dir: Path, class_names: Sequence[str]) -> DetectionSource:
    """Detections of a frame from a results folder (None when the frame has no file)."""
    if not results_dir.is_dir():
        raise DatasetError(f"{results_dir}: detections folder not found")

    def source(frame: KittiFrame) -> FrameDetections | None:
        path = results_dir / f"{frame.frame_id}.txt"
        return read_kitti_result_file(path, frame.calib, class_names) if path.is_file() else None

    return source


#: The files ``--plots`` writes into its folder.
PLOT_FILES = ("pr_curves.png", "calibration.png")


def _load_model(
    model_path: Path,
    *,
    flip_average: bool = False,
    postprocess_overrides: Sequence[str] = (),
    surround: bool = False,
) -> Detector:
    """The Detector of an ONNX model to evaluate (flip-averaged when asked, :mod:`service.flip`), its
    classes checked against KITTI's: loaded before any frame is generated, so a missing model, a class
    KITTI lacks or a bad --postprocess item fails at once, not after minutes of simulation."""
    # onnxruntime is needed only when a model is evaluated
    from service.detector import Detector, DetectorSettings

    settings = DetectorSettings(
        flip_average=flip_average, postprocess_overrides=tuple(postprocess_overrides), surround=surround
    )
    detector = Detector(model_path, settings=settings)
    unknown = [name for name in detector.metadata.class_names if name not in CLASS_NAMES]
    if unknown:
        raise LaserNetError(
            f"{model_path} detects {', '.join(unknown)}, which KITTI's labels do not map to; "
            f"the evaluation scores {', '.join(CLASS_NAMES)}"
        )
    return detector


def _model_source(
    detector: Detector, kitti_results: Path | None = None
) -> tuple[DetectionSource, tuple[str, ...]]:
    """Detections of a frame from ``detector`` run over its sweep (σ included), optionally also written
    as KITTI result files with the model's own box bottoms and heights; and the model's classes, in its
    order (what the evaluation scores)."""
    class_names = tuple(detector.metadata.class_names)
    # a mean-only network predicts no σ (its σ is a constant 1 m): there is nothing to calibrate
    mean_only = detector.postprocess_config.mean_only

    def source(frame: KittiFrame) -> FrameDetections:
        found = detector.detect(frame.sweep).detections
        detections = FrameDetections.from_detections(found, class_names)
        if mean_only:
            detections = dataclasses.replace(detections, sigma=None)
        if kitti_results is not None:
            heights = np.array([d.size[2] for d in found], dtype=np.float64)
            write_kitti_results(
                kitti_results,
                frame.frame_id,
                detections,
                frame.calib,
                class_names,
                z_bottom=detections.center_z - heights / 2,
                height=heights,
            )
        return detections

    return source, class_names


def check_labelled(dataset: KittiDataset, frame_ids: Sequence[str]) -> None:
    """Refuse to score ``frame_ids`` of ``dataset`` unless each has a label file (DatasetError): one
    without is read as a frame without objects, its true detections counted as false positives."""
    if not dataset.label_dir.is_dir():
        raise DatasetError(f"{dataset.label_dir}: no labels to evaluate against")
    unlabelled = dataset.unlabelled(frame_ids)
    if unlabelled:
        raise DatasetError(
            f"{dataset.label_dir}: {len(unlabelled)} of the {len(frame_ids)} frames scored have no label "
            f"file (first: {', '.join(unlabelled[:3])}); an empty file says a frame has no objects"
        )


def evaluation_data(data: str, frames: int | None, *, fov: str = "front") -> Path:
    """The KITTI-layout folder to score on: ``sim-val`` and ``sim-dev`` are generated (once, cached) on
    demand, cast over ``fov`` (``front``, or ``full``: objects labelled all around); anything else is a
    folder."""
    from model_export.data.simulator import ensure_sim_val, eval_split

    split = eval_split(data)
    if split is None:
        return Path(data)
    if Path(data).exists():
        # the generated split won, and the folder named was ignored without a word
        raise DatasetError(
            f"--data {data} names the generated {data} split, and a folder of that name is here too: give "
            f"the folder as ./{data} (or a path), or run elsewhere for the split"
        )
    return ensure_sim_val(frames=500 if frames is None else frames, split=split, fov=fov)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    if args.frames is not None and args.frames < 1:
        raise LaserNetError(f"--frames must be >= 1, got {args.frames}")
    if (args.flip_average or args.postprocess or args.surround) and args.model is None:
        flag = "--flip-average" if args.flip_average else "--surround" if args.surround else "--postprocess"
        raise LaserNetError(f"{flag} needs --model (result files are detections already)")
    if args.kitti_results is not None and args.model is None:
        raise LaserNetError("--kitti-results writes a model's detections: it needs --model")
    # Checked before any frame is scored (500 sim-val frames take minutes), not when writing.
    if Path(args.out).is_dir():
        raise LaserNetError(f"--out {args.out} is a directory; name the metrics file (e.g. metrics.json)")
    if args.plots is not None and Path(args.plots).exists() and not Path(args.plots).is_dir():
        raise LaserNetError(f"--plots {args.plots} is a file; it names a folder to write into")
    if args.kitti_results is not None:
        check_output_folder(args.kitti_results, "--kitti-results")
    out = Path(args.out)
    if args.detections is not None and out.resolve().is_relative_to(Path(args.detections).resolve()):
        # it would replace one of the result files it scores (0000xx.txt), or sit among them
        raise LaserNetError(
            f"--out {args.out} is inside --detections {args.detections}: name a file elsewhere"
        )
    # made now: a folder that cannot be made fails before the scoring, not after it (check_output_file
    # says why: "File exists: one.bin" was the mkdir's word for a folder that is a file)
    with contextlib.suppress(OSError):
        out.parent.mkdir(parents=True, exist_ok=True)
    check_output_file(out, "--out", inputs=[p for p in (args.model, args.detections) if p is not None])
    for other, flag in ((args.kitti_results, "--kitti-results"), (args.plots, "--plots")):
        # one path for two outputs: the second to be written took the first's place after the scoring
        if other is not None and Path(other).resolve() == out.resolve():
            raise LaserNetError(f"--out {args.out} is also {flag}: name the metrics file apart")
    if args.plots and out.resolve().parent == Path(args.plots).resolve() and out.name in PLOT_FILES:
        raise LaserNetError(f"--out {args.out} is a file --plots writes: name the metrics file apart")
    if args.plots is not None:  # an unwritable one failed after the scoring, the metrics unwritten
        with contextlib.suppress(OSError):
            Path(args.plots).mkdir(parents=True, exist_ok=True)
        for name in PLOT_FILES:
            check_output_file(Path(args.plots) / name, "--plots")
    detector = None
    if args.model is not None:
        detector = _load_model(
            Path(args.model),
            flip_average=args.flip_average,
            postprocess_overrides=args.postprocess,
            surround=args.surround,
        )
    around = args.region == "around"
    if around and detector is not None and detector.view == "front":  # view is "full" with --surround
        print(
            "lasernet evaluate: warning: --region around with a model of the front 90° and no --surround: "
            "the objects beyond its view count as missed",
            file=sys.stderr,
        )
    camera_labels = None if args.labels is None else args.labels == "camera"
    dataset = KittiDataset(
        evaluation_data(args.data, args.frames, fov="full" if around else "front"),
        camera_labels=camera_labels,
    )
    if out.resolve().is_relative_to(dataset.split_dir.resolve()):
        # a label file of the frames scored would be replaced by the metrics (the next run fails on it)
        raise LaserNetError(
            f"--out {args.out} is inside the data's {dataset.split_dir}: name a file elsewhere"
        )
    if around and dataset.camera_labels:
        # everything beyond camera 2's view is ignored then: "around" scored about the camera's view
        taken = "taken as" if args.labels is None else "said (--labels camera) to be"
        raise DatasetError(
            f"--region around scores all around, but the labels of {dataset.split_dir} are {taken} camera "
            "2's view only (a folder lasernet simulate did not write is read as real KITTI): everything "
            "beyond it would be ignored; for a folder labelled all around pass --labels all, else score "
            "--region front"
        )
    if around and dataset.simulated_fov == "front":
        # no point and no label beyond the front view: a surround model's detections there were all false
        raise DatasetError(
            f"--region around scores all around, but {dataset.split_dir} was simulated over the front 90° "
            "only (its meta.json: fov front); simulate it with --fov full, or score --region front"
        )
    frame_ids = dataset.frame_ids
    if args.frames is not None:
        if len(frame_ids) < args.frames:
            print(
                f"lasernet evaluate: {dataset.split_dir} has {len(frame_ids)} frame(s), fewer than "
                f"--frames {args.frames}: scoring those",
                file=sys.stderr,
            )
        frame_ids = frame_ids[: args.frames]
    if not frame_ids:
        raise DatasetError(f"{dataset.split_dir}: no frames")
    check_labelled(dataset, frame_ids)
    if args.kitti_results is None:
        return _score(args, dataset, frame_ids, out, None, detector)
    if (
        out.resolve().parent == Path(args.kitti_results).resolve()
        and out.suffix == ".txt"
        and out.stem in frame_ids
    ):
        # the folder may hold the metrics, but not as a frame's result file, moved over them at the end
        raise LaserNetError(
            f"--out {args.out} is the result file of frame {out.stem} in --kitti-results: name the metrics "
            "file apart (e.g. metrics.json)"
        )
    # Written beside the named folder and moved there whole once the metrics are: a failed or interrupted
    # run leaves none of its files (which the devkit would score as a whole run's).
    with staged_folder(args.kitti_results) as staging:
        return _score(args, dataset, frame_ids, out, staging, detector)


def _score(
    args: argparse.Namespace,
    dataset: KittiDataset,
    frame_ids: Sequence[str],
    out: Path,
    results: Path | None,
    detector: Detector | None,
) -> int:
    """Score ``frame_ids`` of ``dataset`` as ``args`` ask, with ``detector`` (--model) or the result
    files, writing KITTI result files into ``results`` (with --model), the tables to stdout and the
    metrics to ``out``."""
    config = EvalConfig(difficulty=not args.no_difficulty)  # result files: the default classes
    around = args.region == "around"
    if detector is not None:
        source, class_names = _model_source(detector, results)
        # a model's own classes, whatever their order (IoU 0.7 for vehicles, 0.5 for the others)
        config = EvalConfig.for_classes(class_names, difficulty=not args.no_difficulty)
    else:
        source = _result_file_source(Path(args.detections), config.class_names)
    if around:
        config = dataclasses.replace(config, half_fov=math.pi)
        if config.difficulty:
            # KITTI's levels need an object's box in camera 2's image: beyond its view none has one, so
            # "hard" scored the camera's objects against every false positive all around, as 360° figures
            print(
                "lasernet evaluate: --region around scores level all only: KITTI's easy/moderate/hard need "
                "an object's box in camera 2's image, which the objects beyond its view lack",
                file=sys.stderr,
            )
            config = dataclasses.replace(config, difficulty=False)
    frames_gt, frames_det, missing = [], [], 0
    progress = ProgressLine("evaluate", len(frame_ids), sys.stderr)
    try:
        for k, frame_id in enumerate(frame_ids, start=1):
            frame = dataset.load_frame(frame_id)
            detections = source(frame)
            if detections is None:
                missing += 1
                detections = FrameDetections.empty()
            frames_gt.append(GroundTruth.from_kitti_frame(frame, config.class_names))
            frames_det.append(detections)
            progress.update(k)
    finally:
        progress.close()  # a frame that fails ends a terminal's line before the error is printed
    if missing and missing == len(frame_ids):
        # a folder of other files, or the devkit's results/<name>/ whose files are in data/
        raise DatasetError(
            f"--detections {args.detections}: none of the {len(frame_ids)} frames has a result file "
            f"(<frame id>.txt, e.g. {frame_ids[0]}.txt); is it the folder that holds them (a devkit run "
            "keeps them in data/)?"
        )
    if missing:
        print(f"warning: {missing} frame(s) have no result file; scored as no detections", file=sys.stderr)
    result = evaluate(frames_gt, frames_det, config)
    payload = result.to_dict()
    payload["detections"] = str(args.model if args.model is not None else args.detections)
    payload["data"] = str(args.data)
    payload["frames_without_results"] = missing
    payload["flip_average"] = bool(args.flip_average)
    payload["surround"] = bool(args.surround)
    payload["region"] = args.region
    payload["labels"] = "camera" if dataset.camera_labels else "all"
    payload["postprocess_overrides"] = list(args.postprocess)
    print(format_table(result, metric="ap40"))
    print()
    print(format_table(result, metric="ap11"))
    if config.difficulty:
        for level in ("easy", "moderate", "hard"):
            print()
            print(format_table(result, metric="ap40", level=level))
    print()
    print(format_calibration(result))
    print()
    print(format_operating_points(result))
    if args.plots:
        plots = Path(args.plots)
        plot_pr_curves(result, plots / PLOT_FILES[0])
        if any(c.num_boxes for c in result.calibration.values()):
            plot_calibration(result, plots / PLOT_FILES[1])
        else:  # an earlier run's plot would sit beside metrics that have no calibration
            (plots / PLOT_FILES[1]).unlink(missing_ok=True)
    # last, and whole or not at all: a metrics file is there only when every output was written
    with replacing(out) as temporary:
        temporary.write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    print(f"wrote {out}")
    return 0
