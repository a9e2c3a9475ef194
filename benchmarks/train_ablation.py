"""Training-side ablation (the rows of the paper's Table 3 that need a network trained another way).

Each variant is a `lasernet train` run of the same config with the variant's switches: mean-only (one
component, no σ), unimodal on an image of uniformly spaced rows (as many as the sensor has lasers, 64, instead
of one row per laser), unimodal without mean shift in the loss and at inference, unimodal, multimodal (the
config's own components); every variant but the uniform one on one row per laser, whatever ``--config`` says.
On a CPU budget they do not start from scratch: with ``--trunk CHECKPOINT`` every variant starts from that
checkpoint's trunk and a fresh prediction layer (``init_trunk_from``), and trains the same ``--steps`` on the
same data; ``--set freeze_trunk=true`` trains the prediction layer alone (no backward pass through the trunk,
so a step is cheaper). Every variant then trains with the loss of the trunk's own run (its checkpoint's
``train_config`` ``[loss]``: class weights, corner symmetry, ...), so the rows differ from the trunk only by
their switches; ``--set loss.KEY=...`` still wins, and ``--config-loss`` takes ``--config``'s loss instead. A
run already there resumes with its own loss. That is not the paper's protocol (each row trained from scratch
for 300k steps): the trunk was trained with the checkpoint's own loss, which favours that variant, and on its
own image (laser rows), which handicaps the uniform one; the table's header says how the runs started.

Then every variant is exported to ONNX (fp32) and scored on the first ``--frames`` frames of
``--data`` (BEV AP, front 90°, 0–70 m, ``lasernet evaluate``'s rules) with the paper's ablation NMS
(fixed IoU 0.1, hard) and with adaptive soft NMS, mean shift at inference as in the variant's
training, without the runtime's bounds on candidates and detections (which only the row without mean shift
reached). One network run per frame and variant; the two NMS settings share it.

Runs go to ``--out/VARIANT`` (``train.log``, ``metrics.csv``, checkpoints, ``model.onnx``); a run that
exists is resumed up to ``--steps`` (a run already there is only scored), so the script can be stopped
and rerun, and ``--steps`` raised later. ``--jobs`` runs train side by side (``threads`` split among
them).

Usage: ``python benchmarks/train_ablation.py --config configs/shipped-cpu.toml --trunk CKPT --steps N
--out DIR [--jobs 2] [--variants a,b] [--frames 500] [--data sim-val] [--config-loss] [--set KEY=VALUE ...]``
"""

from __future__ import annotations

import argparse
import csv
import datetime
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, labelled_dataset

from model_export.checkpoint import load_checkpoint
from model_export.data.kitti import KittiDataset
from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth, evaluate, in_region
from model_export.export import export_onnx
from model_export.train_cli import add_override_argument
from model_export.train_config import ConfigError, format_override, load_train_config
from service.boxes import corners_to_boxes, rotated_iou_bev_paired, wrap_angle
from service.detector import Detector
from service.postprocess import NmsMode

UNIMODAL = "network.components_per_class=[1, 1, 1]"


@dataclass(frozen=True)
class Variant:
    """One trained row: its name, the table's cells, its overrides, and the paper's vehicle AP@0.7
    (ATG4D, Table 3, fixed 0.1 hard NMS)."""

    name: str
    distribution: str
    mean_shift: bool
    overrides: tuple[str, ...]
    paper: float
    spacing: str = "laser"


VARIANTS = (
    Variant("mean-only", "Mean-only", True, (UNIMODAL, "network.predict_sigma=false"), 77.05),
    # as many uniform rows as the sensor has lasers, so the image keeps its size (the export reads data.rows;
    # :func:`spacing_overrides` sets it)
    Variant("unimodal-uniform", "Unimodal", True, (UNIMODAL,), 79.14, spacing="uniform"),
    Variant("unimodal-no-ms", "Unimodal", False, (UNIMODAL, "loss.mean_shift=false"), 80.22),
    Variant("unimodal", "Unimodal", True, (UNIMODAL,), 80.92),
    Variant("multimodal", "Multimodal", True, (), 81.80),
)
NMS = (("0.1 hard", NmsMode.FIXED), ("adaptive soft", NmsMode.ADAPTIVE_SOFT))


class _Progress:
    """One status line on stderr: rewritten in place on a terminal; in a log file, a line a minute."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = -math.inf
        self.text = ""

    def show(self, text: str) -> None:
        self.text = text
        if self.tty:
            print(f"\r{text}".ljust(100), end="", file=sys.stderr, flush=True)
        elif time.monotonic() - self.last >= 60.0:
            self.last = time.monotonic()
            print(text, file=sys.stderr, flush=True)

    def done(self) -> None:
        print("" if self.tty else self.text, file=sys.stderr, flush=True)
        self.last = -math.inf


def _step(run: Path) -> int:
    """The last step ``run/metrics.csv`` logged (0: none yet)."""
    try:
        with (run / "metrics.csv").open(newline="", encoding="utf-8") as handle:
            steps = [int(row["step"]) for row in csv.DictReader(handle) if row["phase"] == "train"]
    except (OSError, ValueError, KeyError):
        return 0
    return max(steps, default=0)


def _checkpoint_step(run: Path) -> int:
    last = run / "last.pt"
    return load_checkpoint(last)[1].step if last.is_file() else 0


def loss_overrides_of(checkpoint: Path) -> list[str]:
    """``--set`` overrides that give a run the loss of the run that wrote ``checkpoint``: every key of
    its ``train_config`` ``[loss]`` (keys it left unset, such as no class weights, are not written by a
    config, so they keep the config's value). Empty for a checkpoint without one."""
    loss = load_checkpoint(checkpoint)[1].extra.get("train_config", {}).get("loss", {})
    return [format_override(f"loss.{key}", value) for key, value in loss.items()]


def spacing_overrides(variant: Variant, lasers: int) -> tuple[str, ...]:
    """The rows of the variant's image, whatever ``--config`` says: one per laser, or for the uniform
    variant ``lasers`` uniformly spaced ones (a config of uniform rows made every row uniform, the table
    still saying "laser")."""
    return (f"data.rows={lasers}",) if variant.spacing == "uniform" else ("data.rows=none",)


def _train_command(args: argparse.Namespace, variant: Variant, threads: int) -> list[str]:
    run = args.out / variant.name
    command = [
        sys.executable,
        "-m",
        "service.cli",
        "train",
        "--out",
        str(run),
        "--iterations",
        str(args.steps),
    ]
    command += ["--no-progress"]
    if args.config is not None:
        command += ["--config", str(args.config)]
    loss = args.loss
    if (run / "last.pt").is_file():
        command.append("--resume")
        # the run's own loss, whatever the trunk's or --config's: a resume must keep it (a run made before
        # the trunk's loss was the default trained with --config's)
        loss = loss_overrides_of(run / "last.pt")
    # no validation (the variants are scored after training), so none of its extras either: a config's
    # validation.mirror would only warn that it scores nothing
    quiet = ["validation.every=0", "validation.mirror=false", "validation.sides=false"]
    overrides = [
        f"threads={threads}",
        *quiet,
        *loss,
        *args.overrides,
        *variant.overrides,
        *spacing_overrides(variant, args.lasers),
    ]
    if args.trunk is not None:
        overrides.append(f"init_trunk_from={str(args.trunk.resolve())!r}")
    for item in overrides:
        command += ["--set", item]
    return command


def train_all(args: argparse.Namespace, variants: list[Variant]) -> None:
    """Train (or resume) every variant not yet at ``--steps``, ``--jobs`` at a time, with a progress line."""
    todo = [v for v in variants if _checkpoint_step(args.out / v.name) < args.steps]
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    running: dict[str, tuple[subprocess.Popen, object]] = {}
    started = time.monotonic()
    progress = _Progress()
    while todo or running:
        while todo and len(running) < args.jobs:
            variant = todo.pop(0)
            run = args.out / variant.name
            run.mkdir(parents=True, exist_ok=True)
            log = (run / "train.log").open("a", encoding="utf-8")
            command = _train_command(args, variant, threads)
            log.write(f"$ {' '.join(command)}\n")
            log.flush()
            running[variant.name] = (subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT), log)
        time.sleep(5.0)
        for name, (proc, log) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[name]
            if proc.returncode != 0:
                for other, _ in running.values():
                    other.terminate()
                raise SystemExit(
                    f"{name}: training failed (exit {proc.returncode}); see {args.out / name}/train.log"
                )
        minutes = (time.monotonic() - started) / 60
        state = ", ".join(f"{name} {_step(args.out / name)}/{args.steps}" for name in running)
        progress.show(f"{minutes:6.1f} min  {state}")
    progress.done()


@dataclass(frozen=True)
class BoxErrors:
    """How the boxes of one class's matched objects err: each ground-truth object of the evaluation
    region is matched to the best-scoring detection whose centre lies within ``MATCH_RADIUS``.

    matched / objects: counts. length / width: median ratio predicted ÷ true. heading_pi /
    heading_2pi: median heading error in degrees, modulo 180° (what BEV IoU sees) and modulo 360°
    (front and back told apart). iou: median BEV IoU of the matched detection with its object (what
    AP's threshold, 0.7 for vehicles, is held against)."""

    matched: int
    objects: int
    length: float
    width: float
    heading_pi: float
    heading_2pi: float
    iou: float


MATCH_RADIUS = 1.5  # metres


@dataclass(frozen=True)
class MatchedObject:
    """One ground-truth object of the evaluation region and the detection matched to it: the
    best-scoring detection of its class whose centre lies within ``MATCH_RADIUS``.

    frame: the index of its frame in the lists given. obj: its index in that frame's ground truth.
    detection: the matched detection's index in the frame's detections, −1 when none. rank: the
    detection's place (1 = first) among the frame's detections of the class by score. length / width:
    ratios detected ÷ true. centre: the centres' distance (m). heading: the heading error in degrees,
    in [0, 180] (modulo 360°). iou: their BEV IoU. All NaN (rank 0) when nothing was matched.
    """

    frame: int
    obj: int
    detection: int
    rank: int
    length: float
    width: float
    centre: float
    heading: float
    iou: float


def matched_objects(
    gts: list[GroundTruth], dets: list[FrameDetections], config: EvalConfig, class_index: int
) -> list[MatchedObject]:
    """Every object of class ``class_index`` in the region, in frame order, with its match
    (``gts[i]`` with ``dets[i]``; ignored objects are left out)."""
    found = []
    nan = math.nan
    for f, (gt, det) in enumerate(zip(gts, dets, strict=True)):
        keep = np.flatnonzero((gt.label == class_index) & ~gt.ignored)
        if not keep.size:
            continue
        centre, size, heading = corners_to_boxes(gt.corners[keep])
        own = np.flatnonzero(det.label == class_index)
        d_centre, d_size, d_heading = corners_to_boxes(det.corners[own])
        score = det.score[own]
        for g in np.flatnonzero(in_region(centre, config)):
            near = np.flatnonzero(np.hypot(*(d_centre - centre[g]).T) < MATCH_RADIUS)
            if near.size == 0:
                found.append(MatchedObject(f, int(keep[g]), -1, 0, nan, nan, nan, nan, nan))
                continue
            best = near[np.argmax(score[near])]
            error = abs(float(wrap_angle(d_heading[best] - heading[g])))  # in [0, π]
            found.append(
                MatchedObject(
                    frame=f,
                    obj=int(keep[g]),
                    detection=int(own[best]),
                    rank=int((score > score[best]).sum()) + 1,
                    length=float(d_size[best, 0] / size[g, 0]),
                    width=float(d_size[best, 1] / size[g, 1]),
                    centre=float(np.hypot(*(d_centre[best] - centre[g]))),
                    heading=math.degrees(error),
                    iou=float(rotated_iou_bev_paired(det.corners[own[best]], gt.corners[keep[g]])),
                )
            )
    return found


def box_errors(
    gts: list[GroundTruth], dets: list[FrameDetections], config: EvalConfig, class_index: int
) -> BoxErrors:
    """:class:`BoxErrors` of class ``class_index`` over frames (``gts[i]`` with ``dets[i]``)."""
    return summarize(matched_objects(gts, dets, config, class_index))


def summarize(objects: list[MatchedObject]) -> BoxErrors:
    """The :class:`BoxErrors` of one class's :func:`matched_objects`."""
    matched = [m for m in objects if m.detection >= 0]

    def median(values: list[float]) -> float:
        return float(np.median(values)) if values else math.nan

    return BoxErrors(
        matched=len(matched),
        objects=len(objects),
        length=median([m.length for m in matched]),
        width=median([m.width for m in matched]),
        heading_pi=median([min(m.heading, 180.0 - m.heading) for m in matched]),
        heading_2pi=median([m.heading for m in matched]),
        iou=median([m.iou for m in matched]),
    )


def score(
    args: argparse.Namespace, variants: list[Variant], dataset: KittiDataset, frame_ids: list[str]
) -> list[tuple[Variant, int, list, BoxErrors, bool]]:
    """Export each variant's ``last.pt``, score it with each :data:`NMS` setting on ``frame_ids`` of
    ``dataset``, and measure the box errors of the first class (vehicles) with the last setting."""
    frames = [dataset.load_frame(frame_id) for frame_id in frame_ids]
    table = []
    progress = _Progress()
    for variant in variants:
        run = args.out / variant.name
        step = _checkpoint_step(run)
        export_onnx(
            run / "last.pt",
            run / "model.onnx",
            model_name=f"lasernet-ablation-{variant.name}",
            model_version=f"step-{step}",
        )
        detector = Detector(run / "model.onnx")
        base = detector.postprocess_config
        config = EvalConfig.for_classes(base.class_names, difficulty=False)
        # A network without σ (mean-only) is scored by its class probability with fixed NMS (the export's
        # PostprocessConfig.mean_only): its adaptive-NMS column is not measured. Unbounded: without mean
        # shift every foreground pixel is a candidate, and the runtime's 100 per class into NMS (which no
        # clustered row reaches) dropped a fifth of that row's matches.
        settings = [
            replace(
                base,
                mean_shift=variant.mean_shift,
                nms=NmsMode.FIXED if base.mean_only else mode,
                fixed_iou_threshold=0.1,
                max_candidates=None,
                max_detections=None,
            )
            for _, mode in NMS
        ]
        gts = [GroundTruth.from_kitti_frame(frame, config.class_names) for frame in frames]
        dets: list[list[FrameDetections]] = [[] for _ in settings]
        for k, frame in enumerate(frames, start=1):
            image, outputs = detector.network_outputs(frame.sweep)
            for s, setting in enumerate(settings):
                found = detector.detections_from_outputs(outputs, image, frame.sweep, config=setting)
                dets[s].append(FrameDetections.from_detections(found, config.class_names))
            progress.show(f"{variant.name}: {k}/{len(frames)} frames")
        progress.done()
        errors = box_errors(gts, dets[-1], config, 0)
        table.append((variant, step, [evaluate(gts, d, config) for d in dets], errors, base.mean_only))
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=None, help="the training config all variants share")
    parser.add_argument("--trunk", type=Path, default=None, help="start every variant from this trunk")
    parser.add_argument("--steps", type=count, required=True, help="training steps per variant")
    parser.add_argument("--out", type=Path, required=True, help="folder of the variants' runs")
    parser.add_argument("--jobs", type=count, default=1, help="variants trained side by side (default 1)")
    parser.add_argument(
        "--variants",
        default=",".join(v.name for v in VARIANTS),
        help="comma-separated subset of the variants",
    )
    parser.add_argument("--data", default="sim-val", help="KITTI-layout folder, or sim-val (default)")
    parser.add_argument("--frames", type=count, default=500, help="frames to score (default 500)")
    parser.add_argument(
        "--config-loss",
        action="store_true",
        help="train with --config's loss, not the loss of the run that trained --trunk",
    )
    add_override_argument(parser)  # for every variant, e.g. --set precision=fp32
    args = parser.parse_args(argv)
    known = {v.name: v for v in VARIANTS}
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        parser.error(f"unknown variant {unknown[0] if unknown else '(none)'}; known: {', '.join(known)}")
    if args.trunk is not None and not args.trunk.is_file():
        parser.error(f"--trunk {args.trunk} not found")
    variants = [known[n] for n in names]
    args.loss = []
    if args.trunk is not None and not args.config_loss:
        try:
            args.loss = loss_overrides_of(args.trunk)
        except ValueError as exc:  # not a LaserNet checkpoint
            parser.error(f"--trunk: {exc}")
        shown = ", ".join(item.removeprefix("loss.") for item in args.loss) or "none recorded"
        print(f"loss of the trunk's run: {shown}", file=sys.stderr)

    from model_export.dataset import image_spec

    # as each variant's run reads it: with the trunk, whose absence --set freeze_trunk=true refuses
    trunk = [] if args.trunk is None else [f"init_trunk_from={str(args.trunk.resolve())!r}"]
    try:
        shared = load_train_config(args.config, [*args.overrides, *trunk])
    except ConfigError as exc:
        parser.error(str(exc))
    args.lasers = image_spec(shared.data, shared.network.class_names).sensor.num_lasers
    # the data checked before hours of training (a folder without labels scored every detection false)
    dataset, frame_ids = labelled_dataset(parser, args.data, args.frames)
    train_all(args, variants)
    table = score(args, variants, dataset, frame_ids)

    now = datetime.datetime.now(datetime.UTC)
    print(f"# training-side ablation — {platform.node()}, {cpu_name()}, {now:%Y-%m-%d %H:%M} UTC")
    saved = load_train_config(args.out / variants[0].name / "config.toml")
    how = "frozen" if saved.freeze_trunk else "fine-tuned"
    if saved.init_trunk_from is not None:
        start = f"trunk of {Path(saved.init_trunk_from).name} ({how}), fresh prediction layer"
    elif saved.init_weights_from is not None:
        start = f"every weight of {Path(saved.init_weights_from).name} (trunk {how})"
    else:
        start = "from scratch"
    print(
        f"config {args.config}, {start}, lr {saved.optim.lr:g}, data seed {saved.data.seed}, "
        f"loss {'of --config' if args.config_loss or args.trunk is None else 'of the trunk run'} (class "
        f"weights {saved.loss.class_weights}, corner symmetry {saved.loss.corner_symmetry}), "
        f"overrides {args.overrides or 'none'}; data {args.data}, {args.frames} frames; "
        "BEV AP@40 (AP@11) 0–70 m, front 90°\n"
    )
    classes = table[0][2][0].config.class_names
    heads = [f"{classes[0]} {nms}" for nms, _ in NMS] + [f"{c} adaptive soft" for c in classes[1:]]
    print(
        "| variant | predicted distribution | image spacing | mean shift | steps | "
        + " | ".join(heads)
        + " | paper vehicle (0.1 hard) |"
    )
    print("|---|---|---|---|---|" + "---|" * len(heads) + "---|")

    def cell(result, name: str) -> str:
        m = result.get(name)
        return "—" if m.num_gt == 0 else f"{100 * m.ap40:.2f} ({100 * m.ap11:.2f})"

    for variant, step, results, _, sigma_free in table:
        cells = [cell(r, classes[0]) for r in results] + [cell(results[-1], c) for c in classes[1:]]
        if sigma_free:  # fixed NMS for every class: the adaptive columns hold the fixed NMS's figures
            cells[len(NMS) - 1] = "— (no σ)"
            cells[len(NMS) :] = [f"{c} (fixed)" for c in cells[len(NMS) :]]
        ms = "yes" if variant.mean_shift else "no"
        rows = load_train_config(args.out / variant.name / "config.toml").data.rows
        spacing = "laser" if rows is None else f"uniform ({rows})"  # what the run trained on
        print(
            f"| {variant.name} | {variant.distribution} | {spacing} | {ms} | {step} | "
            + " | ".join(cells)
            + f" | {variant.paper:.2f} |"
        )
    print(
        f"\n{classes[0]} boxes ({NMS[-1][0]} NMS; fixed for a network without σ): each object of the region "
        "matched to the best-scoring "
        f"detection within {MATCH_RADIUS:g} m of its centre; medians\n"
    )
    print("| variant | matched | length ÷ true | width ÷ true | heading error mod 180° | mod 360° |")
    print("|---|---|---|---|---|---|")

    def value(x: float, unit: str = "") -> str:
        return "—" if math.isnan(x) else f"{x:.2f}" if not unit else f"{x:.1f}{unit}"

    for variant, _, _, e, _ in table:
        print(
            f"| {variant.name} | {e.matched} of {e.objects} | {value(e.length)} | {value(e.width)} "
            f"| {value(e.heading_pi, '°')} | {value(e.heading_2pi, '°')} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
