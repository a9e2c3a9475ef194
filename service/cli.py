"""The ``lasernet`` command line.

Each sub-command is a ``_cmd_*`` function taking the parsed arguments and returning an exit code;
``build_parser`` wires them up explicitly. Domain errors print one clear line and exit 2 instead of
a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from service import __version__
from service.errors import LaserNetError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lasernet",
        description="LaserNet: probabilistic 3D object detection on LiDAR range images.",
    )
    parser.add_argument("--version", action="version", version=f"lasernet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    del sub  # sub-commands are added below as they are implemented
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except LaserNetError as exc:
        print(f"lasernet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"lasernet {args.command}: error: {exc.strerror}: {exc.filename}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
