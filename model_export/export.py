"""Export a LaserNet checkpoint (or model) to one self-describing ONNX file.

The file follows DESIGN.md's ONNX contract: input ``range_image`` float32[B, 5, H, W] of raw channel
values (the normalisation is part of the graph), outputs ``class_probs``, ``corners``, ``log_sigma``,
``mixture_weights``; batch and width are dynamic axes, the height (the sensor's lasers) is fixed.
Its ``metadata_props`` carry everything :class:`service.detector.Detector` needs
(:mod:`service.model_metadata`), so the runtime reads nothing but the ``.onnx`` file.

torch is imported when an export runs, not with this module, so that ``lasernet --help`` (which
registers :func:`add_export_command`) works in a serving install without torch. The exporter is
torch's TorchScript-based one (``dynamo=False``): it needs no extra package (the
dynamo exporter needs ``onnxscript``) and handles this static, convolution-only graph exactly.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import sys
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from model_export.files import replacing
from model_export.quantize import CALIBRATION_FRAMES, SIMULATED_SOURCES
from service import __version__
from service.cli_args import add_sweep_options, int_at_least
from service.model_metadata import (
    HEADING_SYMMETRIES,
    INPUT_NAME,
    OUTPUT_NAMES,
    HeightRule,
    ModelError,
    ModelMetadata,
    check_text,
)
from service.nms import NmsMode
from service.postprocess import PostprocessConfig, with_overrides
from service.range_image import RangeImageConfig, RowMode
from service.sensor import SensorModel, default_sensor_model

if TYPE_CHECKING:
    from model_export.loss import LossConfig
    from model_export.network import LaserNet, LaserNetConfig

__all__ = ["OPSET", "add_export_command", "export_onnx", "training_digest", "write_metadata"]

#: The ONNX opset of every exported model (17: LayerNorm-era, supported by onnxruntime ≥ 1.14).
OPSET = 17
#: The opsets ``lasernet export`` takes: 11 (dynamic Pad) to 23, each of which torch 2.13 exports this
#: network at (older ones lack ops it uses; outside the range torch fails after printing its whole graph).
OPSETS = range(11, 24)

# Which axes of each tensor are dynamic: batch and width (DESIGN.md).
_DYNAMIC_AXES = {
    INPUT_NAME: {0: "batch", 3: "width"},
    "class_probs": {0: "batch", 3: "width"},
    "corners": {0: "batch", 5: "width"},
    "log_sigma": {0: "batch", 4: "width"},
    "mixture_weights": {0: "batch", 4: "width"},
}


def training_digest(model: LaserNet) -> str:
    """sha256 (hex) of the weights and the network config: names, dtypes, shapes and bytes of every
    state-dict tensor in name order, then the config as canonical JSON. Equal weights give equal digests."""
    import torch

    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        value = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    digest.update(json.dumps(model.config.to_dict(), sort_keys=True).encode())
    return digest.hexdigest()


def _load(
    checkpoint_or_model: LaserNet | str | os.PathLike[str],
) -> tuple[LaserNet, SensorModel | None, str, RangeImageConfig, tuple[int, ...] | None, LossConfig | None]:
    """(model in eval mode, the checkpoint's sensor model or None, a default version string, the range
    image it was trained on: :func:`training_image`, its heading symmetry: :func:`training_symmetry`, its
    training loss: :func:`training_loss`)."""
    from model_export.network import LaserNet

    if isinstance(checkpoint_or_model, LaserNet):
        return checkpoint_or_model, None, __version__, RangeImageConfig(), None, None
    from model_export.checkpoint import load_checkpoint

    model, state = load_checkpoint(checkpoint_or_model)
    version = f"{__version__}+step{state.step}"
    extra = state.extra
    return model, state.sensor, version, training_image(extra), training_symmetry(extra), training_loss(extra)


def training_symmetry(extra: dict) -> tuple[int, ...] | None:
    """The heading symmetry a checkpoint's run trained its boxes with, per class: ``loss.corner_symmetry``
    of its training config (``extra["train_config"]``), all 1 (the paper: the ground-truth heading is the
    target) when the run left it unset; None for a checkpoint without a training config (unknown)."""
    config = extra.get("train_config")
    if not isinstance(config, dict):
        return None
    symmetry = (config.get("loss") or {}).get("corner_symmetry")
    if symmetry is None:
        classes = (config.get("network") or {}).get("class_names")
        return None if classes is None else (1,) * len(classes)
    return tuple(int(v) for v in symmetry)


def training_image(extra: dict) -> RangeImageConfig:
    """The range image a checkpoint's run trained on, from its training config (``extra["train_config"]``,
    written by ``lasernet train``): ``data.fov``, ``data.columns``, and ``data.rows`` (uniform rows) or one
    row per laser. A checkpoint without one (written by hand, or before it was recorded): front 90°, the
    sensor's columns, laser rows."""
    data = (extra.get("train_config") or {}).get("data") or {}
    rows = data.get("rows")
    return RangeImageConfig(
        fov=data.get("fov", "front"),
        columns=data.get("columns"),
        row_mode=RowMode.LASER if rows is None else RowMode.UNIFORM,
        rows=rows,
    )


def default_heights(class_names: Sequence[str]) -> HeightRule:
    """The height rule an export writes by default: each default class (vehicle, pedestrian, bike) keeps
    its KITTI minimum height by name, in any order or subset; another class measures h from its points
    alone (0). It went by the number of classes: reordered classes took each other's heights, and a
    vehicle-and-bike model none."""
    default = HeightRule()
    by_name = dict(zip(PostprocessConfig().class_names, default.min_height, strict=True))
    return HeightRule(
        bottom_percentile=default.bottom_percentile,
        min_height=tuple(by_name.get(name, 0.0) for name in class_names),
    )


def default_postprocess(cfg: LaserNetConfig, loss: LossConfig | None = None) -> PostprocessConfig:
    """The runtime defaults an export writes for a network (and training's validation runs): KITTI mean
    widths for the default classes, else the network's size-prior widths; the mean shift of the training
    loss (``loss``: on or off, Δ and iterations; None: the paper's), so a model is scored as it was
    trained (the paper's Table 3 varies mean shift as one setting of the detector); for a network
    without σ (``predict_sigma`` false) the class probability as the score and fixed NMS
    (``PostprocessConfig.mean_only``)."""
    defaults = PostprocessConfig()
    widths = defaults.mean_widths
    if cfg.class_names != defaults.class_names:
        widths = tuple(w for _, w in cfg.size_priors)
    shift = (
        {}
        if loss is None
        else {"mean_shift": loss.mean_shift, "bin_size": loss.bin_size, "iterations": loss.iterations}
    )
    sigma_free = {} if cfg.predict_sigma else {"mean_only": True, "nms": NmsMode.FIXED}
    return PostprocessConfig(
        class_names=cfg.class_names,
        components_per_class=cfg.components_per_class,
        mean_widths=widths,
        **shift,
        **sigma_free,
    )


#: The loss keys the exported post-processing takes from the run (its mean shift's, as the loss ran it).
MEAN_SHIFT_KEYS = ("mean_shift", "bin_size", "iterations")


def training_loss(extra: dict) -> LossConfig | None:
    """The loss config a checkpoint's run trained with (``extra["train_config"]``), None without one.

    A config that no longer reads whole (a key of another version, in any table) gives its mean shift's
    keys alone (:data:`MEAN_SHIFT_KEYS`, what the export takes from it), the rest at their defaults: the
    whole loss fell back to the paper's, and a run trained without mean shift was exported with it,
    unsaid. None too when even those do not read (with a warning on stderr: the paper's are used)."""
    config = extra.get("train_config")
    if not isinstance(config, dict):
        return None
    from model_export.train_config import config_from_dict

    try:
        return config_from_dict(config).loss
    except (ValueError, TypeError, KeyError):
        pass
    table = config.get("loss")
    shift = {k: table[k] for k in MEAN_SHIFT_KEYS if k in table} if isinstance(table, dict) else {}
    try:
        return config_from_dict({"loss": shift}).loss
    except (ValueError, TypeError, KeyError) as error:
        print(
            f"warning: the checkpoint's loss.{'/'.join(MEAN_SHIFT_KEYS)} do not read ({error}): the model "
            "file gets the paper's mean shift",
            file=sys.stderr,
        )
        return None


def _declare_output_shapes(graph: object, classes: int, components: int, height: int) -> None:
    """Write the contract's static dims into the outputs' declared shapes (the tracer leaves the ones it
    computed through reshapes symbolic), keeping batch and width symbolic."""
    fixed = {
        "class_probs": (classes + 1, height),
        "corners": (classes, components, 8, height),
        "log_sigma": (classes, components, height),
        "mixture_weights": (classes, components, height),
    }
    for output in graph.graph.output:  # type: ignore[attr-defined]
        dims = output.type.tensor_type.shape.dim
        values = ("batch", *fixed[output.name], "width")
        if len(dims) != len(values):
            raise ValueError(f"output {output.name} has rank {len(dims)}, expected {len(values)}")
        for dim, value in zip(dims, values, strict=True):
            if isinstance(value, str):
                dim.dim_param = value
            else:
                dim.dim_value = value


def write_metadata(path: str | os.PathLike[str], metadata: ModelMetadata) -> None:
    """Replace the ``lasernet.*`` metadata_props of the ONNX file at ``path`` (atomically)."""
    import onnx

    model = onnx.load(str(path))
    keep = [p for p in model.metadata_props if not p.key.startswith("lasernet.")]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for key, value in metadata.to_props().items():
        model.metadata_props.add(key=key, value=value)
    with replacing(path) as temporary:
        onnx.save(model, str(temporary))


def export_onnx(
    checkpoint_or_model: LaserNet | str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    opset: int = OPSET,
    sensor: SensorModel | None = None,
    model_name: str = "lasernet",
    model_version: str | None = None,
    postprocess: PostprocessConfig | None = None,
    heights: HeightRule | None = None,
    image: RangeImageConfig | None = None,
    postprocess_overrides: Sequence[str] = (),
    heading_symmetry: Sequence[int] | None = None,
) -> ModelMetadata:
    """Write ``out_path`` (.onnx): the network and its metadata; returns the metadata written.

    checkpoint_or_model: a checkpoint path (``model_export.checkpoint``) or a :class:`LaserNet`.
    sensor: default the checkpoint's, else the shipped HDL-64E model. postprocess: the
    runtime's post-processing defaults (class fields are taken from the network; default
    :class:`PostprocessConfig`'s mean widths for the default classes). heights: the z / h rule.
    image: the range image the model takes (its fov, columns, laser or uniform rows); None (the
    default): the one the checkpoint was trained on (:func:`training_image`), front 90° with laser rows
    for a :class:`LaserNet` passed directly. The paper's image is laser rows; uniform rows are its
    "uniform spacing" ablation. postprocess_overrides: ``NAME=VALUE`` changes to those defaults
    (:func:`service.postprocess.with_overrides`), e.g. ``class_bin_sizes=[0.5,0.25,0.25]``.
    heading_symmetry: per class 1, 2 or 4 (``lasernet.heading_symmetry``); None: the checkpoint's
    training config's ``loss.corner_symmetry`` (:func:`training_symmetry`), unrecorded for a
    :class:`LaserNet` passed directly.

    Raises:
        ValueError: the classes of ``postprocess``/``heights`` disagree with the network's, an override
            is refused, the image width is not divisible by 4, or the name or version is not one
            printable line of 1 to 200 characters (:func:`service.model_metadata.check_text`).
            onnx.checker.ValidationError: the graph is invalid.
    """
    import onnx
    import torch

    # the runtime's rule, before any work: a name or version it refuses would make a file nothing loads
    # (a version of None or "" is the checkpoint's own)
    for key, text in (
        ("model_name", model_name),
        *([("model_version", model_version)] if model_version else []),
    ):
        try:
            check_text(key, text)
        except ModelError as exc:
            raise ValueError(str(exc).removeprefix("model metadata ")) from None
    model, checkpoint_sensor, default_version, trained_image, trained_symmetry, loss = _load(
        checkpoint_or_model
    )
    cfg = model.config
    sensor = sensor or checkpoint_sensor or default_sensor_model()
    image = trained_image if image is None else image
    height, width = image.height(sensor), image.width(sensor)
    if width % 4:
        raise ValueError(f"the image width {width} must be divisible by 4 (two width downsamplings)")
    base = default_postprocess(cfg, loss) if postprocess is None else postprocess
    base = with_overrides(base, postprocess_overrides)
    if (base.class_names, base.components_per_class) != (cfg.class_names, cfg.components_per_class):
        raise ValueError(
            f"postprocess has classes {base.class_names} with components {base.components_per_class}; "
            f"the network has {cfg.class_names} with {cfg.components_per_class}"
        )
    if base.mean_only == cfg.predict_sigma:
        # a file the runtime loads without a word: a σ-free network scored by α/(2σ) with σ fixed at 1
        kind = "predicts σ" if cfg.predict_sigma else "predicts no σ"
        raise ValueError(
            f"postprocess has mean_only={base.mean_only}, but the network {kind} (mean_only is the "
            "network's: start from default_postprocess of its config)"
        )
    if heights is None:
        heights = default_heights(cfg.class_names)
    if len(heights.min_height) != cfg.num_classes:
        raise ValueError(f"heights.min_height needs one entry per class ({cfg.num_classes})")

    metadata = ModelMetadata(
        model_name=model_name,
        model_version=model_version or default_version,
        sensor=sensor,
        image=replace(image, columns=width),
        height=height,
        width=width,
        postprocess=base,
        heights=heights,
        training_digest=training_digest(model),
        exported_at=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        precision="fp32",
        network=cfg.to_dict(),
        heading_symmetry=trained_symmetry if heading_symmetry is None else tuple(heading_symmetry),
    )
    symmetry = metadata.heading_symmetry
    # The runtime's own rule (JSON integers, not 2.0 or True): a file it would refuse is not written.
    if symmetry is not None and (
        len(symmetry) != cfg.num_classes
        or not all(type(v) is int and v in HEADING_SYMMETRIES for v in symmetry)
    ):
        raise ValueError(
            f"heading_symmetry needs one of {list(HEADING_SYMMETRIES)} per class ({cfg.num_classes}), "
            f"got {list(symmetry)}"
        )
    was_training = model.training
    model.eval()
    example = torch.zeros(1, 5, height, width)
    with replacing(out_path) as temporary:  # a failed or interrupted export leaves no half-written file
        try:
            with warnings.catch_warnings():
                # The legacy exporter announces its deprecation and constant-folding limits on every call.
                warnings.simplefilter("ignore", (DeprecationWarning, UserWarning, torch.jit.TracerWarning))
                torch.onnx.export(
                    model,
                    (example,),
                    str(temporary),
                    input_names=[INPUT_NAME],
                    output_names=list(OUTPUT_NAMES),
                    dynamic_axes=_DYNAMIC_AXES,
                    opset_version=opset,
                    do_constant_folding=True,
                    dynamo=False,
                )
        except (torch.onnx.errors.OnnxExporterError, RuntimeError) as exc:
            # An opset too old for an op (repeat_interleave before 9) or newer than this torch knows is the
            # user's choice to revisit; anything else is a bug, raised as it is.
            if not (isinstance(exc, torch.onnx.errors.OnnxExporterError) or "opset" in str(exc)):
                raise
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            hint = f" ({OPSET}, the default, exports it)" if opset != OPSET else ""
            raise ValueError(f"torch cannot export it at opset {opset}{hint}: {reason}") from None
        finally:
            model.train(was_training)
        graph = onnx.load(str(temporary))
        _declare_output_shapes(graph, cfg.num_classes, cfg.max_components, height)
        graph.producer_name = "lasernet"
        graph.producer_version = __version__
        shape = f"{image.fov}, {height}x{width}, {image.row_mode.value} rows"
        graph.doc_string = f"LaserNet {model_name} {metadata.model_version} ({shape})"
        for key, value in metadata.to_props().items():
            graph.metadata_props.add(key=key, value=value)
        onnx.checker.check_model(graph, full_check=True)
        onnx.save(graph, str(temporary))
    return metadata


def add_export_command(sub: argparse._SubParsersAction) -> None:
    """``lasernet export CHECKPOINT --out MODEL.onnx [--fov ...] [--int8 --calibration sim-calib|DIR]``."""
    p = sub.add_parser(
        "export",
        help="export a trained checkpoint to a self-describing ONNX model (optionally int8)",
        description=(
            "Export a LaserNet checkpoint to ONNX (dynamic batch and width, metadata for the runtime). "
            "With --int8, also quantize it statically (QDQ, uint8 activations, int8 per-channel weights), "
            "calibrated on simulated sweeps of their own split (sim-calib) or on the sweeps of a folder."
        ),
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a checkpoint written by training")
    p.add_argument("--out", required=True, metavar="MODEL.onnx", help="where to write the model")
    p.add_argument(
        "--fov", choices=("front", "full"), default=None, help="front 90° or 360° (default: as trained)"
    )
    p.add_argument(
        "--columns", type=int_at_least(2), default=None, metavar="N", help="image width (default: as trained)"
    )
    p.add_argument(
        "--rows",
        type=_rows_argument,
        default=None,
        metavar="laser|N",
        help="image rows: one per laser, or N spaced uniformly in elevation (default: as trained)",
    )
    p.add_argument("--name", default="lasernet", help="the model's name (default lasernet)")
    p.add_argument("--version", dest="model_version", default=None, help="the model's version string")
    p.add_argument(
        "--opset",
        type=int,
        default=OPSET,
        help=f"ONNX opset, {OPSETS.start}–{OPSETS.stop - 1} (default {OPSET})",
    )
    p.add_argument("--int8", action="store_true", help="write a statically quantized int8 model instead")
    p.add_argument(
        "--calibration",
        default=SIMULATED_SOURCES[0],
        metavar="sim-calib|sim-val|DIR",
        help="int8 calibration data: simulated sweeps of a split no evaluation uses (sim-calib, the "
        "default), the first sim-val sweeps (the default before 2026-12-23), or a folder of sweep files",
    )
    p.add_argument(
        "--calibration-frames",
        type=int,
        default=CALIBRATION_FRAMES,
        metavar="N",
        help=f"calibration sweeps (default {CALIBRATION_FRAMES})",
    )
    # the calibration folder's sweeps are read as detect reads sweeps (0-255 intensities, a ring column)
    add_sweep_options(p)
    p.add_argument(
        "--int8-weight-bits",
        type=int,
        choices=(8, 7),
        default=8,
        help="7: weights in 7 bits, for x86 CPUs without VNNI (AVX2-only, or AVX-512 before Cascade Lake), "
        "where 8-bit products can saturate in onnxruntime's int8 kernels (default 8)",
    )
    p.add_argument(
        "--postprocess",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="change a post-processing default the model carries (repeatable; PostprocessConfig's fields, "
        "JSON values), e.g. class_bin_sizes=[0.5,0.25,0.25]",
    )
    p.set_defaults(handler=_cmd_export)


def _rows_argument(text: str) -> int | str:
    if text == "laser":
        return text
    try:
        return int_at_least(2)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected laser or a row count (≥ 2), got {text!r}") from None


def _export_image(args: argparse.Namespace) -> RangeImageConfig:
    """The checkpoint's training image with the ``--fov`` / ``--columns`` / ``--rows`` given."""
    from model_export.checkpoint import load_checkpoint

    _, state = load_checkpoint(args.checkpoint)
    image = training_image(state.extra)
    fov = image.fov if args.fov is None else args.fov
    # a new fov without --columns takes the sensor's width for it, not the old fov's (the trained fov,
    # given by name, keeps the trained width)
    columns = args.columns if args.columns is not None else image.columns if fov == image.fov else None
    if args.columns is None and fov != image.fov and image.columns is not None:
        # the network learnt its kernels at the training image's angular resolution: say how to keep it
        if fov == "full":
            keep = f"--columns {image.columns * 4} keeps the trained angular resolution"
        elif image.columns % 16 == 0:
            keep = f"--columns {image.columns // 4} keeps the trained angular resolution"
        else:  # the network takes widths of multiples of 4: a quarter of 264 columns (66) is none
            near = max(4, 4 * round(image.columns / 16))
            keep = f"no width keeps the trained angular resolution exactly; --columns {near} is the nearest"
        print(
            f"note: trained at {image.columns} columns for the {image.fov} view; --fov {fov} without "
            f"--columns takes the sensor's width for it; {keep}",
            file=sys.stderr,
        )
    if args.rows is None:
        mode, rows = image.row_mode, image.rows
    else:
        mode, rows = (RowMode.LASER, None) if args.rows == "laser" else (RowMode.UNIFORM, args.rows)
    return RangeImageConfig(fov=fov, columns=columns, row_mode=mode, rows=rows)


def _cmd_export(args: argparse.Namespace) -> int:
    from service.errors import LaserNetError
    from service.files import check_output_file, input_file_problem

    out = Path(args.out)
    if out.suffix.lower() != ".onnx":
        raise LaserNetError(f"--out must end in .onnx, got {out.name!r}")
    check_output_file(out, "--out", inputs=(args.checkpoint,))
    problem = input_file_problem(args.checkpoint)
    if problem is not None:
        raise LaserNetError(f"checkpoint {args.checkpoint} {problem}")
    if args.opset not in OPSETS:
        raise LaserNetError(
            f"--opset must be {OPSETS.start}–{OPSETS.stop - 1} (default {OPSET}), got {args.opset}"
        )
    if args.calibration_frames < 1:
        raise LaserNetError(f"--calibration-frames must be at least 1, got {args.calibration_frames}")
    if args.int8:
        from model_export.quantize import INT8_MIN_OPSET

        if args.opset < INT8_MIN_OPSET:  # before the fp32 export, whose success line would mislead
            raise LaserNetError(
                f"--int8 (per-channel QDQ) needs --opset {INT8_MIN_OPSET} or newer, got {args.opset}"
            )
    for given, flag in (
        (args.int8_weight_bits != 8, "--int8-weight-bits"),
        (args.calibration != SIMULATED_SOURCES[0], "--calibration"),
        (args.calibration_frames != CALIBRATION_FRAMES, "--calibration-frames"),
    ):
        if given and not args.int8:
            raise LaserNetError(f"{flag} applies to --int8 exports only")
    for given, flag in (
        (args.intensity_scale != 1.0, "--intensity-scale"),
        (args.fields is not None, "--fields"),
    ):
        if given and (not args.int8 or args.calibration in SIMULATED_SOURCES):
            raise LaserNetError(f"{flag} applies to the sweep files of --int8 --calibration DIR only")
    calibration = None
    if args.int8 and args.calibration not in SIMULATED_SOURCES:
        # read before the fp32 export, whose success line would read as the command's
        if not Path(args.calibration).is_dir():
            raise LaserNetError(
                f"--calibration {args.calibration}: no such folder (give one of sweep files, or "
                f"{' / '.join(SIMULATED_SOURCES)})"
            )
        from model_export.quantize import calibration_sweeps

        try:
            calibration = calibration_sweeps(
                args.calibration,
                args.calibration_frames,
                intensity_scale=args.intensity_scale,
                fields=args.fields,
            )
        except ValueError as exc:
            raise LaserNetError(f"--calibration: {exc}") from None
    with tempfile.TemporaryDirectory() as tmp:
        # With --int8 the fp32 model is an intermediate: only the quantized one lands at --out.
        fp32_path = Path(tmp) / "fp32.onnx" if args.int8 else out
        try:
            metadata = export_onnx(
                args.checkpoint,
                fp32_path,
                image=_export_image(args),
                opset=args.opset,
                model_name=args.name,
                model_version=args.model_version,
                postprocess_overrides=args.postprocess,
            )
        except ValueError as exc:
            raise LaserNetError(f"cannot export {args.checkpoint}: {exc}") from None
        if args.int8:
            from model_export.quantize import calibration_images, int8_node_counts, quantize_int8

            try:
                # before the fp32 success line: a folder whose sweeps miss the model's view is refused here
                images = calibration_images(
                    args.calibration, metadata, frames=args.calibration_frames, sweeps=calibration
                )
            except ValueError as exc:
                raise LaserNetError(f"--calibration: {exc}") from None
        print(
            f"exported {args.checkpoint} (opset {args.opset}, {metadata.image.fov} "
            f"{metadata.height}x{metadata.width} {metadata.image.row_mode.value} rows, "
            f"classes {', '.join(metadata.class_names)}, digest {metadata.training_digest[:12]})"
        )
        if args.int8:
            quantize_int8(fp32_path, out, images, reduce_range=args.int8_weight_bits == 7)
            counts = int8_node_counts(out)
            print(
                f"quantized to int8 (QDQ, {args.int8_weight_bits}-bit weights) on {len(images)} "
                f"{args.calibration} image(s); optimized graph: "
                + ", ".join(f"{k} {v}" for k, v in counts.items())
            )
    print(f"wrote {out}")
    return 0
