"""The onnxruntime detector: sweep → range image → ONNX network → post-processing → detections.

A :class:`Detector` is built from ONE ``.onnx`` file written by ``lasernet export`` and needs nothing
else: classes, mixture components, sensor model, image size and post-processing defaults come from the
file's metadata (:mod:`service.model_metadata`). It holds no mutable state after construction and
onnxruntime's ``InferenceSession.run`` is thread-safe, so one detector serves many threads.
"""

from __future__ import annotations

import importlib.resources
import logging
import numbers
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.cpu import MAX_THREADS, available_cpus, int8_products_saturate
from service.detection import Detection, DetectionResult, Timings, detections_from_raw
from service.errors import InvalidSweepError
from service.files import input_file_problem
from service.flip import flip_average, mirror_images
from service.model_metadata import INPUT_NAME, OUTPUT_NAMES, ModelError, ModelMetadata, repeated_metadata_keys
from service.postprocess import PostprocessConfig, postprocess, with_overrides, with_score_floors
from service.range_image import RangeImage, build_range_image
from service.rings import RING_METHODS
from service.surround import QUARTERS, merge_quarters, seam_tolerance, turned_sweeps
from service.sweep import Sweep, read_sweep

__all__ = [
    "MODEL_ENV",
    "Detector",
    "DetectorSettings",
    "ModelError",
    "default_model_path",
    "model_search_paths",
]

log = logging.getLogger("lasernet.detector")

#: Environment variable naming the model file; it overrides the packaged and repository models.
MODEL_ENV = "LASERNET_MODEL"
_PACKAGED_MODEL = "models/lasernet.onnx"
_SEVEN_BIT_MODEL = "lasernet-int8-w7.onnx"


def model_search_paths() -> list[tuple[str, Path]]:
    """Where :func:`default_model_path` looks, in order, as (description, path); ``$LASERNET_MODEL``
    is not included (when set, it is the only place looked at)."""
    packaged = Path(str(importlib.resources.files("service").joinpath(_PACKAGED_MODEL)))
    repository = Path(__file__).resolve().parent.parent / "models" / "lasernet.onnx"
    return [("the packaged model", packaged), ("the repository's model", repository)]


#: protobuf's limit on one message, so on an .onnx file that onnxruntime loads from memory
MAX_MODEL_BYTES = 2**31 - 1
#: The longest warm-up timeout, a day: far past any real warm-up, and inside what threading.Timer can wait
#: (past threading.TIMEOUT_MAX, about 9.2e9 s, its thread failed unseen and the load had no timeout)
MAX_WARMUP_TIMEOUT_S = 86_400.0
#: Where onnxruntime would look for a model's external data: nowhere (a folder that does not exist)
_NO_EXTERNAL_DATA_FOLDER = "/nonexistent/lasernet-no-external-data"


def model_file_problem(path: Path, *, allow_pipe: bool) -> str | None:
    """What keeps ``path`` from being read as a model file, as the words that follow its name ("does not
    exist", "is a directory", ...); None when it can be read.

    allow_pipe: a named pipe counts as a file (the Detector reads ``--model <(...)``; ``lasernet serve``
    refuses one, because a server that restarts its load cannot read a pipe twice). A device never does:
    /dev/zero read whole would fill the memory.
    """
    problem = input_file_problem(path, allow_pipe=allow_pipe)
    if problem is not None:
        return problem
    size = path.stat().st_size
    return f"has {size} bytes, more than an ONNX model can (2 GiB)" if size > MAX_MODEL_BYTES else None


def _read_model_file(path: Path) -> bytes:
    """The bytes of a model file, refused with a ModelError naming it (:func:`model_file_problem`, a named
    pipe allowed) before it is read."""
    problem = model_file_problem(path, allow_pipe=True)
    if problem is not None:
        raise ModelError(f"model file {path} {problem}")
    try:
        with path.open("rb") as handle:
            # a pipe has no size to check beforehand: read one byte past the limit at most
            data = handle.read(MAX_MODEL_BYTES + 1)
    except OSError as exc:
        raise ModelError(f"cannot read model file {path}: {exc.strerror or exc}") from None
    if len(data) > MAX_MODEL_BYTES:
        raise ModelError(f"model file {path} holds more than {MAX_MODEL_BYTES} bytes, more than ONNX allows")
    return data


def default_model_path() -> Path:
    """The model ``lasernet detect`` and the servers use when given none.

    ``$LASERNET_MODEL`` when set to a path (and then it must exist: a mistyped variable is an error, not
    a silent fallback; set to nothing or blanks, it is unset), else the packaged
    ``service/models/lasernet.onnx``, else the repository's ``models/lasernet.onnx``.

    Raises:
        ModelError: no model in any of these places; the message names them all.
    """
    env = os.environ.get(MODEL_ENV, "")
    if env.strip():  # blanks alone are unset, as the settings read them; a path is taken as it is
        path = Path(env)
        if path.is_file():
            return path
        raise ModelError(f"${MODEL_ENV} names {path}, which is not a file")
    places = model_search_paths()
    for _, path in places:
        if path.is_file():
            return path
    where = "; ".join(f"{what} {path}" for what, path in places)
    raise ModelError(
        f"no LaserNet model found: set ${MODEL_ENV} or pass a model file, or put one at {where} "
        "(`lasernet export CHECKPOINT --out models/lasernet.onnx` makes one)"
    )


@dataclass(frozen=True)
class DetectorSettings:
    """How to run the model.

    intra_op_threads: onnxruntime's threads for one run; None = the CPUs this process may use
        (:func:`service.cpu.available_cpus`: the affinity mask capped by a container CPU limit).
    inter_op_threads: threads across independent graph nodes (1: the LaserNet graph is a chain, and
        parallel requests already come from the caller's threads).
    use_cuda: put onnxruntime's CUDA provider first when it is available (ignored otherwise; CPU
        always stays as the fallback).
    postprocess: overrides the model's post-processing defaults (its class fields must match the
        model's); None keeps the model's.
    postprocess_overrides: ``NAME=VALUE`` changes applied on top of those
        (:func:`service.postprocess.with_overrides`: ``class_thresholds=[0.2,0.15,0.15]``, ``nms=fixed``), so
        an operator tunes a setting without exporting the model again; checked against the model at load.
    warmup: run the network once on an empty image at load time, so the first request is not slow.
    warmup_timeout_s: the warm-up run is stopped (onnxruntime's terminate flag) and the load fails after
        this many seconds: a graph that never finishes (a Loop of 2^62 turns) would otherwise hold the
        load, and readiness, for good. The shipped graphs take 0.1 s on 2 cores.
    spin_wait: let onnxruntime's idle pool threads busy-wait for work. Off by default: after a run they
        would keep the cores busy while this thread's numpy post-processing (or another model) needs them.
    flip_average: run the network on each range image and on its mirror image, and average the outputs
        (:mod:`service.flip`): the classes, and the boxes of single-component classes, become
        mirror-symmetric. Off by default (the paper's detector): the network costs twice as much.
    surround: detect all around with a model trained on the front 90°: the sweep turned to face each of
        its four quarters, the four range images through the network in one batch, each quarter's boxes
        turned back (:mod:`service.surround`); ``max_detections`` bounds each quarter's boxes. Off by
        default: the model's own view, at a quarter of the network's cost. A model that takes the 360° image
        already sees all around and refuses it.
    """

    intra_op_threads: int | None = None
    inter_op_threads: int = 1
    use_cuda: bool = False
    postprocess: PostprocessConfig | None = None
    warmup: bool = True
    warmup_timeout_s: float = 60.0
    spin_wait: bool = False
    flip_average: bool = False
    postprocess_overrides: tuple[str, ...] = ()
    surround: bool = False

    def __post_init__(self) -> None:
        for name in ("use_cuda", "warmup", "spin_wait", "flip_average", "surround"):
            # "false" from a config file or the environment is truthy: it turned flip averaging on (twice the
            # network's cost) and the answers reported the string
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        if self.postprocess_overrides is None:
            object.__setattr__(self, "postprocess_overrides", ())
        if isinstance(self.postprocess_overrides, str):  # a str is a sequence too: of one-letter "items"
            raise ValueError(
                f"postprocess_overrides is a sequence of NAME=VALUE strings, got the string "
                f"{self.postprocess_overrides!r}"
            )
        object.__setattr__(self, "postprocess_overrides", tuple(self.postprocess_overrides))
        timeout = self.warmup_timeout_s
        if (
            isinstance(timeout, (bool, np.bool_))
            or not isinstance(timeout, numbers.Real)
            or not 0 < timeout <= MAX_WARMUP_TIMEOUT_S
        ):
            raise ValueError(
                f"warmup_timeout_s must be a positive number of seconds, at most {MAX_WARMUP_TIMEOUT_S:g}, "
                f"got {timeout!r}"
            )
        for name in ("intra_op_threads", "inter_op_threads"):
            value = getattr(self, name)
            # intra_op_threads None: onnxruntime's choice (one a core); inter_op_threads has no such default
            if (value is None and name == "inter_op_threads") or (
                value is not None
                and (
                    isinstance(value, (bool, np.bool_))
                    or not isinstance(value, numbers.Integral)
                    or not 1 <= value <= MAX_THREADS
                )
            ):
                raise ValueError(f"{name} must be an integer in [1, {MAX_THREADS}], got {value!r}")
            if value is not None:  # numpy's integers too (a count from an array), as int
                object.__setattr__(self, name, int(value))
        object.__setattr__(self, "warmup_timeout_s", float(timeout))


class Detector:
    """LaserNet inference with onnxruntime (module docstring).

    Raises (at construction):
        ModelError: the file is missing, unreadable, not an ONNX model, or its metadata, input or
            outputs do not match this runtime (the message says which).
    """

    def __init__(
        self, model_path: str | os.PathLike[str], *, settings: DetectorSettings | None = None
    ) -> None:
        import onnxruntime as ort

        if hasattr(ort, "disable_telemetry_events"):
            # A service must not phone home or write under a (possibly read-only) home directory.
            ort.disable_telemetry_events()
        self.settings = DetectorSettings() if settings is None else settings
        self.model_path = Path(model_path)
        data = _read_model_file(self.model_path)
        options = ort.SessionOptions()
        # Errors only as exceptions, which become one ModelError line: onnxruntime would also print its own
        # (coloured) error and shape-warning lines to stderr before it.
        options.log_severity_level = 4
        options.intra_op_num_threads = self.settings.intra_op_threads or available_cpus()
        options.inter_op_num_threads = self.settings.inter_op_threads
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry(
            "session.intra_op.allow_spinning", "1" if self.settings.spin_wait else "0"
        )
        options.add_session_config_entry(
            "session.inter_op.allow_spinning", "1" if self.settings.spin_wait else "0"
        )
        # A model is one self-contained file: external-data initializers would be read relative to the
        # process's working directory (the file is loaded from bytes), so a model would load or fail by
        # where the server was started. Pointed at a folder that does not exist, every such file fails.
        options.add_session_config_entry(
            "session.model_external_initializers_file_folder_path", _NO_EXTERNAL_DATA_FOLDER
        )
        providers = ["CPUExecutionProvider"]
        if self.settings.use_cuda and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        try:
            session = ort.InferenceSession(data, sess_options=options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail, …)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"{self.model_path} is not a loadable ONNX model: {first}") from None
        repeated = repeated_metadata_keys(data)
        if repeated:  # onnxruntime's map keeps the last of each: the file contradicts itself
            raise ModelError(
                f"{self.model_path}: model metadata {', '.join(repeated[:3])} "
                f"{'is' if len(repeated) == 1 else 'are'} there more than once; a model file holds one of "
                "each"
            )
        try:
            props = session.get_modelmeta().custom_metadata_map
        except UnicodeDecodeError:  # onnxruntime's map of a key or value that is no UTF-8
            raise ModelError(f"{self.model_path}: a model metadata key or value is not UTF-8 text") from None
        try:
            self.metadata = ModelMetadata.from_props(props)
        except ModelError as exc:
            raise ModelError(f"{self.model_path}: {exc}") from None
        _check_signature(session, self.metadata, self.model_path)
        if self.settings.surround and self.metadata.image.fov != "front":
            raise ModelError(
                f"{self.model_path} takes the {self.metadata.image.fov!r} range image and sees all around "
                "already: surround turns the sweep for a model of the front 90° only"
            )
        self._session = session
        self.providers = tuple(session.get_providers())
        if (
            self.metadata.precision == "int8-qdq"
            and self.providers[0] == "CPUExecutionProvider"
            and int8_products_saturate()
        ):
            twin = _seven_bit_twin(self.model_path, self.metadata)
            if twin is not None:
                remedy = (
                    f"the same network with 7-bit weights, {twin} (LASERNET_MODEL or --model), cannot "
                    "saturate; with the shipped weights its outputs came closer to fp32's than the 8-bit "
                    "file's (on a KITTI sweep, vehicle pixels within 1 % against 3.5 % short; "
                    'models/README.md "Latency")'
                )
            else:
                remedy = (
                    "a 7-bit export of its checkpoint (lasernet export --int8 --int8-weight-bits 7) "
                    "cannot saturate"
                )
            log.warning(
                "%s has 8-bit int8 weights and this CPU has no VNNI, so onnxruntime's int8 sums can saturate "
                'and cost accuracy; %s (models/README.md, "int8 depends on the CPU")',
                self.model_path,
                remedy,
            )
        if self.settings.postprocess is None:
            self.postprocess_config = self.metadata.postprocess
        else:
            self.postprocess_config = self._fitted(self.settings.postprocess, "settings.postprocess")
        if self.settings.postprocess_overrides:
            try:
                self.postprocess_config = with_overrides(
                    self.postprocess_config, self.settings.postprocess_overrides
                )
            except ValueError as exc:
                raise ModelError(
                    f"{self.model_path}: a post-processing override does not fit: {exc}"
                ) from None
        if self.settings.warmup:
            m = self.metadata
            try:
                # the batch one sweep runs as (four turned images with surround), so that the first
                # request finds onnxruntime's buffers grown
                batch = len(QUARTERS) if self.settings.surround else 1
                self._warm_up(np.zeros((batch, 5, m.height, m.width), dtype=np.float32))
            except ModelError as exc:
                raise ModelError(f"{self.model_path}: the warm-up run failed: {exc}") from None
            except Exception as exc:  # onnxruntime's own types: a graph that loads but cannot run this image
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise ModelError(
                    f"{self.model_path}: the warm-up run on a {m.height}×{m.width} image failed: {first}"
                ) from None

    @property
    def view(self) -> str:
        """What the detector sees of a sweep: ``front`` (azimuth [−45°, +45°)) or ``full`` (all around:
        a 360° model's own image, or a front model with ``surround``)."""
        return "full" if self.settings.surround else self.metadata.image.fov

    @property
    def model_name(self) -> str:
        return self.metadata.model_name

    @property
    def model_version(self) -> str:
        return self.metadata.model_version

    def answer_model(self, score_floors: Mapping[str, float]) -> dict[str, Any]:
        """The ``model`` part of an answer, the same fields for REST, gRPC's ``ModelInfo`` and ``lasernet
        detect``: which file answered and how it runs (the score it ranks by, flip averaging, the score floors
        the answer was kept at, the heading periods, the operator's post-processing overrides)."""
        m = self.metadata
        return {
            "name": m.model_name,
            "version": m.model_version,
            # here, not only in gRPC's ModelInfo: a REST answer's model lacked it, and code written
            # against response_to_dict's dicts met a KeyError there
            "classes": list(m.class_names),
            "score": self.postprocess_config.score_formula,
            "flip_average": self.settings.flip_average,
            "surround": self.settings.surround,
            "min_scores": dict(score_floors),
            "heading_period_rad": m.heading_periods,
            "precision": m.precision,
            "training_digest": m.training_digest,
            "postprocess_overrides": list(self.settings.postprocess_overrides),
        }

    def _warm_up(self, batch: np.ndarray) -> None:
        """One run of ``batch``, stopped after ``warmup_timeout_s`` (ModelError)."""
        import onnxruntime as ort

        options = ort.RunOptions()
        stopped = threading.Event()

        def stop() -> None:
            stopped.set()
            options.terminate = True

        timer = threading.Timer(self.settings.warmup_timeout_s, stop)
        timer.daemon = True
        timer.start()
        try:
            self._run(batch, run_options=options)
        except Exception:
            if stopped.is_set():
                raise ModelError(
                    f"it did not finish within {self.settings.warmup_timeout_s:g} s (warmup_timeout_s) "
                    "and was stopped"
                ) from None
            raise
        finally:
            timer.cancel()

    def _run(self, batch: np.ndarray, *, run_options: object | None = None) -> list[np.ndarray]:
        """The network's four outputs for float32[B, 5, H, W] range images, flip-averaged when the settings
        say so (the B images and their mirror images in one run of 2B)."""
        if not self.settings.flip_average:
            return self._run_network(batch, run_options)
        both = self._run_network(np.concatenate([batch, mirror_images(batch)]), run_options)
        b = batch.shape[0]
        return flip_average([o[:b] for o in both], [o[b:] for o in both], self.metadata.components_per_class)

    def _run_network(self, batch: np.ndarray, run_options: object | None = None) -> list[np.ndarray]:
        outputs = self._session.run(list(OUTPUT_NAMES), {INPUT_NAME: batch}, run_options)
        # The shapes the graph declares may be symbolic: the ones it gives are checked here (so the
        # warm-up refuses a graph whose outputs do not fit its metadata, instead of every request).
        b, _, h, w = batch.shape
        m = self.metadata
        c, k = len(m.class_names), m.max_components
        expected = {
            "class_probs": (b, c + 1, h, w),
            "corners": (b, c, k, 8, h, w),
            "log_sigma": (b, c, k, h, w),
            "mixture_weights": (b, c, k, h, w),
        }
        for name, array in zip(OUTPUT_NAMES, outputs, strict=True):
            if array.shape != expected[name]:
                raise ModelError(
                    f"the network's {name} has shape {list(array.shape)} for a batch of {b} images, "
                    f"expected {list(expected[name])} (its classes, components and image size)"
                )
            if not np.isfinite(array).all():
                raise ModelError(f"the network produced non-finite values in {name}")
        return outputs

    def _range_image(self, sweep: Sweep, ring_method: str) -> RangeImage:
        _check_ring_method(ring_method)
        return build_range_image(sweep, self.metadata.sensor, self.metadata.image, ring_method=ring_method)

    def _quarter_images(self, sweep: Sweep, ring_method: str) -> tuple[list[Sweep], list[RangeImage], str]:
        """The sweep turned to face each quarter (:data:`service.surround.QUARTERS`), their range images,
        and how the laser ids were found. The ids are found once, on the sweep as it came (recovering them
        from the point order depends on where a ring starts, which a turn moves), and travel with each turned
        copy as its ring field."""
        _check_ring_method(ring_method)  # before the ids are found with it
        turned, method = turned_sweeps(
            sweep, self.metadata.sensor, self.metadata.image.row_mode, ring_method=ring_method
        )
        images = [self._range_image(s, "field" if s.ring is not None else ring_method) for s in turned]
        return turned, images, method

    def network_outputs(
        self, sweep: Sweep, *, ring_method: str = "auto"
    ) -> tuple[RangeImage, list[np.ndarray]]:
        """The range image of ``sweep`` and the network's four outputs for it (batch of one), so that a
        caller can post-process one network run several ways (the inference ablation does). The model's
        own view: ``surround`` does not apply here."""
        image = self._range_image(sweep, ring_method)
        return image, self._run(image.image[None])

    def detections_from_outputs(
        self,
        outputs: list[np.ndarray],
        image: RangeImage,
        sweep: Sweep,
        *,
        config: PostprocessConfig | None = None,
    ) -> tuple[Detection, ...]:
        """Post-process :meth:`network_outputs` into detections; ``config`` overrides the model's."""
        return self._detections(outputs, 0, image, sweep, config)[0]

    def _fitted(self, config: PostprocessConfig, what: str) -> PostprocessConfig:
        """``config`` when it fits the network: its classes, their components and whether it predicts σ
        (``mean_only`` is the network's: a config of the other kind scored a σ-free network by α/(2σ) with
        σ fixed at 1, or a σ network by probability, silently). Raises ModelError."""
        m = self.metadata
        mine = (config.class_names, config.components_per_class)
        if mine != (m.class_names, m.components_per_class):
            raise ModelError(
                f"{what} has classes {mine[0]} with components {mine[1]}; the model has {m.class_names} "
                f"with {m.components_per_class}"
            )
        if config.mean_only != m.postprocess.mean_only:
            kind = "predicts no σ" if m.postprocess.mean_only else "predicts σ"
            raise ModelError(
                f"{what} has mean_only={config.mean_only}, but the model's network {kind} (mean_only is "
                f"the network's: start from the model's own postprocess_config)"
            )
        return config

    def _detections(
        self,
        outputs: list[np.ndarray],
        b: int,
        image: RangeImage,
        sweep: Sweep,
        config: PostprocessConfig | None = None,
    ) -> tuple[tuple[Detection, ...], bool]:
        """The detections of image ``b``, and whether post-processing stopped at ``max_detections``."""
        probs, corners, log_sigma, weights = (o[b] for o in outputs)
        config = self.postprocess_config if config is None else self._fitted(config, "config")
        try:
            raw = postprocess(probs, corners, log_sigma, weights, image.mask > 0, config)
        except ValueError as exc:
            raise ModelError(f"the network's outputs cannot be post-processed: {exc}") from None
        detections = detections_from_raw(
            raw, image.point_index, sweep.points, self.metadata.class_names, self.metadata.heights
        )
        return detections, raw.truncated

    def detect(
        self,
        sweep: Sweep,
        *,
        ring_method: str = "auto",
        decode_ms: float = 0.0,
        min_scores: Mapping[str, float] | None = None,
    ) -> DetectionResult:
        """Detect the objects of one sweep.

        sweep: a validated :class:`Sweep`. ring_method: how laser ids are found (``auto`` | ``field`` |
        ``order`` | ``geometry``). decode_ms: time the caller spent parsing the sweep, added to the
        timings (see :meth:`detect_file`). min_scores: class name → score floor (1/m) for this call,
        raising the model's (:func:`service.postprocess.with_score_floors`): only the detections of each
        class at or above its floor, as a Detector whose ``class_min_scores`` were those floors answers.

        Raises:
            InvalidSweepError: the sweep does not fit the model's sensor (e.g. ``ring_method='field'``
                without a ring field), or ``min_scores`` names no class of the model or holds a floor
                that is not a finite score ≥ 0. ModelError: the network produced non-finite outputs.
        """
        return self.detect_batch(
            [sweep], ring_method=ring_method, decode_ms=decode_ms, min_scores=min_scores
        )[0]

    def postprocess_config_for(self, min_scores: Mapping[str, float] | None) -> PostprocessConfig:
        """The post-processing a call with ``min_scores`` runs (:meth:`detect`); InvalidSweepError for bad
        floors."""
        try:
            return with_score_floors(self.postprocess_config, min_scores or {})
        except ValueError as exc:
            raise InvalidSweepError(f"min_scores: {exc}") from None

    def detect_batch(
        self,
        sweeps: Sequence[Sweep],
        *,
        ring_method: str = "auto",
        decode_ms: float = 0.0,
        min_scores: Mapping[str, float] | None = None,
    ) -> list[DetectionResult]:
        """Detect the objects of several sweeps with ONE network run over the batch.

        Every range image has the model's width, so any sweeps batch together. Each result's
        ``network`` timing is the whole batch's run; ``range_image`` and ``postprocess`` are its own.
        ``min_scores`` applies to every sweep (:meth:`detect`). An empty sequence gives ``[]``.
        """
        config = self.postprocess_config_for(min_scores)  # refused before any work
        if not sweeps:
            return []
        start = time.perf_counter()
        # Per sweep the images it runs as (one; four turned ones with surround) and its ring method.
        inputs: list[tuple[list[Sweep], list[RangeImage], str]] = []
        image_ms = []
        for sweep in sweeps:
            t = time.perf_counter()
            if self.settings.surround:
                inputs.append(self._quarter_images(sweep, ring_method))
            else:
                image = self._range_image(sweep, ring_method)
                inputs.append(([sweep], [image], image.ring_method))
            image_ms.append(1e3 * (time.perf_counter() - t))
        batch = np.stack([image.image for _, images, _ in inputs for image in images])
        t = time.perf_counter()
        outputs = self._run(batch)
        network_ms = 1e3 * (time.perf_counter() - t)
        results = []
        seams = seam_tolerance(config) if self.settings.surround else None
        b = 0
        for turned, images, _ in inputs:
            t = time.perf_counter()
            found = []
            for turned_sweep, image in zip(turned, images, strict=True):
                found.append(self._detections(outputs, b, image, turned_sweep, config))
                b += 1
            if self.settings.surround:
                detections = merge_quarters([d for d, _ in found], seams)
                truncated = any(quarter_truncated for _, quarter_truncated in found)
            else:
                detections, truncated = found[0]
            post_ms = 1e3 * (time.perf_counter() - t)
            results.append((detections, truncated, post_ms))
        total = decode_ms + 1e3 * (time.perf_counter() - start)
        return [
            DetectionResult(
                detections=detections,
                timings=Timings(
                    decode=decode_ms,
                    range_image=image_ms[b],
                    network=network_ms,
                    postprocess=post_ms,
                    total=total if len(sweeps) == 1 else decode_ms + image_ms[b] + network_ms + post_ms,
                ),
                ring_method=inputs[b][2],
                num_points=sweeps[b].num_points,
                score_floors=config.score_floors,
                truncated=truncated,
            )
            for b, (detections, truncated, post_ms) in enumerate(results)
        ]

    def detect_file(self, path: str | os.PathLike[str], *, ring_method: str = "auto") -> DetectionResult:
        """Read a sweep file (``.bin``, ``.npy``, ``.pcd``) and detect; the read is timed as ``decode``."""
        t = time.perf_counter()
        sweep = read_sweep(path)
        return self.detect(sweep, ring_method=ring_method, decode_ms=1e3 * (time.perf_counter() - t))


def _check_ring_method(ring_method: str) -> None:
    """InvalidSweepError unless ``ring_method`` is one of :data:`service.rings.RING_METHODS`."""
    if ring_method not in RING_METHODS:
        raise InvalidSweepError(f"ring_method must be one of {', '.join(RING_METHODS)}, got {ring_method!r}")


def _seven_bit_twin(path: Path, metadata: ModelMetadata) -> Path | None:
    """The 7-bit export of the same network beside ``path`` (the shipped models' layout): the file named
    ``lasernet-int8-w7.onnx`` in its folder when its precision is ``int8-qdq-w7`` and its training digest
    is ``metadata``'s; None otherwise (a user's own lasernet.onnx beside the shipped 7-bit file)."""
    twin = path.with_name(_SEVEN_BIT_MODEL)
    if twin == path or not twin.is_file():
        return None
    import onnxruntime as ort

    try:
        props = ort.InferenceSession(str(twin), providers=["CPUExecutionProvider"]).get_modelmeta()
        theirs = ModelMetadata.from_props(props.custom_metadata_map)
    except Exception:  # onnxruntime's own types, or ModelError: a broken neighbour means no twin to name
        return None
    same = theirs.training_digest == metadata.training_digest and theirs.precision == "int8-qdq-w7"
    return twin if same else None


def _check_signature(session: object, metadata: ModelMetadata, path: Path) -> None:
    """The graph's input and outputs must be the contract's, with shapes matching the metadata."""
    inputs = session.get_inputs()  # type: ignore[attr-defined]
    outputs = session.get_outputs()  # type: ignore[attr-defined]
    if [i.name for i in inputs] != [INPUT_NAME]:
        raise ModelError(
            f"{path}: the model's inputs are {[i.name for i in inputs]}, expected [{INPUT_NAME!r}]"
        )
    names = [o.name for o in outputs]
    if sorted(names) != sorted(OUTPUT_NAMES):
        raise ModelError(f"{path}: the model's outputs are {names}, expected {list(OUTPUT_NAMES)}")
    c, k, h = len(metadata.class_names), metadata.max_components, metadata.height
    expected = {
        INPUT_NAME: (None, 5, h, None),
        "class_probs": (None, c + 1, h, None),
        "corners": (None, c, k, 8, h, None),
        "log_sigma": (None, c, k, h, None),
        "mixture_weights": (None, c, k, h, None),
    }
    for arg in (*inputs, *outputs):
        want = expected[arg.name]
        if arg.type != "tensor(float)":
            raise ModelError(f"{path}: {arg.name} is {arg.type}, expected tensor(float)")
        shape = arg.shape
        # Batch and width are the contract's dynamic axes: flip averaging runs a batch of 2, surround 4,
        # and a fixed one failed in onnxruntime on each such request; a fixed width must be the metadata's.
        if shape and isinstance(shape[0], int):
            raise ModelError(
                f"{path}: {arg.name}'s batch dimension is fixed at {shape[0]}; the contract's is dynamic "
                "(export with lasernet export)"
            )
        if len(shape) == len(want) and isinstance(shape[-1], int) and shape[-1] != metadata.width:
            raise ModelError(
                f"{path}: {arg.name}'s width is fixed at {shape[-1]}, but its metadata's image is "
                f"{metadata.width} columns wide"
            )
        # Symbolic dims come back as strings (or None); only the fixed ones are compared.
        fixed = tuple(d if isinstance(d, int) else None for d in shape)
        if len(shape) != len(want) or any(
            w is not None and f not in (None, w) for f, w in zip(fixed, want, strict=True)
        ):
            raise ModelError(
                f"{path}: {arg.name} has shape {list(shape)}, "
                f"expected {['?' if w is None else w for w in want]} "
                "for the classes, components and image height in its metadata"
            )
