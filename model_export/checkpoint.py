"""Self-describing checkpoints: the model rebuilds from the file alone (config, classes, sensor model).

File layout (``torch.save`` of a dict; loaded with ``weights_only=True``, so only tensors and plain
containers are read back)::

    {"format": "lasernet-checkpoint", "version": 1,
     "config": LaserNetConfig.to_dict(), "class_names": [...], "sensor": SensorModel.to_dict() | None,
     "model": state_dict, "optimizer": optimizer state_dict | None, "step": int, "extra": dict}
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from model_export.files import replacing
from model_export.network import LaserNet, LaserNetConfig
from service.files import input_file_problem
from service.sensor import SensorModel

__all__ = ["CHECKPOINT_FORMAT", "CheckpointState", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "lasernet-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class CheckpointState:
    """What a checkpoint holds besides the weights.

    step: the training step. sensor: the sensor model the training images were built with (or None).
    optimizer: the optimizer's state_dict (or None); load it with ``optimizer.load_state_dict``.
    extra: free-form JSON-like data (loss config, data digest, metrics, …).
    """

    step: int
    sensor: SensorModel | None
    optimizer: dict[str, Any] | None
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | os.PathLike[str],
    model: LaserNet,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    step: int,
    sensor: SensorModel | None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write ``model`` (and optionally the optimizer) to ``path`` atomically (temp file, then rename)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "class_names": list(model.config.class_names),
        "sensor": None if sensor is None else sensor.to_dict(),
        "model": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "step": int(step),
        "extra": dict(extra or {}),
    }
    with replacing(path) as temporary:
        try:
            torch.save(payload, temporary)
        except RuntimeError as exc:  # torch's writer reports a full disk or a refused open this way
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise OSError(f"cannot write the checkpoint {path}: {reason[:200]}") from None


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> tuple[LaserNet, CheckpointState]:
    """Rebuild the model of a checkpoint written by :func:`save_checkpoint` (in eval mode).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the path is not a regular file (a folder, a pipe, a device, a broken link), or the
            file is not a LaserNet checkpoint of a known version (not a torch file at all,
            e.g. an ONNX model or text, included), or its class names or weights disagree with its config.
    """
    problem = input_file_problem(path)
    if problem is not None and problem != "does not exist":
        # a pipe without a writer would block torch.load for good; a folder or a device is no checkpoint
        raise ValueError(f"{path} {problem}")
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        # torch.save writes a zip archive (since torch 1.6; every LaserNet checkpoint is one); torch.load
        # would try the legacy pickle format first, and warn about it on stderr before failing
        raise ValueError(f"{path} is not a LaserNet checkpoint (not the zip archive torch.save writes)")
    try:
        payload = torch.load(Path(path), map_location=map_location, weights_only=True)
    except (FileNotFoundError, IsADirectoryError):
        raise
    except Exception as exc:  # torch.load raises whatever its unpickler meets: say which file, not how
        raise ValueError(f"{path} is not a LaserNet checkpoint (torch.load: {type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a LaserNet checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: unsupported checkpoint version {payload.get('version')!r}")
    # a payload of this format without its keys (written by hand, or by a tool that dropped one): named,
    # not a KeyError traceback
    for key, kinds in (
        ("config", dict), ("class_names", (list, tuple)), ("sensor", (dict, type(None))), ("model", dict),
        ("optimizer", (dict, type(None))), ("step", int), ("extra", dict),
    ):  # fmt: skip
        if key not in payload:
            raise ValueError(f"{path}: the checkpoint has no {key!r}")
        if not isinstance(payload[key], kinds) or isinstance(payload[key], bool):
            raise ValueError(f"{path}: the checkpoint's {key!r} is a {type(payload[key]).__name__}")
    try:
        config = LaserNetConfig.from_dict(payload["config"])
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{path}: its network config does not read ({exc})") from None
    if list(config.class_names) != list(payload["class_names"]):
        raise ValueError(f"{path}: class_names {payload['class_names']} disagree with the config's")
    model = LaserNet(config)
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:  # missing, unexpected or misshapen weights
        lines = str(exc).strip().splitlines()
        detail = " ".join(line.strip() for line in lines[1:3]) if len(lines) > 1 else str(exc)
        detail = detail if len(detail) <= 300 else detail[:300] + "…"
        raise ValueError(f"{path}: its weights do not fit its config ({detail})") from None
    model.eval()
    sensor = None if payload["sensor"] is None else SensorModel.from_dict(payload["sensor"])
    state = CheckpointState(
        step=int(payload["step"]), sensor=sensor, optimizer=payload["optimizer"], extra=payload["extra"]
    )
    return model, state
