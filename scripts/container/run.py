"""Run a command in the LaserNet image here, as ``docker run --rm --network host`` would elsewhere.

A fresh working container (``buildah from``), the command under ``buildah run --isolation chroot``
(the host's network: a server on 127.0.0.1 answers from this machine), and the working container
removed afterwards. SIGINT and SIGTERM are passed on to the command itself, so ``lasernet serve``
drains and exits 0 (buildah, signalled itself, would kill it). The exit status is the command's.

    python3 scripts/container/run.py [--tag dev] [-e NAME=VALUE] [-v HOST:CONTAINER[:ro]] [-- COMMAND ...]

Without a command it runs the image's own (``lasernet serve``, on every interface: ``LASERNET_HOST=0.0.0.0``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import types

import _container
from _container import IMAGE, STORAGE, ContainerError


def image_command(image: str) -> list[str]:
    """The image's ENTRYPOINT followed by its CMD."""
    result = _container.buildah("inspect", "--type", "image", image, capture=True)
    config = json.loads(result.stdout)["Docker"]["config"]
    return [*(config.get("Entrypoint") or []), *(config.get("Cmd") or [])]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tag", default="dev", help=f"run {IMAGE}:TAG (default dev)")
    parser.add_argument("--image", default=None, help="the full image name instead of --tag")
    parser.add_argument("-e", "--env", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("-v", "--volume", action="append", default=[], metavar="HOST:CONTAINER[:ro]")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="after --: the command to run")
    args = parser.parse_args(argv)
    image = args.image or f"{IMAGE}:{args.tag}"
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    name = f"lasernet-run-{os.getpid()}"
    try:
        _container.require("buildah")
        if not _container.image_exists(image):
            # ``buildah from`` would look for it in a registry (this machine reaches none) and fail later
            raise ContainerError(
                f"no image {image} here: build it with python3 scripts/container/build.py"
                + ("" if args.image else f" --tag {args.tag}")
            )
        command = command or image_command(image)
        _container.buildah("from", "--pull=never", "--name", name, image, capture=True)
    except ContainerError as exc:
        print(f"run: error: {exc}", file=sys.stderr)
        return 1
    options = ["--isolation", "chroot"]
    for value in args.env:
        options += ["--env", value]
    for value in args.volume:
        options += ["--volume", value]
    try:
        # A session of its own: a terminal's Ctrl-C reaches only this script, which passes it on.
        child = subprocess.Popen(
            ["buildah", *STORAGE, "run", *options, name, "--", *command], start_new_session=True
        )

        def forward(signum: int, _frame: types.FrameType | None) -> None:
            for pid in _container.leaf_descendants(child.pid):
                try:
                    os.kill(pid, signum)
                except ProcessLookupError:
                    pass

        signal.signal(signal.SIGTERM, forward)
        signal.signal(signal.SIGINT, forward)
        return child.wait()
    finally:
        _container.buildah("rm", name, capture=True, check=False)


if __name__ == "__main__":
    raise SystemExit(main())
