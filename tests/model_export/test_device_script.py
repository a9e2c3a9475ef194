"""scripts/device/train_paper_gpu.py, the prepared GPU run: a CPU smoke run leaves exactly the files the
device tool brings back, resumes from them, and a missing GPU is a clear exit 2 (no GPU in these tests)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.model_export.tiny_training import TINY_TRAINING

pytest.importorskip("torch")

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "device" / "train_paper_gpu.py"
TINY = [*TINY_TRAINING, "batch_size=2", "validation.frames=2"]


def _run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "LASERNET_CACHE_DIR": str(tmp_path / "cache")}
    sets = [f"--set={item}" for item in TINY]
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args, *sets],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=tmp_path,  # the script finds the repository from its own path, not the working directory
    )


def test_a_cpu_smoke_run_leaves_the_returned_files_and_resumes_from_them(tmp_path: Path) -> None:
    from model_export.checkpoint import load_checkpoint

    first = tmp_path / "first"
    done = _run(tmp_path, "--device", "cpu", "--minutes", "1e-9", "--workers", "0", "--out", str(first))
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in first.iterdir()) == [
        "config.toml",
        "last.pt",
        "metrics.csv",
        "summary.json",
    ]
    summary = json.loads((first / "summary.json").read_text())
    assert summary["step"] == summary["steps_this_run"] == 1 and summary["validation"]["step"] == "1"
    # --minutes is the whole run's: the set-up (the validation frames simulated first) is taken from it
    assert summary["setup_s"] > 0 and "set-up took" in done.stdout and "training for 0 s" in done.stdout
    assert summary["validation"]["ap40_pedestrian_mirrored"] != ""  # validated on the mirrored frames too
    assert summary["validation"]["ap40_vehicle_sides"] != ""  # and on the side quarters surround shows
    # the training's own rate (metrics.csv's), not the wall time's, which holds the set-up and validation
    assert summary["steps_per_s"] > summary["wall_steps_per_s"] > 0
    second = tmp_path / "second"
    args = ["--device", "cpu", "--minutes", "1e-9", "--workers", "0", "--out", str(second)]
    done = _run(tmp_path, *args, "--resume-from", str(first / "last.pt"))
    assert done.returncode == 0, done.stderr
    assert load_checkpoint(second / "last.pt")[1].step == 2
    assert json.loads((second / "summary.json").read_text())["steps_this_run"] == 1
    # refused before the set-up, leaving nothing behind (on a lease of minutes): a fresh run into a returned
    # run's folder (it replaced its last.pt), a resume of another loss, or of a run at its iterations
    for extra, message, out in (
        ((), "holds a run already (last.pt, metrics.csv, config.toml, summary.json)", first),
        (
            ("--resume-from", str(first / "last.pt"), "--set", "loss.focal_gamma=1"),
            "cannot resume",
            tmp_path / "x",
        ),
        (
            ("--resume-from", str(second / "last.pt"), "--set", "iterations=2"),
            "nothing to train",
            tmp_path / "y",
        ),
    ):
        done = _run(
            tmp_path, "--device", "cpu", "--minutes", "1e-9", "--workers", "0", "--out", str(out), *extra
        )
        assert done.returncode == 2 and message in done.stderr and "set-up took" not in done.stdout, (
            done.stderr
        )
    assert load_checkpoint(first / "last.pt")[1].step == 1 and not (tmp_path / "x").exists()
    # a killed run, resumed in place from what it left in OUT/run (shutil's SameFileError before)
    killed = tmp_path / "killed"
    (killed / "run").mkdir(parents=True)
    (killed / "run" / "last.pt").write_bytes((first / "last.pt").read_bytes())
    done = _run(tmp_path, *args[:-1], str(killed), "--resume-from", str(killed / "run" / "last.pt"))
    assert done.returncode == 0, done.stderr
    assert json.loads((killed / "summary.json").read_text())["stopped"] == "time limit"


def test_no_gpu_is_a_clear_exit_2(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    done = _run(tmp_path, "--out", str(tmp_path / "out"))
    assert done.returncode == 2 and "no CUDA device" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--set", "data.turns=1.5"), "data.turns is a share of the frames"),
        (("--set", "bogus=1"), "bogus"),
        (("--resume-from", "nope/last.pt"), "--resume-from nope/last.pt is not a file"),
        (("--minutes", "nan"), "must be a number of minutes > 0, got nan"),
        (("--set", "iterations=0"), "iterations must be at least 1"),  # a FileNotFoundError after the set-up
        (("--set", "step_checkpoints=true"), "the step_N.pt files would not come back"),  # deleted, unsaid
    ],
)
def test_a_bad_argument_is_one_line_and_exit_2_before_anything_is_written(
    tmp_path: Path, args: tuple[str, ...], message: str
) -> None:
    """On a lease of minutes a traceback after the set-up, or one that left an empty run folder, cost a
    start: a bad --set (a ConfigError), a missing checkpoint, a time that is no number."""
    done = _run(tmp_path, "--device", "cpu", "--workers", "0", "--out", str(tmp_path / "out"), *args)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and message in done.stderr
    assert not (tmp_path / "out").exists()
