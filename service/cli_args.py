"""Command-line options that several ``lasernet`` commands share: how the model runs (``detect``, ``serve``,
``evaluate``) and how sweep files are read (``detect``, ``range-image``, ``calibrate-sensor``, ``replay``)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["add_detector_options", "add_sweep_options"]


def add_detector_options(p: argparse.ArgumentParser, *, unset_is_none: bool = False, scope: str = "") -> None:
    """Add ``--postprocess NAME=VALUE`` (repeatable), ``--flip-average`` and ``--surround`` to ``p``.

    unset_is_none: they default to None instead of ``[]`` / False, so that a caller whose settings also
        come from the environment (``serve``) can tell "not given" from "given". scope: a prefix for the
        help texts, e.g. ``"with --model: "``.
    """
    p.add_argument(
        "--postprocess",
        action="append",
        default=None if unset_is_none else [],
        metavar="NAME=VALUE",
        help=f"{scope}change a post-processing default of the model (repeatable; "
        "class_thresholds=[0.2,0.15,0.15], class_min_scores=[0.4,1,0.9])",
    )
    p.add_argument(
        "--flip-average",
        action="store_true",
        default=None if unset_is_none else False,
        help=f"{scope}average the network over each image and its mirror image (twice the network time; "
        "service.flip)",
    )
    p.add_argument(
        "--surround",
        action="store_true",
        default=None if unset_is_none else False,
        help=f"{scope}detect all around with a front-90° model: the sweep turned to face each quarter "
        "(four times the network time; service.surround)",
    )


def add_sweep_options(p: argparse.ArgumentParser) -> None:
    """Add ``--intensity-scale S``: the readers divide the intensities by S (the library's
    ``intensity_scale``, REST's ``?intensity_scale=``), and ``--fields``: the column layout of ``.bin``
    files (REST's ``?fields=``, gRPC's ``DetectRequest.fields``)."""
    p.add_argument(
        "--intensity-scale",
        type=_intensity_scale,
        default=1.0,
        metavar="S",
        help="divide the sweep files' intensities by S: 1 for sensors reporting [0, 1] (KITTI; the default), "
        "255 for 0-255 ones",
    )
    p.add_argument(
        "--fields",
        type=_fields,
        default=None,
        metavar="NAMES",
        help="the columns of .bin sweep files, comma-separated float32: x,y,z,intensity (KITTI; the "
        "default) or with ring, e.g. x,y,z,intensity,ring (.npy and .pcd files name their own)",
    )


def _fields(text: str) -> tuple[str, ...]:
    from service.errors import InvalidSweepError
    from service.sweep import parse_fields

    try:
        return parse_fields(text)
    except InvalidSweepError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_max_points_option(p: argparse.ArgumentParser) -> None:
    """Add ``--max-points N``: the most points a sweep file may hold (the servers' ``max_points``), read
    into one buffer whole."""
    from service.sweep import DEFAULT_MAX_POINTS

    p.add_argument(
        "--max-points",
        type=int_at_least(1),
        default=DEFAULT_MAX_POINTS,
        metavar="N",
        help=f"the most points the sweep file may hold (default {DEFAULT_MAX_POINTS}, as the servers' "
        "LASERNET_MAX_POINTS)",
    )


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: a whole number of at least ``minimum`` (argparse names the flag)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected at least {minimum}, got {value}")
        return value

    return parse


def _intensity_scale(text: str) -> float:
    """argparse's type of ``--intensity-scale``: the readers' rule (argparse names the flag)."""
    from service.errors import InvalidSweepError
    from service.sweep import DECIMAL_NUMBER, check_intensity_scale

    if not DECIMAL_NUMBER.fullmatch(text.strip()):  # float() read "2_55" as 255
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    value = float(text)
    try:
        return check_intensity_scale(value)
    except InvalidSweepError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
