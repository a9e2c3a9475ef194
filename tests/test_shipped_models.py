"""The files in models/: one trained network in three precisions, as models/README.md describes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.detector import Detector
from tests.model_fixtures import int8_weight_range

MODELS = Path(__file__).resolve().parents[1] / "models"
#: file → the precision its metadata must name
SHIPPED = {
    "lasernet-fp32.onnx": "fp32",
    "lasernet.onnx": "int8-qdq",
    "lasernet-int8-w7.onnx": "int8-qdq-w7",
}


def test_the_shipped_files_are_one_network_in_three_precisions() -> None:
    # a subset: users export their own models into models/ too (README)
    assert set(SHIPPED) <= {p.name for p in MODELS.glob("*.onnx")}
    metadata = {name: Detector(MODELS / name).metadata for name in SHIPPED}
    for name, precision in SHIPPED.items():
        assert metadata[name].precision == precision, name
    # the same weights (the digest of the trained network) and the same version in every file
    assert len({m.training_digest for m in metadata.values()}) == 1
    assert len({m.model_version for m in metadata.values()}) == 1
    # and the same post-processing defaults
    assert len({m.postprocess for m in metadata.values()}) == 1


def test_the_shipped_files_record_the_heading_symmetry_of_their_training() -> None:
    import tomllib

    # the last training run's config (the fine-tune that wrote the checkpoint they were exported from)
    config = tomllib.loads((MODELS / "shipped-cpu" / "finetune2" / "config.toml").read_text())
    trained = tuple(config["loss"]["corner_symmetry"])
    for name in SHIPPED:
        metadata = Detector(MODELS / name).metadata
        assert metadata.heading_symmetry == trained, name
        assert metadata.heading_periods["pedestrian"] == pytest.approx(np.pi / 2)  # models/README.md says so


def test_the_7_bit_file_keeps_its_weights_within_7_bits() -> None:
    pytest.importorskip("onnx", reason="reading the weights needs onnx (the train extra)")
    # what makes it the file for CPUs without VNNI: no weight product can saturate onnxruntime's int16 sums
    assert int8_weight_range(MODELS / "lasernet-int8-w7.onnx") <= 64
    assert int8_weight_range(MODELS / "lasernet.onnx") > 64


@pytest.mark.kitti
def test_every_shipped_file_finds_the_same_vehicles_in_the_real_sweeps(kitti_bins: list[Path]) -> None:
    from service.sweep import read_sweep

    detectors = {name: Detector(MODELS / name) for name in SHIPPED}
    for path in kitti_bins:
        sweep = read_sweep(path)
        found = {}
        for name, detector in detectors.items():
            centres = [d.center for d in detector.detect(sweep).detections if d.label == "vehicle"]
            found[name] = np.array(centres, dtype=np.float64).reshape(-1, 2)
        # the fp32 file's three best vehicles (detections come sorted by score) each have a vehicle box from
        # every int8 file within 0.5 m: quantization moves boxes by centimetres, not objects
        best = found["lasernet-fp32.onnx"][:3]
        assert len(best) == 3, f"{path.name}: the fp32 model finds fewer than three vehicles"
        for name, centres in found.items():
            assert len(centres) > 0, (path.name, name)
            gaps = np.linalg.norm(best[:, None] - centres[None], axis=2).min(axis=1)
            assert gaps.max() < 0.5, (path.name, name, gaps)


@pytest.mark.kitti
def test_the_fp32_file_is_what_its_checkpoint_exports_today(kitti_bins: list[Path], tmp_path: Path) -> None:
    """models/README.md's fp32 recipe, run with today's export (its decoder changed since the file was
    written: ω's direction, 2026-12-25), gives the shipped file's post-processing and detections."""
    pytest.importorskip("torch", reason="exporting needs torch (the train extra)")
    from model_export.export import export_onnx
    from service.sweep import read_sweep

    shipped = Detector(MODELS / "lasernet-fp32.onnx")
    overrides = (  # the card's PP=(...)
        "class_bin_sizes=[0.5,0.25,0.25]",
        "class_thresholds=[0.2,0.15,0.15]",
        "probability_score=true",
    )
    export_onnx(
        MODELS / "shipped-cpu" / "checkpoint.pt", tmp_path / "fp32.onnx",
        model_name="lasernet-shipped-cpu", model_version=shipped.metadata.model_version,
        postprocess_overrides=overrides,
    )  # fmt: skip
    again = Detector(tmp_path / "fp32.onnx")
    assert again.metadata.postprocess == shipped.metadata.postprocess
    assert again.metadata.training_digest == shipped.metadata.training_digest
    for path in kitti_bins:
        sweep = read_sweep(path)
        old, new = shipped.detect(sweep).detections, again.detect(sweep).detections
        assert [d.label for d in new] == [d.label for d in old], path.name
        np.testing.assert_allclose([d.center for d in new], [d.center for d in old], atol=1e-5)
        np.testing.assert_allclose([d.score for d in new], [d.score for d in old], rtol=1e-5)


@pytest.mark.parametrize("saturates", [True, False, None])
def test_loading_the_8_bit_file_on_a_cpu_without_vnni_points_at_the_7_bit_one(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, saturates: bool | None
) -> None:
    import service.detector

    monkeypatch.setattr(service.detector, "int8_products_saturate", lambda: saturates)
    for name in SHIPPED:
        caplog.clear()
        with caplog.at_level("WARNING", logger="lasernet.detector"):
            Detector(MODELS / name)
        warned = [r.getMessage() for r in caplog.records if "no VNNI" in r.getMessage()]
        if saturates and name == "lasernet.onnx":
            assert len(warned) == 1 and str(MODELS / "lasernet-int8-w7.onnx") in warned[0], warned
            assert str(MODELS / name) in warned[0]
        else:
            assert warned == [], (name, saturates)


def _warning(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, model: Path) -> str:
    import service.detector

    monkeypatch.setattr(service.detector, "int8_products_saturate", lambda: True)
    caplog.clear()
    with caplog.at_level("WARNING", logger="lasernet.detector"):
        Detector(model)
    (warned,) = [r.getMessage() for r in caplog.records if "no VNNI" in r.getMessage()]
    return warned


def test_the_warning_names_a_7_bit_file_beside_only_when_it_is_the_same_network(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    onnx = pytest.importorskip("onnx", reason="editing a model's metadata needs onnx (the train extra)")
    # alone: told how to make one
    alone = tmp_path / "alone" / "lasernet.onnx"
    alone.parent.mkdir()
    alone.write_bytes((MODELS / "lasernet.onnx").read_bytes())
    warned = _warning(monkeypatch, caplog, alone)
    assert "--int8-weight-bits 7" in warned and "lasernet-int8-w7.onnx" not in warned
    # beside the 7-bit export of the same network, whatever the 8-bit file is called: named
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "renamed.onnx").write_bytes((MODELS / "lasernet.onnx").read_bytes())
    (mine / "lasernet-int8-w7.onnx").write_bytes((MODELS / "lasernet-int8-w7.onnx").read_bytes())
    assert str(mine / "lasernet-int8-w7.onnx") in _warning(monkeypatch, caplog, mine / "renamed.onnx")
    # beside a 7-bit file of another network (another training digest): not named
    other = tmp_path / "other"
    other.mkdir()
    (other / "lasernet.onnx").write_bytes((MODELS / "lasernet.onnx").read_bytes())
    model = onnx.load(str(MODELS / "lasernet-int8-w7.onnx"))
    for prop in model.metadata_props:
        if prop.key == "lasernet.training_digest":
            prop.value = "0" * 64
    onnx.save(model, str(other / "lasernet-int8-w7.onnx"))
    warned = _warning(monkeypatch, caplog, other / "lasernet.onnx")
    assert "--int8-weight-bits 7" in warned and "lasernet-int8-w7.onnx" not in warned


@pytest.mark.kitti
def test_detect_says_the_heading_periods_and_that_the_shipped_model_fills_its_cap(
    kitti_bins: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """What README and the card say of the shipped model on a real sweep: 200 boxes, the list cut there, and
    pedestrian headings modulo 90°."""
    import json

    from service.cli import main

    model = MODELS / "lasernet-fp32.onnx"
    assert main(["detect", str(kitti_bins[0]), "--model", str(model), "--top", "0"]) == 0
    printed = json.loads(capsys.readouterr().out)
    cap = Detector(model).postprocess_config.max_detections
    assert printed["truncated"] is True and printed["detections_total"] == cap == 200
    periods = printed["model"]["heading_period_rad"]
    assert periods == pytest.approx({"vehicle": 2 * np.pi, "pedestrian": np.pi / 2, "bike": np.pi})
