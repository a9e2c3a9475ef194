"""`benchmarks/json_memory.py`: its bodies are what they say; its command runs and reports the refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def memory():
    with benchmark_script("json_memory") as module:
        yield module


def test_the_hostile_bodies_fit_their_size_and_the_legal_ones_parse(memory):
    points = np.arange(40, dtype=np.float32).reshape(10, 4) / 7
    bodies = memory.bodies(points, 4096, max_points=50)
    for name in ("empty arrays", "rows of four zeros", "one row of floats", "nested objects"):
        assert 4096 - 32 < len(bodies[name]) <= 4096, name
        json.loads(bodies[name])  # valid JSON: refused for its content, not its syntax
    # distinct keys, each a dict entry: as many as 50 points' commas let through, or as fit the size
    assert len(json.loads(bodies["unknown keys"])) == 1 + 5 * 50 and len(bodies["unknown keys"]) <= 4096
    assert len(json.loads(memory.bodies(None, 2048, max_points=1000)["unknown keys"])) > 200
    exact = json.loads(bodies["KITTI sweep, full precision"])["points"]
    np.testing.assert_array_equal(np.asarray(exact, np.float32), points)
    assert len(json.loads(bodies["max_points rows of five floats"])["points"]) == 50
    assert memory.bodies(None, 4096, max_points=50).keys().isdisjoint({"KITTI sweep, 3 decimals"})


def test_the_command_reports_each_body_decoded_or_refused(memory, kitti_bins, capsys):
    argv = ["--kitti-bin", str(kitti_bins[0]), "--hostile-mib", "0.5", "--max-points", "200000"]
    assert memory.main(argv) == 0
    out = capsys.readouterr().out
    assert "max_points 200000" in out
    assert "| KITTI sweep, full precision | 8.89 |" in out and "| decoded |" in out
    # 0.5 MiB of "[]," opens 174763 arrays: under 200000, so refused only once parsed, for its rows
    assert "refused: 'points' row 0 is a list of 0 values" in out
    assert "| max_points rows of five floats |" in out
    assert "refused: the JSON body opens" in out and "objects; it is one object" in out
    assert "colons (keys); it is one object" in out
    with pytest.raises(SystemExit):
        memory.main(["--max-points", "0"])
