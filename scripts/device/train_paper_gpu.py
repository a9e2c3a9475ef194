"""The paper-size LaserNet training run, prepared for a GPU machine lent for a few minutes (issue: the
training targets need a GPU; see ``/work/.library/device`` for how such a machine is lent).

One command on the device machine trains ``configs/paper.toml`` on CUDA and ends within ``--minutes`` of its
own start, everything included: the imports and CUDA's start, simulating the validation frames (done first,
so that they are not timed as training), the training (``lasernet train --time-limit`` gets what is left,
less :data:`FINAL_S` for the last validation and the files), so the device call's ``timeout_s`` only needs a
little more than ``--minutes``. It leaves in ``--out`` what comes back: ``last.pt`` (weights, optimizer and
scheduler state, so the run resumes anywhere), ``metrics.csv``, ``config.toml`` and ``summary.json`` (the
GPU, steps, the training's steps a second (metrics.csv's median; ``wall_steps_per_s`` counts ``train()``'s
own set-up, checkpoints and last validation too), the last losses and validation AP, on sim-dev as the
config says: sim-val is left for the model card; ``stopped``: "time limit" as planned, or the signal that
ended it, which the exit status says too: 143 for SIGTERM). Nothing else is written there: the device tool
returns at most 8 files of 16 MiB each, and a paper-size checkpoint with Adam's moments is ≈ 16 MB, so the
periodic ``step_N.pt`` checkpoints are switched off; ``last.pt`` is still rewritten every 500 steps
(``step_checkpoints = false``), so a run killed past its time (the tool's ``timeout_s``) or by an error
leaves its last 500-step checkpoint in ``--out``/run. Exporting, int8 and the evaluation on sim-val and the
real KITTI frames run afterwards on CPU, where time is not leased (the commands are in
``models/README.md``).

The machine has PyTorch, numpy, tqdm, onnx and onnxruntime but no network: the project runs from the
working tree (this script puts the repository on ``sys.path``; nothing is installed). The simulator
samples its scenes from KITTI's label statistics when ``--kitti-stats`` names the CSV (carry it in a
git-ignored folder; the data must not be committed) and from its built-in summary otherwise.

Run it through the device tool from the repository root, with the statistics carried (``mkdir -p
.device-data && cp ../shared/data/kitti_train_labels_lidar.csv .device-data/``; the run's ``carry``
names ``.device-data``) and a ``timeout_s`` a minute above ``--minutes``, e.g.::

    PYTHONUNBUFFERED=1 python3 scripts/device/train_paper_gpu.py --minutes 8 --out "$OUT" \\
        --kitti-stats .device-data/kitti_train_labels_lidar.csv     # timeout_s 540

(add ``--set 'loss.class_weights=[1,1,5,13]'`` to weight the focal loss per class as the shipped model's
last fine-tunes did: without it the simulator's pedestrians and bikes, 1/26 and 1/181 of the vehicles'
pixels, were not learnt on CPU; BENCHMARKS.md "Class weights"), and continue a returned run later with
``--resume-from PATH/last.pt`` (same config, the same ``--set`` items and the same statistics, by
``--kitti-stats`` or ``LASERNET_KITTI_STATS``, else a warning says the scenes differ; a resume refuses
another loss; the step count and the learning-rate schedule go on where they stopped; the returned
``config.toml`` names the device's cuda, ``--out`` and workers, so a CPU ``lasernet train --resume`` of it
takes ``--device cpu --out DIR``). Before anything is set up, a fresh run into an ``--out`` that holds a run
is refused (it replaced the returned run's last.pt), and so is a resume its checkpoint would refuse (another
loss, a run at its iterations); a killed run resumes in place from ``--resume-from OUT/run/last.pt``.
``--device cpu --minutes 0.2 --set ...`` smoke-tests it here.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import shutil
import signal
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from model_export.train_cli import add_override_argument  # noqa: E402  (torch-free: the parser only)
from service.cpu import available_cpus  # noqa: E402

DEFAULT_CONFIG = REPO / "configs" / "paper.toml"
#: Seconds kept from the training's time for what follows it: the last validation (the frames, their
#: mirror images and side quarters through the network and the CPU post-processing: 5-10 s measured on the
#: 2-core VM for 50 frames) and moving the files.
FINAL_S = 45.0
#: The shared memory the DataLoader's workers pass batches through should have (paper.toml: 27.5 MB a
#: batch, 2 prefetched per worker): a container's 64 MiB default fails the first batch with a bus error.
SHM_BYTES = 2 << 30
#: The device tool brings back files of at most 16 MiB; a paper-size last.pt is 15.0 MiB.
RETURN_LIMIT_BYTES = 16 << 20
#: What a run leaves in --out (and what a fresh run into it would replace).
RETURNED = ("last.pt", "metrics.csv", "config.toml", "summary.json", "run")


def _minutes(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a number of minutes > 0, got {text}")
    return value


def _fail(message: str) -> int:
    """One line on stderr and exit status 2: a refusal before (or instead of) the run, never a traceback
    that costs a lease its start."""
    print(f"train_paper_gpu: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    started = time.perf_counter()
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument(
        "--out", type=Path, required=True, help="where the run's files go ($OUT on the device)"
    )
    parser.add_argument(
        "--minutes",
        type=_minutes,
        default=7.0,
        help="the whole run's time, set-up and last validation included (default 7)",
    )
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="default configs/paper.toml")
    parser.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    parser.add_argument("--kitti-stats", type=Path, default=None, help="KITTI label statistics CSV")
    parser.add_argument(
        "--resume-from", type=Path, default=None, help="a last.pt of an earlier run to go on from"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="simulator worker processes (default: the CPUs less two; the simulator feeds the GPU)",
    )
    add_override_argument(parser)
    args = parser.parse_args(argv)
    if args.resume_from is not None and not args.resume_from.is_file():
        parser.error(f"--resume-from {args.resume_from} is not a file")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file; it names the folder the run's files come back in")
    held = [name for name in RETURNED if (args.out / name).exists()]
    if held and args.resume_from is None:
        # a fresh run trains in OUT/run and moves its files up: it replaced a returned run's last.pt
        parser.error(
            f"--out {args.out} holds a run already ({', '.join(held)}): choose another --out, or go on from "
            f"it with --resume-from {args.out / 'last.pt'}"
        )
    if args.kitti_stats is not None:
        if not args.kitti_stats.is_file():
            parser.error(f"--kitti-stats {args.kitti_stats} is not a file")
        os.environ["LASERNET_KITTI_STATS"] = str(args.kitti_stats.resolve())
    os.environ.setdefault(
        "LASERNET_CACHE_DIR", str(Path(os.environ.get("TMPDIR", "/tmp")) / "lasernet-cache")
    )

    import torch

    from model_export.train import train
    from model_export.train_config import load_train_config
    from service.errors import LaserNetError

    if args.device == "cuda" and not torch.cuda.is_available():
        print("no CUDA device visible to torch; pass --device cpu to smoke-test on CPU", file=sys.stderr)
        return 2
    # the CPUs this process may use (a sandbox's or container's, where os.cpu_count() may be the host's)
    workers = args.workers if args.workers is not None else max(1, min(available_cpus() - 2, 14))
    if workers and args.device == "cuda":
        free = shutil.disk_usage("/dev/shm").free if Path("/dev/shm").is_dir() else 0
        if free < SHM_BYTES:
            # the workers hand batches over through shared memory: too little is a bus error at batch 1
            fewer = max(1, min(workers, int(free // (4 * 28e6))))
            print(
                f"/dev/shm has {free / 2**20:.0f} MiB free, less than {SHM_BYTES >> 20} MiB: "
                f"{fewer} simulator workers instead of {workers}",
                file=sys.stderr,
                flush=True,
            )
            workers = fewer
    overrides = [
        f"device={args.device!r}",
        f"data.workers={workers}",
        # last.pt only, rewritten every 500 steps (atomically) and at the end: the device returns 8
        # files at most, and a killed run keeps its last checkpoint.
        "checkpoint_every=500",
        "step_checkpoints=false",
        # A short validation at the end (the full sim-val evaluation runs on CPU afterwards), on the
        # frames, on their mirror images (BENCHMARKS.md "Mirror symmetry") and on their left, back and
        # right quarters turned to face forward, as surround detection shows them (ap40_<class>_sides).
        # The training itself faces forward (no data.turns): the targets are the front's, and turned
        # views cost the front AP on CPU (BENCHMARKS.md "Training on turned views").
        "validation.every=1000000000",
        "validation.frames=50",
        "validation.mirror=true",
        "validation.sides=true",
        *args.overrides,
    ]
    run = args.out / "run"
    resume = args.resume_from is not None
    start = 0
    # the config and the checkpoint are read, and a resume checked, before anything is written or set up:
    # a bad --set, a resume of another loss or of a finished run is one line, and leaves no folder behind
    try:
        config = load_train_config(args.config, [*overrides, f"out={str(run)!r}"])
        if config.iterations < 1:
            raise LaserNetError(f"iterations must be at least 1, got {config.iterations}")
        if config.step_checkpoints:
            # its step_N.pt files went with OUT/run, unsaid: the device tool brings back 8 files at most
            raise LaserNetError(
                "step_checkpoints=true: the step_N.pt files would not come back (the device tool returns 8 "
                "files of 16 MiB at most); last.pt is rewritten every 500 steps"
            )
        if resume:
            from model_export.checkpoint import load_checkpoint
            from model_export.train import check_resume

            state = load_checkpoint(args.resume_from)[1]
            check_resume(state, config, name=str(args.resume_from))
            start = state.step
    except (LaserNetError, ValueError, OSError) as exc:
        return _fail(str(exc))
    if resume:
        run.mkdir(parents=True, exist_ok=True)
        for source, name in (
            (args.resume_from, "last.pt"),
            (args.resume_from.with_name("metrics.csv"), "metrics.csv"),
        ):
            # a killed run resumed in place (--resume-from OUT/run/last.pt): the file is there already
            if source.is_file() and not ((run / name).exists() and os.path.samefile(source, run / name)):
                shutil.copyfile(source, run / name)
    gpu = torch.cuda.get_device_name(0) if args.device == "cuda" else platform.processor() or "cpu"
    print(
        f"training {args.config.name} on {gpu} for {args.minutes} min, {workers} simulator workers",
        flush=True,
    )
    from model_export.dataset import image_spec
    from model_export.train import load_side_validation_set, load_validation_set

    # The validation frames first (a bare machine simulates them: a minute or so), so that the training's
    # limit below is what is left of --minutes after them.
    try:
        spec = image_spec(config.data, config.network.class_names)
        load_validation_set(spec, config.validation.frames, config.validation.split)
        if config.validation.sides:
            load_side_validation_set(spec, config.validation.frames, config.validation.split)
    except LaserNetError as exc:
        return _fail(str(exc))
    began = time.perf_counter()
    left = 60.0 * args.minutes - (began - started) - FINAL_S
    print(f"set-up took {began - started:.0f} s; training for {max(left, 0.0):.0f} s", flush=True)
    try:
        result = train(config, resume=resume, progress=False, time_limit_s=max(left, 1e-6))
    except (LaserNetError, OSError) as exc:
        return _fail(f"training failed: {exc}")
    elapsed = time.perf_counter() - began
    # What comes back: the run's files one level up, nothing nested deeper than the tool returns.
    for name in ("last.pt", "metrics.csv", "config.toml"):
        shutil.move(str(run / name), str(args.out / name))
    if (args.out / "last.pt").stat().st_size > RETURN_LIMIT_BYTES:
        print(
            f"last.pt is {(args.out / 'last.pt').stat().st_size / 2**20:.1f} MiB, over the "
            f"{RETURN_LIMIT_BYTES >> 20} MiB the device tool brings back: it will be left out",
            file=sys.stderr,
        )
    shutil.rmtree(run, ignore_errors=True)
    with (args.out / "metrics.csv").open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    val_rows = [
        {k: v for k, v in row.items() if k.startswith("ap40_") or k in ("step", "val_split", "val_frames")}
        for row in rows
        if row["phase"] == "val"
    ]
    # the training's own rate, from this run's rows: the wall time also holds train()'s set-up, the
    # checkpoints and the last validation (a CPU smoke run: 0.12 steps/s of wall time, 2.0 training)
    rates = [float(r["it_per_s"]) for r in rows if r["phase"] == "train" and int(r["step"]) > start]
    summary = {
        "device": gpu,
        "setup_s": round(began - started, 1),
        "torch": torch.__version__,
        "config": args.config.name,
        "step": result.step,
        "steps_this_run": result.step - start,
        "minutes": round(elapsed / 60, 2),
        "steps_per_s": round(statistics.median(rates), 3) if rates else None,
        "wall_steps_per_s": round((result.step - start) / elapsed, 3),
        "last_losses": result.last_losses,
        # this run's validation row only: a resumed run signalled before its own showed the earlier run's
        "validation": val_rows[-1] if val_rows and int(val_rows[-1]["step"]) > start else None,
        "workers": workers,
        # why it ended: "time limit" (the --minutes, as planned), a signal's name, or null (its iterations)
        "stopped": result.stopped,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(summary, indent=1))
    if result.stopped not in (None, "time limit"):
        # a signal ended it: as a shell reports it (143 for SIGTERM), not as a run that went as planned
        return 128 + int(getattr(signal.Signals, result.stopped, signal.SIGTERM))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
