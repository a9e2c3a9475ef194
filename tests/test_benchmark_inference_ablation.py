"""`benchmarks/bench_inference_ablation.py` on a network without σ (the mean-only ablation's export): the rows
adaptive NMS cannot score are left out, not a crash before the first frame."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.benchmark_scripts import benchmark_script


def test_a_mean_only_model_gets_its_fixed_and_soft_rows(tmp_path: Path, monkeypatch, capsys) -> None:
    pytest.importorskip("torch")
    from model_export.data.simulator import write_frames
    from model_export.export import export_onnx
    from tests.model_fixtures import tiny_model

    model = tmp_path / "mean-only.onnx"
    export_onnx(tiny_model(0, predict_sigma=False), model)
    data = write_frames(tmp_path / "sim", 1, seed=3, progress=False)
    with benchmark_script("bench_inference_ablation") as bench:
        assert bench.main(["--model", str(model), "--data", str(data), "--frames", "1"]) == 0
    captured = capsys.readouterr()
    assert "predicts no σ: the adaptive NMS rows are left out" in captured.err
    rows = [line for line in captured.out.splitlines() if line.startswith("| yes") or line.startswith("| no")]
    assert rows and all("adaptive" not in line for line in rows), captured.out
    assert any("| soft |" in line for line in rows) and any("| hard |" in line for line in rows)
