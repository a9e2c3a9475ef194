"""Distributed training: two CPU processes under torchrun (gloo, --standalone picks a free port) end
with identical weights, see different frames, and only rank 0 writes the run folder."""

from __future__ import annotations

import csv
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.model_export.tiny_training import TINY_TRAINING

SCRIPT = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    from model_export.train import dist_context, parameter_digest, train
    from model_export.train_config import load_train_config

    out = Path(sys.argv[1])
    config = load_train_config(None, sys.argv[2:] + [f"out={str(out / 'run')!r}"])
    ctx = dist_context()
    result = train(config, progress=False)
    (out / f"rank{ctx.rank}.sha256").write_text(parameter_digest(result.model))
    """
)

TINY = [*TINY_TRAINING, "batch_size=1", "iterations=3"]


def _torchrun(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    script = tmp_path / "run_rank.py"
    script.write_text(SCRIPT, encoding="utf-8")
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(script),
        str(tmp_path),
        *TINY,
        *overrides,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=240, cwd=tmp_path)


def test_two_cpu_processes_end_with_identical_weights(tmp_path):
    done = _torchrun(tmp_path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    digests = [(tmp_path / f"rank{r}.sha256").read_text() for r in range(2)]
    assert digests[0] == digests[1]
    run = tmp_path / "run"
    with (run / "metrics.csv").open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]  # one writer: rank 0
    from model_export.checkpoint import load_checkpoint
    from model_export.train import parameter_digest

    model, state = load_checkpoint(run / "last.pt")
    assert state.step == 3 and state.extra["world_size"] == 2
    assert parameter_digest(model) == digests[0]


def test_each_rank_reads_its_own_frames():
    from model_export.dataset import SimulatorDataset, image_spec
    from model_export.train_config import DataConfig

    spec = image_spec(DataConfig(columns=64, rows=16), ("vehicle", "pedestrian", "bike"))
    streams = [iter(SimulatorDataset(spec, seed=0, batch_size=1, rank=r, world_size=2)) for r in range(2)]
    first = [next(s).images for s in streams]
    assert not bool((first[0] == first[1]).all())


@pytest.mark.slow
def test_distributed_resume_matches_a_straight_run(tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    straight.mkdir()
    resumed.mkdir()
    for run in (_torchrun(straight), _torchrun(resumed, "iterations=1")):
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]  # what a failing rank said
    # the same script, continuing the 1-step run to 3 steps
    script = resumed / "resume_rank.py"
    script.write_text(
        SCRIPT.replace("train(config, progress=False)", "train(config, resume=True, progress=False)")
    )
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    done = subprocess.run(
        [*command, str(script), str(resumed), *TINY], capture_output=True, text=True, timeout=240, cwd=resumed
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert (straight / "rank0.sha256").read_text() == (resumed / "rank0.sha256").read_text()
