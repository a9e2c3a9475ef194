"""Surround detection: how well a model of the front 90° sees each quarter of a 360° sweep, and at what cost.

On the first ``--frames`` frames of a simulated 360° split (``sim-val`` or ``sim-dev`` cast all around,
``lasernet simulate --fov full``: objects in every quarter, labelled wherever they have points), per model
(``--model``, repeatable; default the shipped 8-bit file) three ways of running it:

- ``plain``: the model's own view, the front range image (azimuth [−45°, +45°)); the other quarters get no
  box, so "all around" shows what a 360° user misses;
- ``surround``: ``DetectorSettings(surround=True)`` (:mod:`service.surround`): the sweep turned to face each
  quarter, one batch of four images, each quarter's boxes turned back;
- ``one 360° image``: the same network on the full 2048-column range image (a copy of the model file whose
  metadata says ``fov: full``; the network is convolutional along the width), whose azimuth channel then
  holds values it never saw in training.

Scored as ``lasernet evaluate`` scores (BEV AP@40, vehicles at IoU 0.7, pedestrians and bikes at 0.5, no
difficulty levels, 0–70 m): per quarter (front, left, back, right: boxes and ground truth turned to face it,
the region the front's ±45°), and all around (the region 360°). Then the time per sweep of plain and surround
detection, taking turns (``--repeats`` each), on a real KITTI sweep (``--sweep``) and on the first simulated
360° frame: the medians of the total, the network and the post-processing.

Usage: ``python benchmarks/surround.py [--model models/lasernet.onnx ...] [--split sim-val] [--frames 200]
[--repeats 15] [--sweep ../shared/data/kitti/training/velodyne/000000.bin]``
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import check_models, count, frames_header

ROOT = Path(__file__).resolve().parents[1]
QUARTER_NAMES = ("front", "left", "back", "right")
METHODS = ("plain", "surround", "one 360° image")


def full_image_copy(model: Path, folder: Path) -> Path:
    """A copy of ``model`` whose metadata declares the 360° range image (``fov: full``, the sensor's 2048
    columns): the same graph, run on the full sweep."""
    import onnx

    from service.sensor import default_sensor_model

    graph = onnx.load(str(model))
    for prop in graph.metadata_props:
        if prop.key == "lasernet.image":
            image = json.loads(prop.value)
            prop.value = json.dumps({**image, "fov": "full", "width": default_sensor_model().columns_360})
    path = folder / f"{model.stem}-360.onnx"
    path.write_bytes(graph.SerializeToString())
    return path


def frame_detections(detections, classes: Sequence[str], quarter_turns: int = 0):
    """:class:`FrameDetections` of a Detector's boxes (as ``lasernet evaluate`` makes them), turned by
    ``quarter_turns``."""
    import dataclasses

    from model_export.evaluation import FrameDetections
    from service.surround import turn_corners

    found = FrameDetections.from_detections(detections, classes)
    return dataclasses.replace(found, corners=turn_corners(found.corners, quarter_turns))


def score(frames, detectors: dict[str, object], classes: Sequence[str]) -> dict[tuple[str, str], object]:
    """(method, region) → EvalResult, region a quarter's name or "all around"."""
    from model_export.evaluation import EvalConfig, GroundTruth, evaluate

    quarter = EvalConfig.for_classes(classes, difficulty=False)
    around = EvalConfig.for_classes(classes, difficulty=False, half_fov=math.pi)
    truth = [GroundTruth.from_kitti_frame(frame, classes) for frame in frames]
    results = {}
    for method, detector in detectors.items():
        found = [detector.detect(frame.sweep).detections for frame in frames]
        for k, name in enumerate(QUARTER_NAMES):
            # turned by −k quarters, quarter k faces forward
            gts = [gt.turned(-k) for gt in truth]
            dets = [frame_detections(d, classes, -k) for d in found]
            results[(method, name)] = evaluate(gts, dets, quarter)
        results[(method, "all around")] = evaluate(
            [gt.turned(0) for gt in truth], [frame_detections(d, classes) for d in found], around
        )
    return results


def accuracy_table(results, classes: Sequence[str]) -> str:
    header = "| method | region | " + " | ".join(f"{c} AP@40 (objects)" for c in classes) + " |"
    lines = [header, "|" + "---|" * (2 + len(classes))]
    for method in METHODS:
        for region in (*QUARTER_NAMES, "all around"):
            if (method, region) not in results:
                continue
            result = results[(method, region)]
            cells = []
            for c in classes:
                r = result.get(c)
                cells.append("–" if r.num_gt == 0 else f"{100 * r.ap40:.2f} ({r.num_gt})")
            lines.append(f"| {method} | {region} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def timing_table(detectors: dict[str, object], sweeps: dict[str, object], repeats: int) -> str:
    """Plain and surround detection taking turns on each sweep: median total, network and post-processing."""
    lines = [
        "| sweep | method | total ms | network ms | post-processing ms | boxes |",
        "|---|---|---|---|---|---|",
    ]
    for sweep_name, sweep in sweeps.items():
        samples: dict[str, list] = {name: [] for name in detectors}
        for detector in detectors.values():
            detector.detect(sweep)  # warm-up
        for _ in range(repeats):
            for name, detector in detectors.items():
                samples[name].append(detector.detect(sweep))
        for name, runs in samples.items():
            median = {
                field: statistics.median(getattr(r.timings, field) for r in runs)
                for field in ("total", "network", "postprocess")
            }
            lines.append(
                f"| {sweep_name} | {name} | {median['total']:.1f} | {median['network']:.1f} | "
                f"{median['postprocess']:.1f} | {len(runs[-1].detections)} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, action="append", help="an ONNX model (repeatable)")
    parser.add_argument("--split", choices=("sim-val", "sim-dev"), default="sim-val")
    parser.add_argument("--frames", type=count, default=200, help="the first N frames (default 200)")
    parser.add_argument("--repeats", type=count, default=15, help="timed detections per method (default 15)")
    parser.add_argument("--sweep", type=Path, default=None, help="a real sweep to time (a KITTI .bin)")
    args = parser.parse_args(argv)
    models = args.model or [ROOT / "models" / "lasernet.onnx"]
    if args.sweep is not None and not args.sweep.is_file():
        parser.error(f"{args.sweep} is not a file")
    check_models(parser, models)  # before the frames are cast

    from model_export.data.kitti import KittiDataset
    from model_export.data.simulator import SIM_DEV, SIM_VAL, ensure_sim_val
    from service.detector import Detector, DetectorSettings
    from service.sweep import read_sweep

    split = SIM_VAL if args.split == "sim-val" else SIM_DEV
    dataset = KittiDataset(ensure_sim_val(frames=args.frames, split=split, fov="full"))
    frames = [dataset.load_frame(i) for i in dataset.frame_ids[: args.frames]]
    print(frames_header("Surround detection", len(frames), f"{args.split} cast all around (fov full)") + "\n")
    with tempfile.TemporaryDirectory() as tmp:
        for model in models:
            plain = Detector(model)
            classes = tuple(plain.metadata.class_names)
            detectors = {
                "plain": plain,
                "surround": Detector(model, settings=DetectorSettings(surround=True)),
                "one 360° image": Detector(full_image_copy(model, Path(tmp))),
            }
            print(f"### {model.name} ({plain.metadata.model_name} {plain.metadata.model_version})\n")
            print(accuracy_table(score(frames, detectors, classes), classes) + "\n")
            sweeps = {"simulated 360° frame 0": frames[0].sweep}
            if args.sweep is not None:
                sweeps = {args.sweep.name: read_sweep(args.sweep), **sweeps}
            timed = {name: detectors[name] for name in ("plain", "surround")}
            print(timing_table(timed, sweeps, args.repeats) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
