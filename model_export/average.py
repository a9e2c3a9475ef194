"""Checkpoint averaging: the uniform mean of the weights of several checkpoints of one run, with the
BatchNorm statistics estimated afresh (stochastic weight averaging, Izmailov et al. 2018).

Late in a run at a small learning rate the weights wander around a minimum, and AP swings by a point
or more between checkpoints 500 steps apart; the mean of those weights lies nearer the middle. The
running BatchNorm statistics of the checkpoints belong to each checkpoint's own weights, not to their
mean, so they are re-estimated: the averaged network runs in train mode, without gradients, over
frames of the run's data source (:func:`torch.optim.swa_utils.update_bn` does this, as a cumulative
mean over batches of one size, so every frame counts the same).

The result is a checkpoint like any other (:mod:`model_export.checkpoint`): ``lasernet export`` takes
it. It has no optimizer state, so it starts a new run (``init_weights_from``), not a ``--resume``.
Its ``extra`` keeps the latest checkpoint's ``train_config`` (the export reads its range image from
it) and adds ``averaged_from`` (the checkpoints' file names and steps) and ``batchnorm`` (frames and
seed).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from model_export.checkpoint import load_checkpoint, save_checkpoint
from model_export.dataset import image_spec, make_loader
from model_export.network import LaserNet
from model_export.train_config import ConfigError, config_from_dict, config_to_dict, data_stream
from service.progress import ProgressLine
from service.sensor import SensorModel

__all__ = ["AveragedCheckpoint", "average_checkpoints", "average_state_dicts", "recalibrate_batchnorm"]

# Checkpoint extras that describe one point of the run (the optimizer's schedule, the RNG) and mean
# nothing for an average; the rest (train_config, range_image, …) is the run's and is kept.
_PER_STEP_EXTRAS = ("scheduler", "torch_rng", "cuda_rng")


def average_state_dicts(states: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of ``states`` (state_dicts of one architecture).

    Floating tensors are averaged in float64 and cast back to their dtype; integer tensors (BatchNorm's
    ``num_batches_tracked``) take the last state's value, as they count, not measure.

    Raises:
        ValueError: no states, or the states differ in their keys or in a tensor's shape or dtype.
    """
    if not states:
        raise ValueError("average_state_dicts needs at least one state_dict")
    first = states[0]
    for n, state in enumerate(states[1:], start=1):
        if state.keys() != first.keys():
            missing = sorted(set(first) ^ set(state))
            raise ValueError(f"state {n} has other parameters than state 0: {missing[:5]}")
        for key, value in state.items():
            if value.shape != first[key].shape or value.dtype != first[key].dtype:
                raise ValueError(
                    f"state {n}: {key} is {value.dtype}{list(value.shape)}, "
                    f"state 0 has {first[key].dtype}{list(first[key].shape)}"
                )
    averaged: dict[str, torch.Tensor] = {}
    for key, value in first.items():
        if value.is_floating_point():
            total = torch.zeros(value.shape, dtype=torch.float64)
            for state in states:
                total += state[key].detach().to("cpu", torch.float64)
            averaged[key] = (total / len(states)).to(value.dtype)
        else:
            averaged[key] = states[-1][key].detach().clone()
    return averaged


def recalibrate_batchnorm(model: LaserNet, images: Iterable[torch.Tensor]) -> int:
    """Replace every BatchNorm's running mean and variance by their mean over the batches of ``images``.

    images: float32[B, 5, H, W] raw range-image batches (what the network's forward takes), read once,
    as they come. Returns the number of frames seen; with none the model keeps its statistics. The
    model ends in eval mode.
    """
    iterator = iter(images)
    first = next(iterator, None)
    if first is None:
        model.eval()
        return 0
    seen = 0

    def counted() -> Iterator[torch.Tensor]:
        nonlocal seen
        for batch in itertools.chain([first], iterator):
            seen += int(batch.shape[0])
            yield batch

    # update_bn resets the statistics, runs a cumulative mean (momentum None) and restores the
    # momenta; it leaves autograd on, and a graph per batch is memory for nothing.
    with torch.no_grad():
        torch.optim.swa_utils.update_bn(counted(), model)
    model.eval()
    return seen


@dataclass(frozen=True)
class AveragedCheckpoint:
    """What :func:`average_checkpoints` wrote: ``out``, the steps averaged and the BatchNorm frames."""

    out: Path
    steps: tuple[int, ...]
    batchnorm_frames: int


def _describe(sensor: SensorModel | None) -> dict[str, Any] | None:
    return None if sensor is None else sensor.to_dict()


def average_checkpoints(
    paths: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    batchnorm_frames: int = 256,
    seed: int = 1001,
    batch_size: int | None = None,
    progress: bool = True,
) -> AveragedCheckpoint:
    """Average the checkpoints at ``paths`` (one network config, sensor and range image) into ``out``.

    The latest checkpoint (the highest step) gives the result its step and training config.
    batchnorm_frames: frames for the BatchNorm statistics, rounded up to whole batches of ``batch_size``
    (None: the run's own batch size, so each batch's variance is the kind training saw; 0 frames keeps
    the mean of the checkpoints' running statistics), drawn from the data source of the latest
    checkpoint's training config without augmentation, with ``seed`` as its data seed: a simulator
    source simulates frames of that seed (pick one that no training run or split uses; sim-val's is
    :data:`model_export.data.simulator.SIM_VAL_SEED`), a folder source takes its frames in the order
    of its shuffle with that seed (repeating them beyond one epoch).

    Raises:
        ValueError: fewer than two paths, a path given twice (or two files of the same weights, as a
            run's last.pt and its last step_N.pt), a file that is not a checkpoint,
            checkpoints that differ in network config, class names, sensor model or range image, or a
            latest checkpoint without a training config when BatchNorm frames are asked for.
    """
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two checkpoints, got {len(paths)}")
    if Path(out).suffix.lower() != ".pt":
        raise ValueError(f"the averaged checkpoint is a torch file: name it *.pt, got {Path(out).name!r}")
    resolved = [Path(p).resolve() for p in paths]
    twice = next((p for p, r in zip(paths, resolved, strict=True) if resolved.count(r) > 1), None)
    if twice is not None:
        raise ValueError(f"{twice} is given twice; each checkpoint counts once in the mean")
    if batchnorm_frames < 0:
        raise ValueError(f"the BatchNorm frames (--batchnorm-frames) must be ≥ 0, got {batchnorm_frames}")
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"the batch size (--batch-size) must be ≥ 1, got {batch_size}")
    if seed < 0:
        raise ValueError(f"the BatchNorm frames' data seed (--seed) must be ≥ 0, got {seed}")
    missing = next((p for p in paths if not Path(p).exists()), None)
    if missing is not None:  # before any loads (it was "[Errno 2] No such file or directory: …")
        raise ValueError(f"checkpoint {missing} does not exist")
    models, states = [], []
    for path in paths:
        model, state = load_checkpoint(path, map_location="cpu")
        if models:
            _check_same_run(paths[0], models[0], states[0], path, model, state)
        for earlier, earlier_model, earlier_state in zip(paths, models, states, strict=False):
            # last.pt and step_N.pt of a run's last step (a glob of its folder) are one checkpoint twice
            if earlier_state.step == state.step and _same_weights(earlier_model, model):
                raise ValueError(
                    f"{earlier} and {path} hold the same weights (step {state.step}); pass one, as each "
                    "checkpoint counts once in the mean"
                )
        models.append(model)
        states.append(state)
    latest = max(range(len(states)), key=lambda i: states[i].step)
    model = models[latest]
    model.load_state_dict(average_state_dicts([m.state_dict() for m in models]))
    last = states[latest]
    extra = {k: v for k, v in last.extra.items() if k not in _PER_STEP_EXTRAS}
    extra["averaged_from"] = [
        {"file": Path(p).name, "step": s.step} for p, s in zip(paths, states, strict=True)
    ]
    seen = 0
    frozen = bool((last.extra.get("train_config") or {}).get("freeze_trunk"))
    if batchnorm_frames > 0 and frozen:
        # A frozen trunk kept its BatchNorm statistics through the run (every checkpoint holds the same)
        # and the prediction layer was fitted to them: estimating them again would shift them under it.
        print(
            "note: the run trained with freeze_trunk: its BatchNorm statistics are the trunk's, kept "
            "(no frames simulated for them)",
            file=sys.stderr,
        )
    elif batchnorm_frames > 0:
        seen = recalibrate_batchnorm(
            model, _batchnorm_images(last.extra, batchnorm_frames, seed, batch_size, progress)
        )
    extra["batchnorm"] = {"frames": seen, "seed": seed if seen else None}
    save_checkpoint(out, model, optimizer=None, step=last.step, sensor=last.sensor, extra=extra)
    return AveragedCheckpoint(Path(out), tuple(s.step for s in states), seen)


def _same_weights(a: LaserNet, b: LaserNet) -> bool:
    other = b.state_dict()
    return all(torch.equal(value, other[name]) for name, value in a.state_dict().items())


def _check_same_run(path0, model0: LaserNet, state0, path, model: LaserNet, state) -> None:
    """Refuse what cannot average; warn when the runs' data differ (weights of two runs of one network
    average without error, but rarely into a better network)."""
    if model.config != model0.config:
        raise ValueError(
            f"{path}: its network config differs from {path0}'s; only one network's weights average"
        )
    if _describe(state.sensor) != _describe(state0.sensor):
        raise ValueError(f"{path}: its sensor model differs from {path0}'s")
    if state.extra.get("range_image") != state0.extra.get("range_image"):
        raise ValueError(f"{path}: its range image ({state.extra.get('range_image')}) differs from {path0}'s")
    data, data0 = _data_stream(state.extra), _data_stream(state0.extra)
    if data != data0:  # a resume may change the workers, never the frames
        print(
            f"warning: {path} was trained on other data than {path0} ({data} against {data0}); "
            "averaging checkpoints of one run is what this is for",
            file=sys.stderr,
        )


def _data_stream(extra: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's data table as the frames it names: through the config's dataclass, as a resume
    compares it, so a key written out at its default (or added since, absent from an older checkpoint)
    is no difference; as saved where the config no longer loads."""
    saved = extra.get("train_config") or {}
    try:
        saved = config_to_dict(config_from_dict(saved))
    except ConfigError:
        pass
    return data_stream(saved.get("data"))


def _batchnorm_images(
    extra: Mapping[str, Any], frames: int, seed: int, batch_size: int | None, progress: bool
) -> Iterator[torch.Tensor]:
    """``frames`` raw images (whole batches) from the run's data source, unaugmented; the simulator's
    with ``seed``."""
    saved = extra.get("train_config")
    if not saved:
        raise ValueError(
            "the latest checkpoint has no train_config, so there is no data source for BatchNorm"
        )
    config = config_from_dict(saved)
    data = dataclasses.replace(config.data, seed=seed, workers=0)
    spec = image_spec(data, config.network.class_names)
    size = config.batch_size if batch_size is None else batch_size
    loader = make_loader(data, spec, batch_size=size, augment_config=None)
    total = -(-frames // size) * size  # whole batches: what the line counts up to
    line = ProgressLine("BatchNorm statistics", max(total, 1), sys.stderr if progress else None)
    done = 0
    try:
        for batch in loader:
            # Whole batches only (rounding up): update_bn weighs each batch the same, not each frame.
            done += int(batch.images.shape[0])
            line.update(done)
            yield batch.images
            if done >= frames:
                break
    finally:
        line.close()
