"""What a LaserNet ``.onnx`` file says about itself: the metadata contract between export and runtime.

The exporter (``model_export.export``) writes these keys into the model's ``metadata_props``; the
:class:`service.detector.Detector` reads them back and needs nothing else. Every value is a JSON
string (ONNX metadata values are strings), keys are prefixed ``lasernet.``:

=============================  ==========================================================================
``lasernet.format``            ``"lasernet-onnx"``
``lasernet.format_version``    ``1`` (this runtime reads :data:`MODEL_FORMAT_VERSION` only)
``lasernet.model_name``        e.g. ``"lasernet"``
``lasernet.model_version``     free text, e.g. ``"0.1.0"`` or a training run id
``lasernet.classes``           ``["vehicle", "pedestrian", "bike"]`` (the C class planes, in order)
``lasernet.components``        K_c per class, e.g. ``[3, 1, 1]``
``lasernet.sensor``            the sensor model (:meth:`service.sensor.SensorModel.to_dict`)
``lasernet.image``             ``{"height": 64, "width": 512, "fov": "front", "row_mode": "laser"}``
``lasernet.postprocess``       :class:`service.postprocess.PostprocessConfig` defaults (no class fields;
                               ``max_candidates``, ``max_detections`` and ``min_score`` may be
                               absent, as in files written before they existed: then this
                               runtime's defaults apply; ``null`` means unbounded;
                               ``class_thresholds``, ``class_bin_sizes`` and
                               ``class_min_scores``, one value per class, are present only
                               when set, ``probability_score`` and ``mean_only`` only when true)
``lasernet.heights``           the z / h rule: ``{"bottom_percentile": 5, "min_height": [...]}`` (m)
``lasernet.training_digest``   sha256 hex of the weights and the network config
``lasernet.exported_at``       ISO 8601 UTC time of the export
``lasernet.precision``         ``"fp32"``, ``"int8-qdq"`` or ``"int8-qdq-w7"`` (7-bit weights)
``lasernet.network``           the network config (provenance; the runtime does not read it)
``lasernet.heading_symmetry``  optional, per class the turns of a box the model does not tell apart, 1, 2
                               or 4 (training's ``loss.corner_symmetry``): its headings are known modulo
                               360°, 180° or 90° (:attr:`ModelMetadata.heading_periods`); absent from
                               files written before it (then unknown)
=============================  ==========================================================================

The graph's input is ``range_image`` float32[B, 5, H, W] and its outputs are :data:`OUTPUT_NAMES`
(DESIGN.md's ONNX contract).

A file is not trusted further than this contract: values must have their JSON types (``"false"`` is not a
boolean, ``2.7`` not an iteration count), the name and version are one printable line of at most 200
characters, class names are distinct (ignoring case), without ``,`` or ``:`` (they name the score floors,
``CLASS:SCORE,...``) or spaces at their ends, and mean shift runs at most
:data:`service.postprocess.MAX_ITERATIONS` iterations; a file that breaks a rule is refused at load
(ModelError), its value quoted short.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from service.errors import ModelError, SensorModelError, quoted
from service.nms import NmsMode
from service.postprocess import PostprocessConfig
from service.range_image import FOVS, RangeImageConfig, RowMode
from service.sensor import SensorModel, uniform_variant
from service.sweep import MAX_COORDINATE

__all__ = [
    "HEADING_SYMMETRIES",
    "INPUT_NAME",
    "MAX_TEXT",
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "OUTPUT_NAMES",
    "PRECISIONS",
    "HeightRule",
    "ModelError",
    "ModelMetadata",
    "check_text",
]

MODEL_FORMAT = "lasernet-onnx"
MODEL_FORMAT_VERSION = 1
INPUT_NAME = "range_image"
OUTPUT_NAMES = ("class_probs", "corners", "log_sigma", "mixture_weights")
#: int8-qdq-w7: weights in 7 bits (``lasernet export --int8 --int8-weight-bits 7``), for CPUs without VNNI
PRECISIONS = ("fp32", "int8-qdq", "int8-qdq-w7")
_PREFIX = "lasernet."
# Post-processing fields added after format version 1 was first written: optional in a file.
_BOUNDS = ("max_candidates", "max_detections", "min_score")
# Per-class post-processing settings, optional in a file (absent: the single value for every class).
_PER_CLASS = ("class_thresholds", "class_bin_sizes", "class_min_scores")
#: The turns of a box a model may not tell apart: none (1), a half turn (2), a quarter turn (4).
HEADING_SYMMETRIES = (1, 2, 4)
#: the longest model name, version, digest or export time (characters)
MAX_TEXT = 200

_REQUIRED = (
    "format",
    "format_version",
    "model_name",
    "model_version",
    "classes",
    "components",
    "sensor",
    "image",
    "postprocess",
    "heights",
    "training_digest",
    "exported_at",
    "precision",
)


@dataclass(frozen=True)
class HeightRule:
    """How a detection's z and h come from its member points (the network predicts BEV boxes only).

    bottom = the ``bottom_percentile``-th percentile of the member points' z (a low percentile rather
    than the minimum, so that one stray ground return does not stretch the box); top = the highest
    member z; when top − bottom is below the class's ``min_height`` (an object seen only from above, its
    lower part hidden), the bottom is lowered to top − min_height. z is the middle of [bottom, top] (the
    volume centre, as the KITTI reader's boxes) and h = top − bottom.

    The default minimum heights are the 5th percentiles of the KITTI training labels' h
    (``shared/data/kitti_train_labels_lidar.csv``): vehicle 1.37 m, pedestrian 1.48 m, bike 1.59 m.
    """

    bottom_percentile: float = 5.0
    min_height: tuple[float, ...] = (1.37, 1.48, 1.59)

    def __post_init__(self) -> None:
        if not 0.0 <= self.bottom_percentile <= 100.0:
            raise ValueError(f"bottom_percentile must lie in [0, 100], got {self.bottom_percentile}")
        # bounded as a sweep's coordinates are: 1e300 m became an infinite height in gRPC's float32
        if not all(math.isfinite(h) and 0 <= h <= MAX_COORDINATE for h in self.min_height):
            raise ValueError(
                f"min_height must be non-negative metres, at most {MAX_COORDINATE:g}, got {self.min_height}"
            )
        object.__setattr__(self, "min_height", tuple(float(h) for h in self.min_height))

    def to_dict(self) -> dict[str, Any]:
        return {"bottom_percentile": self.bottom_percentile, "min_height": list(self.min_height)}


@dataclass(frozen=True, eq=False)
class ModelMetadata:
    """Everything the runtime needs to know about a model (module docstring for the stored form)."""

    model_name: str
    model_version: str
    sensor: SensorModel
    image: RangeImageConfig
    height: int
    width: int
    postprocess: PostprocessConfig
    heights: HeightRule
    training_digest: str
    exported_at: str
    precision: str = "fp32"
    network: Mapping[str, Any] = field(default_factory=dict)
    #: per class 1, 2 or 4: the turns (of 360°/n) of a box the model was trained not to tell apart; None:
    #: not recorded (a file exported before the key existed)
    heading_symmetry: tuple[int, ...] | None = None

    @property
    def heading_periods(self) -> dict[str, float]:
        """Per class name, the period (radians) modulo which the model knows a box's heading: 2π, π or π/2
        (a box turned by it has the same corners, up to their order); empty when not recorded."""
        if self.heading_symmetry is None:
            return {}
        return {
            name: 2 * math.pi / turns
            for name, turns in zip(self.class_names, self.heading_symmetry, strict=True)
        }

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.postprocess.class_names

    @property
    def components_per_class(self) -> tuple[int, ...]:
        return self.postprocess.components_per_class

    @property
    def max_components(self) -> int:
        return max(self.components_per_class)

    def to_props(self) -> dict[str, str]:
        """The ``metadata_props`` of the ONNX file: key → JSON text."""
        pp = self.postprocess
        values: dict[str, Any] = {
            "format": MODEL_FORMAT,
            "format_version": MODEL_FORMAT_VERSION,
            "model_name": self.model_name,
            "model_version": self.model_version,
            "classes": list(pp.class_names),
            "components": list(pp.components_per_class),
            "sensor": self.sensor.to_dict(),
            "image": {
                "height": self.height,
                "width": self.width,
                "fov": self.image.fov,
                "row_mode": self.image.row_mode.value,
            },
            "postprocess": {
                "mean_widths": list(pp.mean_widths),
                "probability_threshold": pp.probability_threshold,
                "bin_size": pp.bin_size,
                "iterations": pp.iterations,
                "mean_shift": pp.mean_shift,
                "nms": pp.nms.value,
                "fixed_iou_threshold": pp.fixed_iou_threshold,
                "min_sigma": pp.min_sigma,
                "max_sigma": pp.max_sigma,
                "max_candidates": pp.max_candidates,
                "max_detections": pp.max_detections,
                "min_score": pp.min_score,
                # Written only when set, so a file without them is byte-for-byte what it was before they
                # existed. A runtime older than them ignores them (and uses the one value for all).
                **{name: list(getattr(pp, name)) for name in _PER_CLASS if getattr(pp, name) is not None},
                **({"probability_score": True} if pp.probability_score else {}),
                **({"mean_only": True} if pp.mean_only else {}),
            },
            "heights": self.heights.to_dict(),
            "training_digest": self.training_digest,
            "exported_at": self.exported_at,
            "precision": self.precision,
            "network": dict(self.network),
            # Written only when known, so a file without it is what it was before the key existed.
            **({} if self.heading_symmetry is None else {"heading_symmetry": list(self.heading_symmetry)}),
        }
        return {_PREFIX + k: json.dumps(v, allow_nan=False, sort_keys=True) for k, v in values.items()}

    @classmethod
    def from_props(cls, props: Mapping[str, str]) -> ModelMetadata:
        """Parse and validate ``metadata_props``.

        Raises:
            ModelError: a key is missing, a value is not JSON of the right form, or the format or its
                version is not the one this runtime reads.
        """
        missing = [_PREFIX + k for k in _REQUIRED if _PREFIX + k not in props]
        if missing:
            raise ModelError(
                f"model metadata is missing {', '.join(missing)} (was the file written by `lasernet export`?)"
            )
        values: dict[str, Any] = {}
        for key in (*_REQUIRED, "network", "heading_symmetry"):
            text = props.get(_PREFIX + key)
            if text is None:
                continue
            try:
                values[key] = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ModelError(f"model metadata {_PREFIX}{key} is not valid JSON ({exc})") from None
            except ValueError as exc:  # an integer past Python's digit limit
                raise ModelError(
                    f"model metadata {_PREFIX}{key} holds a number that cannot be read ({exc})"
                ) from None
            except RecursionError:  # nested deeper than the parser goes: no exporter writes that
                raise ModelError(f"model metadata {_PREFIX}{key} is nested too deeply to be read") from None
        if values["format"] != MODEL_FORMAT:
            raise ModelError(f"model metadata format is {values['format']!r}, expected {MODEL_FORMAT!r}")
        version = values["format_version"]
        # True == 1 and 1.0 == 1 in Python: only the integer itself is the version
        if type(version) is not int or version != MODEL_FORMAT_VERSION:
            raise ModelError(
                f"unknown model format version {values['format_version']!r} "
                f"(this runtime reads version {MODEL_FORMAT_VERSION})"
            )
        try:
            return cls._build(values)
        except ModelError:
            raise
        except (KeyError, TypeError, ValueError, OverflowError, RecursionError, SensorModelError) as exc:
            detail = f"missing field {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ModelError(f"model metadata is malformed: {detail}") from None

    @classmethod
    def _build(cls, values: dict[str, Any]) -> ModelMetadata:
        classes = values["classes"]
        components = values["components"]
        if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
            raise ModelError(f"model metadata classes must be a list of names, got {quoted(classes)}")
        if not isinstance(components, list) or not all(
            isinstance(k, int) and not isinstance(k, bool) for k in components
        ):
            raise ModelError(
                f"model metadata components must be a list of integers, got {quoted(components)}"
            )
        pp = dict(values["postprocess"])
        # Absent from files written before the bounds existed: this runtime's defaults apply.
        bounds = {f.name: pp.get(f.name, f.default) for f in fields(PostprocessConfig) if f.name in _BOUNDS}
        if bounds["min_score"] is not None:  # true would pass as 1 to a numeric check
            bounds["min_score"] = _number(bounds["min_score"], "postprocess.min_score")
        per_class = {name: pp[name] for name in _PER_CLASS if pp.get(name) is not None}
        probability_score, mean_only = pp.get("probability_score", False), pp.get("mean_only", False)
        for name, flag in (("probability_score", probability_score), ("mean_only", mean_only)):
            if not isinstance(flag, bool):
                raise ModelError(
                    f"model metadata postprocess.{name} must be true or false, got {quoted(flag)}"
                )
        widths = pp["mean_widths"]
        if not isinstance(widths, list):
            raise ModelError(f"model metadata postprocess.mean_widths must be a list, got {quoted(widths)}")
        threshold = pp["probability_threshold"]
        # JSON's own types as written by export, not what Python would convert: "false" is true to bool(),
        # "0.5" a number to float(), 2.7 an iteration count to int().
        postprocess = PostprocessConfig(
            class_names=tuple(classes),
            components_per_class=tuple(components),
            mean_widths=tuple(_number(w, "postprocess.mean_widths") for w in widths),
            probability_threshold=None
            if threshold is None
            else _number(threshold, "postprocess.probability_threshold"),
            bin_size=_number(pp["bin_size"], "postprocess.bin_size"),
            iterations=pp["iterations"],
            mean_shift=pp["mean_shift"],
            nms=NmsMode(pp["nms"]),
            fixed_iou_threshold=_number(pp["fixed_iou_threshold"], "postprocess.fixed_iou_threshold"),
            min_sigma=_number(pp["min_sigma"], "postprocess.min_sigma"),
            max_sigma=_number(pp["max_sigma"], "postprocess.max_sigma"),
            **bounds,
            **per_class,
            probability_score=probability_score,
            mean_only=mean_only,
        )
        image = values["image"]
        if image["fov"] not in FOVS:
            raise ModelError(f"model metadata fov must be one of {', '.join(FOVS)}, got {image['fov']!r}")
        height, width = image["height"], image["width"]
        for name, value in (("height", height), ("width", width)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ModelError(f"model metadata image {name} must be a positive integer, got {value!r}")
        sensor = SensorModel.from_dict(values["sensor"])
        mode = image.get("row_mode", RowMode.LASER.value)
        try:
            # a uniform image has as many rows as the model's height; a laser image one per laser
            config = RangeImageConfig(
                fov=image["fov"],
                columns=width,
                row_mode=mode,
                rows=height if mode == RowMode.UNIFORM.value else None,
            )
        except ValueError as exc:
            raise ModelError(f"model metadata image: {exc}") from None
        if config.height(sensor) != height:
            raise ModelError(
                f"model metadata image height {height} disagrees with its sensor's "
                f"{config.height(sensor)} rows"
            )
        if config.row_mode == RowMode.UNIFORM:
            # Refused here, not on every request: a sensor without an elevation span has no uniform rows,
            # and each sweep's range image would fail as if the sweep were at fault (a 400).
            try:
                uniform_variant(sensor, height)
            except SensorModelError as exc:
                raise ModelError(f"model metadata image: uniform rows of its sensor: {exc}") from None
        rule = values["heights"]
        min_height = rule["min_height"]
        if not isinstance(min_height, list):
            raise ModelError(f"model metadata heights.min_height must be a list, got {quoted(min_height)}")
        heights = HeightRule(
            bottom_percentile=_number(rule["bottom_percentile"], "heights.bottom_percentile"),
            min_height=tuple(_number(h, "heights.min_height") for h in min_height),
        )
        if len(heights.min_height) != len(classes):
            raise ModelError(
                f"model metadata heights.min_height has {len(heights.min_height)} entries for "
                f"{len(classes)} classes"
            )
        if values["precision"] not in PRECISIONS:
            raise ModelError(
                f"model metadata precision must be one of {', '.join(PRECISIONS)}, "
                f"got {values['precision']!r}"
            )
        for key in ("model_name", "model_version", "training_digest", "exported_at"):
            check_text(key, values[key])
        return cls(
            model_name=values["model_name"],
            model_version=values["model_version"],
            sensor=sensor,
            image=config,
            height=height,
            width=width,
            postprocess=postprocess,
            heights=heights,
            training_digest=values["training_digest"],
            exported_at=values["exported_at"],
            precision=values["precision"],
            network=values.get("network") or {},
            heading_symmetry=_heading_symmetry(values.get("heading_symmetry"), len(classes)),
        )


def check_text(key: str, value: object) -> None:
    """Refuse (ModelError) a ``model_name``, ``model_version``, ``training_digest`` or ``exported_at`` that
    is not one printable line of 1 to :data:`MAX_TEXT` characters; the exporter checks what it is given by
    the same rule, so that it never writes a file the runtime refuses."""
    # echoed in every answer and in log lines: one printable line of bounded length (a model file could
    # otherwise make each answer megabytes, or write control characters into clients' logs)
    if not isinstance(value, str) or not 0 < len(value) <= MAX_TEXT or not value.isprintable():
        raise ModelError(
            f"model metadata {key} must be printable text of 1 to {MAX_TEXT} characters, got {quoted(value)}"
        )


def _heading_symmetry(value: object, classes: int) -> tuple[int, ...] | None:
    if value is None:
        return None
    if (
        not isinstance(value, list)
        or len(value) != classes
        or not all(isinstance(v, int) and not isinstance(v, bool) and v in HEADING_SYMMETRIES for v in value)
    ):
        raise ModelError(
            f"model metadata heading_symmetry must list one of {list(HEADING_SYMMETRIES)} per class "
            f"({classes}), got {quoted(value)}"
        )
    return tuple(value)


def _number(value: object, name: str) -> float:
    """A JSON number of the metadata as a float; a string, a boolean or null is refused."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ModelError(f"model metadata {name} must be a number, got {quoted(value)}")
    return float(value)


#: ModelProto's field number of ``metadata_props`` (onnx.proto: ``repeated StringStringEntryProto``).
_METADATA_PROPS_FIELD = 14


def repeated_metadata_keys(model: bytes) -> list[str]:
    """The ``lasernet.*`` metadata keys an ONNX file (``model``, its serialized ModelProto) holds more than
    once, sorted; [] for bytes that are no protobuf (onnxruntime names that problem).

    onnxruntime's ``custom_metadata_map`` keeps the last of each key, so two contradicting
    ``lasernet.postprocess`` entries loaded silently, the second winning (``onnx.checker`` refuses such a
    file). Only the top level of the message is walked: the graph, one length-delimited field, is skipped
    by its length, so this reads a few bytes of a file of any size."""
    counts: dict[bytes, int] = {}  # by the key's bytes: two keys that are no UTF-8 are not one
    prefix = _PREFIX.encode()
    try:
        for number, value in _fields(model):
            if number != _METADATA_PROPS_FIELD or not isinstance(value, memoryview):
                continue
            for entry_number, key in _fields(value):
                if entry_number == 1 and isinstance(key, memoryview) and bytes(key).startswith(prefix):
                    counts[bytes(key)] = counts.get(bytes(key), 0) + 1
    except ValueError:
        return []
    return sorted(key.decode("utf-8", "replace") for key, count in counts.items() if count > 1)


def _fields(message: bytes | memoryview) -> Iterator[tuple[int, int | memoryview]]:
    """The (field number, value) pairs of one protobuf message's top level: ints for varint and fixed
    fields, views (no copy: the graph is most of the file) for length-delimited ones; groups (the
    deprecated wire types 3 and 4, which onnx still parses as unknown fields) are skipped. Raises
    ValueError on bytes that are no protobuf."""
    view, at = memoryview(message), 0
    while at < len(view):
        number, wire, value, at = _field(view, at)
        if wire == 4:
            raise ValueError("a group's end without its start")
        if value is not None:
            yield number, value


def _field(view: memoryview, at: int) -> tuple[int, int, int | memoryview | None, int]:
    """The field whose tag starts at ``at``: (its number, its wire type, its value, None for a group's
    start or end, the position after it: after a group's end tag for a group's start)."""
    key, at = _varint(view, at)
    number, wire = key >> 3, key & 7
    value: int | memoryview | None = None
    if wire == 0:
        value, at = _varint(view, at)
    elif wire == 1 or wire == 5:
        size = 8 if wire == 1 else 4
        if at + size > len(view):
            raise ValueError("truncated fixed field")
        value, at = int.from_bytes(view[at : at + size], "little"), at + size
    elif wire == 2:
        length, at = _varint(view, at)
        if at + length > len(view):
            raise ValueError("truncated length-delimited field")
        value, at = view[at : at + length], at + length
    elif wire == 3:  # a group: its fields up to its own end tag (nested as deep as protobuf parsed it)
        while True:
            if at >= len(view):
                raise ValueError("unterminated group")
            inner, inner_wire, _, at = _field(view, at)
            if inner_wire == 4:
                if inner != number:
                    raise ValueError("mismatched group end")
                break
    elif wire != 4:
        raise ValueError(f"wire type {wire}")
    return number, wire, value, at


def _varint(view: memoryview, at: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if at >= len(view) or shift > 63:
            raise ValueError("truncated or overlong varint")
        byte = view[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, at
        shift += 7
