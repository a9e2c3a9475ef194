"""Distributed training: two CPU processes under torchrun (gloo, --standalone picks a free port) end
with identical weights, see different frames, share validation and score it as one process would, and
only rank 0 writes the run folder."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from contextlib import contextmanager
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


@contextmanager
def _one_thread() -> Iterator[None]:
    """torch on one thread in this process, as the ranks run (threads=1): the same kernels' sums, to the
    last bit."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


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


def test_two_cpu_processes_end_with_identical_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))  # the ranks inherit it
    validation = ("validation.every=3", "validation.frames=3", "validation.split='sim-dev'")
    done = _torchrun(tmp_path, *validation)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    digests = [(tmp_path / f"rank{r}.sha256").read_text() for r in range(2)]
    assert digests[0] == digests[1]
    run = tmp_path / "run"
    with (run / "metrics.csv").open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert [(int(r["step"]), r["phase"]) for r in rows] == [
        (1, "train"),
        (2, "train"),
        (3, "train"),
        (3, "val"),
    ]
    from model_export.checkpoint import load_checkpoint
    from model_export.dataset import image_spec
    from model_export.train import load_validation_set, parameter_digest, validate
    from model_export.train_config import load_train_config

    model, state = load_checkpoint(run / "last.pt")
    assert state.step == 3 and state.extra["world_size"] == 2
    assert parameter_digest(model) == digests[0]
    # the shared validation row: the whole split's 3 frames, scored as one process scores the checkpoint
    config = load_train_config(run / "config.toml")
    data = load_validation_set(image_spec(config.data, config.network.class_names), 3, "sim-dev")
    with _one_thread():
        alone = validate(model, data)
    val = rows[-1]
    assert val["val_frames"] == "3" and val["val_split"] == data.name
    for name in config.network.class_names:
        logged, expected = float(val[f"ap40_{name}"]), alone.get(name).ap40
        assert (math.isnan(logged) and math.isnan(expected)) or math.isclose(logged, expected), name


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


SHARED_VALIDATION = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import torch
    import torch.distributed as dist
    from model_export.checkpoint import load_checkpoint
    from model_export.dataset import image_spec
    from model_export.train import (
        dist_context, load_side_validation_set, load_validation_set, share_buffers, validate,
    )
    from model_export.train_config import DataConfig

    torch.set_num_threads(1)
    out, checkpoint = Path(sys.argv[1]), sys.argv[2]
    ctx = dist_context()
    dist.init_process_group("gloo")
    model, _ = load_checkpoint(checkpoint)
    if ctx.rank == 1:
        # what a rank's own training forwards leave: BatchNorm statistics of its own batches
        for name, buffer in model.named_buffers():
            if name.endswith("running_mean"):
                buffer += 0.5
    share_buffers(model)
    spec = image_spec(DataConfig(), model.config.class_names)
    shard = (ctx.rank, ctx.world_size)

    def load():
        return load_validation_set(spec, 5, "sim-dev", shard=shard), load_side_validation_set(
            spec, 3, "sim-dev", shard=shard
        )

    if ctx.rank == 0:  # simulates the splits into the cache, as training does before the others read them
        front, sides = load()
    dist.barrier()
    if ctx.rank != 0:
        front, sides = load()
    results = {
        "front": validate(model, front, ctx=ctx),
        "mirrored": validate(model, front, mirrored=True, ctx=ctx),
        "sides": validate(model, sides, ctx=ctx),
    }
    answer = {k: None if v is None else v.to_dict() for k, v in results.items()}
    (out / f"rank{ctx.rank}.json").write_text(json.dumps({"images": len(front.images), **answer}))
    dist.destroy_process_group()
    """
)


def test_shared_validation_scores_the_whole_set_with_rank_0s_model(tmp_path, monkeypatch):
    """Each rank scores its share of the frames (here 3 and 2 of 5; 2 and 1 of 3 frames' side quarters);
    rank 0's AP is the one process's on the whole set, to every point of every curve, although rank 1's
    BatchNorm statistics had drifted (they are rank 0's for the validation), and rank 1 gets none."""
    from model_export.checkpoint import load_checkpoint
    from model_export.dataset import image_spec
    from model_export.train import load_side_validation_set, load_validation_set, validate
    from model_export.train_config import DataConfig

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    shipped = Path(__file__).resolve().parents[2] / "models" / "shipped-cpu" / "checkpoint.pt"
    script = tmp_path / "validate_rank.py"
    script.write_text(SHARED_VALIDATION, encoding="utf-8")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    done = subprocess.run(
        [*command, str(script), str(tmp_path), str(shipped)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["images"] for r in ranks] == [3, 2]
    assert all(ranks[1][k] is None for k in ("front", "mirrored", "sides"))

    model, _ = load_checkpoint(shipped)
    spec = image_spec(DataConfig(), model.config.class_names)
    front = load_validation_set(spec, 5, "sim-dev")
    with _one_thread():
        alone = {
            "front": validate(model, front),
            "mirrored": validate(model, front, mirrored=True),
            "sides": validate(model, load_side_validation_set(spec, 3, "sim-dev")),
        }
    assert alone["front"].get("vehicle").ap40 > 0.3  # a model that finds things: the curves can differ
    for key, result in alone.items():
        assert ranks[0][key] == json.loads(json.dumps(result.to_dict())), key
