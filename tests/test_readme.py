"""The README's Python example runs as written and prints what its comments say."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.DOTALL)
    examples = [block for block in blocks if "from service import Detector" in block]
    assert len(examples) == 1, "README.md should have one Python example using Detector"
    return examples[0]


@pytest.mark.kitti
def test_the_python_example_detects_and_times_every_stage(kitti_dir: Path, tmp_path: Path) -> None:
    code = _python_example()
    assert "../shared/data/kitti" in code
    # the README's path is relative to the checkout beside ../shared; the test's data may live elsewhere
    code = code.replace("../shared/data/kitti", kitti_dir.as_posix())
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.strip().splitlines()
    assert any(line.split()[0] in ("vehicle", "pedestrian", "bike") for line in lines[:-1]), run.stdout
    timings = dict(re.findall(r"(\w+)=([0-9.]+)", lines[-1]))
    assert set(timings) == {"decode", "range_image", "network", "postprocess", "total"}, lines[-1]
    assert all(float(value) > 0 for value in timings.values()), lines[-1]  # decode too: the read is timed
