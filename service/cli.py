"""The ``lasernet`` command line.

Each sub-command is a ``_cmd_*`` function taking the parsed arguments and returning an exit code;
``build_parser`` wires them up explicitly. Domain errors print one clear line and exit 2 instead of
a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import itertools
import math
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from service import __version__
from service.cli_args import add_max_points_option, add_sweep_options
from service.errors import LaserNetError, install_hint, os_error_text
from service.files import check_output_file, replacing

if TYPE_CHECKING:
    from service.sweep import Sweep


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lasernet",
        description="LaserNet: probabilistic 3D object detection on LiDAR range images.",
    )
    parser.add_argument("--version", action="version", version=f"lasernet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_calibrate_sensor(sub)
    _add_range_image(sub)
    # The simulator is numpy-only (model_export.data), so it works in a serving install too.
    from model_export.data.simulator import add_simulate_command

    add_simulate_command(sub)
    from model_export.kitti_results import add_evaluate_command

    add_evaluate_command(sub)
    from service.cli_detect import add_detect_command

    add_detect_command(sub)
    from service.cli_serve import add_serve_command

    add_serve_command(sub)
    from service.cli_health import add_health_command

    add_health_command(sub)
    from service.cli_replay import add_replay_command

    add_replay_command(sub)
    # Registers the parser only; torch is imported when an export actually runs.
    from model_export.export import add_export_command

    add_export_command(sub)
    # Registers the parser only; torch is imported when training actually starts.
    from model_export.train_cli import add_average_command, add_train_command

    add_train_command(sub)
    add_average_command(sub)
    return parser


def read_sweep_file(
    path: str | Path,
    *,
    intensity_scale: float = 1.0,
    max_points: int | None = None,
    fields: tuple[str, ...] | None = None,
) -> Sweep:
    """``read_sweep`` for a command: the file named in the error when the reader's message does not,
    and a sweep without points refused (as the servers refuse an empty body: an empty or truncated
    file, not a measurement). intensity_scale: the file's intensities are divided by it
    (``--intensity-scale``, :func:`service.cli_args.add_sweep_options`); max_points: the most points it
    may hold (``--max-points``, :func:`service.cli_args.add_max_points_option`; None: the default);
    fields: a ``.bin`` file's columns (``--fields``; None: x, y, z, intensity)."""
    from service.errors import InvalidSweepError
    from service.pcd import only_missing_returns
    from service.sweep import DEFAULT_MAX_POINTS, bin_fields, read_sweep

    try:
        limit = DEFAULT_MAX_POINTS if max_points is None else max_points
        # the layout of .bin files: the others name their own columns (as replay reads a folder of both)
        layout = bin_fields(path, fields)
        sweep = read_sweep(path, fields=layout, intensity_scale=intensity_scale, max_points=limit)
    except InvalidSweepError as exc:
        if str(path) in str(exc):
            raise
        raise InvalidSweepError(f"{path}: {exc}") from None
    if sweep.num_points == 0 and not only_missing_returns(path, limit):
        raise InvalidSweepError(f"{path}: the sweep has no points")
    return sweep


def _add_calibrate_sensor(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-sensor",
        help="fit a sensor model (per-laser elevation and vertical offset) to ordered sweeps",
        description=(
            "Fit a sensor model to sweeps stored ring after ring (KITTI .bin): per laser a robust line "
            "z = offset + tan(elevation)·ρ, the ring start azimuth and the mounting height."
        ),
    )
    p.add_argument("sweeps", nargs="+", metavar="SWEEP", help="ordered sweep files (.bin, .npy, .pcd)")
    p.add_argument("--out", required=True, metavar="SENSOR.json", help="where to write the model")
    p.add_argument("--name", default="calibrated-sensor", help="the model's name")
    p.add_argument(
        "--mounting-height",
        type=float,
        default=None,
        metavar="M",
        help="sensor height above the ground in metres (default: estimated from the ground returns)",
    )
    p.add_argument("--table", action="store_true", help="also print every laser's fit")
    add_sweep_options(p)
    add_max_points_option(p)
    p.set_defaults(handler=_cmd_calibrate_sensor)


def _cmd_calibrate_sensor(args: argparse.Namespace) -> int:
    from service.rings import calibrate_sensor
    from service.sensor import FrameRecord
    from service.sweep import DEFAULT_MAX_POINTS

    if args.mounting_height is not None and not (
        math.isfinite(args.mounting_height) and args.mounting_height >= 0
    ):
        raise LaserNetError(f"--mounting-height must be a finite number >= 0, got {args.mounting_height}")
    # before the fit: a path that is one of the sweeps would be overwritten, a missing folder found last
    check_output_file(args.out, "--out", inputs=args.sweeps)
    clouds, rings, frames = [], [], []
    for path in args.sweeps:
        sweep = read_sweep_file(
            path, intensity_scale=args.intensity_scale, max_points=args.max_points, fields=args.fields
        )
        clouds.append(sweep.xyz)
        rings.append(sweep.ring)
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        frames.append(FrameRecord(path=str(path), sha256=digest, num_points=sweep.num_points))
    command = [
        "lasernet",
        "calibrate-sensor",
        *map(str, args.sweeps),
        "--name",
        args.name,
        "--out",
        str(args.out),
    ]
    if args.mounting_height is not None:
        command += ["--mounting-height", repr(args.mounting_height)]
    # what the reading needed too, so that the recorded command reproduces the model
    if args.max_points != DEFAULT_MAX_POINTS:
        command += ["--max-points", str(args.max_points)]
    if args.intensity_scale != 1.0:
        command += ["--intensity-scale", repr(args.intensity_scale)]
    if args.fields is not None:
        command += ["--fields", ",".join(args.fields)]
    model = calibrate_sensor(
        clouds,
        name=args.name,
        mounting_height=args.mounting_height,
        command=shlex.join(command),
        frames=frames,
        rings=rings,
    )
    with replacing(args.out) as temporary:
        model.save(temporary)

    record = model.calibration
    assert record is not None
    deg = [math.degrees(e) for e in model.elevation]
    ordered = sorted(deg)
    spacing = sorted(b - a for a, b in itertools.pairwise(ordered))
    worst = int(record.residual_rms.argmax())
    print(
        f"calibrated {model.name!r} on {len(clouds)} sweep(s) ({sum(c.shape[0] for c in clouds)} points): "
        f"{model.num_lasers} lasers"
    )
    print(
        f"  elevation   {max(deg):+.3f}° .. {min(deg):+.3f}°"
        + (f" (spacing {spacing[0]:.3f}° .. {spacing[-1]:.3f}°)" if spacing else "")
    )
    print(f"  offset      {model.vertical_offset.min():+.4f} .. {model.vertical_offset.max():+.4f} m")
    print(
        f"  fit RMS     {1e3 * record.residual_rms.min():.2f} .. {1e3 * record.residual_rms.max():.2f} mm "
        f"(worst: laser {worst}); inliers >= {100 * record.inlier_fraction.min():.2f} %"
    )
    print(f"  ring start  {math.degrees(model.ring_start_azimuth):.6f}°")
    print(
        f"  mounting    {model.mounting_height:.3f} m ("
        + ("given" if args.mounting_height is not None else "estimated from ground returns")
        + ")"
    )
    if args.table:
        print("  laser  elevation°   offset m   RMS mm   inliers   points")
        for k in range(model.num_lasers):
            print(
                f"  {k:5d}  {deg[k]:+10.4f}  {model.vertical_offset[k]:+8.4f}  "
                f"{1e3 * record.residual_rms[k]:7.3f}  {100 * record.inlier_fraction[k]:7.2f}%  "
                f"{record.num_points[k]:7d}"
            )
    print(f"wrote {args.out}")
    return 0


def _add_range_image(sub: argparse._SubParsersAction) -> None:
    from service.range_image import FOVS
    from service.rings import RING_METHODS

    p = sub.add_parser(
        "range-image",
        help="turn a sweep into LaserNet's 5-channel range image (.npy or .png)",
        description=(
            "Build the range image (channels range, height, azimuth, intensity, mask; rows = lasers by "
            "elevation, columns = azimuth) of a sweep and write it as .npy (float32 [5, H, W]) or .png."
        ),
    )
    p.add_argument("sweep", metavar="SWEEP", help="a sweep file (.bin, .npy, .pcd)")
    p.add_argument("--fov", choices=FOVS, default="front", help="front 90° (default) or full 360°")
    p.add_argument(
        "--ring",
        choices=RING_METHODS,
        default=None,
        help="how to get laser ids: from the ring field, the point order, the sensor geometry, or auto "
        "(the default); not with --uniform, whose rows need none",
    )
    p.add_argument(
        "--sensor", metavar="FILE", default=None, help="sensor model JSON (default: HDL-64E KITTI)"
    )
    p.add_argument(
        "--uniform", action="store_true", help="uniform elevation rows (the paper's ablation; no laser ids)"
    )
    p.add_argument("--out", required=True, metavar="FILE", help="output .npy or .png")
    add_sweep_options(p)
    add_max_points_option(p)
    p.set_defaults(handler=_cmd_range_image)


def _cmd_range_image(args: argparse.Namespace) -> int:
    import numpy as np

    from service.range_image import RangeImageConfig, RowMode, build_range_image, range_image_channels_png
    from service.sensor import default_sensor_model, load_sensor_model

    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".npy", ".png"):
        raise LaserNetError(f"--out must end in .npy or .png, got {out.name!r}")
    if args.uniform and args.ring is not None:
        # a flag that does nothing is refused, not dropped (--ring field passed a sweep without the field)
        raise LaserNetError(
            f"--ring {args.ring} with --uniform: uniform rows are placed by elevation and use no laser ids"
        )
    ring = "auto" if args.ring is None else args.ring
    check_output_file(out, "--out", inputs=(args.sweep, *(() if args.sensor is None else (args.sensor,))))
    sensor = default_sensor_model() if args.sensor is None else load_sensor_model(args.sensor)
    sweep = read_sweep_file(
        args.sweep, intensity_scale=args.intensity_scale, max_points=args.max_points, fields=args.fields
    )
    config = RangeImageConfig(fov=args.fov, row_mode=RowMode.UNIFORM if args.uniform else RowMode.LASER)
    result = build_range_image(sweep, sensor, config, ring_method=ring)
    with replacing(out) as temporary:  # whole or not at all, also on a full disk or Ctrl-C
        if suffix == ".npy":
            with temporary.open("wb") as fp:
                np.save(fp, result.image, allow_pickle=False)
        else:
            temporary.write_bytes(range_image_channels_png(result))
    channels, height, width = result.image.shape
    print(
        f"{args.sweep}: {sweep.num_points} points -> range image {channels}x{height}x{width} "
        f"({args.fov}, {config.row_mode.value} rows, sensor {sensor.name}), fill {result.fill_fraction:.1%}, "
        f"ring method {result.ring_method}"
    )
    print(f"wrote {out}")
    return 0


#: The extra that brings a module a command imports when it runs: a client install (``lasernet[client]``)
#: runs replay, and ``detect`` there says what to install instead of a traceback.
_SERVE_MODULES = (
    "onnxruntime", "fastapi", "starlette", "uvicorn", "pydantic", "pydantic_settings", "prometheus_client",
    "PIL", "orjson", "grpc_reflection",
)  # fmt: skip
_EXTRA_OF = {
    **dict.fromkeys(_SERVE_MODULES, "serve"),
    **dict.fromkeys(("grpc", "google", "grpc_health"), "client"),
    **dict.fromkeys(("torch", "onnx", "tqdm"), "train"),
}


def _serve_json_argv(argv: Sequence[str]) -> bool:
    """Whether ``argv`` asks for serve in JSON mode, before it is parsed (:func:`_json_logs` after)."""
    if argv[:1] != ["serve"]:
        return False
    chosen = os.environ.get("LASERNET_LOG_FORMAT", "")
    for i, arg in enumerate(argv):
        if arg == "--log-format" and i + 1 < len(argv):
            chosen = argv[i + 1]
        elif arg.startswith("--log-format="):
            chosen = arg.partition("=")[2]
    return chosen.strip().lower() == "json"


def _json_logs(args: argparse.Namespace) -> bool:
    """Whether ``serve`` logs JSON (``--log-format json`` or ``LASERNET_LOG_FORMAT=json``): then its fatal
    error is a JSON line too."""
    if args.command != "serve":
        return False
    chosen = getattr(args, "log_format", None) or os.environ.get("LASERNET_LOG_FORMAT", "")
    return chosen.strip().lower() == "json"


def _fail(
    args: argparse.Namespace, message: str, json_logs: bool, *, traceback: bool = False, level: str = "ERROR"
) -> None:
    """The command's one error line on stderr; a JSON object (as serve's log lines) in JSON mode, at
    ``level``, with the exception being handled in its ``exception`` field when ``traceback``."""
    if not json_logs:
        print(f"lasernet {args.command}: error: {message}", file=sys.stderr)
        return
    import logging

    from service.json_logs import JsonLogFormatter

    record = logging.LogRecord(
        "lasernet.cli",
        logging.getLevelName(level),
        __file__,
        0,
        f"{args.command}: {message}",
        None,
        sys.exc_info() if traceback else None,
    )
    print(JsonLogFormatter().format(record), file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    # gRPC core logs connection attempts and TLS handshakes on stderr at its default verbosity, several
    # lines before the command's own one-line error; read when grpc is first imported, so set here.
    argv = sys.argv[1:] if argv is None else list(argv)
    # serve in JSON mode: argparse's usage and error lines would break the one-object-a-line stream
    usage_errors = io.StringIO() if _serve_json_argv(argv) else None
    try:
        # Ctrl-C while the subcommands' modules import: a line and 130, as later
        parser = build_parser()
        with contextlib.redirect_stderr(usage_errors) if usage_errors else contextlib.nullcontext():
            args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("\nlasernet: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:
        if usage_errors is not None and exc.code == 2:
            lines = usage_errors.getvalue().strip().splitlines()
            message = lines[-1].partition(": error: ")[2] if lines else "invalid arguments"
            _fail(argparse.Namespace(command="serve"), message, json_logs=True)
            return 2
        # argparse's usage errors exit 2, which Docker reserves for itself: the health check's are 1
        # (service.cli_health), after argparse's own line
        if exc.code == 2 and argv[:1] == ["health"]:
            return 1
        raise
    json_logs = _json_logs(args)
    # In JSON mode gRPC core's own (text) lines would break the one-object-a-line stream: the service says
    # what failed in its own line.
    os.environ.setdefault("GRPC_VERBOSITY", "NONE" if json_logs else "ERROR")
    try:
        return int(args.handler(args) or 0)
    except LaserNetError as exc:
        _fail(args, str(exc), json_logs)
        return 2
    except OSError as exc:
        # Missing, unreadable or mistyped paths (a folder where a file is wanted): one line, no traceback.
        _fail(args, os_error_text(exc), json_logs)
        return 2
    except ModuleNotFoundError as exc:
        extra = _EXTRA_OF.get((exc.name or "").split(".")[0])
        if extra is None:
            if not json_logs:
                raise
            _fail(args, f"unexpected error: ModuleNotFoundError: {exc}", json_logs, traceback=True)
            return 1
        _fail(
            args,
            f"this command needs {exc.name}, which this install leaves out: {install_hint(extra)}",
            json_logs,
        )
        return 2
    except KeyboardInterrupt:
        # Ctrl-C: what was written stays (the writers are atomic); no traceback. 130 as a shell reports it.
        if json_logs:
            _fail(args, "interrupted", json_logs, level="WARNING")
        else:
            print(f"\nlasernet {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if not json_logs:
            raise  # Python's traceback, and its status 1
        # A log shipper reads one JSON object a line: the traceback goes in one field, not over many lines.
        _fail(args, f"unexpected error: {type(exc).__name__}: {exc}", json_logs, traceback=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
