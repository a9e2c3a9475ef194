"""Static int8 quantization of an exported LaserNet model (onnxruntime.quantization, QDQ format).

uint8 activations and int8 per-channel weights, calibrated (min/max) on range images of simulated
sweeps of a split of their own (``sim-calib``, not one that is evaluated on) or of the sweep files in a
folder. Only the feature network is quantized (the
``/extract*`` and ``/aggregate*`` nodes: convolutions, residual adds, concatenations, ReLUs); the input
normalisation, the 1×1 head and the in-graph box decoding stay float32, because the corners are absolute
metres (uint8 steps over a 100 m range would be ~0.4 m) and the class probabilities feed a threshold.

:func:`int8_node_counts` reports what actually runs in int8: onnxruntime fuses each
DequantizeLinear → op → QuantizeLinear group into one integer kernel (QLinearConv, QLinearAdd, …)
when it can, and the counts come from the graph it optimised (``SessionOptions.optimized_model_filepath``).

The AP change of quantization needs a trained model and an evaluation; :func:`quantization_ap_change`
takes the evaluation as a callback (model path → AP), so the evaluation code stays where it lives.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export.files import replacing
from service.errors import InvalidSweepError
from service.model_metadata import INPUT_NAME, ModelMetadata
from service.range_image import CHANNELS, build_range_image
from service.sweep import LOCAL_MAX_POINTS, SUPPORTED_SUFFIXES, Sweep, bin_fields, read_sweep

__all__ = [
    "INT8_OPS",
    "QuantizationAPChange",
    "calibration_images",
    "int8_node_counts",
    "quantization_ap_change",
    "quantize_int8",
]

#: Operators of onnxruntime's optimised graph that compute in integers.
INT8_OPS = (
    "QLinearConv",
    "QLinearAdd",
    "QLinearMul",
    "QLinearConcat",
    "QLinearMatMul",
    "QLinearLeakyRelu",
    "QLinearSigmoid",
    "QLinearAveragePool",
    "QLinearGlobalAveragePool",
    "QGemm",
    "ConvInteger",
    "MatMulInteger",
    "DynamicQuantizeMatMul",
)
# Float operators worth counting next to them: what quantization left in float32.
_FLOAT_OPS = ("Conv", "FusedConv", "NchwcConv", "ConvTranspose", "QuantizeLinear", "DequantizeLinear")
_QUANTIZED_PREFIXES = ("/extract", "/aggregate")
#: The simulated calibration sources :func:`calibration_images` makes on the fly; the first is the default.
SIMULATED_SOURCES = ("sim-calib", "sim-val")
#: Calibration sweeps by default (``lasernet export --calibration-frames``).
CALIBRATION_FRAMES = 32


def calibration_files(source: str | Path, frames: int) -> list[Path]:
    """The first ``frames`` sweep files of a calibration folder (a KITTI layout's ``training/velodyne``
    or a ``velodyne`` folder inside it is taken); ValueError when it is no folder or holds none."""
    folder = Path(source)
    for sub in ("training/velodyne", "velodyne"):
        if (folder / sub).is_dir():
            folder = folder / sub
            break
    if not folder.is_dir():
        raise ValueError(
            f"calibration source {str(source)!r} is neither {' nor '.join(SIMULATED_SOURCES)} nor a folder"
        )
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SUPPORTED_SUFFIXES)[:frames]
    if not files:
        raise ValueError(f"{folder} holds no sweep files ({', '.join(SUPPORTED_SUFFIXES)})")
    return files


def calibration_sweeps(
    source: str | Path,
    frames: int,
    *,
    intensity_scale: float = 1.0,
    fields: tuple[str, ...] | None = None,
) -> list[Sweep]:
    """The sweeps of :func:`calibration_files`, read (up to ``LOCAL_MAX_POINTS`` points each).

    intensity_scale: the files' intensities are divided by it (255 for a 0-255 sensor). fields: the
    columns of ``.bin`` files (None: x, y, z, intensity; the other formats name their own).

    Raises:
        ValueError: as :func:`calibration_files`, or a file that does not read, named (the message of
            its reader alone did not say which of the folder's files it was).
    """
    sweeps = []
    for path in calibration_files(source, frames):
        layout = bin_fields(path, fields)
        try:
            sweeps.append(
                read_sweep(path, fields=layout, intensity_scale=intensity_scale, max_points=LOCAL_MAX_POINTS)
            )
        except (InvalidSweepError, OSError) as exc:
            raise ValueError(f"{path}: {exc}") from None
    return sweeps


def calibration_images(
    source: str,
    metadata: ModelMetadata,
    *,
    frames: int = CALIBRATION_FRAMES,
    sweeps: Sequence[Sweep] | None = None,
) -> list[np.ndarray]:
    """float32[5, H, W] range images to calibrate on, built as the runtime builds them.

    source: ``"sim-calib"`` (frames 0 … frames−1 of the simulator's calibration split, made on the fly
    with the model's sensor and field of view and the built-in statistics, as the evaluation splits are
    written, but sharing no frame with them), ``"sim-val"`` (the same from the sim-val split, the
    default of exports before 2026-12-23: its first frames are among those the model card scores) or a
    folder of sweep files (``.bin``/``.npy``/``.pcd``, sorted by name; a KITTI layout's
    ``training/velodyne`` or ``velodyne`` subfolder is used when present).

    sweeps: a folder's :func:`calibration_sweeps`, read already (the export checks them before its fp32
    model, whose success line would read as the command's).

    Raises:
        ValueError: the folder holds no sweep files or one that does not read, ``frames`` < 1, or sweeps
            that fill less than :data:`MIN_CALIBRATION_FILL` of the model's image (nothing in its view).
    """
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if source in SIMULATED_SOURCES:
        from model_export.data.kitti_stats import builtin_stats
        from model_export.data.simulator import (
            SIM_CALIB_SPLIT,
            SIM_VAL_SEED,
            SIM_VAL_SPLIT,
            frame_seed,
            simulate_frame,
        )

        split = SIM_CALIB_SPLIT if source == "sim-calib" else SIM_VAL_SPLIT
        # the built-in statistics, as sim-val itself is written: not $LASERNET_KITTI_STATS, which would
        # make these frames, and so the int8 scales, depend on the environment
        stats = builtin_stats()
        sweeps: Iterator = (
            simulate_frame(
                frame_seed(SIM_VAL_SEED, i, split), sensor=metadata.sensor, fov=metadata.image.fov,
                stats=stats,
            ).sweep
            for i in range(frames)
        )  # fmt: skip
    else:
        # the user's own files: not held to a server's limit on a request (LOCAL_MAX_POINTS)
        sweeps = calibration_sweeps(source, frames) if sweeps is None else sweeps
    images = [build_range_image(s, metadata.sensor, metadata.image).image for s in sweeps]
    filled = float(np.mean([image[CHANNELS.index("mask")].mean() for image in images])) if images else 1.0
    if filled < MIN_CALIBRATION_FILL:
        # the activation ranges would be fit on empty images: an int8 file of vehicle AP 1.3 against 70,
        # written without a word (sweeps of the rear half only, for a front model)
        raise ValueError(
            f"the calibration sweeps hold points in {filled:.2%} of the model's {metadata.image.fov} "
            "image's pixels (a real sweep fills most of them): the int8 scales would not fit real sweeps; "
            "give sweeps that see the model's view"
            + (" (the front 90°, x ahead)" if metadata.image.fov == "front" else "")
        )
    return images


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over a list of images (one per batch)."""

    def __init__(self, images: Sequence[np.ndarray]) -> None:
        self._images = iter(images)

    def get_next(self) -> dict[str, np.ndarray] | None:
        image = next(self._images, None)
        return None if image is None else {INPUT_NAME: np.ascontiguousarray(image[None], dtype=np.float32)}

    def rewind(self) -> None:  # pragma: no cover - the min/max calibrator reads once
        raise NotImplementedError


#: The least share of the calibration images' pixels that must hold a point (KITTI and simulated sweeps
#: fill 85-91 % of the front image; measured 2026-12-25 on the three real frames and sim-calib's first three).
MIN_CALIBRATION_FILL = 0.2
#: The oldest opset an int8 model can be: per-channel DequantizeLinear (its ``axis``) came in opset 13.
INT8_MIN_OPSET = 13


def quantize_int8(
    fp32_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    images: Sequence[np.ndarray],
    *,
    reduce_range: bool = False,
) -> None:
    """Write the static int8 (QDQ) version of the fp32 model at ``fp32_path`` to ``out_path``.

    images: float32[5, H, W] calibration range images (:func:`calibration_images`). The metadata is
    copied over with ``lasernet.precision`` set to ``"int8-qdq"`` (``"int8-qdq-w7"`` with reduce_range).
    reduce_range: weights in 7 bits instead of 8 (onnxruntime's ``reduce_range``). On x86 CPUs without
    VNNI onnxruntime multiplies uint8 activations by int8 weights in pairs summed into int16, which can
    saturate; a 7-bit range cannot. Where VNNI sums in int32 it only costs resolution (models/README.md,
    "int8 depends on the CPU").

    Raises:
        ValueError: no calibration images, or a model of an opset before :data:`INT8_MIN_OPSET`.
    """
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not images:
        raise ValueError("quantization needs at least one calibration image")
    model = onnx.load(str(fp32_path))
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < INT8_MIN_OPSET:
        raise ValueError(
            f"int8 (per-channel QDQ) needs opset {INT8_MIN_OPSET} or newer (DequantizeLinear's axis), "
            f"the model is opset {opset}"
        )
    # a failed or interrupted quantization leaves no half-written file at out_path
    with replacing(out_path) as temporary:
        with tempfile.TemporaryDirectory() as tmp:
            # onnxruntime's pre-processing turns the exporter's Constant nodes into initializers (the
            # quantizer only quantizes initializer weights) and folds what it can; the symbolic shape
            # pass is skipped because it cannot resolve the decode's dynamic reshapes (and is not needed).
            prepared = Path(tmp) / "prepared.onnx"
            quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
            names = [n.name for n in onnx.load(str(prepared)).graph.node]
            reader = type("Reader", (_Reader, CalibrationDataReader), {})(images)
            quantize_static(
                str(prepared),
                str(temporary),
                reader,
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=True,
                reduce_range=reduce_range,
                nodes_to_quantize=[n for n in names if n.startswith(_QUANTIZED_PREFIXES)],
                op_types_to_quantize=["Conv", "Add", "Concat", "Relu"],
            )
        metadata = ModelMetadata.from_props({p.key: p.value for p in model.metadata_props})
        metadata = dataclasses.replace(metadata, precision="int8-qdq-w7" if reduce_range else "int8-qdq")
        quantized = onnx.load(str(temporary))
        del quantized.metadata_props[:]
        others = [p for p in model.metadata_props if not p.key.startswith("lasernet.")]
        quantized.metadata_props.extend(others)
        for key, value in metadata.to_props().items():
            quantized.metadata_props.add(key=key, value=value)
        quantized.producer_name = model.producer_name
        quantized.producer_version = model.producer_version
        quantized.doc_string = model.doc_string + " int8 QDQ"
        onnx.checker.check_model(quantized)
        onnx.save(quantized, str(temporary))


def int8_node_counts(model_path: str | os.PathLike[str]) -> dict[str, int]:
    """Operator counts of the graph onnxruntime runs (CPU; extended optimisations, which include the
    QDQ fusions; the layout-specific level above them only re-blocks float convolutions).

    Returns ``{"int8": n, "float conv": m, <op type>: count, …}``: ``int8`` sums the :data:`INT8_OPS`
    nodes, ``float conv`` the convolutions still in float32; then each integer op type and the
    remaining Q/DQ boundaries by name. Zero counts are left out of the per-type entries.
    """
    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        optimised = Path(tmp) / "optimised.onnx"
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
        options.optimized_model_filepath = str(optimised)
        options.intra_op_num_threads = 1
        ort.InferenceSession(str(model_path), sess_options=options, providers=["CPUExecutionProvider"])
        counts = collections.Counter(n.op_type for n in onnx.load(str(optimised)).graph.node)
    int8 = sum(counts[op] for op in INT8_OPS)
    float_conv = sum(counts[op] for op in ("Conv", "FusedConv", "NchwcConv", "ConvTranspose"))
    report = {"int8": int8, "float conv": float_conv}
    report.update({op: counts[op] for op in (*INT8_OPS, *_FLOAT_OPS) if counts[op]})
    return report


@dataclass(frozen=True)
class QuantizationAPChange:
    """AP of the fp32 and the int8 model under one evaluation, and the change (int8 − fp32)."""

    fp32: float
    int8: float

    @property
    def change(self) -> float:
        return self.int8 - self.fp32


def quantization_ap_change(
    fp32_path: str | os.PathLike[str],
    int8_path: str | os.PathLike[str],
    evaluate: Callable[[Path], float],
) -> QuantizationAPChange:
    """Evaluate both models with ``evaluate`` (model path → AP, e.g. sim-val BEV AP through the
    Detector) and return both figures. Needs a trained model to mean anything."""
    return QuantizationAPChange(fp32=float(evaluate(Path(fp32_path))), int8=float(evaluate(Path(int8_path))))
