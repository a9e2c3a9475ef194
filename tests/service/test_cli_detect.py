"""``lasernet detect``: JSON on stdout (and --json), a top-view PNG, and clear errors (exit 2)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
Image = pytest.importorskip("PIL.Image")

from service.cli import main  # noqa: E402
from service.detector import MODEL_ENV  # noqa: E402
from service.sweep import Sweep, read_sweep, write_kitti_bin  # noqa: E402


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from tests.model_fixtures import export_tiny

    return export_tiny(tmp_path_factory.mktemp("cli") / "tiny.onnx")


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from model_export.data.simulator import simulate_frame

    path = tmp_path_factory.mktemp("sweeps") / "sim.bin"
    write_kitti_bin(path, simulate_frame(7).sweep)
    return path


def test_detect_prints_json_and_writes_json_and_png(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_json, out_png = tmp_path / "d.json", tmp_path / "d.png"
    code = main(
        [
            "detect",
            str(sweep_file),
            "--model",
            str(model_path),
            "--json",
            str(out_json),
            "--png",
            str(out_png),
            "--threads",
            "1",
        ]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out_json.read_text(encoding="utf-8"))
    assert printed["model"]["name"] == "lasernet" and printed["model"]["precision"] == "fp32"
    assert printed["model"]["score"] == "alpha / (2 sigma)"  # the tiny model keeps the paper's score
    assert printed["num_points"] == np.fromfile(sweep_file, dtype=np.float32).size // 4
    assert set(printed["timings"]) == {
        "decode_ms",
        "range_image_ms",
        "network_ms",
        "postprocess_ms",
        "total_ms",
    }
    assert printed["detections"], "the test model detects something on this sweep"
    fields = {
        "label",
        "score",
        "probability",
        "center",
        "z",
        "size",
        "heading",
        "corners",
        "sigma",
        "variance",
    }
    assert fields | {"component", "num_points"} == set(printed["detections"][0])
    with Image.open(io.BytesIO(out_png.read_bytes())) as picture:
        picture.load()
        assert picture.format == "PNG" and picture.size == (1000, 800)  # ±50 m × 80 m at 10 px/m
        pixels = np.asarray(picture.convert("RGB"))
    # Box outlines are drawn in the class colours (vehicle amber, pedestrian magenta).
    amber = np.all(pixels == (255, 200, 0), axis=-1).sum()
    magenta = np.all(pixels == (255, 60, 200), axis=-1).sum()
    labels = {d["label"] for d in printed["detections"]}
    assert (amber > 0) == ("vehicle" in labels) and (magenta > 0) == ("pedestrian" in labels)


def test_the_front_picture_holds_the_evaluation_region_and_counts_boxes_beyond_it() -> None:
    import math

    from service.boxes import box_corners
    from service.detection import Detection
    from service.topview import render_topview, view_region

    (x0, x1), (y0, y1) = view_region("front")
    # the front 90° up to 70 m: its corners at ±45° reach |y| = 49.5 m, which ±40 m cut off
    edge = 70 * math.sin(math.radians(45))
    assert x0 <= 0 and x1 >= 70 and y0 <= -edge and y1 >= edge

    def box(x: float, y: float) -> Detection:
        corners = box_corners(np.array([x, y]), np.array([4.0, 1.8]), 0.0).reshape(4, 2)
        return Detection(
            label="vehicle", score=0.5, probability=0.5, center=(x, y), z=0.0, size=(4.0, 1.8, 1.5),
            heading=0.0, corners=tuple(map(tuple, corners)), sigma=0.2, variance=0.04, component=0,
            num_points=10,
        )  # fmt: skip

    inside, far = box(46.0, 45.0), box(95.0, 20.0)
    alone = render_topview(np.zeros((0, 4)), [inside])
    with_far = render_topview(np.zeros((0, 4)), [inside, far])
    picture = np.asarray(Image.open(io.BytesIO(alone)).convert("RGB"))
    assert np.all(picture == (255, 200, 0), axis=-1).any()  # the box at azimuth 44°, 64 m is drawn
    # the far box is not drawn, and the picture says so: the two differ in the corner's note alone
    a = np.asarray(Image.open(io.BytesIO(alone)).convert("RGB"))
    b = np.asarray(Image.open(io.BytesIO(with_far)).convert("RGB"))
    differ = np.argwhere(np.any(a != b, axis=-1))
    assert differ.size and differ[:, 0].max() < 20 and differ[:, 1].max() < 300


def test_topview_of_an_empty_sweep_decodes() -> None:
    from service.topview import render_topview

    data = render_topview(np.zeros((0, 4), np.float32), (), x_range=(-5.0, 5.0), y_range=(-2.0, 2.0))
    with Image.open(io.BytesIO(data)) as picture:
        assert picture.size == (40, 100)
    with pytest.raises(ValueError, match="x0 < x1"):
        render_topview(np.zeros((0, 4), np.float32), (), x_range=(1.0, 1.0))


def test_an_empty_sweep_file_is_refused_before_the_model_loads(
    model_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """As the servers refuse an empty body: an empty file is a mistake, not a measurement (the Python
    API still detects nothing in an empty Sweep: test_detector). The sweep is read first, so a bad one
    costs no model load: a model path that does not exist is never reached."""
    path = tmp_path / "empty.bin"
    write_kitti_bin(path, Sweep(points=np.zeros((0, 4), dtype=np.float32)))
    for model in (model_path, tmp_path / "no-such-model.onnx"):
        assert main(["detect", str(path), "--model", str(model)]) == 2
        err = capsys.readouterr().err
        assert f"{path}: the sweep has no points" in err and len(err.strip().splitlines()) == 1, err
    assert main(["range-image", str(path), "--out", str(tmp_path / "image.npy")]) == 2
    assert "the sweep has no points" in capsys.readouterr().err
    assert not (tmp_path / "image.npy").exists()


def test_an_organised_pcd_of_only_missing_returns_is_answered_as_one_of_origin_placeholders(
    model_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A blocked sensor's frame: every return missing, written NaN (PCL) or (0, 0, 0) by its driver. Both
    # are a measurement with nothing in it; the NaN form was refused as an empty file.
    head = "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
    answers = []
    for name, row in (("nan", "nan nan nan 0"), ("origin", "0 0 0 0")):
        path = tmp_path / f"{name}.pcd"
        path.write_text(head + "WIDTH 50\nHEIGHT 1\nPOINTS 50\nDATA ascii\n" + f"{row}\n" * 50)
        assert main(["detect", str(path), "--model", str(model_path)]) == 0
        answers.append(json.loads(capsys.readouterr().out))
    assert [a["detections"] for a in answers] == [[], []]
    # a file of no rows at all is still an empty file
    none = tmp_path / "none.pcd"
    none.write_text(head + "WIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA ascii\n")
    assert main(["detect", str(none), "--model", str(model_path)]) == 2
    assert "the sweep has no points" in capsys.readouterr().err


def test_missing_default_model_exits_2_naming_the_places(
    sweep_file: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import service.detector as detector_module

    monkeypatch.delenv(MODEL_ENV, raising=False)
    places = [("the packaged model", tmp_path / "p.onnx"), ("the repository's model", tmp_path / "r.onnx")]
    monkeypatch.setattr(detector_module, "model_search_paths", lambda: places)
    assert main(["detect", str(sweep_file)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lasernet detect: error: no LaserNet model found")
    assert MODEL_ENV in err and str(places[0][1]) in err and str(places[1][1]) in err
    assert len(err.strip().splitlines()) == 1


def test_bad_inputs_exit_2(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    assert main(["detect", str(sweep_file), "--model", str(tmp_path / "broken.onnx")]) == 2
    assert "not a loadable ONNX model" in capsys.readouterr().err
    (tmp_path / "bad.bin").write_bytes(b"\x00" * 10)
    assert main(["detect", str(tmp_path / "bad.bin"), "--model", str(model_path)]) == 2
    assert "bad.bin" in capsys.readouterr().err
    assert main(["detect", str(sweep_file), "--model", str(model_path), "--fov", "full"]) == 2
    assert "'front' field of view" in capsys.readouterr().err
    assert (
        main(["detect", str(sweep_file), "--model", str(model_path), "--png", str(tmp_path / "x.jpg")]) == 2
    )
    capsys.readouterr()
    # NaN would pass no detection (every comparison with it is false) and say nothing
    assert main(["detect", str(sweep_file), "--model", str(model_path), "--min-score", "nan"]) == 2
    assert "--min-score must be a finite score ≥ 0" in capsys.readouterr().err
    # a negative floor was no floor, said nowhere (replay's --min-scores and REST's min_scores refuse it)
    assert main(["detect", str(sweep_file), "--model", str(model_path), "--min-score", "-0.5"]) == 2
    assert "--min-score must be a finite score ≥ 0 (1/m), got -0.5" in capsys.readouterr().err


@pytest.mark.kitti
def test_detect_on_a_real_kitti_sweep(
    model_path: Path, kitti_bins: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "kitti.png"
    assert main(["detect", str(kitti_bins[0]), "--model", str(model_path), "--png", str(png)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["ring_method"] == "order" and printed["timings"]["decode_ms"] > 0
    with Image.open(png) as picture:
        assert picture.size == (1000, 800)


def test_a_bin_with_a_ring_column_is_read_with_fields(
    model_path: Path, kitti_bins: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An N×5 .bin (x, y, z, intensity, ring: nuScenes' layout) that REST's ?fields= and gRPC's fields take
    could not be read by the CLI at all, and the error named a flag it lacked."""
    from service.rings import recover_rings
    from service.sensor import default_sensor_model

    points = read_sweep(kitti_bins[0]).points
    points = points[: len(points) - (len(points) % 4 == 0)]  # 5 × 4 × N bytes, no whole 16-byte rows
    four, five = tmp_path / "four.bin", tmp_path / "five.bin"
    points.astype("<f4").tofile(four)
    ring, _ = recover_rings(points[:, :3], sensor=default_sensor_model(), method="order")
    np.concatenate([points, ring[:, None].astype(np.float32)], axis=1).astype("<f4").tofile(five)
    base = ["detect", "--model", str(model_path), "--top", "0", "--threads", "1"]
    assert main([*base, str(four), "--ring", "order"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*base, str(five), "--fields", "x,y,z,intensity,ring", "--ring", "field"]) == 0
    read = json.loads(capsys.readouterr().out)
    assert read["ring_method"] == "field" and read["detections"] == plain["detections"]
    assert main([*base, str(five)]) == 2  # without the flag: the hint names it
    assert "did you mean fields=x,y,z,intensity,ring? (lasernet's --fields" in capsys.readouterr().err
    # the layout of .bin files: an .npy names its own columns (replay reads a folder of both so)
    npy = tmp_path / "four.npy"
    np.save(npy, points)
    assert main([*base, str(npy), "--fields", "x,y,z,intensity,ring", "--ring", "order"]) == 0
    assert json.loads(capsys.readouterr().out)["detections"] == plain["detections"]
    # ring ids the sensor has no laser for: refused naming the file, as every other problem of the sweep
    beyond = tmp_path / "beyond.bin"
    np.concatenate([points, np.full((len(points), 1), 200, np.float32)], axis=1).astype("<f4").tofile(beyond)
    assert main([*base, str(beyond), "--fields", "x,y,z,intensity,ring", "--ring", "field"]) == 2
    err = capsys.readouterr().err
    assert f"{beyond}: the sweep's ring field has laser ids 200..200" in err
    # advice a detect user can take (a served model's sensor is the model's own: there is none to pass)
    assert "the ring methods auto, order and geometry find the ids without it" in err
    assert "pass the sensor model" not in err
    assert main([*base, str(beyond), "--fields", "x,y,z,intensity,ring", "--ring", "auto"]) == 0
    assert json.loads(capsys.readouterr().out)["ring_method"] != "field"
    with pytest.raises(SystemExit):  # a layout that lacks a column is argparse's error
        main([*base, str(five), "--fields", "x,y"])
    assert "lack z, intensity" in capsys.readouterr().err


def test_detect_shows_the_most_likely_detections(
    model_path: Path, sweep_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["detect", str(sweep_file), "--model", str(model_path), "--threads", "1"]
    assert main([*base, "--top", "0"]) == 0
    everything = json.loads(capsys.readouterr().out)
    total = everything["detections_total"]
    assert total == len(everything["detections"]) >= 1
    scores = [d["score"] for d in everything["detections"]]
    assert scores == sorted(scores, reverse=True)

    assert main([*base, "--top", "1"]) == 0
    top = json.loads(capsys.readouterr().out)
    assert top["detections_total"] == total and top["detections"] == everything["detections"][:1]

    cut = scores[len(scores) // 2]
    assert main([*base, "--min-score", str(cut)]) == 0
    floored = json.loads(capsys.readouterr().out)
    above = floored["detections"]
    assert above == [d for d in everything["detections"] if d["score"] >= cut][:50]
    # applied as the floor of every class, so the answer says so (it was filtered unsaid)
    assert floored["model"]["min_scores"] == dict.fromkeys(("vehicle", "pedestrian", "bike"), cut)
    assert floored["detections_total"] == sum(d["score"] >= cut for d in everything["detections"])

    assert main([*base, "--top", "-1"]) == 2
    assert "--top" in capsys.readouterr().err


def test_flip_average_detects_with_the_network_averaged_over_the_mirror_image(
    model_path: Path, sweep_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--flip-average: the detections of a flip-averaged Detector, and the JSON says which ran."""
    from service.detector import Detector, DetectorSettings

    base = ["detect", str(sweep_file), "--model", str(model_path), "--threads", "1", "--top", "0"]
    assert main(base) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*base, "--flip-average"]) == 0
    flipped = json.loads(capsys.readouterr().out)
    assert plain["model"]["flip_average"] is False and flipped["model"]["flip_average"] is True
    detector = Detector(model_path, settings=DetectorSettings(intra_op_threads=1, flip_average=True))
    expected = detector.detect_file(sweep_file).detections
    assert [d["score"] for d in flipped["detections"]] == pytest.approx([d.score for d in expected], rel=1e-5)
    assert [d["score"] for d in flipped["detections"]] != pytest.approx(
        [d["score"] for d in plain["detections"]], rel=1e-3
    )


def test_surround_detects_all_around_and_takes_fov_full(
    model_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--surround: a surround Detector's detections (boxes behind the sensor too), the JSON says so, and
    --fov full is accepted with it (and refused without it, naming --surround)."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector, DetectorSettings

    sweep_file = tmp_path / "all-around.bin"
    sweep_file.write_bytes(simulate_frame(11, fov="full", stats=builtin_stats()).sweep.points.tobytes())
    base = ["detect", str(sweep_file), "--model", str(model_path), "--threads", "1", "--top", "0"]
    assert main([*base, "--surround", "--fov", "full", "--png", str(tmp_path / "top.png")]) == 0
    answer = json.loads(capsys.readouterr().out)
    assert answer["model"]["surround"] is True
    detector = Detector(model_path, settings=DetectorSettings(intra_op_threads=1, surround=True))
    expected = detector.detect_file(sweep_file).detections
    assert [d["center"] for d in answer["detections"]] == [list(d.center) for d in expected]
    assert any(d.center[0] < -5 for d in expected)
    assert (tmp_path / "top.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*base, "--fov", "full"]) == 2
    assert "--surround" in capsys.readouterr().err


def test_postprocess_overrides_change_what_detect_finds(
    model_path: Path, sweep_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--postprocess NAME=VALUE changes a default of the model for this run; one the model cannot take is a
    one-line error with status 2."""
    base = ["detect", str(sweep_file), "--model", str(model_path), "--threads", "1", "--top", "0"]
    assert main(base) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["detections_total"] > 0 and plain["model"]["min_scores"] == {}
    # score floors per class: the answer says which, and keeps exactly the boxes at or above them (a box
    # scoring the floor itself is kept, one just above it goes)
    top = plain["detections"][0]
    names = ["vehicle", "pedestrian", "bike"]
    for floor, kept in ((top["score"], True), (float(np.nextafter(top["score"], np.inf)), False)):
        floors = [floor if name == top["label"] else 0.0 for name in names]
        assert main([*base, "--postprocess", "class_min_scores=" + json.dumps(floors)]) == 0
        floored = json.loads(capsys.readouterr().out)
        # a floor of 0 keeps every box: no floor, left out of the answer
        assert floored["model"]["min_scores"] == {top["label"]: floor}
        expected = [d for d in plain["detections"] if d["score"] >= floors[names.index(d["label"])]]
        assert (top in expected) is kept
        assert [(d["label"], d["score"]) for d in floored["detections"]] == [
            (d["label"], d["score"]) for d in expected
        ]
    assert main([*base, "--postprocess", "probability_threshold=0.999"]) == 0
    assert json.loads(capsys.readouterr().out)["detections_total"] == 0
    assert main([*base, "--postprocess", "nms=sideways"]) == 2
    err = capsys.readouterr().err
    assert "nms must be one of" in err and len(err.strip().splitlines()) == 1, err


def test_intensity_scale_reads_a_0_255_sensors_file_as_the_same_sweep(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A sensor reporting 0-255: without --intensity-scale the file is refused with the flag to pass; with
    --intensity-scale 255 it gives the detections of the same sweep in [0, 1]."""
    points = np.fromfile(sweep_file, dtype="<f4").reshape(-1, 4).copy()
    points[:, 3] *= 255.0
    scaled = tmp_path / "0-255.bin"
    points.tofile(scaled)
    base = ["--model", str(model_path), "--threads", "1", "--top", "0"]
    assert main(["detect", str(sweep_file), *base]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main(["detect", str(scaled), *base]) == 2
    assert "--intensity-scale" in capsys.readouterr().err
    assert main(["detect", str(scaled), *base, "--intensity-scale", "255"]) == 0
    read = json.loads(capsys.readouterr().out)
    assert read["detections_total"] == plain["detections_total"] > 0
    assert [d["score"] for d in read["detections"]] == pytest.approx(
        [d["score"] for d in plain["detections"]], rel=1e-5
    )
    # "2_55" and Arabic-Indic digits: float() read them as 255
    for bad in ("0", "-255", "nan", "inf", "lots", "2_55", "\u0662\u0665\u0665"):
        with pytest.raises(SystemExit) as exited:
            main(["detect", str(scaled), *base, "--intensity-scale", bad])
        assert exited.value.code == 2
        assert "--intensity-scale" in capsys.readouterr().err


def test_max_points_lets_the_commands_read_a_larger_sweep(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A sweep past the default 300,000 points (copies of one sweep in one file) is refused with the flag
    that raises the limit; with it, detect and range-image read it (they had no way)."""
    points = np.fromfile(sweep_file, dtype="<f4").reshape(-1, 4)
    copies = 300_000 // len(points) + 1
    big = tmp_path / "big.bin"
    np.concatenate([points] * copies).tofile(big)
    n = copies * len(points)
    base = ["--model", str(model_path), "--threads", "1", "--top", "0"]
    assert main(["detect", str(big), *base]) == 2
    err = capsys.readouterr().err
    assert f"has {n} points, more than the limit max_points=300000" in err and "--max-points" in err
    assert main(["detect", str(big), *base, "--max-points", str(n)]) == 0
    assert json.loads(capsys.readouterr().out)["num_points"] == n
    image = tmp_path / "image.npy"
    assert main(["range-image", str(big), "--out", str(image), "--max-points", str(n)]) == 0
    assert main(["range-image", str(big), "--out", str(image), "--max-points", str(n - 1)]) == 2
    assert "max_points=" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        main(["detect", str(big), *base, "--max-points", "0"])
    assert exited.value.code == 2 and "--max-points" in capsys.readouterr().err


def test_ctrl_c_is_one_line_and_status_130_not_a_traceback(
    sweep_file: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import service.cli

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(service.cli, "read_sweep_file", interrupted)
    assert main(["detect", str(sweep_file)]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "lasernet detect: interrupted"


@pytest.mark.parametrize("target", ["sweep", "model"])
def test_an_output_that_is_an_input_is_refused_before_any_work(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], target: str
) -> None:
    # copies: the refusal must leave them as they were
    sweep, model = tmp_path / "s.bin", tmp_path / "m.onnx"
    sweep.write_bytes(sweep_file.read_bytes())
    model.write_bytes(model_path.read_bytes())
    victim = sweep if target == "sweep" else model
    before = victim.read_bytes()
    code = main(["detect", str(sweep), "--model", str(model), "--json", str(victim)])
    assert code == 2
    assert f"--json {victim} is one of this command's inputs" in capsys.readouterr().err
    assert victim.read_bytes() == before


def test_an_output_that_cannot_be_written_fails_before_the_others_are_written(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_json = tmp_path / "d.json"
    code = main(
        ["detect", str(sweep_file), "--model", str(model_path), "--json", str(out_json),
         "--png", str(tmp_path / "missing" / "d.png")]
    )  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "--png" in err and "does not exist" in err
    assert not out_json.exists(), "the JSON was written beside a PNG that could not be"


def test_a_failed_write_leaves_no_half_file_and_keeps_the_old_one(
    model_path: Path, sweep_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    """A full disk mid-write: the command fails with one line, the old --json file stays as it was and no
    temporary file is left (the writes are atomic)."""
    out_json = tmp_path / "d.json"
    out_json.write_text("old", encoding="utf-8")
    real = Path.write_text

    def full_disk(self: Path, *args: object, **kwargs: object) -> int:
        real(self, "partial", encoding="utf-8")
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full_disk)
    code = main(["detect", str(sweep_file), "--model", str(model_path), "--json", str(out_json)])
    monkeypatch.undo()
    assert code == 2
    assert "No space left on device" in capsys.readouterr().err
    assert out_json.read_text(encoding="utf-8") == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json"]
