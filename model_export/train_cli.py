"""``lasernet train`` and ``lasernet average``: the sub-commands' parsers. Imports nothing heavy (torch
is imported by the handlers), so that the ``service`` CLI can register it in a serving install.

Also runnable as a module, which is how ``torchrun`` starts distributed training::

    torchrun --standalone --nproc_per_node 2 -m model_export.train_cli --config configs/smoke.toml
"""

from __future__ import annotations

import argparse
import math
import shlex
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from service.errors import LaserNetError, install_hint, os_error_text

__all__ = ["add_average_command", "add_override_argument", "add_train_command", "main"]


def add_override_argument(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``, for :func:`load_train_config`."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set batch_size=4 --set network.channels=[16,16,32] (repeatable)",
    )


def _configure(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument(
        "--config", metavar="FILE", default=None, help="a TOML training config (default: all defaults)"
    )
    add_override_argument(parser)
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="the run folder (overrides the config's out)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last.pt (with the run's own config.toml unless --config)",
    )
    parser.add_argument(
        "--device", choices=("cpu", "cuda"), default=None, help="overrides the config's device"
    )
    parser.add_argument(
        "--iterations", type=int, default=None, metavar="N", help="total steps (overrides the config)"
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="MINUTES",
        help="stop after the step that ends past MINUTES of training, checkpointed and validated as a last "
        "step (--resume continues it); for a machine lent for a fixed time",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_cmd_train)
    return parser


def add_train_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lasernet train`` on a CLI's sub-parsers (handler :func:`_cmd_train`)."""
    parser = subparsers.add_parser(
        "train",
        help="train LaserNet (on simulated frames or a KITTI-layout folder); torchrun for several processes",
        description=(
            "Train LaserNet: Adam with the paper's step decay, validation AP on sim-val or sim-dev "
            "(validation.split), metrics.csv and "
            "checkpoints (last.pt, step_N.pt) in the run folder. Start it with torchrun for distributed "
            "data-parallel training (gloo on CPU, NCCL on CUDA)."
        ),
    )
    return _configure(parser)


def _needs_training_extra(command: str, error: ImportError) -> LaserNetError:
    return LaserNetError(f"lasernet {command} needs the training extra ({install_hint('train')}): {error}")


def _cmd_train(args: argparse.Namespace) -> int:
    if args.time_limit is not None and not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise LaserNetError(f"--time-limit must be a number of minutes > 0, got {args.time_limit:g}")
    try:
        from model_export.train import dist_context, run_cli
    except ImportError as error:
        raise _needs_training_extra("train", error) from None
    result = run_cli(
        args.config,
        args.overrides,
        out=args.out,
        device=args.device,
        iterations=args.iterations,
        resume=args.resume,
        progress=not args.no_progress,
        time_limit_s=None if args.time_limit is None else 60.0 * args.time_limit,
    )
    if result.stopped is None or result.stopped == "time limit":
        status = 0
    else:
        # as a shell reports a process the signal ended: 128 + its number (130 for Ctrl-C); every rank alike
        status = 128 + int(getattr(signal.Signals, result.stopped, signal.SIGINT))
    context = dist_context()
    if not context.is_main:
        return status
    losses = ", ".join(f"{k} {v:.4f}" for k, v in result.last_losses.items())
    if result.step == 0 and not (result.out / "last.pt").exists():
        print(f"no step to run (iterations 0): nothing written to {result.out}")
        return status
    print(f"step {result.step}, run folder {result.out}" + (f"; last losses: {losses}" if losses else ""))
    if result.stopped is not None:
        why = "the time limit" if result.stopped == "time limit" else result.stopped
        # a run of several processes resumes with as many (the checkpoint's data shards are per rank)
        # quoted for a shell: pasted, "my run" was two arguments
        out = shlex.quote(str(result.out))
        again = (
            f"torchrun --standalone --nproc_per_node {context.world_size} -m model_export.train_cli "
            f"--out {out} --resume"
            if context.world_size > 1
            else f"lasernet train --out {out} --resume"
        )
        print(
            f"stopped by {why} after step {result.step}, saved in {result.out / 'last.pt'}; "
            f"`{again}` continues"
        )
    return status


def add_average_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lasernet average`` (handler :func:`_cmd_average`)."""
    parser = subparsers.add_parser(
        "average",
        help="average the weights of several checkpoints of one run (SWA), BatchNorm re-estimated",
        description=(
            "Write the uniform mean of the checkpoints' weights as a new checkpoint (for lasernet export), "
            "with the BatchNorm statistics estimated afresh over frames of the run's data source, "
            "unaugmented. The latest checkpoint (the highest step) supplies the step and the training config."
        ),
    )
    parser.add_argument(
        "checkpoints", nargs="+", metavar="CHECKPOINT", help="two or more .pt files of one run"
    )
    parser.add_argument("--out", required=True, metavar="FILE", help="the averaged checkpoint (.pt)")
    parser.add_argument(
        "--batchnorm-frames",
        type=int,
        default=256,
        metavar="N",
        help="frames for the BatchNorm statistics, whole batches (default 256; 0: the mean of the "
        "checkpoints' own)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=1001,
        help="data seed of the BatchNorm frames (the simulator's frames, or a folder's shuffle); pick one no "
        "run or split uses (default 1001)",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        metavar="B",
        help="frames per BatchNorm batch (default: the run's batch size)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(handler=_cmd_average)
    return parser


def _cmd_average(args: argparse.Namespace) -> int:
    from service.files import check_output_file

    check_output_file(args.out, "--out")
    out = Path(args.out).resolve()
    if out in {Path(c).resolve() for c in args.checkpoints} or (
        out.name == "last.pt" and (out.parent / "config.toml").is_file()
    ):
        # the average holds no optimizer state: a run's last.pt overwritten with it could not resume
        raise LaserNetError(f"--out {args.out} is a checkpoint of the run; write the average beside it")
    try:
        from model_export.average import average_checkpoints
    except ImportError as error:
        raise _needs_training_extra("average", error) from None
    try:
        result = average_checkpoints(
            args.checkpoints,
            args.out,
            batchnorm_frames=args.batchnorm_frames,
            seed=args.seed,
            batch_size=args.batch_size,
            progress=not args.quiet,
        )
    except (ValueError, FileNotFoundError) as error:
        raise LaserNetError(str(error)) from None
    steps = ", ".join(str(s) for s in result.steps)
    print(
        f"wrote {result.out}: the mean of {len(result.steps)} checkpoints (steps {steps}), "
        f"BatchNorm over {result.batchnorm_frames} frames"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m model_export.train_cli [options]``: the options of ``lasernet train``."""
    parser = _configure(argparse.ArgumentParser(prog="lasernet-train"))
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except LaserNetError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        # a path that cannot be used (a file where the run folder goes): one line, as `lasernet train`
        print(f"error: {os_error_text(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl-C before the first step (torchrun passes it to every rank): one line each, as `lasernet
        # train` says it, not a traceback a rank; 130 as a shell reports it
        print("\nlasernet-train: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
