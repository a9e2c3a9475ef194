"""Training configuration: frozen dataclasses, loaded from TOML and overridden by ``key.sub=value`` flags.

A config file mirrors :class:`TrainConfig`: top-level keys are its scalar fields, tables are its nested
dataclasses (``[network]`` → :class:`model_export.network.LaserNetConfig`, ``[loss]`` →
:class:`model_export.loss.LossConfig`, ``[data]``, ``[augment]``, ``[optim]``, ``[validation]``). Every
key is checked against the dataclass fields and converted by the field's annotation (a TOML array for a
tuple, ``"none"`` for an optional field left unset); an unknown key or a value of the wrong type is a
:class:`ConfigError` naming the dotted key. ``--set`` values are parsed as TOML values (``4``, ``0.5``,
``true``, ``[16, 16, 32]``, ``"front"``); anything that is not a TOML value is taken as a bare string, so
``--set data.source=folder`` works without quotes; and a string field takes an unquoted value as typed
even where TOML reads a number or a date (``--set data.folder=2011_09_26``, not 20110926).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model_export.data.kitti import KITTI_CLASS_MAP
from model_export.data.simulator import FOVS
from model_export.loss import LossConfig
from model_export.network import LaserNetConfig
from service.errors import LaserNetError
from service.sensor import MAX_COLUMNS, MAX_ROWS

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, as a package (the train extra needs it there)
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = [
    "AugmentConfig",
    "ConfigError",
    "DataConfig",
    "OptimConfig",
    "TrainConfig",
    "ValidationConfig",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "config_to_toml",
    "load_train_config",
    "parse_override",
]

DATA_SOURCES = ("simulator", "folder")
DEVICES = ("cpu", "cuda")
PRECISIONS = ("fp32", "bf16")
#: the simulator's evaluation splits (model_export.data.simulator.EVAL_SPLITS), by name
VALIDATION_SPLITS = ("sim-val", "sim-dev")


class ConfigError(LaserNetError, ValueError):
    """A config file or override that does not fit :class:`TrainConfig`."""


@dataclass(frozen=True)
class DataConfig:
    """Where training frames come from and what images they become.

    source: ``simulator`` (frames simulated on the fly, never stored) or ``folder`` (a KITTI-layout
        folder, e.g. written by ``lasernet simulate`` or the real KITTI training split).
    folder: the folder for ``source = "folder"`` (the split folder or the folder above ``training/``).
    seed: data seed; simulated frame ``g`` is ``simulate_frame(frame_seed(seed, g, 0))`` (facing the
        quarter ``turns`` draws for it) and the augmentation of sample ``g`` draws from its own seed (see
        :mod:`model_export.dataset`).
    workers: DataLoader worker processes (0: in the training process).
    fov: ``front`` (±45°) or ``full`` (360°), for the simulator and the range image alike.
    columns: range-image width (None: the sensor's, 512 for the front view of the HDL-64E).
    rows: None for one row per laser (the paper); an int for that many uniform elevation rows
        (small test images).
    sensor: a sensor model JSON (None: the shipped HDL-64E calibrated on KITTI).
    vulnerable_draws: simulator only: extra draws of pedestrians and cyclists per direction
        (:attr:`model_export.data.scene.SceneConfig.vulnerable_draws`; 0, the default, simulates
        frames as sim-val's).
    turns: simulator, front view only: the share of frames cast facing another quarter of the scene
        (left, back or right, each a third of them) and turned so that it lies in front, as surround
        detection turns a sweep (:func:`model_export.data.simulator.simulate_frame`'s ``quarter``).
        The scenes hold objects all around, and a front-view model trained on the front alone meets
        cars along the road beside it only at inference. 0 (the default): every frame faces forward,
        as sim-val's.
    """

    source: str = "simulator"
    folder: str | None = None
    seed: int = 0
    workers: int = 0
    fov: str = "front"
    columns: int | None = None
    rows: int | None = None
    sensor: str | None = None
    vulnerable_draws: int = 0
    turns: float = 0.0

    def __post_init__(self) -> None:
        if self.source not in DATA_SOURCES:
            raise ConfigError(f"data.source must be one of {', '.join(DATA_SOURCES)}, got {self.source!r}")
        if self.source == "folder" and not self.folder:
            raise ConfigError('data.source = "folder" needs data.folder')
        if self.source != "folder" and self.folder:
            # else the simulator would train in its place, unannounced
            raise ConfigError(
                f'data.folder is read with data.source = "folder" only (source is {self.source!r})'
            )
        if self.fov not in FOVS:
            raise ConfigError(f"data.fov must be one of {', '.join(FOVS)}, got {self.fov!r}")
        if self.seed < 0 or self.workers < 0 or self.vulnerable_draws < 0:
            raise ConfigError("data.seed, data.workers and data.vulnerable_draws must be ≥ 0")
        if self.vulnerable_draws and self.source != "simulator":
            raise ConfigError("data.vulnerable_draws adds simulated objects: it needs source = simulator")
        if not 0.0 <= self.turns <= 1.0:
            raise ConfigError(f"data.turns is a share of the frames, in [0, 1]; got {self.turns}")
        if self.turns and (self.source != "simulator" or self.fov != "front"):
            raise ConfigError(
                "data.turns casts the simulator's scenes facing other quarters: it needs source = "
                f'simulator and fov = "front" (source is {self.source!r}, fov {self.fov!r})'
            )
        for name, limit in (("columns", MAX_COLUMNS), ("rows", MAX_ROWS)):
            value = getattr(self, name)
            if value is not None and not 2 <= value <= limit:
                raise ConfigError(f"data.{name} must be in [2, {limit}] or unset, got {value}")
        if self.columns is not None and self.columns % 4:
            # refused here, not at the first step: the network halves the image width twice
            raise ConfigError(f"data.columns must be divisible by 4 (or unset), got {self.columns}")


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (:func:`model_export.dataset.augment`).

    flip: probability of mirroring y (the image columns and the sign of azimuth, y and heading).
    max_shift: horizontal pixel shifts are drawn uniformly from [−max_shift, max_shift] (0: none).
    paired_flip: every frame comes with its mirror image, next to it in the same batch (images 2i and
        2i + 1 are a frame, shifted, and that image flipped), so each step sees both orientations of
        the same scenes; ``flip`` is then unused and ``batch_size`` counts images (it must be even:
        ``batch_size / 2`` frames per step). Needed by ``loss.mirror_consistency``.
    """

    flip: float = 0.5
    max_shift: int = 0
    paired_flip: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip <= 1.0:
            raise ConfigError(f"augment.flip must be a probability, got {self.flip}")
        if self.max_shift < 0:
            raise ConfigError(f"augment.max_shift must be ≥ 0, got {self.max_shift}")


@dataclass(frozen=True)
class OptimConfig:
    """Adam with a step decay (the paper: lr 0.002, ×0.99 every 150 iterations)."""

    lr: float = 0.002
    decay: float = 0.99
    decay_every: int = 150
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if not (self.lr > 0 and 0 < self.decay <= 1 and self.decay_every >= 1 and self.weight_decay >= 0):
            raise ConfigError("optim needs lr > 0, 0 < decay ≤ 1, decay_every ≥ 1, weight_decay ≥ 0")


@dataclass(frozen=True)
class ValidationConfig:
    """Validation on sim-val or sim-dev (BEV AP@40 of level "all", 0–70 m, per class).

    every: validate every this many steps and after the last one (0: never).
    frames: the split's first frames (generated once into ``$LASERNET_CACHE_DIR`` by ``ensure_sim_val``).
    split: ``sim-val`` (the split the model card reports) or ``sim-dev`` (disjoint from it: for a run
        whose validation rows will choose a checkpoint, so that sim-val stays unseen).
    mirror: also score the frames mirrored in y (training's flip; the outputs mirrored back), as the
        ``ap40_<class>_mirrored`` columns. A network trained on flips should score alike on both; the
        shipped model's pedestrians drifted to one orientation in a fine-tune, and a choice made on one
        orientation favours what suits it (BENCHMARKS.md "Mirror symmetry"). Doubles validation's time.
    sides: front view only: also score the other three quarters, as the ``ap40_<class>_sides`` columns:
        the split's first frames cast all around, each turned to face its left, back and right quarter
        (:func:`model_export.train.load_side_validation_set`), scored together as one set of 3 × frames.
        What surround detection's side quarters get, and what a run with ``data.turns`` trains for (its
        front rows alone showed only what it cost; BENCHMARKS.md "Training on turned views"), pooled over
        the three and without surround's seam rule, so near but not equal to ``benchmarks/surround.py``'s
        per-quarter AP. Adds 3 × validation's time and holds 3 × frames more images in memory (a 5×64×512
        float32 image is 0.66 MB: 390 MB for 200 frames), both shared among a distributed run's ranks.
    """

    every: int = 0
    frames: int = 20
    split: str = "sim-val"
    mirror: bool = False
    sides: bool = False

    def __post_init__(self) -> None:
        if self.every < 0 or self.frames < 1:
            raise ConfigError("validation.every must be ≥ 0 and validation.frames ≥ 1")
        if self.split not in VALIDATION_SPLITS:
            raise ConfigError(
                f"validation.split must be one of {', '.join(VALIDATION_SPLITS)}, got {self.split!r}"
            )


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    batch_size: images per step and process (the global batch is batch_size × world size).
    iterations: optimizer steps in total (a resumed run continues up to this).
    device: ``cpu`` or ``cuda``; precision: ``fp32`` or ``bf16`` (autocast of the forward pass; the
        loss runs in fp32); channels_last: NHWC memory format for the network and its input.
    threads: torch intra-op threads (None: torch's default, one per core). Where the cores are shared
        (a DataLoader worker, other jobs) set fewer: OpenMP threads spin-waiting for a descheduled
        sibling made steps 10–70× slower on a 2-core machine.
    log_every / checkpoint_every: steps between CSV rows / ``step_N.pt`` checkpoints (``last.pt`` is
        written with every checkpoint and at the end).
    step_checkpoints: False writes ``last.pt`` alone every ``checkpoint_every`` steps, no ``step_N.pt``:
        for a run whose output files are counted (a leased GPU machine returns a few), which still
        loses at most ``checkpoint_every`` steps when it is killed.
    out: the run folder (metrics.csv, checkpoints, config.toml).
    seed: torch seed of the weight initialisation.
    init_trunk_from: a LaserNet checkpoint whose trunk (every layer but the final 1×1 prediction
        convolution) a new run starts from; the prediction layer is initialised fresh, so runs whose
        heads differ (K, σ) or whose losses differ share the same starting features. The trunk's
        config (channels, blocks, input normalisation) must match. Used for the training-side
        ablation at a CPU budget (BENCHMARKS.md); ignored on ``resume``, where the run's own
        ``last.pt`` holds every weight. None: train from scratch.
    init_weights_from: a LaserNet checkpoint whose every weight (trunk and prediction layer) a new
        run starts from: a fine-tune, e.g. with another loss, with a fresh optimizer and the learning
        rate schedule from step 0 (set ``optim.lr`` to go on at the old run's rate). The network
        config must match the checkpoint's in full. Ignored on ``resume``; not with ``init_trunk_from``.
    freeze_trunk: train the prediction layer alone on the trunk of ``init_trunk_from`` or
        ``init_weights_from``, which keeps its weights and batch-norm statistics (no backward pass
        through it).
    dist_timeout_s: under torchrun, how long a rank waits in a collective before the run fails: the
        other ranks wait at a barrier while rank 0 simulates the validation frames on a machine's first
        run, and NCCL's own default (10 minutes; gloo's is 30) is shorter than a large split can take
        (0.19 s a frame with its side quarters on one core of a 2-core AMD EPYC VM, measured 2026-12-24:
        about 3100 frames in 10 minutes; paper.toml's 200 take 40 s). Not a resume key.
    """

    network: LaserNetConfig = field(default_factory=LaserNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    batch_size: int = 2
    iterations: int = 1000
    device: str = "cpu"
    precision: str = "fp32"
    channels_last: bool = False
    threads: int | None = None
    log_every: int = 10
    checkpoint_every: int = 500
    step_checkpoints: bool = True
    out: str = "runs/lasernet"
    seed: int = 0
    init_trunk_from: str | None = None
    init_weights_from: str | None = None
    freeze_trunk: bool = False
    dist_timeout_s: float = 1800.0

    def __post_init__(self) -> None:
        if self.device not in DEVICES:
            raise ConfigError(f"device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.batch_size < 1 or self.iterations < 0 or self.log_every < 1 or self.checkpoint_every < 1:
            raise ConfigError("batch_size, log_every, checkpoint_every must be ≥ 1 and iterations ≥ 0")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"threads must be ≥ 1 or unset, got {self.threads}")
        if not self.dist_timeout_s > 0:  # inf and NaN are refused as every float field's
            raise ConfigError(
                f"dist_timeout_s must be a positive number of seconds, got {self.dist_timeout_s}"
            )
        if self.init_trunk_from is not None and self.init_weights_from is not None:
            raise ConfigError("init_trunk_from and init_weights_from exclude each other: set one")
        if self.freeze_trunk and self.init_trunk_from is None and self.init_weights_from is None:
            raise ConfigError("freeze_trunk needs init_trunk_from or init_weights_from (a trunk to keep)")
        labelled = list(dict.fromkeys(KITTI_CLASS_MAP.values()))
        unlabelled = [name for name in self.network.class_names if name not in labelled]
        if unlabelled:
            # matched by name: a class "car" got no label and trained as background, unseen until evaluate
            raise ConfigError(
                f"network.class_names: no label maps to {', '.join(map(repr, unlabelled))}: the simulator's "
                f"and KITTI's types map to {', '.join(labelled)} (model_export.data.kitti.KITTI_CLASS_MAP)"
            )
        symmetry = self.loss.corner_symmetry
        if symmetry is not None and len(symmetry) != self.network.num_classes:
            raise ConfigError(
                f"loss.corner_symmetry needs one entry per class ({', '.join(self.network.class_names)}), "
                f"got {list(symmetry)}"
            )
        weights = self.loss.class_weights
        if weights is not None and len(weights) != self.network.num_classes + 1:
            raise ConfigError(
                "loss.class_weights needs the background's weight, then one per class "
                f"({', '.join(self.network.class_names)}), got {list(weights)}"
            )
        if self.augment.paired_flip and self.batch_size % 2:
            raise ConfigError(
                f"augment.paired_flip puts a frame and its mirror image in one batch: batch_size must be "
                f"even, got {self.batch_size}"
            )
        if self.validation.sides and self.data.fov != "front":
            raise ConfigError(
                "validation.sides scores the quarters a front-view model sees turned: it needs "
                f'data.fov = "front", got {self.data.fov!r}'
            )
        if self.loss.mirror_consistency > 0 and not self.augment.paired_flip:
            raise ConfigError(
                "loss.mirror_consistency compares each frame's outputs with its mirror image's: it needs "
                "augment.paired_flip = true"
            )


# ------------------------------------------------------------------------------------------ conversion


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp)


@dataclass(frozen=True)
class _BareOverride:
    """An unquoted ``--set`` value that TOML reads as other than a string: ``parsed`` for a field of that
    type, its ``text`` for a string field (``data.folder=2011_09_26`` is a folder, not 20110926)."""

    parsed: Any
    text: str


def _admits_str(tp: Any) -> bool:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return str in typing.get_args(tp)
    return tp is str


def _coerce(tp: Any, value: Any, key: str) -> Any:
    """``value`` (from TOML or an override) as the annotated type ``tp``; ConfigError when it is not one."""
    if isinstance(value, _BareOverride):
        if _admits_str(tp):
            return value.text
        value = value.parsed
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if type(None) in typing.get_args(tp) and (value is None or value in ("none", "None", "null")):
            return None
        errors = []
        for arg in args:
            try:
                return _coerce(arg, value, key)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{key}: {value!r} fits none of {tp}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} is a table ([{key}]), got {value!r}")
        return _build(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(f"{key} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(
                f"{key} must be one of {', '.join(str(m.value) for m in tp)}, got {value!r}"
            ) from None
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key} must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key} must be an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ConfigError(f"{key} must be a finite number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key} must be a string, got {value!r}")
    raise ConfigError(f"{key}: unsupported field type {_type_name(tp)}")


def _build(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config key {where}{unknown[0]} (known {'in [' + prefix + ']' if prefix else 'keys'}: "
            f"{', '.join(names)})"
        )
    kwargs = {
        name: _coerce(hints[name], value, f"{prefix}.{name}" if prefix else name)
        for name, value in data.items()
    }
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"[{prefix or 'top level'}] {error}") from None


#: The network's per-class settings whose defaults belong to the default classes by name.
_PER_CLASS_KEYS = ("components_per_class", "size_priors")


def _per_class_defaults(network: Any) -> Any:
    """``network`` (the ``[network]`` table) with the per-class keys it leaves out taken by class name
    from the defaults: they went by position, and ``class_names = ["pedestrian", "vehicle", "bike"]``
    trained pedestrians as 3 components of a 4 m prior."""
    if not isinstance(network, Mapping) or "class_names" not in network:
        return network
    names = network["class_names"]
    if (
        isinstance(names, str)
        or not isinstance(names, Sequence)
        or not all(isinstance(n, str) for n in names)
    ):
        return network  # the dataclass says what is wrong with it
    left_out = [key for key in _PER_CLASS_KEYS if key not in network]
    defaults = LaserNetConfig()
    if not left_out or tuple(names) == defaults.class_names:
        return network
    if any(n not in defaults.class_names for n in names):
        return network  # no label maps to it: refused as such by the config's check
    index = [defaults.class_names.index(n) for n in names]
    filled = dict(network)
    for key in left_out:
        filled[key] = [
            list(v) if isinstance(v, tuple) else v for v in (getattr(defaults, key)[i] for i in index)
        ]
    return filled


def config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """A :class:`TrainConfig` from nested plain data (as TOML gives); missing keys take the defaults (the
    network's per-class ones by class name: :func:`_per_class_defaults`)."""
    if isinstance(data, Mapping) and "network" in data:
        data = {**data, "network": _per_class_defaults(data["network"])}
    return _build(TrainConfig, data)


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


#: ``data`` keys that change how the frames are made, never which: a resumed run and checkpoints of one run
#: may differ in them (the simulator's worker count, chosen per machine).
DATA_KEYS_NOT_IN_THE_STREAM = ("workers",)


def data_stream(data: Mapping[str, Any] | None) -> dict[str, Any]:
    """A config's ``data`` table (as :func:`config_to_dict` writes it) less
    :data:`DATA_KEYS_NOT_IN_THE_STREAM`: what two runs compare to know whether they saw the same frames."""
    return {k: v for k, v in (data or {}).items() if k not in DATA_KEYS_NOT_IN_THE_STREAM}


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """Nested plain data (None fields left out, as TOML cannot hold them); :func:`config_from_dict`
    inverts it."""
    return _plain(dataclasses.asdict(config))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def config_to_toml(config: TrainConfig) -> str:
    """The config as a TOML file that :func:`load_train_config` reads back to an equal config."""
    data = config_to_dict(config)
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, table in data.items():
        if isinstance(table, dict):
            lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def format_override(key: str, value: Any) -> str:
    """The ``--set`` text that :func:`parse_override` reads back as ``key`` (dotted) and ``value`` (a bool,
    number, string or list of them, as a config holds)."""
    return f"{key}={_toml_value(value)}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` → (["a", "b"], value); the value is parsed as TOML, else kept as a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set expects key.sub=value, got {text!r}")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.split("."), value


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A deep copy of ``data`` with every ``key.sub=value`` override set (later ones win)."""

    def copy(node: Any) -> Any:
        return {k: copy(v) for k, v in node.items()} if isinstance(node, Mapping) else node

    result = copy(data)
    for text in overrides:
        path, value = parse_override(text)
        raw = text.partition("=")[2].strip()
        if not isinstance(value, (str, Mapping)) and raw[:1] not in ("[", "'", '"'):
            value = _BareOverride(value, raw)
        node = result
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {text!r}: {part} is not a table")
            node = child
        _merge(node, {path[-1]: value})
    return result


def _merge(into: dict[str, Any], table: Mapping[str, Any]) -> None:
    """Set ``table``'s keys in ``into``; an inline table into a table sets its keys, as dotted ones would
    (it replaced the whole table, and the file's other keys of it fell back to their defaults unsaid)."""
    for key, value in table.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def load_train_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """The config of a TOML file (None: the defaults) with ``overrides`` applied."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as handle:
                data = tomllib.load(handle)
        except OSError as error:
            raise ConfigError(f"{path}: cannot read the config ({error.strerror})") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"{path}: not valid TOML ({error})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not valid TOML (not UTF-8 text: is it a config file?)") from None
    try:
        return config_from_dict(apply_overrides(data, overrides))
    except ConfigError as error:
        if path is None:
            raise
        # Name what is wrong: the file, unless the file alone is fine and an override broke it.
        blame = str(path)
        if overrides:
            try:
                config_from_dict(data)
                blame = "--set"
            except ConfigError:
                pass
        raise ConfigError(f"{blame}: {error}") from None
