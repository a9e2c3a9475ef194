"""`benchmarks/class_frequency.py` (the pixel counts behind `loss.class_weights`) against targets whose
counts are known, empty input, and a real run of its command on simulated frames."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.targets import Targets
from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def frequency():
    with benchmark_script("class_frequency") as module:
        yield module


def _targets(labels, objects, valid=None, ignore=None) -> Targets:
    labels = np.asarray(labels, np.int64)
    valid = np.ones(labels.shape, bool) if valid is None else np.asarray(valid, bool)
    ignore = np.zeros(labels.shape, bool) if ignore is None else np.asarray(ignore, bool)
    return Targets(labels, np.asarray(objects), np.zeros((8, *labels.shape), np.float32), valid, ignore)


def test_counts_of_targets_made_to_measure(frequency):
    one = _targets(
        [[0, 1, 1, 2], [0, 0, 1, 3]], [[-1, 0, 0, 1], [-1, -1, 2, 3]], ignore=[[0, 0, 0, 0], [1, 0, 0, 0]]
    )
    # an invalid pixel and an object whose only pixel is ignored count nowhere
    two = _targets([[2, 1, 0]], [[0, 1, -1]], valid=[[1, 1, 0]], ignore=[[0, 1, 0]])
    pixels, objects = frequency.class_counts([one, two], 3)
    np.testing.assert_array_equal(pixels, [2, 3, 2, 1])
    np.testing.assert_array_equal(
        objects, [0, 2, 2, 1]
    )  # vehicles 0 and 2; pedestrians 1 (image 1) and 0 (image 2)
    table = frequency.table(pixels, objects, ("vehicle", "pedestrian", "bike"))
    assert "| pedestrian | 2 | 25.00 % | 2 | 1 | 2 |" in table


def test_no_targets(frequency):
    pixels, objects = frequency.class_counts([], 3)
    assert pixels.tolist() == [0, 0, 0, 0] and objects.tolist() == [0, 0, 0, 0]
    assert "| bike | 0 | 0.00 % | 0 | — | — |" in frequency.table(
        pixels, objects, ("vehicle", "pedestrian", "bike")
    )


def test_the_command_on_simulated_frames(frequency, capsys):
    assert frequency.main(["--frames", "2", "--columns", "64"]) == 0
    out = capsys.readouterr().out
    assert "first 2 simulated training frames of data seed 0" in out and "| vehicle |" in out
    with pytest.raises(SystemExit):
        frequency.main(["--frames", "0"])
    assert frequency.main(["--frames", "1", "--columns", "64", "--vulnerable-draws", "2"]) == 0
    assert "(front, vulnerable_draws 2, turns 0)" in capsys.readouterr().out
    # every frame facing another quarter: other frames, so other counts
    assert frequency.main(["--frames", "2", "--columns", "64", "--turns", "1"]) == 0
    turned = capsys.readouterr().out
    assert "turns 1)" in turned and turned.split("\n\n", 1)[1] != out.split("\n\n", 1)[1]
    with pytest.raises(SystemExit):
        frequency.main(["--turns", "2"])
    with pytest.raises(SystemExit):
        frequency.main(["--vulnerable-draws", "-1"])
