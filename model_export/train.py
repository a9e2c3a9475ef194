"""The LaserNet training loop (paper §3.5, §4): single process or distributed (``torchrun``).

One step: a batch per process (:mod:`model_export.dataset`), the network's raw outputs (under bf16
autocast when asked; the outputs are cast back to fp32 so that the loss, its exp/log and the mean
shift run in fp32), :class:`model_export.loss.LaserNetLoss`, Adam, then the StepLR decay (lr × decay
every ``decay_every`` steps; the paper: 0.002, × 0.99 every 150).

Distributed: started by ``torchrun`` (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` in the environment) the
loop joins a process group (gloo on CPU, NCCL on CUDA) and wraps the network in DistributedDataParallel,
so every process applies the same averaged gradients to the same weights; each process reads its own
frames (rank-dependent sample positions, :mod:`model_export.dataset`). BatchNorm statistics are per
process (plain BN, as DDP's default); DDP broadcasts rank 0's buffers at every forward. Only rank 0
writes the CSV and checkpoints; the logged losses are the mean over the processes. Validation is shared:
each rank scores its share of the frames with rank 0's weights and BatchNorm statistics (the model rank 0
checkpoints), and rank 0 gathers the detections and computes the AP of the whole set, so that no rank
waits for one validating alone (:func:`validate`).

The run folder ``out``: ``config.toml`` (the effective config), ``metrics.csv`` (one ``train`` row every
``log_every`` steps: step, lr of that step, the loss parts averaged over the interval, seconds spent
waiting for data and computing, it/s; a ``val`` row with AP@40 per class at every validation, and what it
was measured on: ``val_split``, the split's folder name such as ``sim-val-v2``, and ``val_frames``),
``last.pt`` and ``step_N.pt`` checkpoints every ``checkpoint_every`` steps (``last.pt`` alone with
``step_checkpoints = false``; :func:`model_export.checkpoint.save_checkpoint`, with the optimizer, the
scheduler and the torch RNG state in ``extra``), and ``tb/`` when TensorBoard is
installed. ``resume=True`` continues from ``out/last.pt`` exactly: the same weights, optimizer and
scheduler state, and the data stream from the next batch (it is keyed by sample position), so 2 + 2
steps give the weights of 4.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import nullcontext, suppress
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from model_export.checkpoint import CheckpointState, load_checkpoint, save_checkpoint
from model_export.data.kitti import KittiDataset
from model_export.data.simulator import SIMULATOR_VERSION, ensure_sim_val, eval_split, stats_identity
from model_export.dataset import (
    Batch,
    ImageSpec,
    flip_corner_planes,
    flip_image,
    image_spec,
    make_loader,
    next_batch,
)
from model_export.evaluation import EvalConfig, EvalResult, FrameDetections, GroundTruth, evaluate
from model_export.export import default_postprocess
from model_export.files import replacing
from model_export.loss import LaserNetLoss, LossParts
from model_export.network import LaserNet, LaserNetRawOutputs
from model_export.train_config import (
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    config_to_toml,
    data_stream,
)
from service.errors import LaserNetError
from service.postprocess import PostprocessConfig, postprocess
from service.range_image import build_range_image

__all__ = [
    "DistContext",
    "TrainError",
    "TrainResult",
    "ValidationSet",
    "bf16_is_native",
    "detect_frames",
    "dist_context",
    "load_side_validation_set",
    "load_validation_set",
    "parameter_digest",
    "share_buffers",
    "train",
    "validate",
]

LOSS_PARTS = LossParts._fields
# consistency (since 2026-12-23) is written last, so that older files keep their columns where they were
_TRAIN_PARTS = tuple(p for p in LOSS_PARTS if p != "consistency")
METRIC_FIELDS = ("step", "phase", "lr", *_TRAIN_PARTS, "data_s", "compute_s", "it_per_s", "elapsed_s")
#: what a validation row was measured on: the split's folder name (``sim-val-v2``) and its first N frames
VALIDATION_FIELDS = ("val_split", "val_frames")
# Settings a resumed run must share with the run it continues (the rest may change: more iterations,
# other logging, another device or precision).
RESUME_KEYS = ("network", "loss", "data", "augment", "optim", "batch_size", "seed", "freeze_trunk")


#: Box corners beyond this (metres, a thousand kilometres; no LiDAR sees a hundredth of it) mean the
#: network diverged: the mean shift takes no centre beyond 2**31 of its bins.
DIVERGED_M = 1e6
#: how long a distributed process waits after destroy_process_group for gloo's worker threads (:func:`train`)
_GLOO_DRAIN_S = 0.2


class TrainError(LaserNetError):
    """A run that cannot start or continue (a run folder in the way, a diverged loss, …)."""


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly one-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def dist_context(environ: dict[str, str] | None = None) -> DistContext:
    """The context torchrun sets in the environment (one process when it is not set)."""
    env = os.environ if environ is None else environ
    world = int(env.get("WORLD_SIZE", "1"))
    return DistContext(
        rank=int(env.get("RANK", "0")), world_size=world, local_rank=int(env.get("LOCAL_RANK", "0"))
    )


@dataclass(frozen=True, eq=False)
class TrainResult:
    """What a finished run leaves in memory: the trained network (unwrapped), the last step, the run
    folder and the mean loss parts of the last logging interval (empty when no step ran)."""

    model: LaserNet
    step: int
    out: Path
    last_losses: dict[str, float]
    #: why the run ended before ``iterations``: "time limit", or the signal's name ("SIGINT",
    #: "SIGTERM"); None when it ran to its end
    stopped: str | None = None


def parameter_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the parameters' bytes in state-dict order (equal weights ⇔ equal digests)."""
    import hashlib

    digest = hashlib.sha256()
    for name, tensor in model.named_parameters():
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------ validation


@dataclass(frozen=True, eq=False)
class ValidationSet:
    """Validation frames prepared once: images float32[5, H, W] and their ground truth, and the name of the
    split they are the first frames of (its folder's name, which carries the simulator version).

    A rank's share of a distributed run's set holds some of the images: ``positions`` gives each image's
    place in the whole set (empty: 0, 1, …, the whole set) and ``size`` the whole set's image count (0: as
    many as ``images``), so that the shares gathered on rank 0 score as the whole set would.
    """

    images: tuple[np.ndarray, ...]
    ground_truth: tuple[GroundTruth, ...]
    name: str
    positions: tuple[int, ...] = ()
    size: int = 0

    def __post_init__(self) -> None:
        if len(self.images) != len(self.ground_truth):
            raise ValueError(f"{len(self.images)} images but {len(self.ground_truth)} ground truths")
        if not self.positions:
            object.__setattr__(self, "positions", tuple(range(len(self.images))))
        if len(self.positions) != len(self.images):
            raise ValueError(f"{len(self.images)} images but {len(self.positions)} positions")
        if not self.size:
            object.__setattr__(self, "size", len(self.images))


def _shard_frames(count: int, shard: tuple[int, int]) -> range:
    """The frame indices of ``shard`` = (rank, world size) among ``count``: rank, rank + world, …"""
    rank, world = shard
    if not 0 <= rank < world:
        raise ValueError(f"shard must be (rank, world size) with 0 <= rank < world size, got {shard}")
    return range(rank, count, world)


def load_validation_set(
    spec: ImageSpec,
    frames: int,
    split: str = "sim-val",
    *,
    progress: bool = False,
    shard: tuple[int, int] = (0, 1),
) -> ValidationSet:
    """The first ``frames`` frames of the evaluation split ``split`` (``sim-val`` or ``sim-dev``; generated
    under ``$LASERNET_CACHE_DIR`` when missing, with a progress line on stderr when ``progress``) as images
    of ``spec``'s layout.

    The splits are simulated with the default sensor; their images are built with ``spec.sensor``.
    ``shard`` = (rank, world size): only the frames rank, rank + world size, … (a distributed run's share).
    Two processes must not simulate the same missing split at once: let one load it first.
    """
    which = eval_split(split)
    if which is None:
        raise ValueError(f"unknown evaluation split {split!r}")
    folder = ensure_sim_val(frames=frames, fov=spec.range_config.fov, progress=progress, split=which)
    dataset = KittiDataset(folder)
    images, truth = [], []
    indices = _shard_frames(len(dataset), shard)
    for index in indices:
        frame = dataset[index]
        images.append(build_range_image(frame.sweep, spec.sensor, spec.range_config).image)
        truth.append(GroundTruth.from_kitti_frame(frame, spec.class_names))
    return ValidationSet(tuple(images), tuple(truth), which.folder_name, tuple(indices), len(dataset))


def load_side_validation_set(
    spec: ImageSpec,
    frames: int,
    split: str = "sim-val",
    *,
    progress: bool = False,
    shard: tuple[int, int] = (0, 1),
) -> ValidationSet:
    """The side quarters of the first ``frames`` frames of ``split`` (``validation.sides``): the split
    cast all around (``fov full``, generated under ``$LASERNET_CACHE_DIR`` when missing), each frame
    turned by −1, −2 and −3 quarters so that its left, back and right quarter faces forward (as surround
    detection turns a sweep, :func:`service.surround.turned_sweeps`, the laser ids found once),
    as front images of ``spec``'s layout with their ground truth turned alike: 3 × ``frames`` images,
    frame by frame (left, back, right). Scored in the front region, each image is its quarter's.

    ``shard`` as for :func:`load_validation_set` (by frame: a frame's three quarters stay together).

    Raises ValueError for a split that is not an evaluation split or a spec of another view than the
    front.
    """
    from service.surround import turned_sweeps

    which = eval_split(split)
    if which is None:
        raise ValueError(f"unknown evaluation split {split!r}")
    if spec.range_config.fov != "front":
        raise ValueError(
            f"side quarters are turned to face a front view; the spec's is {spec.range_config.fov!r}"
        )
    folder = ensure_sim_val(frames=frames, fov="full", progress=progress, split=which)
    images, truth, positions = [], [], []
    sides = (1, 2, 3)
    dataset = KittiDataset(folder)
    for index in _shard_frames(len(dataset), shard):
        frame = dataset[index]
        gt = GroundTruth.from_kitti_frame(frame, spec.class_names)
        turned, _ = turned_sweeps(frame.sweep, spec.sensor, spec.range_config.row_mode, quarters=sides)
        for side, (quarter, sweep) in enumerate(zip(sides, turned, strict=True)):
            ring_method = "field" if sweep.ring is not None else "auto"
            images.append(
                build_range_image(sweep, spec.sensor, spec.range_config, ring_method=ring_method).image
            )
            truth.append(gt.turned(-quarter))
            positions.append(len(sides) * index + side)
    return ValidationSet(
        tuple(images),
        tuple(truth),
        f"{which.folder_name}-sides",
        tuple(positions),
        len(sides) * len(dataset),
    )


def validate(
    model: LaserNet,
    data: ValidationSet,
    device: torch.device | str = "cpu",
    *,
    mirrored: bool = False,
    ctx: DistContext | None = None,
    postprocess_config: PostprocessConfig | None = None,
) -> EvalResult | None:
    """BEV AP of ``model`` on ``data``: the network, then the numpy post-processing, then
    :func:`model_export.evaluation.evaluate` (level "all"). Leaves every module's train/eval mode as it
    was (a frozen trunk stays in eval mode).

    ``mirrored``: the network sees each image flipped (:func:`~model_export.dataset.flip_image`, the image
    of the sweep mirrored in y) and its outputs are flipped back before the post-processing, so the
    detections are scored against the same ground truth. ``postprocess_config``: as for
    :func:`detect_frames`.

    ``ctx`` of a distributed run: a collective call. Every rank passes its share of the set (the loaders'
    ``shard``) and the same weights and buffers (:func:`share_buffers`); rank 0 gathers every share's
    detections and ground truth and returns the AP of the whole set, as one process would score it, and
    the other ranks return None.
    """
    detections = detect_frames(
        model, data.images, device, mirrored=mirrored, postprocess_config=postprocess_config
    )
    positions, truth = data.positions, data.ground_truth
    if ctx is not None and ctx.distributed:
        shares: list[Any] | None = [None] * ctx.world_size if ctx.is_main else None
        dist.gather_object((positions, detections, truth), shares, dst=0)
        if shares is None:
            return None
        # frame order, as one process scores them (ties in score rank by it)
        merged = sorted(
            (item for share in shares for item in zip(*share, strict=True)), key=lambda item: item[0]
        )
        if [position for position, _, _ in merged] != list(range(data.size)):
            raise TrainError(
                f"validation: the ranks' shares do not make up the {data.size} images of {data.name}"
            )
        detections = [frame for _, frame, _ in merged]
        truth = tuple(gt for _, _, gt in merged)
    return evaluate(truth, detections, EvalConfig.for_classes(model.config.class_names, difficulty=False))


def share_buffers(model: torch.nn.Module) -> None:
    """Rank 0's buffers (BatchNorm statistics) on every rank, in place: a collective call.

    DDP broadcasts them at the start of each forward, and each rank's training forward then moves its own
    copy with its own batch; before a shared validation every rank must hold the model rank 0 checkpoints.
    """
    for buffer in model.buffers():
        dist.broadcast(buffer, src=0)


@torch.no_grad()
def detect_frames(
    model: LaserNet,
    images: Sequence[np.ndarray],
    device: torch.device | str = "cpu",
    *,
    mirrored: bool = False,
    postprocess_config: PostprocessConfig | None = None,
) -> list[FrameDetections]:
    """The detections of ``model`` on each of ``images`` (float32[5, H, W]): the network in eval mode,
    then the numpy post-processing ``postprocess_config``, by default what an export of the network
    writes without its training loss (:func:`~model_export.export.default_postprocess`; a run passes
    its loss's) (``mirrored`` as in :func:`validate`)."""
    modes = [(module, module.training) for module in model.modules()]
    model.eval()
    # what an export of the network writes as its defaults, so a row's AP is the exported model's (before
    # any post-processing chosen afterwards; until 2026-12-24 the width priors stood in for the mean widths)
    pp = default_postprocess(model.config) if postprocess_config is None else postprocess_config
    detections = []
    try:
        for image in images:
            seen = flip_image(image) if mirrored else image
            outputs = model(torch.from_numpy(seen)[None].to(device))
            probs, corners, log_sigma, weights = (t[0].float().cpu().numpy() for t in outputs)
            if mirrored:
                back = (np.ascontiguousarray(a[..., ::-1]) for a in (probs, log_sigma, weights))
                probs, log_sigma, weights = back
                corners = flip_corner_planes(corners)
            if not np.abs(corners).max(initial=0.0) < DIVERGED_M:  # NaN too
                # the training step's outputs passed; these, in eval mode (BatchNorm's running statistics),
                # reached 1e15 m, and the mean shift's ValueError was a traceback
                raise TrainError(
                    f"the network's boxes lie beyond {DIVERGED_M:g} m in eval mode (it diverged); "
                    "lower optim.lr?"
                )
            raw = postprocess(probs, corners, log_sigma, weights, image[4] > 0, pp)
            detections.append(FrameDetections.from_raw(raw))
    finally:
        for module, mode in modes:
            module.training = mode
    return detections


def _validation_sets(
    config: TrainConfig, spec: ImageSpec, ctx: DistContext, *, progress: bool
) -> tuple[ValidationSet | None, ValidationSet | None]:
    """This rank's share of the validation frames and of their side quarters (``validation.sides``; None
    when off, both None without validation). The first run on a machine simulates the split (200 frames
    for paper.toml: minutes), one process per cache folder (two writing one folder would race): rank 0,
    then each other machine's local rank 0 (a cache of its own, or rank 0's shared one, complete by then),
    then the rest."""
    if not config.validation.every:
        return None, None

    def load() -> tuple[ValidationSet, ValidationSet | None]:
        shard = (ctx.rank, ctx.world_size)
        frames, split = config.validation.frames, config.validation.split
        show = progress and ctx.is_main
        validation = load_validation_set(spec, frames, split, progress=show, shard=shard)
        sides = (
            load_side_validation_set(spec, frames, split, progress=show, shard=shard)
            if config.validation.sides
            else None
        )
        return validation, sides

    if not ctx.distributed:
        return load()
    loaded = load() if ctx.is_main else None
    dist.barrier()
    if loaded is None and ctx.local_rank == 0:
        loaded = load()
    dist.barrier()
    return loaded if loaded is not None else load()


def _validation_summary(row: dict[str, Any], class_names: Sequence[str], seconds: float) -> str:
    """One line for the terminal from a validation row of metrics.csv: the step, the split and its frames,
    the time it took and AP@40 in % per class (then mirrored and side quarters when the row has them).
    A class with no object in the frames has no AP: "—"."""

    def aps(suffix: str) -> str:
        cells = []
        for name in class_names:
            value = row[f"ap40_{name}{suffix}"]
            cells.append(f"{name} {'—' if math.isnan(value) else f'{100 * value:.1f}'}")
        return ", ".join(cells)

    groups = [f"AP@40 {aps('')}"]
    groups += [
        f"{label} {aps(suffix)}"
        for suffix, label in (("_mirrored", "mirrored"), ("_sides", "sides"))
        if f"ap40_{class_names[0]}{suffix}" in row
    ]
    return (
        f"validation at step {row['step']}, {row['val_split']} ({row['val_frames']} frames, "
        f"{seconds:.1f} s): " + "; ".join(groups)
    )


def _ap_row(result: EvalResult, suffix: str = "") -> dict[str, float]:
    overall = result.config.bin_names[0]
    return {f"ap40_{name}{suffix}": result.get(name, overall).ap40 for name in result.config.class_names}


def _check_image(config: TrainConfig, spec: ImageSpec) -> None:
    """Refuse an image the network cannot take, or one the shift blanks, before the first step.

    The network halves the width twice: data.columns is checked so at the config, but an image as wide as
    the sensor gives (a quarter of its columns_360 for the front) was a traceback at the first step. A
    front-view shift clears the columns it shifts in: one of the whole width blanks every image (the run
    trained on nothing, its loss exactly 0)."""
    width = spec.range_config.width(spec.sensor)
    if width % 4:
        raise TrainError(
            f"the image is {width} columns wide (a quarter of data.sensor's columns_360="
            f"{spec.sensor.columns_360}, the front view): the network needs a multiple of 4; set "
            f"data.columns (e.g. {width - width % 4})"
        )
    shift = config.augment.max_shift
    if spec.range_config.fov == "front" and shift >= width:
        raise TrainError(
            f"augment.max_shift={shift} is not less than the image's width ({width} columns): a front "
            "image shifted so far is blank"
        )


# ------------------------------------------------------------------------------------------ logging


class _MetricsLog:
    """metrics.csv (and TensorBoard when installed), written by rank 0 only."""

    def __init__(self, out: Path, class_names: Sequence[str], resume_step: int | None) -> None:
        self.path = out / "metrics.csv"
        # the validation data after the AP columns, so that files written before they were recorded
        # (2026-12-22) keep their columns where they were
        self.fields = [
            *METRIC_FIELDS,
            *(f"ap40_{name}" for name in class_names),
            *VALIDATION_FIELDS,
            *(f"ap40_{name}_mirrored" for name in class_names),  # validation.mirror (since 2026-12-23)
            "consistency",  # L_mirror of augment.paired_flip's pairs (since 2026-12-23)
            *(f"ap40_{name}_sides" for name in class_names),  # validation.sides (since 2026-12-24)
            # when the process writing the row started (since 2026-12-25): elapsed_s counts from 0 in each
            # session of a resumed run, and a session is told by this, not by guessing from a drop
            "session",
        ]
        self.session = datetime.datetime.now(datetime.UTC).isoformat(timespec="microseconds")
        kept: list[dict[str, str]] = []
        if resume_step is not None and self.path.is_file():
            # rows an interrupted run wrote after its last checkpoint are redone by the resumed run
            with self.path.open(newline="", encoding="utf-8") as handle:
                kept = [row for row in csv.DictReader(handle) if int(row["step"]) <= resume_step]
        #: what the last kept validation row was measured on ("" when not recorded), None without one
        self.last_validation: str | None = None
        #: the steps of the kept validation rows
        self.validated_steps: set[int] = set()
        for row in kept:
            if row["phase"] == "val":
                self.last_validation = _validation_label(row.get("val_split"), row.get("val_frames"))
                self.validated_steps.add(int(row["step"]))
        # the kept rows rewritten whole (a crash here leaves the old file, not half of it), then appended to
        with replacing(self.path) as temporary, temporary.open("w", newline="", encoding="utf-8") as handle:
            rewriter = csv.DictWriter(handle, fieldnames=self.fields, restval="")
            rewriter.writeheader()
            rewriter.writerows(kept)
        self.handle = self.path.open("a", newline="", encoding="utf-8")
        self.writer = csv.DictWriter(self.handle, fieldnames=self.fields, restval="")
        #: rows this process wrote
        self.rows = 0
        self.board = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            pass
        else:
            # purge_step: the points an interrupted run logged after its last checkpoint are dropped, as
            # the CSV's rows are, and redone (TensorBoard showed both)
            purge = None if resume_step is None else resume_step + 1
            self.board = SummaryWriter(str(out / "tb"), purge_step=purge)

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({**row, "session": self.session})
        self.handle.flush()
        self.rows += 1
        if self.board is not None:
            for key, value in row.items():
                if key not in ("step", "phase") and isinstance(value, float) and math.isfinite(value):
                    self.board.add_scalar(f"{row['phase']}/{key}", value, int(row["step"]))

    def close(self) -> None:
        self.handle.close()
        if self.board is not None:
            self.board.close()


@dataclass(frozen=True)
class _RunFolder:
    """What a run folder held before a fresh run wrote to it: a run that fails before its first row and
    its first checkpoint (its first batch does not load or fit, the first step diverges) takes away what
    it wrote, as a run that cannot start does: a config.toml and a metrics.csv of no rows read as a run
    that began."""

    out: Path
    existed: bool
    board_files: frozenset[str]
    #: of config.toml and metrics.csv, those that were there (rewritten by the run, but not removed)
    kept: frozenset[str]

    @classmethod
    def of(cls, out: Path) -> _RunFolder:
        board = out / "tb"
        files = frozenset(p.name for p in board.iterdir()) if board.is_dir() else frozenset()
        kept = frozenset(name for name in ("config.toml", "metrics.csv") if (out / name).exists())
        return cls(out=out, existed=out.exists(), board_files=files, kept=kept)

    def discard_unstarted(self, log: _MetricsLog) -> None:
        """Remove what this run wrote when it wrote no row and no ``last.pt`` (nothing is removed
        otherwise: the rows of a run that diverged at step 300 are how one sees why); a config.toml or
        metrics.csv that was there before (a user's config given as --config in its run folder) stays."""
        if log.rows or (self.out / "last.pt").exists():
            return
        for name in ("config.toml", "metrics.csv"):
            if name not in self.kept:
                (self.out / name).unlink(missing_ok=True)
        board = self.out / "tb"
        if board.is_dir():
            for path in board.iterdir():
                if path.name not in self.board_files and path.is_file():
                    path.unlink()
        for folder in (board, self.out):
            if folder == self.out and self.existed:
                break
            with suppress(OSError):  # not empty: something else is in it, left as it is
                folder.rmdir()


# ------------------------------------------------------------------------------------------ the loop


def _device(config: TrainConfig, ctx: DistContext) -> torch.device:
    if config.device == "cuda":
        if not torch.cuda.is_available():
            raise TrainError("device cuda asked for, but torch sees no CUDA device")
        torch.cuda.set_device(ctx.local_rank)
        return torch.device("cuda", ctx.local_rank)
    return torch.device("cpu")


def _resume_checkpoint(path: Path) -> tuple[LaserNet, CheckpointState]:
    """The run's ``last.pt`` for ``--resume``, on the CPU; one that does not load is a TrainError."""
    try:
        return load_checkpoint(path, map_location="cpu")
    except (OSError, ValueError) as error:
        raise TrainError(f"--resume: cannot load {path}: {error}") from error


def check_resume(
    state: CheckpointState,
    config: TrainConfig,
    world_size: int = 1,
    *,
    name: str = "the checkpoint",
    larger: str = "iterations (--set iterations=N)",
) -> None:
    """Whether ``config`` can resume the checkpoint ``state`` (its last.pt) in a run of ``world_size``
    processes: :func:`train`'s own check, for a caller that wants the refusal before its own set-up.
    name: the checkpoint as the refusal names it; larger: how to ask for more iterations.

    Raises:
        TrainError: the configs differ where a resume needs them equal, or another world size, or the
            checkpoint is at ``config.iterations`` already.
    """
    _check_resumable(
        dict(state.extra.get("train_config", {})), config, world_size, int(state.extra.get("world_size", 1))
    )
    if state.step >= config.iterations:
        raise TrainError(
            f"{name} is at step {state.step} and iterations is {config.iterations}: nothing to train; "
            f"resume with a larger {larger}"
        )


def _check_resumable(saved: dict[str, Any], config: TrainConfig, world_size: int, saved_world: int) -> None:
    current = config_to_dict(config)
    try:
        # through the dataclass: a key added since the checkpoint was written takes its default
        saved = config_to_dict(config_from_dict(saved))
    except ConfigError as error:
        raise TrainError(f"cannot resume: the checkpoint's config no longer loads ({error})") from None
    for section in (current, saved):
        section["data"] = data_stream(section.get("data"))
    differ = [key for key in RESUME_KEYS if saved.get(key) != current.get(key)]
    if differ:
        raise TrainError(f"cannot resume: the config's {', '.join(differ)} differ from the checkpoint's")
    if saved_world != world_size:
        raise TrainError(f"cannot resume: the run had {saved_world} processes, this one has {world_size}")


def _validation_label(split: str | None, frames: str | int | None) -> str:
    """``sim-val-v2, 100 frames`` ("" when the row does not record it: files written before 2026-12-22)."""
    return f"{split}, {frames} frames" if split else ""


def _warn_validation_change(log: _MetricsLog, validation: ValidationSet) -> None:
    """Say so when a resumed run validates on other frames than its last validation row: metrics.csv then
    holds AP of two kinds, told apart by the rows' val_split and val_frames."""
    now = _validation_label(validation.name, validation.size)  # the whole set's, not this rank's share
    before = log.last_validation
    if before is not None and before != now:
        before = before or "frames it did not record"
        print(
            f"warning: the run's validation rows so far were measured on {before}; from here on they "
            f"are measured on {now} (metrics.csv: val_split, val_frames)",
            file=sys.stderr,
        )


def _warn_simulator_change(extra: dict[str, Any], config: TrainConfig, ctx: DistContext) -> None:
    """Say so when a simulator run resumes on another simulator version than it trained on: the config is
    the same, so the resume goes on, but the labels (or scenes) it learns from have changed."""
    if config.data.source != "simulator" or not ctx.is_main:
        return
    # checkpoints from before the key was written (2026-12-22) were all trained on version 1
    saved = int(extra.get("simulator_version", 1))
    if saved != SIMULATOR_VERSION:
        print(
            f"warning: this run trained on simulator version {saved}; it resumes on version "
            f"{SIMULATOR_VERSION}, whose frames differ (model_export/data/simulator.py, SIMULATOR_VERSION)",
            file=sys.stderr,
        )
    # the statistics come from the environment, not the config: a resume without LASERNET_KITTI_STATS
    # (or --kitti-stats) went on silently on the built-in ones (checkpoints before 2026-12-25 lack the key)
    stats, now = extra.get("simulator_stats"), stats_identity()
    if stats is not None and stats != now:
        print(
            f"warning: this run trained on the object statistics {stats}; it resumes on "
            f"{now} ($LASERNET_KITTI_STATS), whose scenes differ",
            file=sys.stderr,
        )


#: LaserNetConfig fields the trunk's weights depend on (the prediction layer aside).
TRUNK_KEYS = ("channels", "extraction_blocks", "aggregation_blocks", "input_mean", "input_std")


def load_trunk(model: LaserNet, path: str | os.PathLike[str]) -> int:
    """Copy every weight of the checkpoint at ``path`` into ``model`` except the prediction layer
    (``head.*``), which keeps its fresh initialisation; returns the checkpoint's step.

    Raises:
        TrainError: ``path`` is not a LaserNet checkpoint, or its trunk config differs from ``model``'s.
    """
    return _load_weights(model, path, TRUNK_KEYS, "init_trunk_from", head=False)


def load_weights(model: LaserNet, path: str | os.PathLike[str]) -> int:
    """Copy every weight of the checkpoint at ``path`` into ``model``, the prediction layer included;
    returns the checkpoint's step.

    Raises:
        TrainError: ``path`` is not a LaserNet checkpoint, or its network config differs from ``model``'s.
    """
    keys = tuple(f.name for f in dataclasses.fields(model.config))
    return _load_weights(model, path, keys, "init_weights_from", head=True)


def _load_weights(
    model: LaserNet, path: str | os.PathLike[str], keys: tuple[str, ...], setting: str, *, head: bool
) -> int:
    try:
        source, state = load_checkpoint(path, map_location="cpu")
    except (OSError, ValueError) as error:
        raise TrainError(f"{setting}: cannot load {path}: {error}") from error
    differ = [k for k in keys if getattr(source.config, k) != getattr(model.config, k)]
    if differ:
        # both sides named: the checkpoint's values alone read as this run's
        raise TrainError(
            f"{setting}: {path}'s network {', '.join(differ)} differ from this run's (the checkpoint's "
            f"{', '.join(f'{k}={getattr(source.config, k)}' for k in differ)}; this run's "
            f"{', '.join(f'{k}={getattr(model.config, k)}' for k in differ)})"
        )
    weights = {k: v for k, v in source.state_dict().items() if head or not k.startswith("head.")}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    stray = [k for k in (*missing, *unexpected) if head or not k.startswith("head.")]
    if stray:
        raise TrainError(f"{setting}: {path}'s layers do not fit this network ({', '.join(stray[:3])})")
    return state.step


class _RawForward(torch.nn.Module):
    """``forward`` = the network's ``forward_raw``: DistributedDataParallel synchronises through
    ``forward`` only."""

    def __init__(self, model: LaserNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, range_image: torch.Tensor) -> LaserNetRawOutputs:
        return self.model.forward_raw(range_image)


def _everywhere(ok: bool, ctx: DistContext, device: torch.device) -> bool:
    """``ok`` on every process (one process stopping alone would leave the others waiting)."""
    if not ctx.distributed:
        return ok
    flag = torch.tensor([1.0 if ok else 0.0], device=device)  # NCCL reduces CUDA tensors only
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item() == 1.0)


class _StopSignals:
    """SIGINT (Ctrl-C) and SIGTERM (a scheduler's stop) while training: the step in progress finishes,
    ``last.pt`` is written and the run ends, resumable, instead of dying mid-step with nothing saved
    since the last checkpoint. A second signal acts as it would without this (the handlers before).
    Only in the main thread (where Python delivers signals); elsewhere a no-op. :meth:`install` takes
    them over, :meth:`restore` (idempotent) gives them back."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: object) -> None:
        self.received = signal.Signals(signum).name
        self.restore()

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


def _float_outputs(raw: LaserNetRawOutputs) -> LaserNetRawOutputs:
    return LaserNetRawOutputs(*(t.float() for t in raw))


def _checkpoint(
    path: Path,
    model: LaserNet,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    step: int,
    spec: ImageSpec,
    config: TrainConfig,
    ctx: DistContext,
) -> None:
    extra: dict[str, Any] = {
        "scheduler": scheduler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "train_config": config_to_dict(config),
        "world_size": ctx.world_size,
        "range_image": spec.range_config.to_dict(),
    }
    if config.data.source == "simulator":
        extra["simulator_version"] = SIMULATOR_VERSION
        extra["simulator_stats"] = stats_identity()
    if torch.cuda.is_available() and config.device == "cuda":
        extra["cuda_rng"] = torch.cuda.get_rng_state_all()
    save_checkpoint(path, model, optimizer=optimizer, step=step, sensor=spec.sensor, extra=extra)


def train(
    config: TrainConfig, *, resume: bool = False, progress: bool = True, time_limit_s: float | None = None
) -> TrainResult:
    """Run (or, with ``resume``, continue) the training of ``config`` (module docstring for the folder).

    time_limit_s: stop after the step that ends past this many seconds of training (this call's, data
    loading included; start-up and validation before the first step are not counted), as if it were the
    last: its loss row, validation and ``last.pt`` are written, and ``resume`` with a larger budget or
    ``iterations`` continues from it. For a fixed machine lease (a GPU for some minutes) or a session's
    CPU budget. None: no limit.

    SIGINT (Ctrl-C) or SIGTERM, called from the main thread, ends the run after the step in progress: its
    ``last.pt`` is written (no validation) and the result's ``stopped`` names the signal, instead of a
    KeyboardInterrupt mid-step; a second signal acts as it would without this. ``stopped`` is "time limit"
    when the limit ended it, None when it ran to ``iterations``.

    Raises:
        TrainError: ``out`` already holds a run and ``resume`` is False, ``resume`` without
            ``out/last.pt`` or with one already at ``iterations``, a checkpoint of another config, a
            non-finite loss, or a time limit that is not a positive number.
    """
    if time_limit_s is not None and not time_limit_s > 0:
        raise TrainError(f"the time limit must be a positive number of seconds, got {time_limit_s!r}")
    ctx = dist_context()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    device = _device(config, ctx)
    if ctx.distributed and not dist.is_initialized():
        dist.init_process_group(
            backend="nccl" if device.type == "cuda" else "gloo",
            timeout=datetime.timedelta(seconds=config.dist_timeout_s),
        )
    try:
        result = _train(config, ctx, device, resume=resume, progress=progress, time_limit_s=time_limit_s)
        if ctx.distributed:
            # No rank may tear the group down while another still talks to it (rank 0 writes the last
            # checkpoint after the final step): gloo aborts the early leaver otherwise (seen in CI).
            dist.barrier()
        return result
    finally:
        if ctx.distributed and dist.is_initialized():
            dist.destroy_process_group()
            # gloo's worker threads outlive destroy_process_group and free each finished collective's
            # tensors after its caller has moved on: a tensor whose Python object has gone needs the GIL
            # for that. A process exiting at once takes the GIL into the interpreter's finalisation, the
            # worker thread is killed while taking it and the rank aborts ("terminate called without an
            # active exception", SIGABRT, after a run that completed; seen in about 1 of 25 test runs, the
            # worker's stack in ~AsyncBarrierWork). Sleeping lets it take the GIL first.
            time.sleep(_GLOO_DRAIN_S)


def bf16_is_native(device: torch.device) -> bool:
    """Whether bf16 autocast on ``device`` runs on bf16 kernels: CUDA's own check, and on the CPU oneDNN's
    (x86 with AVX-512 or AMX, Arm with its bf16 extension). Elsewhere autocast still works, emulated: an
    AVX2-only machine is better off in fp32. On an AMD EPYC with AVX512-BF16, bf16 trained the half-width
    network 1.5× as fast as fp32 (BENCHMARKS.md, "Training on the CPU")."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return True  # no check to ask; autocast decides
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch built without oneDNN
        return False


def _train(
    config: TrainConfig,
    ctx: DistContext,
    device: torch.device,
    *,
    resume: bool,
    progress: bool,
    time_limit_s: float | None,
) -> TrainResult:
    out = Path(config.out)
    last = out / "last.pt"
    if out.exists() and not out.is_dir():  # it was "File exists: …" from the folder's mkdir
        raise TrainError(f"{out} is a file: --out names the run's folder")
    if resume and not last.is_file():
        raise TrainError(f"--resume: {last} not found")
    if not resume and last.is_file():
        raise TrainError(f"{out} already holds a run (last.pt): pass --resume, or choose another --out")
    spec = image_spec(config.data, config.network.class_names)
    _check_image(config, spec)
    torch.manual_seed(config.seed)
    model = LaserNet(config.network).to(device)
    memory_format = torch.channels_last if config.channels_last else torch.contiguous_format
    model = model.to(memory_format=memory_format)
    if config.freeze_trunk:
        for name, parameter in model.named_parameters():
            parameter.requires_grad_(name.startswith("head."))
    optimizer = torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad],
        lr=config.optim.lr,
        weight_decay=config.optim.weight_decay,
    )
    scheduler = torch.optim.lr_scheduler.StepLR(
        optimizer, step_size=config.optim.decay_every, gamma=config.optim.decay
    )
    start = 0
    if resume:
        # On the CPU whatever the device: the RNG states must be CPU byte tensors for set_rng_state, and
        # the weights and Adam's moments move to the model's device as they are loaded.
        loaded, state = _resume_checkpoint(last)
        # refused before config.toml is rewritten: a plain --resume later would be a no-op too
        check_resume(state, config, ctx.world_size, name=str(last), larger="--iterations")
        _warn_simulator_change(state.extra, config, ctx)
        model.load_state_dict(loaded.state_dict())
        if state.optimizer is None:
            raise TrainError(f"{last} holds no optimizer state")
        optimizer.load_state_dict(state.optimizer)
        scheduler.load_state_dict(state.extra["scheduler"])
        torch.set_rng_state(state.extra["torch_rng"])
        if "cuda_rng" in state.extra and device.type == "cuda":
            torch.cuda.set_rng_state_all(state.extra["cuda_rng"])
        start = state.step
    elif config.init_trunk_from is not None:
        trunk_step = load_trunk(model, config.init_trunk_from)
        if ctx.is_main and progress:
            print(f"trunk from {config.init_trunk_from} (step {trunk_step}); prediction layer fresh")
    elif config.init_weights_from is not None:
        weights_step = load_weights(model, config.init_weights_from)
        if ctx.is_main and progress:
            print(f"weights from {config.init_weights_from} (step {weights_step}); optimizer fresh")
    net: torch.nn.Module = _RawForward(model)
    if ctx.distributed:
        net = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    model.train()
    if config.freeze_trunk:
        # a frozen trunk normalises with the batch-norm statistics it was trained with
        for name, module in model.named_children():
            module.train(name == "head")
    loss_fn = LaserNetLoss(config.network, config.loss, mirror_pairs=config.augment.paired_flip)
    autocast = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        if config.precision == "bf16"
        else nullcontext()
    )
    if config.precision == "bf16" and ctx.is_main and not bf16_is_native(device):
        print(
            f"warning: precision=bf16, but this {device.type} has no bf16 kernels: autocast runs emulated, "
            "usually slower than fp32 (--set precision=fp32)",
            file=sys.stderr,
        )

    unused = [name for name in ("mirror", "sides") if getattr(config.validation, name)]
    if unused and not config.validation.every and ctx.is_main:
        # a warning, not an error: a quick run of a config that validates turns validation off by a flag
        print(
            f"warning: validation.every is 0, so {' and '.join('validation.' + n for n in unused)} "
            f"{'score' if len(unused) > 1 else 'scores'} nothing: this run writes no validation rows "
            "(--set validation.every=N)",
            file=sys.stderr,
        )

    # what the exported model runs: the mean shift of this run's loss, no σ-based score without σ
    scored_as = default_postprocess(config.network, config.loss)
    # made (and its data checked: a folder source that is not one fails here) before the run folder is
    # written: a run that cannot start leaves no config.toml or metrics.csv behind
    loader = make_loader(
        config.data,
        spec,
        batch_size=config.batch_size,
        augment_config=config.augment,
        rank=ctx.rank,
        world_size=ctx.world_size,
        start_batch=start,
    )
    # the validation frames too: the first run on a machine simulates them (minutes), and a Ctrl-C then
    # leaves no run folder
    validation, sides = _validation_sets(config, spec, ctx, progress=progress)
    log = None
    # what a fresh run that fails before its first row or checkpoint takes away again (_discard_unstarted)
    before = _RunFolder.of(out)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.toml").write_text(config_to_toml(config), encoding="utf-8")
        log = _MetricsLog(out, config.network.class_names, start if resume else None)
    if log is not None and validation is not None:
        _warn_validation_change(log, validation)

    from tqdm import tqdm

    bar = tqdm(
        total=config.iterations,
        initial=start,
        disable=not (progress and ctx.is_main),
        unit="it",
        dynamic_ncols=True,
    )
    batches = iter(loader)
    sums = torch.zeros(len(LOSS_PARTS), dtype=torch.float64)
    interval_steps, data_s, compute_s = 0, 0.0, 0.0
    last_losses: dict[str, float] = {}
    began = time.perf_counter()
    interval_began = began

    def validate_at(step: int) -> None:
        """Validate the model as it is after ``step``: a ``val`` row, a line for the terminal."""
        assert validation is not None
        validation_began = time.perf_counter()
        if ctx.distributed:
            share_buffers(model)
        result = validate(model, validation, device, ctx=ctx, postprocess_config=scored_as)
        mirrored = (
            validate(model, validation, device, mirrored=True, ctx=ctx, postprocess_config=scored_as)
            if config.validation.mirror
            else None
        )
        side = (
            None if sides is None else validate(model, sides, device, ctx=ctx, postprocess_config=scored_as)
        )
        if log is not None and result is not None:
            row = {
                "step": step,
                "phase": "val",
                "elapsed_s": time.perf_counter() - began,
                **_ap_row(result),
                "val_split": validation.name,
                "val_frames": validation.size,
                **({} if mirrored is None else _ap_row(mirrored, "_mirrored")),
                **({} if side is None else _ap_row(side, "_sides")),
            }
            log.write(row)
            # with or without the bar (--no-progress: a batch job's log keeps its AP lines)
            seconds = time.perf_counter() - validation_began
            bar.write(_validation_summary(row, config.network.class_names, seconds))

    step = start
    stopped: str | None = None
    signals = _StopSignals()
    ended = False
    try:
        signals.install()
        if resume and validation is not None and start % config.validation.every == 0:
            # A run stopped by a signal at a validation step checkpointed and left its validation to the
            # resumed run: measured now, on the checkpoint's weights, before the first new step.
            missing = log is not None and start not in log.validated_steps
            if ctx.distributed:
                missing = not _everywhere(not missing, ctx, device)
            if missing:
                validate_at(start)
        # the time limit counts from the first step (a resumed run's validation above is not charged to
        # it, as the docstring says: with 300 frames it took a 3 s budget's whole but two steps)
        limit_began = time.perf_counter()
        interval_began = limit_began  # nor to the first row's it_per_s
        while step < config.iterations:
            t0 = time.perf_counter()
            batch: Batch = next_batch(batches)
            t1 = time.perf_counter()
            batch = batch.to(device)
            images = batch.images.contiguous(memory_format=memory_format)
            lr = optimizer.param_groups[0]["lr"]
            with autocast:
                raw = net(images)
            raw = _float_outputs(raw)
            # diverged weights: stop with the step, before the mean shift trips over non-finite boxes or
            # finite ones beyond its bins (a ValueError traceback from the loss's mean shift before)
            finite = bool(
                torch.isfinite(raw.class_logits).all()
                and torch.isfinite(raw.corners).all()
                and raw.corners.abs().max() < DIVERGED_M
            )
            if not _everywhere(finite, ctx, device):
                raise TrainError(
                    f"step {step + 1}: the network's outputs are not finite or its boxes lie beyond "
                    f"{DIVERGED_M:g} m (it diverged); lower optim.lr?"
                )
            parts = loss_fn(raw, batch.targets)
            optimizer.zero_grad(set_to_none=True)
            parts.total.backward()
            optimizer.step()
            scheduler.step()
            values = torch.stack([p.detach().double().cpu() for p in parts])
            if not _everywhere(bool(torch.isfinite(values).all()), ctx, device):
                raise TrainError(
                    f"step {step + 1}: the loss is not finite ({values.tolist()}); lower optim.lr?"
                )
            step += 1
            # Every rank stops at the same step: one past the limit stops them all (a rank stopping
            # alone would leave the others waiting in the next all-reduce).
            out_of_time = time_limit_s is not None and not _everywhere(
                time.perf_counter() - limit_began < time_limit_s, ctx, device
            )
            # torchrun passes a signal to every rank, each between its own steps: they agree on the step.
            interrupted = signals.received is not None
            if ctx.distributed:
                interrupted = not _everywhere(not interrupted, ctx, device)
            if step == config.iterations:
                # the last step: the run is done, whatever came during it (its validation runs too)
                interrupted = out_of_time = False
            elif interrupted:
                stopped = signals.received or "a signal on another rank"
            elif out_of_time:
                stopped = "time limit"
            final = step == config.iterations or out_of_time or interrupted
            sums += values
            interval_steps += 1
            data_s += t1 - t0
            compute_s += time.perf_counter() - t1
            bar.update(1)

            # rows at multiples of log_every, also after a resume from another step: a resume from a
            # checkpoint (a multiple of checkpoint_every) then keeps every row up to it
            if step % config.log_every == 0 or final:
                if ctx.distributed:
                    reduced = sums.to(device)
                    dist.all_reduce(reduced)
                    sums = reduced.cpu() / ctx.world_size
                means = (sums / interval_steps).tolist()
                last_losses = dict(zip(LOSS_PARTS, means, strict=True))
                if not config.augment.paired_flip:
                    del last_losses["consistency"]  # not measured: a blank column, not a 0
                now = time.perf_counter()
                if log is not None:
                    log.write(
                        {
                            "step": step,
                            "phase": "train",
                            "lr": lr,
                            **last_losses,
                            "data_s": data_s,
                            "compute_s": compute_s,
                            "it_per_s": interval_steps / max(now - interval_began, 1e-9),
                            "elapsed_s": now - began,
                        }
                    )
                mirror = last_losses.get("consistency")
                bar.set_postfix(
                    loss=f"{last_losses['total']:.3f}",
                    cls=f"{last_losses['classification']:.3f}",
                    reg=f"{last_losses['regression']:.3f}",
                    **({} if mirror is None else {"mirror": f"{mirror:.4f}"}),
                    refresh=False,
                )
                sums.zero_()
                interval_steps, data_s, compute_s, interval_began = 0, 0.0, 0.0, now

            # checkpointed before the validation: a lease or a grace that ends during it keeps the step
            # (validation changes nothing rank 0 saves)
            aside = time.perf_counter()
            if ctx.is_main:
                if step % config.checkpoint_every == 0 or final:
                    _checkpoint(last, model, optimizer, scheduler, step, spec, config, ctx)
                    if step % config.checkpoint_every == 0 and config.step_checkpoints:
                        _checkpoint(
                            out / f"step_{step}.pt", model, optimizer, scheduler, step, spec, config, ctx
                        )
            # an interrupted run stops at once, checkpointed: its validation waits for the resumed run
            # (a scheduler's grace, or torchrun's 30 s before SIGKILL, may not cover one); every rank
            # agrees on interrupted and final, so every rank takes its share or none
            if validation is not None and not interrupted and (step % config.validation.every == 0 or final):
                validate_at(step)
            # not training: the next row's it_per_s leaves the checkpoint and the validation out (a row after
            # a validation of 200 frames said 1.7 it/s, its steps ran at 7)
            interval_began += time.perf_counter() - aside
            if out_of_time or interrupted:
                break
        ended = True
    finally:
        signals.restore()
        bar.close()
        if log is not None:
            log.close()
            # a fresh run that did not end, or ended before a step (iterations 0: a config.toml and a
            # metrics.csv of no rows read as a run that began, and --resume found no last.pt)
            if (not ended or step == 0) and not resume:
                before.discard_unstarted(log)
        del batches
    return TrainResult(model=model, step=step, out=out, last_losses=last_losses, stopped=stopped)


def run_cli(
    config_path: str | None,
    overrides: Sequence[str],
    *,
    out: str | None = None,
    device: str | None = None,
    iterations: int | None = None,
    resume: bool = False,
    progress: bool = True,
    time_limit_s: float | None = None,
) -> TrainResult:
    """``lasernet train``: the config file with its overrides, then the flags that shortcut them.

    ``resume`` without a config file continues with the run folder's own ``config.toml`` (the config it
    was started with, which training writes there), not with the defaults; without that file, with the
    config its ``last.pt`` carries.
    """
    from model_export.train_config import apply_overrides, config_from_dict, load_train_config

    config = None
    if resume and config_path is None:
        # The folder the run will use: --out, else an `out` override, else the default.
        folder = out if out is not None else load_train_config(None, overrides).out
        saved = Path(folder) / "config.toml"
        if saved.is_file():
            config_path = str(saved)
        elif (Path(folder) / "last.pt").is_file():
            # a checkpoint carries its run's config: the folder's config.toml is a copy of it for people
            _, state = _resume_checkpoint(Path(folder) / "last.pt")
            carried = state.extra.get("train_config")
            if carried:
                config = config_from_dict(apply_overrides(carried, overrides))
    if config is None:
        config = load_train_config(config_path, overrides)
    changes: dict[str, Any] = {}
    if out is not None:
        changes["out"] = out
    if device is not None:
        changes["device"] = device
    if iterations is not None:
        changes["iterations"] = iterations
    return train(replace(config, **changes), resume=resume, progress=progress, time_limit_s=time_limit_s)
