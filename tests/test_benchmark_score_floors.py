"""benchmarks/bench_score_floors.py: against a real server, each transport's answers with the request's floors
are the Detector's with them, smaller than without; bad floors are refused before a server starts."""

from __future__ import annotations

import numpy as np
import pytest

from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def floors_script():
    with benchmark_script("bench_score_floors") as module:
        yield module


def test_a_run_compares_each_transport_with_and_without_floors(
    floors_script, tiny_model_path, tmp_path, capsys
):
    from model_export.data.simulator import simulate_frame
    from service.detector import Detector, DetectorSettings
    from service.sweep import Sweep
    from tests.model_fixtures import median_floors

    points = np.ascontiguousarray(simulate_frame(3).sweep.points, dtype="<f4")
    sweep_file = tmp_path / "sweep.bin"
    points.tofile(sweep_file)
    detector = Detector(tiny_model_path, settings=DetectorSettings(warmup=False))
    # the server reads the file's 4 columns as x, y, z, intensity and recovers the rings from their order
    sweep = Sweep(points=np.fromfile(sweep_file, dtype="<f4").reshape(-1, 4))
    plain = detector.detect(sweep)
    floors = median_floors(plain.detections)
    floored = detector.detect(sweep, min_scores=floors)
    assert 0 < len(floored.detections) < len(plain.detections)
    text = ",".join(f"{name}:{value!r}" for name, value in floors.items())
    argv = [
        "--model",
        str(tiny_model_path),
        "--sweep",
        str(sweep_file),
        "--requests",
        "2",
        "--min-scores",
        text,
    ]
    assert floors_script.main(argv) == 0
    out = capsys.readouterr().out
    rows = [
        [c.strip() for c in line.strip("|").split("|")] for line in out.splitlines() if line.startswith("| ")
    ]
    cells = {(r[0], r[1]): r for r in rows[1:] if r[0] != "---"}
    for transport in ("gRPC Detect", "REST, binary body"):
        none, asked = cells[(transport, "none")], cells[(transport, "request floors")]
        assert int(none[5]) == len(plain.detections) and int(asked[5]) == len(floored.detections), transport
        assert int(asked[4]) < int(none[4]), transport  # fewer boxes, fewer bytes
        assert float(none[2]) >= float(none[3]) > 0 and float(asked[2]) >= float(asked[3]) > 0  # rtt ≥ server


@pytest.mark.parametrize(
    ("floors", "words"),
    [("vehicle=1", "is not CLASS:SCORE"), ("", "names no floor"), ("bike:x", "'x' is not a number")],
)
def test_bad_floors_are_refused_before_a_server_starts(floors_script, tiny_model_path, floors, words, capsys):
    with pytest.raises(SystemExit) as exit_info:
        floors_script.main(["--model", str(tiny_model_path), "--min-scores", floors])
    assert exit_info.value.code == 2 and words in capsys.readouterr().err
