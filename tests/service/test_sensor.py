"""Sensor models: JSON round trip, bad files, row order, the uniform variant, the shipped default."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from service.errors import SensorModelError
from service.sensor import (
    CalibrationRecord,
    FrameRecord,
    SensorModel,
    default_sensor_model,
    load_sensor_model,
    uniform_variant,
)


def random_sensor(rng: np.random.Generator, lasers: int = 16, calibrated: bool = True) -> SensorModel:
    """Distinct elevations in random laser-id order, offsets of either sign."""
    elevation = np.radians(
        rng.permutation(np.linspace(3.0, -25.0, lasers) + rng.uniform(-0.05, 0.05, lasers))
    )
    record = None
    if calibrated:
        record = CalibrationRecord(
            command="lasernet calibrate-sensor a.bin --out s.json",
            frames=(FrameRecord("a.bin", "ab" * 32, 1234),),
            residual_rms=rng.uniform(0, 1e-3, lasers),
            inlier_fraction=rng.uniform(0.9, 1, lasers),
            num_points=rng.integers(0, 5000, lasers),
            method="test",
        )
    return SensorModel(
        name="test-sensor",
        elevation=elevation,
        vertical_offset=rng.uniform(-0.2, 0.2, lasers),
        mounting_height=float(rng.uniform(1.0, 2.0)),
        columns_360=1024,
        ring_start_azimuth=float(rng.uniform(-math.pi, math.pi)),
        provenance="random test sensor",
        calibration=record,
    )


def assert_same_model(a: SensorModel, b: SensorModel) -> None:
    assert a.name == b.name and a.provenance == b.provenance
    np.testing.assert_array_equal(a.elevation, b.elevation)
    np.testing.assert_array_equal(a.vertical_offset, b.vertical_offset)
    assert (a.mounting_height, a.columns_360, a.ring_start_azimuth) == (
        b.mounting_height,
        b.columns_360,
        b.ring_start_azimuth,
    )
    assert (a.calibration is None) == (b.calibration is None)
    if a.calibration is not None and b.calibration is not None:
        assert a.calibration.command == b.calibration.command
        assert a.calibration.frames == b.calibration.frames
        np.testing.assert_array_equal(a.calibration.residual_rms, b.calibration.residual_rms)
        np.testing.assert_array_equal(a.calibration.num_points, b.calibration.num_points)


@pytest.mark.parametrize("calibrated", [True, False])
def test_json_round_trip_is_exact(rng: np.random.Generator, calibrated: bool) -> None:
    model = random_sensor(rng, calibrated=calibrated)
    assert_same_model(SensorModel.from_json(model.to_json()), model)


def test_save_and_load(rng: np.random.Generator, tmp_path: Path) -> None:
    model = random_sensor(rng)
    path = tmp_path / "sensor.json"
    model.save(path)
    assert_same_model(load_sensor_model(path), model)


def test_a_model_recording_a_file_name_that_is_no_utf8_saves_and_loads_back(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    """A Linux file name's Latin-1 byte reaches argv as a lone surrogate, and calibrate-sensor records it:
    the save was a UnicodeEncodeError traceback, and it emptied the file it was replacing."""
    import dataclasses

    model = random_sensor(rng)
    path = tmp_path / "sensor.json"
    model.save(path)
    odd = dataclasses.replace(model, provenance="calibrated from /data/caf\udce9.bin; 0.5°")
    odd.save(path)
    assert load_sensor_model(path).provenance == odd.provenance
    # written as it is where UTF-8 carries it
    assert '"0.5°"' in dataclasses.replace(model, provenance="0.5°").to_json()


def test_a_calibration_list_of_the_wrong_length_is_the_one_named(rng: np.random.Generator) -> None:
    """residual_rms cut to 3 values was reported as "calibration.inlier_fraction has 64 values, expected 3";
    num_lasers "64" as "num_lasers is '64' but elevation lists 64 lasers"."""
    import json

    data = json.loads(random_sensor(rng, calibrated=True).to_json())
    lasers = data["num_lasers"]
    short = {
        **data,
        "calibration": {**data["calibration"], "residual_rms": data["calibration"]["residual_rms"][:3]},
    }
    with pytest.raises(
        SensorModelError,
        match=rf"residual_rms, inlier_fraction and num_points have 3, {lasers} and {lasers} values",
    ):
        SensorModel.from_dict(short)
    with pytest.raises(SensorModelError, match=r"num_lasers must be an integer, got '64'"):
        SensorModel.from_dict({**data, "num_lasers": "64"})


def test_arrays_are_read_only_copies(rng: np.random.Generator) -> None:
    elevation = np.radians(np.linspace(2, -24, 8))
    model = SensorModel("s", elevation, np.zeros(8), 1.7)
    elevation[0] = 0.5
    assert model.elevation[0] != 0.5
    with pytest.raises(ValueError):
        model.elevation[0] = 0.0


def test_rows_sort_lasers_by_elevation_top_first(rng: np.random.Generator) -> None:
    model = random_sensor(rng, lasers=32)
    expected = sorted(range(32), key=lambda k: -model.elevation[k])
    assert model.rows.tolist() == expected
    for row, laser in enumerate(model.rows):
        assert model.row_of_laser[laser] == row
    assert model.vertical_fov == (min(model.elevation), max(model.elevation))


def _good_dict(rng: np.random.Generator) -> dict:
    return json.loads(random_sensor(rng, lasers=4).to_json())


def _mutations() -> list[tuple[str, object]]:
    def set_key(key: str, value: object):
        def apply(d: dict) -> None:
            d[key] = value

        return apply

    def drop(key: str):
        return lambda d: d.pop(key)

    return [
        ("format", set_key("format", "something-else")),
        ("version", set_key("version", 2)),
        ("version a boolean", set_key("version", True)),  # True == 1 to Python
        ("missing elevation", drop("elevation")),
        ("missing mounting height", drop("mounting_height")),
        ("wrong length", set_key("vertical_offset", [0.1, 0.2, 0.3])),
        ("elevation not a list", set_key("elevation", "1,2,3,4")),
        ("elevation nested", set_key("elevation", [[0.1, 0.2], [0.3, 0.4]])),
        ("elevation with null", set_key("elevation", [0.1, None, 0.0, -0.1])),
        ("duplicate elevation", set_key("elevation", [0.02, -0.1, 0.02, -0.2])),
        ("elevation beyond ±90°", set_key("elevation", [0.02, -0.1, 1.6, -0.2])),
        ("empty", lambda d: d.update(elevation=[], vertical_offset=[], calibration=None, num_lasers=0)),
        ("infinite offset", set_key("vertical_offset", [0.1, 1e999, 0.1, 0.1])),
        ("offset beyond any sensor", set_key("vertical_offset", [0.1, 1e300, 0.1, 0.1])),
        ("elevation as text", set_key("elevation", ["0.02", "-0.1", "-0.15", "-0.2"])),
        ("offset as booleans", set_key("vertical_offset", [True, False, False, False])),
        ("mounting height beyond any mast", set_key("mounting_height", 1e6)),
        ("negative mounting height", set_key("mounting_height", -1.0)),
        ("mounting height text", set_key("mounting_height", "1.7")),
        ("columns not a multiple of 4", set_key("columns_360", 2047)),
        ("columns not an integer", set_key("columns_360", 20.5)),
        ("ring start out of range", set_key("ring_start_azimuth", 4.0)),
        ("num_lasers mismatch", set_key("num_lasers", 5)),
        ("calibration wrong length", lambda d: d["calibration"].update(residual_rms=[0.0])),
        ("calibration not an object", set_key("calibration", [1, 2])),
        ("frame point count fractional", lambda d: d["calibration"]["frames"][0].update(num_points=12.7)),
        ("frame point count negative", lambda d: d["calibration"]["frames"][0].update(num_points=-5)),
        ("frame point count text", lambda d: d["calibration"]["frames"][0].update(num_points="12")),
        ("name empty", set_key("name", "")),
    ]


@pytest.mark.parametrize(("what", "mutate"), _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_models_raise_sensor_model_error(rng: np.random.Generator, what: str, mutate) -> None:
    data = _good_dict(rng)
    SensorModel.from_dict(data)  # the unmutated model is fine
    mutate(data)
    with pytest.raises(SensorModelError):
        SensorModel.from_json(json.dumps(data))


@pytest.mark.parametrize(
    "text",
    ["", "not json", "[1, 2]", '{"format": "lasernet-sensor-model", "version": 1, "elevation": [NaN]}'],
)
def test_bad_json_raises_sensor_model_error(text: str) -> None:
    with pytest.raises(SensorModelError):
        SensorModel.from_json(text)


def test_json_beyond_the_parser_raises_sensor_model_error(rng: np.random.Generator) -> None:
    # Python's json reads 1e400 as inf (no NaN/Infinity token for parse_constant to refuse), which
    # int() cannot hold; and nesting deeper than its recursion limit is a RecursionError.
    text = random_sensor(rng, lasers=4).to_json().replace('"num_points": 1234', '"num_points": 1e400')
    assert "1e400" in text
    with pytest.raises(SensorModelError, match="num_points"):
        SensorModel.from_json(text)
    with pytest.raises(SensorModelError, match="nested too deeply"):
        SensorModel.from_json("[" * 100_000 + "]" * 100_000)


def _huge(path: tuple[object, ...]):
    def mutate(data: dict) -> None:
        *parents, last = path
        for key in parents:
            data = data[key]
        data[last] = 10**400  # JSON holds an integer of any length; float() and isfinite() cannot

    return mutate


@pytest.mark.parametrize(
    "path",
    [
        ("mounting_height",),
        ("ring_start_azimuth",),
        ("columns_360",),
        ("elevation", 0),
        ("calibration", "residual_rms", 0),
        ("calibration", "num_points", 0),
        ("calibration", "frames", 0, "num_points"),
    ],
    ids=lambda path: ".".join(map(str, path)),
)
def test_an_integer_of_400_digits_is_a_sensor_model_error_with_a_short_message(
    rng: np.random.Generator, path: tuple[object, ...]
) -> None:
    """OverflowError escaped (a traceback from `lasernet range-image --sensor`), where a model file's
    metadata or a hand-edited sensor file can hold such a number."""
    data = _good_dict(rng)
    _huge(path)(data)
    with pytest.raises(SensorModelError) as info:
        SensorModel.from_json(json.dumps(data))
    assert len(str(info.value)) < 300


def test_json_the_parser_reads_but_python_cannot_is_a_sensor_model_error(rng: np.random.Generator) -> None:
    text = random_sensor(rng, lasers=4).to_json()
    # an integer past Python's digit limit: int() refuses it with a plain ValueError
    with pytest.raises(SensorModelError, match="number that cannot be read"):
        SensorModel.from_json(text.replace('"version": 1', '"version": ' + "1" * 5000, 1))
    # an elevation nested 900 deep: the parser takes it, a recursive check of it hit the recursion limit
    nested = text.replace('"elevation": [', '"elevation": [' + "[" * 900 + "0.1" + "]" * 900 + ",", 1)
    with pytest.raises(SensorModelError, match="must be a list of numbers") as info:
        SensorModel.from_json(nested)
    assert len(str(info.value)) < 300
    # 1e300 points in a calibration record became garbage int64 counts
    data = _good_dict(rng)
    data["calibration"]["num_points"][0] = 1e300
    with pytest.raises(SensorModelError, match=r"integers in \[0, 2\^62\]"):
        SensorModel.from_json(json.dumps(data))


def test_load_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text("{oops")
    with pytest.raises(SensorModelError, match=r"broken\.json"):
        load_sensor_model(path)
    with pytest.raises(FileNotFoundError):
        load_sensor_model(tmp_path / "missing.json")
    # a device behind a .json name was read until the memory ran out (range-image --sensor, simulate)
    (tmp_path / "zero.json").symlink_to("/dev/zero")
    with pytest.raises(SensorModelError, match=r"zero\.json is not a regular file \(a pipe or a device\)"):
        load_sensor_model(tmp_path / "zero.json")
    with pytest.raises(SensorModelError, match="is a directory, not a file"):
        load_sensor_model(tmp_path)


def test_uniform_variant_is_evenly_spaced_between_the_extremes(rng: np.random.Generator) -> None:
    model = random_sensor(rng, lasers=32)
    uniform = uniform_variant(model, rows=48)
    assert uniform.num_lasers == 48
    assert uniform.elevation[0] == max(model.elevation)
    assert uniform.elevation[-1] == pytest.approx(min(model.elevation), abs=1e-12)
    np.testing.assert_allclose(np.diff(uniform.elevation), np.diff(uniform.elevation)[0], rtol=1e-9)
    assert np.diff(uniform.elevation)[0] < 0
    assert not uniform.vertical_offset.any()
    assert uniform.rows.tolist() == list(range(48))
    assert (uniform.mounting_height, uniform.columns_360) == (model.mounting_height, model.columns_360)
    with pytest.raises(SensorModelError):
        uniform_variant(model, rows=1)


def test_default_model_is_a_plausible_hdl64e() -> None:
    model = default_sensor_model()
    assert model is default_sensor_model()  # cached
    assert model.num_lasers == 64
    assert model.columns_360 == 2048
    low, high = model.vertical_fov
    # HDL-64E: about +2° to −24.9° (datasheet: 26.9° vertical field of view)
    assert math.degrees(high) == pytest.approx(2.0, abs=0.5)
    assert math.degrees(low) == pytest.approx(-24.9, abs=0.5)
    assert math.degrees(high - low) == pytest.approx(26.9, abs=0.5)
    # each laser sits 0.1-0.2 m above the sensor origin (the two laser blocks)
    assert np.all((model.vertical_offset > 0.1) & (model.vertical_offset < 0.22))
    assert 1.6 < model.mounting_height < 1.8  # KITTI: 1.73 m
    assert model.ring_start_azimuth == 0.0  # KITTI starts every ring straight ahead
    # KITTI stores the top laser first: laser ids are already in row order
    assert model.rows.tolist() == list(range(64))
    record = model.calibration
    assert record is not None
    assert record.command.startswith("lasernet calibrate-sensor")
    assert len(record.frames) == 3
    assert record.residual_rms.shape == (64,) and np.all(record.residual_rms < 0.005)
