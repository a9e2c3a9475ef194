"""The onnxruntime Detector: end to end against the pipeline built by hand, bad models, threads."""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from service.boxes import box_corners, corners_to_boxes  # noqa: E402
from service.detection import member_heights  # noqa: E402
from service.detector import (  # noqa: E402
    MODEL_ENV,
    Detector,
    DetectorSettings,
    default_model_path,
)
from service.model_metadata import INPUT_NAME, OUTPUT_NAMES, HeightRule, ModelError, ModelMetadata  # noqa: E402
from service.postprocess import NmsMode, postprocess  # noqa: E402
from service.range_image import RowMode, build_range_image  # noqa: E402
from service.sweep import Sweep, read_sweep  # noqa: E402


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from tests.model_fixtures import export_tiny

    return export_tiny(tmp_path_factory.mktemp("detector") / "tiny.onnx")


@pytest.fixture(scope="module")
def detector(model_path: Path) -> Detector:
    return Detector(model_path, settings=DetectorSettings(intra_op_threads=1))


@pytest.fixture(scope="module")
def sim_sweep() -> Sweep:
    from model_export.data.simulator import simulate_frame

    return simulate_frame(7).sweep


def _by_hand(model_path: Path, sweep: Sweep):
    """The pipeline written out: range image, a plain ORT session, post-processing (raw detections)."""
    session = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    metadata = ModelMetadata.from_props(session.get_modelmeta().custom_metadata_map)
    image = build_range_image(sweep, metadata.sensor, metadata.image)
    outputs = session.run(list(OUTPUT_NAMES), {INPUT_NAME: image.image[None]})
    raw = postprocess(*(o[0] for o in outputs), image.image[4] > 0, metadata.postprocess)
    return raw, image, metadata


def _reference_heights(z: list[float], percentile: float, min_height: float) -> tuple[float, float]:
    """(centre, height) by the documented rule, with the percentile computed by hand (linear)."""
    ordered = sorted(z)
    position = percentile / 100.0 * (len(ordered) - 1)
    low = math.floor(position)
    high = min(low + 1, len(ordered) - 1)
    bottom = ordered[low] + (ordered[high] - ordered[low]) * (position - low)
    top = ordered[-1]
    bottom = min(bottom, top - min_height)
    return 0.5 * (top + bottom), top - bottom


@pytest.mark.parametrize("percentile", [0.0, 5.0, 37.5, 100.0])
def test_member_heights_match_the_rule(rng: np.random.Generator, percentile: float) -> None:
    rule = HeightRule(bottom_percentile=percentile, min_height=(1.5, 0.2))
    counts = rng.integers(1, 400, size=30)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    label = rng.integers(0, 2, size=30)
    z = rng.normal(-1.0, 0.6, size=int(indptr[-1])).astype(np.float32)
    centre, height = member_heights(z, indptr, label, rule)
    for i in range(30):
        members = z[indptr[i] : indptr[i + 1]].tolist()
        want = _reference_heights(members, percentile, rule.min_height[label[i]])
        assert centre[i] == pytest.approx(want[0], abs=1e-6)
        assert height[i] == pytest.approx(want[1], abs=1e-6)
        assert height[i] >= rule.min_height[label[i]] - 1e-9
    empty = member_heights(np.zeros(0, np.float32), np.zeros(1, np.int64), np.zeros(0, np.int64), rule)
    assert empty[0].shape == empty[1].shape == (0,)


def test_empty_sweep_gives_no_detections(detector: Detector) -> None:
    result = detector.detect(Sweep(points=np.zeros((0, 4), dtype=np.float32)))
    assert result.detections == () and result.num_points == 0
    t = result.timings
    assert t.decode == 0.0 and min(t.range_image, t.network, t.postprocess) >= 0.0
    assert t.total >= t.range_image + t.network + t.postprocess - 1e-6
    assert result.to_dict()["detections"] == []


def test_detections_match_the_pipeline_by_hand(
    detector: Detector, model_path: Path, sim_sweep: Sweep
) -> None:
    result = detector.detect(sim_sweep)
    raw, image, metadata = _by_hand(model_path, sim_sweep)
    assert len(raw) > 0, "the test model should detect something on this sweep"
    assert len(result.detections) == len(raw)
    assert result.num_points == sim_sweep.num_points and result.ring_method == image.ring_method
    for i, det in enumerate(result.detections):
        assert det.label == metadata.class_names[raw.label[i]]
        assert det.score == pytest.approx(raw.alpha[i] / (2.0 * raw.sigma[i]), rel=1e-6)
        assert det.sigma == pytest.approx(raw.sigma[i], rel=1e-6)
        assert det.variance == pytest.approx(det.sigma**2, rel=1e-12)
        np.testing.assert_allclose(det.corners, raw.corners[i], atol=1e-5)
        members = image.point_index.reshape(-1)[raw.members(i)]
        assert det.num_points == members.size
        want = _reference_heights(
            sim_sweep.points[members, 2].tolist(),
            metadata.heights.bottom_percentile,
            metadata.heights.min_height[raw.label[i]],
        )
        assert (det.z, det.size[2]) == pytest.approx(want, abs=1e-5)


def _assert_well_formed(result, class_names: tuple[str, ...]) -> None:
    scores = [d.score for d in result.detections]
    assert scores == sorted(scores, reverse=True)
    for det in result.detections:
        assert det.label in class_names
        assert 0.0 <= det.probability <= 1.0 and det.sigma > 0 and det.num_points >= 1
        corners = np.array(det.corners)
        assert corners.shape == (4, 2)
        center, size, heading = corners_to_boxes(corners)
        np.testing.assert_allclose(center, det.center, atol=1e-9)
        np.testing.assert_allclose(size, det.size[:2], atol=1e-9)
        assert heading == pytest.approx(det.heading, abs=1e-9)
        # The fused box is a mean of rectangles: close to the rectangle its centre/size/heading describe.
        np.testing.assert_allclose(box_corners(center, size, heading), corners, atol=0.05 * max(size) + 1e-6)
        assert -math.pi < det.heading <= math.pi
        assert det.variance == pytest.approx(det.sigma**2)
        assert det.size[2] > 0 and math.isfinite(det.z)


@pytest.mark.kitti
def test_real_kitti_sweeps(detector: Detector, kitti_bins: list[Path]) -> None:
    found = 0
    for path in kitti_bins:
        result = detector.detect_file(path)
        assert result.timings.decode > 0 and result.ring_method == "order"
        assert result.num_points == read_sweep(path).num_points
        _assert_well_formed(result, detector.metadata.class_names)
        found += len(result.detections)
    assert found > 0


def test_orjson_writes_a_detection_as_its_to_dict(detector: Detector, sim_sweep: Sweep) -> None:
    """The REST answer hands the Detection dataclasses to orjson directly; that must be to_dict's JSON."""
    orjson = pytest.importorskip("orjson")
    detections = detector.detect(sim_sweep).detections
    assert detections
    assert orjson.dumps(detections) == orjson.dumps([d.to_dict() for d in detections])


def test_batch_equals_singles(detector: Detector, sim_sweep: Sweep) -> None:
    from model_export.data.simulator import simulate_frame

    sweeps = [sim_sweep, simulate_frame(8).sweep, Sweep(points=np.zeros((0, 4), dtype=np.float32))]
    batch = detector.detect_batch(sweeps)
    assert detector.detect_batch([]) == []
    for sweep, together in zip(sweeps, batch, strict=True):
        alone = detector.detect(sweep)
        assert len(together.detections) == len(alone.detections)
        for a, b in zip(together.detections, alone.detections, strict=True):
            assert a.label == b.label and a.component == b.component and a.num_points == b.num_points
            assert a.score == pytest.approx(b.score, rel=1e-4)
            np.testing.assert_allclose(a.corners, b.corners, atol=1e-4)


def test_a_calls_score_floors_are_a_detector_with_those_floors(detector: Detector, sim_sweep: Sweep) -> None:
    """detect(min_scores=...) answers what post-processing with those class_min_scores answers (one network
    run, post-processed both ways), applies to every sweep of a batch, and refuses what no model class or
    no score could be."""
    from model_export.data.simulator import simulate_frame
    from service.errors import InvalidSweepError
    from tests.model_fixtures import median_floors

    sweep = Sweep(points=simulate_frame(3).sweep.points)  # where the tiny model finds a dozen boxes
    plain = detector.detect(sweep)
    floors = median_floors(plain.detections)
    asked = detector.detect(sweep, min_scores=floors)
    image, outputs = detector.network_outputs(sweep)
    config = replace(detector.postprocess_config, class_min_scores=tuple(floors.values()))
    assert asked.detections == detector.detections_from_outputs(outputs, image, sweep, config=config)
    assert 0 < len(asked.detections) < len(plain.detections)
    assert asked.score_floors == {c: f for c, f in floors.items() if f} and plain.score_floors == {}
    sweeps = [sweep, sim_sweep]
    for alone, together in zip(sweeps, detector.detect_batch(sweeps, min_scores=floors), strict=True):
        assert [d.score for d in together.detections] == pytest.approx(
            [d.score for d in detector.detect(alone, min_scores=floors).detections], rel=1e-4
        )
    for bad, words in (
        ({"car": 1.0}, "min_scores: no class 'car'; the model's classes are vehicle, pedestrian, bike"),
        ({"bike": -0.5}, "the floor of 'bike' must be a finite score ≥ 0"),
        ({"bike": math.inf}, "the floor of 'bike' must be a finite score ≥ 0"),
        ({"bike": "high"}, "the floor of 'bike' must be a finite score ≥ 0"),
    ):
        with pytest.raises(InvalidSweepError, match=re.escape(words)):
            detector.detect(sim_sweep, min_scores=bad)
    with pytest.raises(InvalidSweepError, match="no class 'car'"):
        detector.detect_batch([], min_scores={"car": 1.0})  # refused before any work, even none


def test_one_network_run_post_processed_several_ways(detector: Detector, sim_sweep: Sweep) -> None:
    from service.postprocess import NmsMode

    image, outputs = detector.network_outputs(sim_sweep)
    same = detector.detections_from_outputs(outputs, image, sim_sweep)
    assert same == detector.detect(sim_sweep).detections and len(same) > 0
    config = replace(detector.postprocess_config, nms=NmsMode.FIXED, fixed_iou_threshold=0.0)
    strict = detector.detections_from_outputs(outputs, image, sim_sweep, config=config)
    # Any overlap at all removes the less likely box: never more boxes than adaptive soft NMS keeps.
    assert 0 < len(strict) <= len(same)


def test_threads_give_the_sequential_results(detector: Detector, sim_sweep: Sweep) -> None:
    from model_export.data.simulator import simulate_frame

    sweeps = [sim_sweep, simulate_frame(9).sweep]
    expected = [detector.detect(s).detections for s in sweeps]
    results: dict[tuple[int, int], object] = {}
    errors: list[BaseException] = []

    def work(thread: int) -> None:
        try:
            for j in range(3):
                results[thread, j] = detector.detect(sweeps[(thread + j) % 2]).detections
        except BaseException as exc:  # collected so that the main thread fails the test with it
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for (thread, j), detections in results.items():
        assert detections == expected[(thread + j) % 2]
    assert len(results) == 12


def test_settings_defaults_and_validation(model_path: Path) -> None:
    import os

    detector = Detector(model_path, settings=DetectorSettings(warmup=False))
    assert detector.providers == ("CPUExecutionProvider",)
    assert DetectorSettings().intra_op_threads is None  # resolved at load to the allowed CPUs
    assert len(os.sched_getaffinity(0)) >= 1
    with pytest.raises(ValueError, match="intra_op_threads"):
        DetectorSettings(intra_op_threads=0)
    # None is intra_op_threads' "one a core"; inter_op_threads has none (a pybind TypeError at load)
    with pytest.raises(ValueError, match="inter_op_threads must be an integer in"):
        DetectorSettings(inter_op_threads=None)  # type: ignore[arg-type]
    # past threading.Timer's bound the timer failed in its thread, unseen, and the load had no timeout
    for timeout in (1e10, math.inf, math.nan, 0):
        with pytest.raises(
            ValueError, match="warmup_timeout_s must be a positive number of seconds, at most"
        ):
            DetectorSettings(warmup_timeout_s=timeout)
    assert DetectorSettings(warmup_timeout_s=86_400).warmup_timeout_s == 86_400
    # "false" from a config file is truthy: it ran flip averaging (twice the network) and reported "false"
    for name in ("flip_average", "surround", "warmup", "spin_wait", "use_cuda"):
        with pytest.raises(ValueError, match=f"{name} must be true or false, got 'false'"):
            DetectorSettings(**{name: "false"})
    # numpy's numbers, as elsewhere in the library, and None overrides as none
    numpy_made = DetectorSettings(
        intra_op_threads=np.int64(2), warmup_timeout_s=np.float32(5), flip_average=np.bool_(True),
        postprocess_overrides=None,  # type: ignore[arg-type]
    )  # fmt: skip
    assert (numpy_made.intra_op_threads, numpy_made.warmup_timeout_s, numpy_made.postprocess_overrides) == (
        2,
        5.0,
        (),
    )
    assert type(numpy_made.intra_op_threads) is int and numpy_made.flip_average is True
    # CUDA is asked for but absent here: the CPU provider carries on.
    assert "CPUExecutionProvider" in Detector(model_path, settings=DetectorSettings(use_cuda=True)).providers


# ----------------------------------------------------------------------------------------- bad models


def _with_props(model_path: Path, out: Path, edit) -> Path:
    graph = onnx.load(str(model_path))
    props = {p.key: p.value for p in graph.metadata_props}
    edit(props)
    del graph.metadata_props[:]
    for key, value in props.items():
        graph.metadata_props.add(key=key, value=value)
    onnx.save(graph, str(out))
    return out


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        Detector(tmp_path / "none.onnx")


def test_truncated_file(model_path: Path, tmp_path: Path) -> None:
    data = model_path.read_bytes()
    for size in (0, 100, len(data) // 2):
        (tmp_path / "cut.onnx").write_bytes(data[:size])
        with pytest.raises(ModelError, match="not a loadable ONNX model"):
            Detector(tmp_path / "cut.onnx")


def test_missing_metadata(model_path: Path, tmp_path: Path) -> None:
    path = _with_props(model_path, tmp_path / "m.onnx", lambda p: p.pop("lasernet.sensor"))
    with pytest.raises(ModelError, match=r"missing lasernet\.sensor"):
        Detector(path)
    bare = _with_props(model_path, tmp_path / "bare.onnx", lambda p: p.clear())
    with pytest.raises(ModelError, match="lasernet export"):
        Detector(bare)


def test_unknown_version_and_malformed_metadata(model_path: Path, tmp_path: Path) -> None:
    path = _with_props(model_path, tmp_path / "v.onnx", lambda p: p.update({"lasernet.format_version": "99"}))
    with pytest.raises(ModelError, match="unknown model format version 99"):
        Detector(path)
    path = _with_props(model_path, tmp_path / "j.onnx", lambda p: p.update({"lasernet.classes": "[oops"}))
    with pytest.raises(ModelError, match=r"lasernet\.classes is not valid JSON"):
        Detector(path)
    path = _with_props(model_path, tmp_path / "s.onnx", lambda p: p.update({"lasernet.sensor": "{}"}))
    with pytest.raises(ModelError, match="malformed"):
        Detector(path)
    path = _with_props(
        model_path,
        tmp_path / "r.onnx",
        lambda p: p.update({"lasernet.image": p["lasernet.image"].replace('"laser"', '"diagonal"')}),
    )
    with pytest.raises(ModelError, match="row_mode must be one of laser, uniform, got 'diagonal'"):
        Detector(path)


def test_metadata_a_model_file_could_abuse_is_refused_in_one_line(model_path: Path, tmp_path: Path) -> None:
    """Nesting past the JSON parser's depth (RecursionError), a boolean or float format version, and
    strings every answer repeats (the digest, the export time) that are huge or hold control characters."""
    for key, value, words in (
        ("lasernet.network", "[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ("lasernet.format_version", "true", "unknown model format version True"),
        ("lasernet.format_version", "1.0", "unknown model format version 1.0"),
        ("lasernet.training_digest", '"' + "a" * 1_000_000 + '"', "training_digest must be printable text"),
        ("lasernet.exported_at", '"2026-12-24\\u001b[31m"', "exported_at must be printable text"),
        # an integer past Python's digit limit, and one beyond float64 in the sensor: plain ValueError and
        # OverflowError escaped the loader
        ("lasernet.format_version", "1" * 5000, "holds a number that cannot be read"),
        ("lasernet.sensor", None, "mounting_height must be finite, got an integer of 401 digits"),
    ):
        if value is None:
            props = {p.key: p.value for p in onnx.load(str(model_path)).metadata_props}
            sensor = json.loads(props["lasernet.sensor"])
            sensor["mounting_height"] = 10**400
            value = json.dumps(sensor)
        path = _with_props(model_path, tmp_path / "abuse.onnx", lambda p, k=key, v=value: p.update({k: v}))
        with pytest.raises(ModelError, match=re.escape(words)):
            Detector(path)


def _graph_edited(model_path: Path, out: Path, edit) -> Path:
    graph = onnx.load(str(model_path))
    edit(graph)
    onnx.save(graph, str(out))
    return out


def _output_through(graph, name: str, make_nodes) -> None:
    """Route output ``name`` through new nodes (``make_nodes(source, name)``), its declared shape symbolic."""
    for node in graph.graph.node:
        node.output[:] = [f"{name}_raw" if o == name else o for o in node.output]
    graph.graph.node.extend(make_nodes(f"{name}_raw", name))
    declared = next(o for o in graph.graph.output if o.name == name)
    for i, dim in enumerate(declared.type.tensor_type.shape.dim):
        dim.dim_param = f"{name}_{i}"


def test_outputs_of_the_wrong_shape_fail_the_load_not_every_request(model_path: Path, tmp_path: Path) -> None:
    """Symbolic output dims pass the signature check; the warm-up's outputs must still fit the metadata
    (a class_probs of C channels instead of C + 1 failed every request with a 500 before)."""
    from onnx import helper, numpy_helper

    def three_channels(graph) -> None:
        # the slice's end comes from the data (0 · min(image) + 3), so nothing can infer the shape
        for name, value in (("s0", [0]), ("ax", [1]), ("one", [1])):
            graph.graph.initializer.append(numpy_helper.from_array(np.array(value, np.int64), name))
        graph.graph.initializer.append(numpy_helper.from_array(np.array(0, np.float32), "zero"))
        graph.graph.initializer.append(numpy_helper.from_array(np.array(3, np.float32), "three"))
        end = [
            helper.make_node("ReduceMin", [INPUT_NAME], ["lowest"], keepdims=0),
            helper.make_node("Mul", ["lowest", "zero"], ["nothing"]),
            helper.make_node("Add", ["nothing", "three"], ["end_f"]),
            helper.make_node("Cast", ["end_f"], ["end_0d"], to=7),  # int64
            helper.make_node("Reshape", ["end_0d", "one"], ["end"]),
        ]

        def nodes(a: str, b: str) -> list:
            return [*end, helper.make_node("Slice", [a, "s0", "end", "ax"], [b])]

        _output_through(graph, "class_probs", nodes)

    path = _graph_edited(model_path, tmp_path / "c3.onnx", three_channels)
    shapes = r"class_probs has shape \[1, 3, 64, 512\].*expected \[1, 4, 64, 512\]"
    with pytest.raises(ModelError, match=shapes):
        Detector(path)


def test_a_warm_up_that_never_ends_fails_the_load_after_its_timeout(model_path: Path, tmp_path: Path) -> None:
    from onnx import TensorProto, helper, numpy_helper

    def endless(graph) -> None:
        passes = [helper.make_node("Identity", [x], [f"{x}_out"]) for x in ("cond", "v")]
        body = helper.make_graph(
            passes,
            "body",
            [helper.make_tensor_value_info("i", TensorProto.INT64, []),
             helper.make_tensor_value_info("cond", TensorProto.BOOL, []),
             helper.make_tensor_value_info("v", TensorProto.FLOAT, None)],
            [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
             helper.make_tensor_value_info("v_out", TensorProto.FLOAT, None)],
        )  # fmt: skip
        graph.graph.initializer.append(numpy_helper.from_array(np.array(1 << 62, np.int64), "trips"))
        graph.graph.initializer.append(numpy_helper.from_array(np.array(True), "forever"))
        _output_through(
            graph,
            "class_probs",
            lambda a, b: [helper.make_node("Loop", ["trips", "forever", a], [b], body=body)],
        )

    path = _graph_edited(model_path, tmp_path / "loop.onnx", endless)
    start = time.monotonic()
    with pytest.raises(ModelError, match=r"warm-up run failed: it did not finish within 0\.5 s"):
        Detector(path, settings=DetectorSettings(warmup_timeout_s=0.5))
    assert time.monotonic() - start < 20


def test_a_model_with_external_data_is_refused_wherever_the_server_starts(
    model_path: Path, tmp_path: Path, monkeypatch
) -> None:
    """Loaded from bytes, onnxruntime would read external data relative to the working directory: the
    same file would load beside its data file and fail elsewhere. A model is one self-contained file."""
    graph = onnx.load(str(model_path))
    onnx.save(graph, str(tmp_path / "split.onnx"), save_as_external_data=True, location="weights.bin",
              size_threshold=0)  # fmt: skip
    monkeypatch.chdir(tmp_path)  # beside weights.bin, where it loaded before
    with pytest.raises(ModelError, match=r"not a loadable ONNX model: .*[Ee]xternal data"):
        Detector(tmp_path / "split.onnx")


def test_a_model_read_from_a_pipe_stops_at_the_size_limit(tmp_path: Path, monkeypatch) -> None:
    import service.detector as detector_module

    monkeypatch.setattr(detector_module, "MAX_MODEL_BYTES", 1000)
    pipe = tmp_path / "model.fifo"
    os.mkfifo(pipe)
    writer = threading.Thread(target=lambda: pipe.write_bytes(bytes(5000)), daemon=True)
    writer.start()
    with pytest.raises(ModelError, match="holds more than 1000 bytes"):
        Detector(pipe)
    writer.join(5)


def _postprocess_edit(**changes: object):
    def edit(props: dict[str, str]) -> None:
        props["lasernet.postprocess"] = json.dumps({**json.loads(props["lasernet.postprocess"]), **changes})

    return edit


def _edit(key: str, **changes: object):
    """Change fields of the JSON object under ``lasernet.<key>``."""

    def edit(props: dict[str, str]) -> None:
        props[f"lasernet.{key}"] = json.dumps({**json.loads(props[f"lasernet.{key}"]), **changes})

    return edit


def _sensor_edit(field: str, change):
    def edit(props: dict[str, str]) -> None:
        sensor = json.loads(props["lasernet.sensor"])
        sensor[field] = change(sensor[field])
        props["lasernet.sensor"] = json.dumps(sensor)

    return edit


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (_postprocess_edit(min_score=True), "postprocess.min_score must be a number"),
        (_postprocess_edit(min_score="0.1"), "postprocess.min_score must be a number"),
        (_edit("heights", bottom_percentile="5"), "heights.bottom_percentile must be a number"),
        (_edit("heights", bottom_percentile=False), "heights.bottom_percentile must be a number"),
        (_edit("heights", min_height=["1.37", 1.48, 1.59]), "heights.min_height must be a number"),
        (_edit("heights", min_height="1.37"), "heights.min_height must be a list"),
        (_sensor_edit("elevation", lambda e: [str(v) for v in e]), "elevation must be a list of numbers"),
        (
            _sensor_edit("vertical_offset", lambda o: [True, *o[1:]]),
            "vertical_offset must be a list of numbers",
        ),
        (
            _sensor_edit("vertical_offset", lambda o: [1e300, *o[1:]]),
            r"vertical_offset values must lie within",
        ),
        (_sensor_edit("mounting_height", lambda h: 1e300), r"mounting_height must lie in \[0, 10000\]"),
        # JSON's own types: no conversion that would read "false" as true, or cut 2.7 iterations to 2
        (_postprocess_edit(mean_shift="false"), "mean_shift must be true or false"),
        (_postprocess_edit(iterations=2.7), "iterations must be an integer"),
        (_postprocess_edit(iterations=True), "iterations must be an integer"),
        (_postprocess_edit(bin_size="0.5"), "postprocess.bin_size must be a number"),
        (_postprocess_edit(mean_widths=[1.7, "0.6", 0.6]), "postprocess.mean_widths must be a number"),
        # a mean shift of 10^9 iterations would hang every request (and the server's stop)
        (_postprocess_edit(iterations=10**9), r"iterations must be an integer in \[0, 100\]"),
        # the classes label every box and name the score floors
        (
            lambda p: p.update({"lasernet.classes": '["vehicle", "vehicle", "bike"]'}),
            "'vehicle' is there twice",
        ),
        (
            lambda p: p.update({"lasernet.classes": '["vehicle", "Vehicle", "bike"]'}),
            "'Vehicle' is there twice",
        ),
        (lambda p: p.update({"lasernet.classes": '["vehicle", "", "bike"]'}), "got ''"),
        (lambda p: p.update({"lasernet.classes": '["vehicle", "a:b", "bike"]'}), "got 'a:b'"),
        # echoed in every answer and log line
        (
            lambda p: p.update({"lasernet.model_name": '"x\\nERROR fake log line"'}),
            "model_name must be printable",
        ),
        (lambda p: p.update({"lasernet.model_version": "null"}), "model_version must be printable"),
        # and so is the sensor's name (ring errors, GET /v2/models/lasernet, GetModel): a million characters
        # made each ring error a megabyte; a lone surrogate made every model answer a 500
        (_sensor_edit("name", lambda n: "s" * 1_000_000), "name must be printable text of 1 to 200"),
        (_sensor_edit("name", lambda n: "hdl\ud800\u001b[2J"), "name must be printable text"),
        # beyond any sweep's coordinates: an infinite height in gRPC's float32
        (_edit("heights", min_height=[1e300, 1.48, 1.59]), "min_height must be non-negative metres, at most"),
        (_postprocess_edit(max_detections=2**32), "max_detections must be a positive integer"),
        # a period per class, from the turns a box may take
        (lambda p: p.update({"lasernet.heading_symmetry": "[1, 3, 2]"}), "heading_symmetry must list"),
        (lambda p: p.update({"lasernet.heading_symmetry": "[1, 4]"}), "one of .* per class"),
        (lambda p: p.update({"lasernet.heading_symmetry": "[true, 4, 2]"}), "heading_symmetry must list"),
        (lambda p: p.update({"lasernet.heading_symmetry": '"1,4,2"'}), "heading_symmetry must list"),
    ],
)
def test_metadata_values_of_the_wrong_type_or_beyond_bounds_are_refused(
    model_path: Path, tmp_path: Path, edit, reason: str
) -> None:
    with pytest.raises(ModelError, match=reason):
        Detector(_with_props(model_path, tmp_path / "bad.onnx", edit))


def test_a_metadata_key_there_twice_is_refused(model_path: Path, tmp_path: Path) -> None:
    """onnxruntime keeps the last of each key: a second lasernet.postprocess (max_detections 1) and a second
    model name loaded silently, the second winning (onnx.checker refuses such a file)."""
    import copy

    graph = onnx.load(str(model_path))
    post = next(p.value for p in graph.metadata_props if p.key == "lasernet.postprocess")
    twice = copy.deepcopy(graph)
    twice.metadata_props.add(key="lasernet.model_name", value='"second"')
    twice.metadata_props.add(
        key="lasernet.postprocess", value=json.dumps({**json.loads(post), "max_detections": 1})
    )
    onnx.save(twice, str(tmp_path / "twice.onnx"))
    with pytest.raises(
        ModelError, match=r"lasernet.model_name, lasernet.postprocess are there more than once"
    ):
        Detector(tmp_path / "twice.onnx")
    other = copy.deepcopy(graph)  # keys outside lasernet.* are the file's own business
    other.metadata_props.add(key="producer_note", value="a")
    other.metadata_props.add(key="producer_note", value="b")
    onnx.save(other, str(tmp_path / "other.onnx"))
    assert Detector(tmp_path / "other.onnx", settings=DetectorSettings(warmup=False)).metadata is not None


def _entry(key: bytes, value: bytes = b"v") -> bytes:
    """One ModelProto.metadata_props entry (field 14) as its bytes, appended to a file's: protobuf
    concatenates a message's fields."""
    body = bytes([0x0A, len(key)]) + key + bytes([0x12, len(value)]) + value
    return bytes([0x72, len(body)]) + body


def test_a_metadata_key_that_is_no_utf8_is_a_model_error(model_path: Path, tmp_path: Path) -> None:
    """onnxruntime's metadata map raised a raw UnicodeDecodeError: a traceback out of detect."""
    path = tmp_path / "odd.onnx"
    path.write_bytes(model_path.read_bytes() + _entry(b"producer.\xff"))
    with pytest.raises(ModelError, match="not UTF-8 text"):
        Detector(path)


def test_repeated_metadata_keys_match_onnx_s_own_reading(model_path: Path) -> None:
    """The top-level protobuf walk against onnx's parser, on files with random repeats, and on bytes that
    are no protobuf (truncated anywhere): [] and no exception, onnxruntime names that problem."""
    import collections
    import random

    from service.model_metadata import repeated_metadata_keys

    rng = random.Random(5)
    data = model_path.read_bytes()
    assert repeated_metadata_keys(data) == []
    keys = [p.key for p in onnx.load(str(model_path)).metadata_props]
    for _ in range(20):
        graph = onnx.load(str(model_path))
        for key in [*rng.sample(keys, 3), "other.key", "lasernet.extra"]:
            for _ in range(rng.randint(0, 2)):
                graph.metadata_props.add(key=key, value="x" * rng.randint(0, 300))
        counts = collections.Counter(
            p.key for p in onnx.load_from_string(graph.SerializeToString()).metadata_props
        )
        expected = sorted(k for k, n in counts.items() if n > 1 and k.startswith("lasernet."))
        assert repeated_metadata_keys(graph.SerializeToString()) == expected
    # a group (wire types 3/4, which onnx parses as an unknown field) is skipped, not the end of the walk
    twice = onnx.load(str(model_path))
    twice.metadata_props.add(key="lasernet.postprocess", value="{}")
    group = bytes([0xA3, 0x06, 0x08, 0x01, 0xA4, 0x06])  # field 100 start, a varint inside, field 100 end
    for payload in (group + twice.SerializeToString(), twice.SerializeToString() + group):
        assert len(onnx.load_from_string(payload).metadata_props) == len(twice.metadata_props)
        assert repeated_metadata_keys(payload) == ["lasernet.postprocess"]
    # keys that are no UTF-8 are told apart by their bytes (both read as "lasernet.\ufffd")
    assert repeated_metadata_keys(data + _entry(b"lasernet.\xff") + _entry(b"lasernet.\xfe")) == []
    assert repeated_metadata_keys(data + _entry(b"lasernet.\xff") * 2) == ["lasernet.\ufffd"]
    for cut in (1, 2, 10, len(data) // 2, len(data) - 1):
        assert repeated_metadata_keys(data[:cut]) == []
    assert repeated_metadata_keys(b"") == [] and repeated_metadata_keys(b"\xff" * 20) == []


def test_a_huge_bad_value_is_quoted_short(model_path: Path, tmp_path: Path) -> None:
    names = json.dumps(["vehicle", "pedestrian", "bike", *[f"c{i}" for i in range(100_000)], 7])
    with pytest.raises(ModelError) as info:
        Detector(
            _with_props(model_path, tmp_path / "huge.onnx", lambda p: p.update({"lasernet.classes": names}))
        )
    assert len(str(info.value)) < 400 and "characters)" in str(info.value)


def test_a_directory_or_a_device_as_the_model_is_refused_before_reading(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="is a directory"):
        Detector(tmp_path)
    with pytest.raises(ModelError, match=r"is not a file \(a device\)"):
        Detector("/dev/zero")  # read whole, it would fill the memory
    loop = tmp_path / "loop.onnx"
    loop.symlink_to(loop)
    with pytest.raises(ModelError, match="is a broken link"):
        Detector(loop)
    dangling = tmp_path / "dangling.onnx"
    dangling.symlink_to(tmp_path / "gone.onnx")
    with pytest.raises(ModelError, match="is a broken link"):
        Detector(dangling)


def test_uniform_rows_of_a_sensor_without_an_elevation_span_are_refused_at_load(
    model_path: Path, tmp_path: Path, simulated_sweep: Sweep
) -> None:
    """Such a model would fail every request's range image, answered as the client's fault (400): it is the
    model's, and loading it fails."""

    def flat_uniform(props: dict[str, str]) -> None:  # one laser (two at one elevation are refused anyway)
        sensor = json.loads(props["lasernet.sensor"])
        sensor |= {"elevation": sensor["elevation"][:1], "vertical_offset": sensor["vertical_offset"][:1]}
        sensor |= {"num_lasers": 1}
        sensor.pop("calibration", None)
        props["lasernet.sensor"] = json.dumps(sensor)
        image = json.loads(props["lasernet.image"])
        props["lasernet.image"] = json.dumps({**image, "row_mode": "uniform"})

    path = _with_props(model_path, tmp_path / "flat.onnx", flat_uniform)
    with pytest.raises(ModelError, match=r"uniform rows of its sensor: .* has a single elevation"):
        Detector(path)

    def uniform(props: dict[str, str]) -> None:
        image = json.loads(props["lasernet.image"])
        props["lasernet.image"] = json.dumps({**image, "row_mode": "uniform"})

    # the same model with the sensor's own elevations loads, and detects
    detector = Detector(_with_props(model_path, tmp_path / "uniform.onnx", uniform))
    assert detector.metadata.image.row_mode is RowMode.UNIFORM
    assert detector.detect(simulated_sweep).num_points == simulated_sweep.num_points


def test_metadata_disagreeing_with_the_graph(model_path: Path, tmp_path: Path) -> None:
    def two_classes(props: dict[str, str]) -> None:
        props["lasernet.classes"] = '["vehicle", "pedestrian"]'
        props["lasernet.components"] = "[3, 1]"
        props["lasernet.heights"] = '{"bottom_percentile": 5, "min_height": [1, 1]}'
        props["lasernet.postprocess"] = props["lasernet.postprocess"].replace(
            '"mean_widths": [1.685, 0.657, 0.597]', '"mean_widths": [1.685, 0.657]'
        )

    path = _with_props(model_path, tmp_path / "c.onnx", two_classes)
    with pytest.raises(ModelError, match="class_probs has shape"):
        Detector(path)


def test_valid_onnx_with_the_wrong_outputs(model_path: Path, tmp_path: Path) -> None:
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", 5, 64, "width"])
    y = helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["batch", 5, 64, "width"])
    graph = helper.make_graph([helper.make_node("Identity", [INPUT_NAME], ["scores"])], "wrong", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    props = {p.key: p.value for p in onnx.load(str(model_path)).metadata_props}
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp_path / "wrong.onnx"))
    with pytest.raises(ModelError, match="outputs are \\['scores'\\]"):
        Detector(tmp_path / "wrong.onnx")


def test_non_finite_network_outputs(model_path: Path, tmp_path: Path, sim_sweep: Sweep) -> None:
    graph = onnx.load(str(model_path))
    (bias,) = [t for t in graph.graph.initializer if t.name == "head.bias"]
    values = onnx.numpy_helper.to_array(bias).copy()
    values[1] = np.nan
    bias.CopyFrom(onnx.numpy_helper.from_array(values, "head.bias"))
    onnx.save(graph, str(tmp_path / "nan.onnx"))
    with pytest.raises(ModelError, match="non-finite"):
        Detector(tmp_path / "nan.onnx")  # the warm-up run already sees it
    detector = Detector(tmp_path / "nan.onnx", settings=DetectorSettings(warmup=False))
    with pytest.raises(ModelError, match="non-finite values in class_probs"):
        detector.detect(sim_sweep)


def test_a_graph_that_cannot_run_the_declared_image_fails_at_load_with_model_error(
    model_path: Path, tmp_path: Path
) -> None:
    from tests.model_fixtures import with_image_width

    (tmp_path / "odd.onnx").write_bytes(with_image_width(model_path, 513))
    with pytest.raises(ModelError, match=r"odd.onnx: the warm-up run on a 64×513 image failed: "):
        Detector(tmp_path / "odd.onnx")


# ------------------------------------------------------------------------------------ default model


def test_default_model_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, model_path: Path, tmp_path: Path
) -> None:
    monkeypatch.setenv(MODEL_ENV, str(model_path))
    assert default_model_path() == model_path
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "typo.onnx"))
    with pytest.raises(ModelError, match=r"typo\.onnx"):
        default_model_path()


def test_no_default_model_names_every_place(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import service.detector as detector_module

    monkeypatch.delenv(MODEL_ENV, raising=False)
    places = [("the packaged model", tmp_path / "a.onnx"), ("the repository's model", tmp_path / "b.onnx")]
    monkeypatch.setattr(detector_module, "model_search_paths", lambda: places)
    with pytest.raises(ModelError) as info:
        default_model_path()
    message = str(info.value)
    assert MODEL_ENV in message and str(places[0][1]) in message and str(places[1][1]) in message
    (tmp_path / "b.onnx").write_bytes(b"")
    assert default_model_path() == tmp_path / "b.onnx"


def test_search_paths_are_the_packaged_then_the_repository_model() -> None:
    import service
    from service.detector import model_search_paths

    (_, packaged), (_, repository) = model_search_paths()
    root = Path(service.__file__).resolve().parent
    assert packaged == root / "models" / "lasernet.onnx"
    assert repository == root.parent / "models" / "lasernet.onnx"


def test_postprocess_override_must_match_the_model(model_path: Path, sim_sweep: Sweep) -> None:
    from service.nms import NmsMode
    from service.postprocess import PostprocessConfig

    hard = PostprocessConfig(nms=NmsMode.ADAPTIVE_HARD)
    detector = Detector(model_path, settings=DetectorSettings(postprocess=hard, warmup=False))
    raw, _, _ = _by_hand(model_path, sim_sweep)
    assert detector.postprocess_config.nms is NmsMode.ADAPTIVE_HARD
    # The model's default is soft NMS, which keeps an overlapping box (raising its σ) where hard removes it.
    assert len(detector.detect(sim_sweep).detections) <= len(raw)
    other = PostprocessConfig(class_names=("car",), components_per_class=(1,), mean_widths=(1.0,))
    with pytest.raises(ModelError, match=r"settings\.postprocess has classes"):
        Detector(model_path, settings=DetectorSettings(postprocess=other))


def test_unknown_ring_method_is_a_sweep_error(detector: Detector, sim_sweep: Sweep) -> None:
    from service.errors import InvalidSweepError

    with pytest.raises(InvalidSweepError, match="ring_method"):
        detector.detect(sim_sweep, ring_method="guess")
    no_ring = Sweep(points=sim_sweep.points)
    with pytest.raises(InvalidSweepError):
        detector.detect(no_ring, ring_method="field")


def test_postprocess_overrides_change_the_models_defaults(model_path: Path, sim_sweep: Sweep) -> None:
    """DetectorSettings.postprocess_overrides: NAME=VALUE changes on top of the model's defaults, checked
    against the model at load (one clear ModelError), a bare string refused."""
    plain = Detector(model_path, settings=DetectorSettings(warmup=False))
    assert plain.detect(sim_sweep).detections, "the tiny model finds something here, or this test is void"
    strict = Detector(
        model_path,
        settings=DetectorSettings(warmup=False, postprocess_overrides=["probability_threshold=0.999"]),
    )
    assert strict.settings.postprocess_overrides == ("probability_threshold=0.999",)
    assert strict.postprocess_config == replace(plain.postprocess_config, probability_threshold=0.999)
    assert strict.detect(sim_sweep).detections == ()
    for bad, message in (
        ("class_thresholds=[0.2, 0.2]", "one per class"),
        ("bin_siz=0.5", "unknown post-processing field 'bin_siz'"),
        ("components_per_class=[1,1,1]", "is the network's"),
    ):
        with pytest.raises(ModelError, match=rf"post-processing override does not fit: .*{message}"):
            Detector(model_path, settings=DetectorSettings(warmup=False, postprocess_overrides=(bad,)))
    with pytest.raises(ValueError, match="a sequence of NAME=VALUE strings"):
        DetectorSettings(postprocess_overrides="nms=fixed")  # type: ignore[arg-type]


def test_a_postprocess_config_of_the_other_kind_than_the_network_is_refused(
    model_path: Path, tmp_path: Path, sim_sweep: Sweep
) -> None:
    """mean_only is the network's: a σ-free network was scored by α/(2σ) with σ fixed at 1 when given a
    config without mean_only, and a σ network by probability with one, silently."""
    from model_export.export import export_onnx
    from tests.model_fixtures import tiny_model

    sigma_free = tmp_path / "mean-only.onnx"
    export_onnx(tiny_model(predict_sigma=False), sigma_free)
    for path in (model_path, sigma_free):
        own = Detector(path, settings=DetectorSettings(warmup=False)).postprocess_config
        other = replace(own, mean_only=not own.mean_only, nms=NmsMode.FIXED)
        with pytest.raises(ModelError, match=f"mean_only={other.mean_only}, but the model's network"):
            Detector(path, settings=DetectorSettings(warmup=False, postprocess=other))
        detector = Detector(path, settings=DetectorSettings(warmup=False, postprocess=own))  # its own: fine
        image, outputs = detector.network_outputs(sim_sweep)
        with pytest.raises(ModelError, match="mean_only"):
            detector.detections_from_outputs(outputs, image, sim_sweep, config=other)


@pytest.mark.parametrize("axis", ["batch", "width"])
def test_a_graph_with_a_fixed_batch_or_another_width_fails_the_load(
    model_path: Path, tmp_path: Path, axis: str
) -> None:
    """The contract's batch and width are dynamic: a graph fixed at batch 1 loaded and failed in
    onnxruntime on every flip-averaged (batch 2) or surround (4) request; a fixed width other than the
    metadata's on every request."""
    width = Detector(model_path, settings=DetectorSettings(warmup=False)).metadata.width

    def fix(graph) -> None:
        for value in (*graph.graph.input, *graph.graph.output):
            dims = value.type.tensor_type.shape.dim
            if axis == "batch":
                dims[0].dim_value = 1
            else:
                dims[-1].dim_value = width * 2

    path = _graph_edited(model_path, tmp_path / f"fixed-{axis}.onnx", fix)
    words = "batch dimension is fixed at 1" if axis == "batch" else f"width is fixed at {width * 2}"
    with pytest.raises(ModelError, match=words):
        Detector(path, settings=DetectorSettings(warmup=False))
