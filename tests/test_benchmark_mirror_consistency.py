"""`benchmarks/mirror_consistency.py`: a transformed image is taken back into the image's own columns, and the
script end to end on the shipped checkpoint (its divergence, `model_export.loss.jeffreys_divergence`, is
tested in tests/model_export/test_loss.py)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.benchmark_scripts import BENCHMARKS, benchmark_script

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def script():
    with benchmark_script("mirror_consistency") as module:
        yield module


@pytest.mark.parametrize(("mirrored", "shift"), [(True, 0), (True, 1), (True, -1), (False, 3), (False, -2)])
def test_a_transformed_image_taken_back_is_the_image_where_both_are_valid(script, mirrored, shift):
    from model_export.dataset import image_spec, simulated_sample
    from model_export.train_config import DataConfig

    sample = simulated_sample(image_spec(DataConfig(columns=64, rows=16), ("vehicle",)), 7, 0)
    moved = script.transformed(sample, mirrored, shift)
    back, valid = script.taken_back(
        torch.from_numpy(moved.image), torch.from_numpy(moved.targets.valid), mirrored, shift
    )
    valid = valid.numpy() & sample.targets.valid
    assert valid.sum() >= sample.targets.valid.sum() - abs(shift) * 16 > 0
    unsigned = [0, 1, 3, 4]  # the azimuth channel (2) changes sign under the mirror
    np.testing.assert_array_equal(back.numpy()[unsigned][:, valid], sample.image[unsigned][:, valid])
    sign = -1.0 if mirrored else 1.0
    np.testing.assert_array_equal(back.numpy()[2][valid], sign * sample.image[2][valid])


def test_on_the_shipped_checkpoint_a_shift_by_the_networks_stride_is_near_exact_and_the_mirror_is_not():
    """The network downsamples the width by 4 at most: a 4-column shift changes (almost) nothing but the
    edges, while the mirror image is classified differently (BENCHMARKS.md "Mirror symmetry")."""
    checkpoint = BENCHMARKS.parent / "models" / "shipped-cpu" / "checkpoint.pt"
    command = [sys.executable, str(BENCHMARKS / "mirror_consistency.py"), "--checkpoint", str(checkpoint)]
    run = subprocess.run(
        [*command, "--frames", "2", "--shifts", "4"], capture_output=True, text=True, timeout=600, check=True
    )
    rows = {
        line.split(" | ")[1]: float(line.split(" | ")[2])
        for line in run.stdout.splitlines()
        if line.startswith("| checkpoint.pt |")
    }
    assert list(rows) == ["mirror", "mirror, shift +1", "mirror, shift −1", "shift +4"]
    assert rows["shift +4"] < 0.25 * rows["mirror"], rows
    refused = subprocess.run([*command[:-1], str(BENCHMARKS)], capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and "is not a file" in refused.stderr
