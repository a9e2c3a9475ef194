"""ONNX export: the graph is valid and dynamic, matches torch, and carries the runtime's metadata."""

from __future__ import annotations

import argparse
import datetime
import os
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from model_export.checkpoint import save_checkpoint  # noqa: E402
from model_export.export import OPSET, add_export_command, export_onnx, training_digest  # noqa: E402
from service.errors import LaserNetError  # noqa: E402
from service.model_metadata import INPUT_NAME, OUTPUT_NAMES, ModelMetadata  # noqa: E402
from service.range_image import RangeImageConfig, RowMode, build_range_image  # noqa: E402
from service.sensor import default_sensor_model  # noqa: E402
from service.sweep import Sweep, read_sweep  # noqa: E402
from tests.model_fixtures import int8_weight_range, random_range_images, tiny_model  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path]:
    model = tiny_model(0)
    path = tmp_path_factory.mktemp("export") / "tiny.onnx"
    export_onnx(model, path)
    return model, path


def _session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def _assert_parity(model: object, session: ort.InferenceSession, images: np.ndarray) -> None:
    with torch.no_grad():
        expected = model(torch.from_numpy(images))
    got = session.run(list(OUTPUT_NAMES), {INPUT_NAME: images})
    for name, want, have in zip(OUTPUT_NAMES, expected, got, strict=True):
        want = want.numpy()
        assert have.shape == want.shape, name
        # class probabilities and weights are unitless in [0, 1]; corners are metres.
        tolerance = 1e-3 if name == "corners" else 1e-4
        np.testing.assert_allclose(have, want, rtol=0, atol=tolerance, err_msg=name)


def test_registering_the_command_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = (
        "import argparse, sys\n"
        "from model_export.export import add_export_command\n"
        "add_export_command(argparse.ArgumentParser().add_subparsers())\n"
        "print('torch' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_graph_is_checker_clean_with_the_contract_signature(tiny: tuple[object, Path]) -> None:
    _, path = tiny
    graph = onnx.load(str(path))
    onnx.checker.check_model(graph, full_check=True)
    assert {o.domain: o.version for o in graph.opset_import}[""] == OPSET
    assert [i.name for i in graph.graph.input] == [INPUT_NAME]
    assert [o.name for o in graph.graph.output] == list(OUTPUT_NAMES)
    dims = [d.dim_param or d.dim_value for d in graph.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", 5, 64, "width"]
    corners = [d.dim_param or d.dim_value for d in graph.graph.output[1].type.tensor_type.shape.dim]
    assert corners == ["batch", 3, 3, 8, 64, "width"]


def test_metadata_round_trip(tiny: tuple[object, Path]) -> None:
    model, path = tiny
    session = _session(path)
    metadata = ModelMetadata.from_props(session.get_modelmeta().custom_metadata_map)
    config = model.config
    assert metadata.class_names == config.class_names
    assert metadata.components_per_class == config.components_per_class
    assert (metadata.height, metadata.width, metadata.image.fov) == (64, 512, "front")
    assert metadata.sensor.to_dict() == default_sensor_model().to_dict()
    assert metadata.training_digest == training_digest(model)
    assert metadata.precision == "fp32"
    assert type(config).from_dict(dict(metadata.network)) == config
    exported = datetime.datetime.fromisoformat(metadata.exported_at)
    assert abs((datetime.datetime.now(datetime.UTC) - exported).total_seconds()) < 3600
    # Writing the parsed metadata back gives the same properties.
    assert ModelMetadata.from_props(metadata.to_props()).to_props() == metadata.to_props()


@pytest.mark.parametrize("width", [512, 256])
def test_onnxruntime_matches_torch_on_random_images(
    tiny: tuple[object, Path], width: int, rng: np.random.Generator
) -> None:
    model, path = tiny
    _assert_parity(model, _session(path), random_range_images(rng, 1, 64, width))


def test_dynamic_batch_and_width(tiny: tuple[object, Path], rng: np.random.Generator) -> None:
    _, path = tiny
    session = _session(path)
    for batch, width in ((1, 512), (3, 128), (2, 64)):
        probs, corners, log_sigma, weights = session.run(
            list(OUTPUT_NAMES), {INPUT_NAME: random_range_images(rng, batch, 64, width)}
        )
        assert probs.shape == (batch, 4, 64, width)
        assert corners.shape == (batch, 3, 3, 8, 64, width)
        assert log_sigma.shape == weights.shape == (batch, 3, 3, 64, width)
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)


@pytest.mark.kitti
@pytest.mark.slow
def test_onnxruntime_matches_torch_on_real_kitti_images(
    tiny: tuple[object, Path], kitti_bins: list[Path]
) -> None:
    model, path = tiny
    sensor = default_sensor_model()
    images = np.stack([build_range_image(read_sweep(p), sensor).image for p in kitti_bins])
    session = _session(path)
    _assert_parity(model, session, images)
    _assert_parity(model, session, np.ascontiguousarray(images[:, :, :, 128:384]))


def test_digest_follows_the_weights() -> None:
    a, b = tiny_model(0), tiny_model(0)
    assert training_digest(a) == training_digest(b)
    with torch.no_grad():
        b.head.bias[5] += 1e-3
    assert training_digest(a) != training_digest(b)


@pytest.mark.slow
def test_export_from_checkpoint_keeps_its_sensor_and_step(tmp_path: Path) -> None:
    model = tiny_model(1)
    sensor = default_sensor_model()
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, model, step=1234, sensor=sensor)
    out = tmp_path / "model.onnx"
    metadata = export_onnx(checkpoint, out, image=RangeImageConfig(fov="full"), model_name="tiny")
    read = ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map)
    assert read.model_name == "tiny" and "step1234" in read.model_version
    assert (read.width, read.image.fov) == (2048, "full")
    assert read.training_digest == metadata.training_digest == training_digest(model)
    assert not (tmp_path / "model.onnx.tmp").exists()


def test_export_records_the_heading_symmetry_the_checkpoint_trained_with(tmp_path: Path) -> None:
    """loss.corner_symmetry of the run becomes the model's heading symmetry (all 1 when the run left it
    unset: the paper's loss); a checkpoint without a training config leaves it unrecorded; an export
    argument wins."""
    model = tiny_model(1)
    cases = (
        ({"train_config": {"loss": {"corner_symmetry": [1, 4, 2]}}}, None, (1, 4, 2)),
        (
            {"train_config": {"loss": {}, "network": {"class_names": ["vehicle", "pedestrian", "bike"]}}},
            None,
            (1, 1, 1),
        ),
        ({}, None, None),
        ({}, (2, 2, 4), (2, 2, 4)),
    )
    for extra, given, expected in cases:
        checkpoint = tmp_path / "model.pt"
        save_checkpoint(checkpoint, model, step=1, sensor=None, extra=extra)
        out = tmp_path / "model.onnx"
        export_onnx(checkpoint, out, heading_symmetry=given)
        read = ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map)
        assert read.heading_symmetry == expected, extra
        if expected is None:
            assert "lasernet.heading_symmetry" not in _session(out).get_modelmeta().custom_metadata_map
    for bad in (
        (1, 4),
        (1, 3, 2),
        (2.0, 1, 4),
        (True, 2, 4),
    ):  # a file the runtime would refuse is not written
        with pytest.raises(ValueError, match=r"one of \[1, 2, 4\] per class"):
            export_onnx(model, tmp_path / "bad.onnx", heading_symmetry=bad)
    assert not (tmp_path / "bad.onnx").exists()


def test_export_keeps_the_runs_mean_shift_when_its_config_holds_a_key_of_another_version(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The model file's mean shift is the run's (loss.mean_shift, bin_size, iterations), also when another
    key of the run's config does not read here: it fell back to the paper's, silently."""
    model = tiny_model(1)
    run = {"mean_shift": False, "bin_size": 0.3, "iterations": 2}
    for config in (
        {"loss": run},
        {"loss": run, "augment": {"old_aug": 1}},  # a key of an older or newer version
        {"loss": {**run, "old_loss_key": 1}},
    ):
        checkpoint = tmp_path / "model.pt"
        save_checkpoint(checkpoint, model, step=1, sensor=None, extra={"train_config": config})
        export_onnx(checkpoint, tmp_path / "model.onnx")
        pp = ModelMetadata.from_props(_session(tmp_path / "model.onnx").get_modelmeta().custom_metadata_map)
        assert (pp.postprocess.mean_shift, pp.postprocess.bin_size, pp.postprocess.iterations) == (
            False,
            0.3,
            2,
        )
    assert capsys.readouterr().err == ""
    # keys that do not read even alone: the paper's mean shift, said
    bad = {"train_config": {"loss": {"mean_shift": "maybe"}}}
    save_checkpoint(tmp_path / "bad.pt", model, step=1, sensor=None, extra=bad)
    export_onnx(tmp_path / "bad.pt", tmp_path / "bad.onnx")
    assert "the model file gets the paper's mean shift" in capsys.readouterr().err
    read = ModelMetadata.from_props(_session(tmp_path / "bad.onnx").get_modelmeta().custom_metadata_map)
    assert read.postprocess.mean_shift is True


def test_export_rejects_postprocess_for_other_classes(tiny: tuple[object, Path], tmp_path: Path) -> None:
    from service.postprocess import PostprocessConfig

    other = PostprocessConfig(class_names=("car",), components_per_class=(1,), mean_widths=(1.0,))
    with pytest.raises(ValueError, match="classes"):
        export_onnx(tiny[0], tmp_path / "x.onnx", postprocess=other)


def test_export_refuses_postprocess_of_the_other_kind_than_the_network(tmp_path: Path) -> None:
    """mean_only is the network's: a σ-free network exported with a σ post-processing was loaded and
    scored by α/(2σ) with σ fixed at 1, without a word (and a σ network the other way round)."""
    import dataclasses

    from model_export.export import default_postprocess
    from service.nms import NmsMode
    from service.postprocess import PostprocessConfig

    for network, given in (
        (tiny_model(0, predict_sigma=False, foreground=0.01), PostprocessConfig(bin_size=0.4)),
        (tiny_model(0), dataclasses.replace(PostprocessConfig(), mean_only=True, nms=NmsMode.FIXED)),
    ):
        with pytest.raises(
            ValueError, match=r"postprocess has mean_only=(True|False), but the network predicts"
        ):
            export_onnx(network, tmp_path / "bad.onnx", postprocess=given)
        assert not (tmp_path / "bad.onnx").exists()
        mine = dataclasses.replace(default_postprocess(network.config), bin_size=0.4)
        assert export_onnx(network, tmp_path / "ok.onnx", postprocess=mine).postprocess.bin_size == 0.4


@pytest.mark.parametrize(
    ("names", "expected"),
    [
        (("vehicle", "pedestrian", "bike"), (1.37, 1.48, 1.59)),
        (("pedestrian", "bike", "vehicle"), (1.48, 1.59, 1.37)),  # took the vehicles' 1.37 m and so on
        (("vehicle", "bike"), (1.37, 1.59)),  # had no minimum height at all
        (("car", "truck", "bus"), (0.0, 0.0, 0.0)),  # had the default classes' by position
    ],
)
def test_the_default_minimum_heights_follow_the_class_names(
    names: tuple[str, ...], expected: tuple[float, ...], tmp_path: Path
) -> None:
    from model_export.network import LaserNet, LaserNetConfig

    config = LaserNetConfig(
        channels=(4, 4, 8), extraction_blocks=1, aggregation_blocks=1, class_names=names,
        components_per_class=(1,) * len(names), size_priors=((4.0, 1.7),) * len(names),
    )  # fmt: skip
    metadata = export_onnx(LaserNet(config).eval(), tmp_path / "m.onnx")
    assert metadata.heights.min_height == expected


@pytest.mark.slow
def test_export_command_sets_post_processing_defaults_and_refuses_bad_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, tiny_model(0), step=5, sensor=None)
    parser = argparse.ArgumentParser()
    add_export_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "tuned.onnx"
    overrides = [
        "--postprocess",
        "class_bin_sizes=[0.5,0.25,0.25]",
        "--postprocess",
        "class_thresholds=[0.25,0.25,0.2]",
    ]
    args = parser.parse_args(["export", str(checkpoint), "--out", str(out), *overrides])
    assert args.handler(args) == 0
    read = ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map).postprocess
    assert read.bin_sizes == (0.5, 0.25, 0.25) and read.thresholds == (0.25, 0.25, 0.2)
    assert read.nms.value == "adaptive_soft"  # the rest as without overrides
    for bad, message in (("class_bin_sizes=[0.5]", "one per class"), ("class_names=[]", "the network's")):
        args = parser.parse_args(
            ["export", str(checkpoint), "--out", str(tmp_path / "bad.onnx"), "--postprocess", bad]
        )
        with pytest.raises(LaserNetError, match=message):
            args.handler(args)
    assert not (tmp_path / "bad.onnx").exists()


@pytest.mark.slow
def test_export_command_writes_a_loadable_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, tiny_model(0), step=5, sensor=None)
    parser = argparse.ArgumentParser()
    add_export_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "exported.onnx"
    args = parser.parse_args(["export", str(checkpoint), "--out", str(out)])
    assert args.handler(args) == 0
    assert "exported" in capsys.readouterr().out
    assert ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map).model_version.endswith(
        "step5"
    )
    int8 = tmp_path / "int8.onnx"
    args = parser.parse_args(
        ["export", str(checkpoint), "--out", str(int8), "--int8", "--calibration-frames", "1"]
    )
    assert args.handler(args) == 0
    assert "QLinearConv" in capsys.readouterr().out
    assert (
        ModelMetadata.from_props(_session(int8).get_modelmeta().custom_metadata_map).precision == "int8-qdq"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exported.onnx", "int8.onnx", "model.pt"]
    # 7-bit weights, for CPUs without VNNI: every int8 weight within ±64 (8 bits reach ±127), and the
    # metadata says so
    w7 = tmp_path / "w7.onnx"
    args = parser.parse_args(
        [
            "export",
            str(checkpoint),
            "--out",
            str(w7),
            "--int8",
            "--calibration-frames",
            "1",
            "--int8-weight-bits",
            "7",
        ]
    )
    assert args.handler(args) == 0
    assert "7-bit weights" in capsys.readouterr().out
    assert (
        ModelMetadata.from_props(_session(w7).get_modelmeta().custom_metadata_map).precision == "int8-qdq-w7"
    )
    assert int8_weight_range(w7) <= 64 < int8_weight_range(int8)
    for flags, message in (
        (["--int8-weight-bits", "7"], "--int8-weight-bits applies to --int8 exports only"),
        (["--calibration", "sim-val"], "--calibration applies to --int8 exports only"),
        (["--calibration-frames", "4"], "--calibration-frames applies to --int8 exports only"),
        (["--opset", "7"], "--opset must be 11–23"),  # torch would fail after printing its whole graph
        (["--opset", "99"], "--opset must be 11–23"),
        # per-channel QDQ needs opset 13: refused before the fp32 export (it was a checker traceback after
        # the "exported" line)
        (["--int8", "--opset", "12"], "--int8 .per-channel QDQ. needs --opset 13 or newer, got 12"),
        # what the runtime refuses at load (every detect, every serve) is refused before the export
        (["--version", "run 7\nfinal"], r"model_version must be printable text of 1 to 200 characters"),
        (["--version", "v" * 201], r"model_version must be printable text of 1 to 200 characters"),
        (["--name", ""], r"model_name must be printable text of 1 to 200 characters, got ''"),
    ):
        with pytest.raises(LaserNetError, match=message):
            args = parser.parse_args(["export", str(checkpoint), "--out", str(out), *flags])
            args.handler(args)
    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)  # read, it would block until a writer came
    for source, message in (
        (tmp_path, "is a directory, not a file"),
        (fifo, r"is not a regular file \(a pipe or a device\)"),
        (Path("/dev/null"), r"is not a regular file \(a pipe or a device\)"),
        (tmp_path / "gone.pt", "does not exist"),
    ):
        with pytest.raises(LaserNetError, match=message):
            args = parser.parse_args(["export", str(source), "--out", str(out)])
            args.handler(args)
    # checked before any work: an --out it could not write, a calibration folder that is not there or
    # holds a sweep that does not read (named: it failed after the fp32 export's success line, unnamed)
    (tmp_path / "d.onnx").mkdir()
    broken = tmp_path / "calib"
    broken.mkdir()
    (broken / "000000.bin").write_bytes(bytes(16 * 200))
    (broken / "000001.bin").write_bytes(b"\x00")
    for flags, message in (
        (["--out", str(tmp_path / "d.onnx")], "is a directory; name the file to write"),
        (["--out", str(tmp_path / "nowhere" / "m.onnx")], "the folder .* does not exist"),
        (["--out", str(out), "--int8", "--calibration", str(tmp_path / "none")], "no such folder"),
        (["--out", str(out), "--int8", "--calibration", str(broken)], r"--calibration: .*000001\.bin: "),
    ):
        with pytest.raises(LaserNetError, match=message):
            args = parser.parse_args(["export", str(checkpoint), *flags])
            args.handler(args)
        assert "exported" not in capsys.readouterr().out
    assert not list(tmp_path.glob("**/*.tmp"))


@pytest.mark.slow
def test_export_reads_calibration_sweeps_as_detect_does_and_checks_them_before_its_success_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A folder of 0-255 intensities, or of .bin files with a ring column, calibrates with
    --intensity-scale / --fields (export had neither: the refusal pointed at a flag it lacked); sweeps that
    miss the model's view are refused before the fp32 model's "exported" line (it came first)."""
    from model_export.data.simulator import simulate_frame

    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, tiny_model(0), step=5, sensor=None)
    parser = argparse.ArgumentParser()
    add_export_command(parser.add_subparsers(dest="command"))
    points = simulate_frame(3).sweep.points
    wide, ringed, behind = (tmp_path / name for name in ("wide", "ringed", "behind"))
    for folder in (wide, ringed, behind):
        folder.mkdir()
    (points * np.float32([1, 1, 1, 255])).astype("<f4").tofile(wide / "000000.bin")
    np.column_stack([points, np.zeros(len(points), np.float32)]).astype("<f4").tofile(ringed / "000000.bin")
    points[points[:, 0] < 0].astype("<f4").tofile(behind / "000000.bin")  # the rear half: nothing in view
    base = [
        "export",
        str(checkpoint),
        "--out",
        str(tmp_path / "q.onnx"),
        "--int8",
        "--calibration-frames",
        "1",
    ]
    for folder, flags in (
        (wide, ["--intensity-scale", "255"]),
        (ringed, ["--fields", "x,y,z,intensity,ring"]),
    ):
        args = parser.parse_args([*base, "--calibration", str(folder)])
        with pytest.raises(LaserNetError, match=r"--calibration: .*000000\.bin: "):
            args.handler(args)
        args = parser.parse_args([*base, "--calibration", str(folder), *flags])
        assert args.handler(args) == 0
        assert "quantized to int8" in capsys.readouterr().out
    args = parser.parse_args([*base, "--calibration", str(behind)])
    with pytest.raises(LaserNetError, match=r"--calibration: the calibration sweeps hold points in 0\.00%"):
        args.handler(args)
    assert "exported" not in capsys.readouterr().out
    # the flags read a folder's files: refused where there is none to read
    for flags in (["--intensity-scale", "255"], ["--int8", "--fields", "x,y,z,intensity,ring"]):
        args = parser.parse_args(["export", str(checkpoint), "--out", str(tmp_path / "x.onnx"), *flags])
        with pytest.raises(
            LaserNetError, match="applies to the sweep files of --int8 --calibration DIR only"
        ):
            args.handler(args)


def test_int8_quantization_runs_the_feature_network_in_int8(
    tiny: tuple[object, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rng: np.random.Generator
) -> None:
    from model_export.quantize import calibration_images, int8_node_counts, quantize_int8

    _, path = tiny
    metadata = ModelMetadata.from_props(_session(path).get_modelmeta().custom_metadata_map)
    images = calibration_images("sim-calib", metadata, frames=2)
    assert len(images) == 2 and images[0].shape == (5, 64, 512)
    monkeypatch.chdir(tmp_path)  # the quantizer must not leave files in the working directory
    out = tmp_path / "int8.onnx"
    quantize_int8(path, out, images)
    assert sorted(os.listdir(tmp_path)) == ["int8.onnx"]

    feature_convs = sum(
        1 for n in onnx.load(str(path)).graph.node if n.op_type == "Conv" and not n.name.startswith("/head/")
    )
    counts = int8_node_counts(out)
    assert counts["QLinearConv"] == feature_convs
    # Only the head stays float: the width upsampling is exported as 1×1 convs that quantize.
    assert counts["float conv"] == 1 and "ConvTranspose" not in counts
    assert {"ConvTranspose", "Softmax"}.isdisjoint(n.op_type for n in onnx.load(str(path)).graph.node)
    assert int8_node_counts(path)["int8"] == 0
    read = ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map)
    assert read.precision == "int8-qdq" and read.training_digest == metadata.training_digest

    # int8 stays close to fp32 on the calibration distribution (loose: a random network, 8 bits).
    batch = images[0][None]
    fp32 = _session(path).run(list(OUTPUT_NAMES), {INPUT_NAME: batch})
    int8 = _session(out).run(list(OUTPUT_NAMES), {INPUT_NAME: batch})
    assert np.abs(int8[0] - fp32[0]).mean() < 0.05
    valid = batch[0, 4] > 0
    assert np.median(np.abs(int8[1] - fp32[1])[..., valid]) < 0.5


def test_sim_val_calibration_images_are_sim_val_whatever_the_statistics_variable_says(
    tmp_path: Path, tiny: tuple[object, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    from model_export.data.kitti_stats import STATS_ENV
    from model_export.data.simulator import ensure_sim_val
    from model_export.quantize import calibration_images

    _, path = tiny
    metadata = ModelMetadata.from_props(_session(path).get_modelmeta().custom_metadata_map)
    folder = ensure_sim_val(tmp_path / "sim-val", frames=2, progress=False)
    expected = [
        build_range_image(
            read_sweep(folder / "velodyne" / f"{i:06d}.bin"), metadata.sensor, metadata.image
        ).image
        for i in range(2)
    ]
    stats = tmp_path / "stats.csv"  # a file of other statistics: every object a 9 m van at 30 m
    stats.write_text(
        "frame,cls,truncated,occluded,alpha,h,w,l,x,y,z,yaw\n"
        + "".join(f"{i:06d},Van,0,0,0,3,2.5,9,30,{i % 5 - 2},-1,0\n" for i in range(40))
    )
    monkeypatch.setenv(STATS_ENV, str(stats))
    for image, want in zip(calibration_images("sim-val", metadata, frames=2), expected, strict=True):
        np.testing.assert_array_equal(image, want)
    # The default source, sim-calib, is made the same way from a split of its own: no sim-val frame.
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import SIM_CALIB_SPLIT, SIM_VAL_SEED, frame_seed, simulate_frame

    calib = calibration_images("sim-calib", metadata, frames=3)
    for i, image in enumerate(calib):
        sweep = simulate_frame(
            frame_seed(SIM_VAL_SEED, i, SIM_CALIB_SPLIT), sensor=metadata.sensor, fov=metadata.image.fov,
            stats=builtin_stats(),
        ).sweep  # fmt: skip
        np.testing.assert_array_equal(image, build_range_image(sweep, metadata.sensor, metadata.image).image)
        assert not any(np.array_equal(image, want) for want in expected)
    with pytest.raises(ValueError, match="neither sim-calib nor sim-val nor a folder"):
        calibration_images(str(tmp_path / "missing"), metadata)


def test_calibration_from_a_folder(tmp_path: Path, tiny: tuple[object, Path]) -> None:
    from model_export.data.simulator import simulate_frame
    from model_export.quantize import calibration_images
    from service.sweep import write_kitti_bin

    _, path = tiny
    metadata = ModelMetadata.from_props(_session(path).get_modelmeta().custom_metadata_map)
    velodyne = tmp_path / "training" / "velodyne"
    velodyne.mkdir(parents=True)
    sweeps = [simulate_frame(seed).sweep for seed in (3, 4)]
    for i, sweep in enumerate(sweeps):
        write_kitti_bin(velodyne / f"{i:06d}.bin", sweep)
    images = calibration_images(str(tmp_path), metadata, frames=5)
    assert len(images) == 2
    expected = build_range_image(read_sweep(velodyne / "000001.bin"), metadata.sensor, metadata.image).image
    np.testing.assert_array_equal(images[1], expected)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no sweep files"):
        calibration_images(str(tmp_path / "empty"), metadata)
    # sweeps with nothing in the model's view (the rear half, for a front model): an int8 file fit on
    # empty images was written without a word (vehicle AP 1.3 against 70)
    behind = tmp_path / "behind"
    behind.mkdir()
    for i, sweep in enumerate(sweeps):
        write_kitti_bin(behind / f"{i:06d}.bin", Sweep(sweep.points[sweep.points[:, 0] < 0]))
    with pytest.raises(ValueError, match=r"hold points in 0\.00% of the model's front image's pixels"):
        calibration_images(str(behind), metadata)


def test_a_checkpoint_exports_the_image_it_was_trained_on(tmp_path: Path) -> None:
    """The paper's uniform-spacing ablation end to end: a checkpoint trained on 48 uniform rows of 256 columns
    exports a model whose metadata says so, and the runtime builds that image for it, not the sensor's
    laser rows at its own width (which a fully convolutional network would run on without complaint)."""
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector

    model = tiny_model(2)
    checkpoint = tmp_path / "uniform.pt"
    trained = {"train_config": {"data": {"fov": "front", "rows": 48, "columns": 256}}}
    save_checkpoint(checkpoint, model, step=7, sensor=None, extra=trained)
    sweep = simulate_frame(3).sweep
    as_trained = RangeImageConfig(columns=256, row_mode=RowMode.UNIFORM, rows=48)
    for image, expected in ((None, as_trained), (RangeImageConfig(), RangeImageConfig(columns=512))):
        out = tmp_path / "model.onnx"
        metadata = export_onnx(checkpoint, out, image=image)
        assert metadata.image == expected
        read = ModelMetadata.from_props(_session(out).get_modelmeta().custom_metadata_map)
        assert (read.image, read.height, read.width) == (expected, *expected.shape(read.sensor)[1:])
        built, outputs = Detector(out).network_outputs(sweep)
        np.testing.assert_array_equal(built.image, build_range_image(sweep, read.sensor, expected).image)
        assert outputs[0].shape[2:] == (read.height, read.width)
        _assert_parity(model, _session(out), built.image[None])


def test_export_command_image_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = tmp_path / "model.pt"
    trained = {"train_config": {"data": {"fov": "front", "rows": 32, "columns": 128}}}
    save_checkpoint(checkpoint, tiny_model(0), step=1, sensor=None, extra=trained)
    parser = argparse.ArgumentParser()
    add_export_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "u.onnx"
    for flags, shape in (
        ([], "front 32x128 uniform rows"),  # as trained
        (["--rows", "laser"], "front 64x128 laser rows"),
        (["--rows", "16", "--columns", "256"], "front 16x256 uniform rows"),
        (["--fov", "full"], "full 32x2048 uniform rows"),  # another fov: the sensor's width for it
        (["--fov", "front"], "front 32x128 uniform rows"),  # the trained fov by name: as trained
    ):
        args = parser.parse_args(["export", str(checkpoint), "--out", str(out), *flags])
        assert args.handler(args) == 0
        captured = capsys.readouterr()
        assert shape in captured.out, flags
        # another fov at the sensor's width changes the angular resolution the network learnt: it says so
        changed = "full" in flags
        assert ("--columns 512 keeps the trained angular resolution" in captured.err) == changed
    # a full image whose quarter is no multiple of 4 (264 columns: 66): no width keeps its resolution
    save_checkpoint(checkpoint, tiny_model(0), step=1, sensor=None, extra={"train_config": {"data": {
        "fov": "full", "rows": 32, "columns": 264}}})  # fmt: skip
    args = parser.parse_args(["export", str(checkpoint), "--out", str(out), "--fov", "front"])
    assert args.handler(args) == 0
    err = capsys.readouterr().err
    assert "no width keeps the trained angular resolution exactly; --columns 64 is the nearest" in err
    assert "--columns 66" not in err
    for bad in (["--rows", "1"], ["--rows", "many"], ["--columns", "x"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["export", str(checkpoint), "--out", str(out), *bad])
    assert "row count" in capsys.readouterr().err
