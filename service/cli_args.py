"""Command-line options that ``lasernet detect``, ``serve`` and ``evaluate`` share: how the model runs."""

from __future__ import annotations

import argparse

__all__ = ["add_detector_options"]


def add_detector_options(p: argparse.ArgumentParser, *, unset_is_none: bool = False, scope: str = "") -> None:
    """Add ``--postprocess NAME=VALUE`` (repeatable) and ``--flip-average`` to ``p``.

    unset_is_none: both default to None instead of ``[]`` / False, so that a caller whose settings also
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
