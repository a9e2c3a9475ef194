"""``lasernet range-image`` and ``lasernet calibrate-sensor`` through ``service.cli.main``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service.cli import main
from service.reference.range_image import simulate_ordered_sweep
from service.sensor import SensorModel, default_sensor_model, load_sensor_model
from service.sweep import Sweep, write_kitti_bin


@pytest.fixture
def ordered_bin(tmp_path: Path, rng: np.random.Generator) -> Path:
    """A synthetic KITTI-style .bin from the default sensor model (ring after ring)."""
    points, _ = simulate_ordered_sweep(default_sensor_model(), rng, points_per_ring=600)
    path = tmp_path / "sweep.bin"
    write_kitti_bin(path, Sweep(points))
    return path


def run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_range_image_npy(ordered_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "image.npy"
    code, stdout, _ = run(capsys, "range-image", ordered_bin, "--out", out)
    assert code == 0
    image = np.load(out)
    assert image.shape == (5, 64, 512) and image.dtype == np.float32
    assert "5x64x512" in stdout and "ring method order" in stdout and "fill" in stdout
    assert set(np.unique(image[4])) <= {0.0, 1.0} and image[4].any()


@pytest.mark.parametrize(
    ("args", "shape", "method"),
    [
        (["--fov", "full", "--ring", "geometry"], (5, 64, 2048), "geometry"),
        (["--uniform"], (5, 64, 512), "none"),
        (["--ring", "order"], (5, 64, 512), "order"),
    ],
)
def test_range_image_options(
    ordered_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], shape, method: str
) -> None:
    out = tmp_path / "image.npy"
    code, stdout, _ = run(capsys, "range-image", ordered_bin, *args, "--out", out)
    assert code == 0
    assert np.load(out).shape == shape
    assert f"ring method {method}" in stdout


def test_range_image_png(ordered_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "image.png"
    code, _, _ = run(capsys, "range-image", ordered_bin, "--out", out)
    assert code == 0
    with Image.open(out) as picture:
        assert picture.format == "PNG"
        assert picture.size == (512, 5 * (12 + 2 * 64))


def test_range_image_bad_input(ordered_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    corrupt = tmp_path / "corrupt.bin"
    corrupt.write_bytes(b"\x00" * 17)  # not a whole number of 16-byte points
    code, _, stderr = run(capsys, "range-image", corrupt, "--out", tmp_path / "x.npy")
    assert code == 2 and "error" in stderr and "corrupt.bin" in stderr
    assert len(stderr.strip().splitlines()) == 1 and not (tmp_path / "x.npy").exists()

    code, _, stderr = run(capsys, "range-image", tmp_path / "missing.bin", "--out", tmp_path / "x.npy")
    assert code == 2 and "missing.bin" in stderr

    folder = tmp_path / "a_folder.bin"
    folder.mkdir()
    code, _, stderr = run(capsys, "range-image", folder, "--out", tmp_path / "x.npy")
    assert code == 2 and "a_folder.bin" in stderr and len(stderr.strip().splitlines()) == 1

    code, _, stderr = run(capsys, "range-image", ordered_bin, "--out", tmp_path / "x.jpg")
    assert code == 2 and ".npy or .png" in stderr

    code, _, stderr = run(capsys, "range-image", ordered_bin, "--ring", "field", "--out", tmp_path / "x.npy")
    assert code == 2 and "ring field" in stderr
    # uniform rows use no laser ids: a --ring beside them did nothing, said nowhere
    code, _, stderr = run(
        capsys, "range-image", ordered_bin, "--uniform", "--ring", "field", "--out", tmp_path / "x.npy"
    )
    assert code == 2 and "--ring field with --uniform" in stderr and not (tmp_path / "x.npy").exists()

    bad_sensor = tmp_path / "sensor.json"
    bad_sensor.write_text('{"format": "lasernet-sensor-model"}')
    code, _, stderr = run(
        capsys, "range-image", ordered_bin, "--sensor", bad_sensor, "--out", tmp_path / "x.npy"
    )
    assert code == 2 and "sensor.json" in stderr


def test_range_image_refuses_to_write_over_its_sweep(
    ordered_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep = tmp_path / "sweep.npy"
    np.save(sweep, np.fromfile(ordered_bin, dtype=np.float32).reshape(-1, 4))
    before = sweep.read_bytes()
    code, _, stderr = run(capsys, "range-image", sweep, "--out", sweep)
    assert code == 2 and "is one of this command's inputs" in stderr
    assert sweep.read_bytes() == before


def test_ctrl_c_while_the_commands_load_is_a_line_and_130(
    monkeypatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import service.cli as cli

    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["detect", "x.bin"]) == 130
    assert capsys.readouterr().err.strip() == "lasernet: interrupted"


def synthetic_sensor(lasers: int = 32) -> SensorModel:
    elevation = np.radians(np.linspace(3.0, -20.0, lasers))
    offset = np.where(np.arange(lasers) < lasers // 2, 0.2, 0.12)
    return SensorModel("truth", elevation, offset, mounting_height=1.9, ring_start_azimuth=0.0)


def test_calibrate_sensor_then_use_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = synthetic_sensor()
    rng = np.random.default_rng(11)
    paths = []
    for i in range(2):
        points, _ = simulate_ordered_sweep(truth, rng, points_per_ring=800, min_range=1.5, range_noise=0.02)
        paths.append(tmp_path / f"{i:06d}.bin")
        write_kitti_bin(paths[-1], Sweep(points))
    out = tmp_path / "fitted.json"
    code, stdout, _ = run(capsys, "calibrate-sensor", *paths, "--name", "fitted", "--out", out, "--table")
    assert code == 0
    model = load_sensor_model(out)
    assert model.name == "fitted" and model.num_lasers == 32
    np.testing.assert_allclose(model.elevation, truth.elevation, atol=math.radians(0.001))
    np.testing.assert_allclose(model.vertical_offset, truth.vertical_offset, atol=0.001)
    assert model.mounting_height == pytest.approx(1.9, abs=0.01)
    record = model.calibration
    assert record is not None and len(record.frames) == 2
    assert record.command.startswith("lasernet calibrate-sensor") and "--name fitted" in record.command
    assert [f.num_points for f in record.frames] == [p.stat().st_size // 16 for p in paths]
    assert "32 lasers" in stdout and "mounting" in stdout and "estimated" in stdout
    assert len([line for line in stdout.splitlines() if line.strip()[:2].strip().isdigit()]) >= 32  # --table

    image = tmp_path / "image.npy"
    code, stdout, _ = run(capsys, "range-image", paths[0], "--sensor", out, "--out", image)
    assert code == 0 and "ring method order" in stdout
    assert np.load(image).shape == (5, 32, 512)

    code, stdout, _ = run(capsys, "calibrate-sensor", paths[0], "--mounting-height", "1.5", "--out", out)
    assert code == 0 and "given" in stdout
    assert load_sensor_model(out).mounting_height == 1.5
    # the recorded command reproduces the model: the reading's options are in it (a sweep over the
    # default max_points could not be read again without its --max-points)
    code, _, _ = run(capsys, "calibrate-sensor", paths[0], "--out", out, "--max-points", "400000",
                     "--intensity-scale", "255")  # fmt: skip
    command = load_sensor_model(out).calibration.command
    assert code == 0 and "--max-points 400000" in command and "--intensity-scale 255.0" in command
    # and the .bin layout (N×5 files read again without it were read as N×4 rows)
    code, _, _ = run(capsys, "calibrate-sensor", paths[0], "--out", out, "--fields", "x,y,z,intensity")
    assert code == 0 and "--fields x,y,z,intensity" in load_sensor_model(out).calibration.command

    code, _, stderr = run(capsys, "calibrate-sensor", paths[0], "--mounting-height", "-1", "--out", out)
    assert code == 2 and "mounting-height" in stderr

    # refused before the fit: an --out that is one of the sweeps (it was overwritten with the JSON), or in
    # a folder that does not exist (found after the fit)
    before = paths[1].read_bytes()
    code, _, stderr = run(capsys, "calibrate-sensor", *paths, "--out", paths[1])
    assert code == 2 and "is one of this command's inputs" in stderr
    assert paths[1].read_bytes() == before
    code, _, stderr = run(capsys, "calibrate-sensor", *paths, "--out", tmp_path / "nowhere" / "s.json")
    assert code == 2 and "the folder" in stderr and "does not exist" in stderr
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.kitti
def test_shipped_default_is_what_calibrate_sensor_makes_of_the_kitti_frames(
    kitti_bins: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "hdl64e.json"
    code, _, _ = run(capsys, "calibrate-sensor", *kitti_bins, "--name", "hdl64e-kitti", "--out", out)
    assert code == 0
    fresh, shipped = load_sensor_model(out), default_sensor_model()
    np.testing.assert_allclose(fresh.elevation, shipped.elevation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fresh.vertical_offset, shipped.vertical_offset, rtol=0, atol=1e-12)
    assert (fresh.mounting_height, fresh.ring_start_azimuth) == (
        shipped.mounting_height,
        shipped.ring_start_azimuth,
    )
    assert shipped.calibration is not None and fresh.calibration is not None
    assert [f.sha256 for f in fresh.calibration.frames] == [f.sha256 for f in shipped.calibration.frames]


@pytest.mark.kitti
def test_range_image_of_a_kitti_frame(
    kitti_bins: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "kitti.npy"
    code, stdout, _ = run(capsys, "range-image", kitti_bins[0], "--out", out)
    assert code == 0 and "ring method order" in stdout
    image = np.load(out)
    assert image.shape == (5, 64, 512)
    filled = image[4] > 0
    np.testing.assert_array_less(-np.pi / 4 - 1e-6, image[2][filled])
    np.testing.assert_array_less(image[2][filled], np.pi / 4)
