"""Build the LaserNet service image here: ``localhost/lasernet:TAG`` from the repository's Dockerfile.

1. the base image ``localhost/debian-python:bookworm`` (made once with debootstrap, then kept);
2. the wheelhouse (downloaded once on this machine into the cache, then kept), staged as the build
   context's ``wheelhouse/`` (hard links) for the build and removed afterwards; a ``wheelhouse/`` that
   is already there is used as it is and left alone. ``--online`` skips it (the build's pip then needs
   the index, which builds here cannot reach);
3. ``buildah --storage-driver vfs bud --isolation chroot --format docker --build-arg BASE_IMAGE=...``.

Prints the time of each step and the image's size. As root, from any folder:

    python3 scripts/container/build.py [--tag dev] [--base-image IMAGE] [--online] [--rebuild-base]
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import _container
import base_image
import wheelhouse
from _container import BASE_IMAGE, IMAGE, REPO, ContainerError, Stopwatch


@contextlib.contextmanager
def staged_wheelhouse(source: Path, context: Path = REPO) -> Iterator[Path]:
    """``context/wheelhouse`` holding ``source``'s wheels while the block runs."""
    target = context / "wheelhouse"
    if target.exists():
        print(f"using the existing {target} as it is", file=sys.stderr)
        yield target
        return
    target.mkdir()
    try:
        for wheel in source.glob("*.whl"):
            try:
                os.link(wheel, target / wheel.name)
            except OSError:  # another file system: copy instead
                shutil.copy2(wheel, target / wheel.name)
        yield target
    finally:
        shutil.rmtree(target)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def build_image(image: str, base: str, *, context: Path = REPO, quiet: bool = False) -> float:
    """``buildah bud`` of ``context``'s Dockerfile; returns the seconds it took."""
    clock = Stopwatch()
    previous = _container.image_id(image)
    command = [
        "bud", "--isolation", "chroot",
        # docker format: the OCI image config has no HEALTHCHECK, buildah would drop it.
        "--format", "docker",
        "--build-arg", f"BASE_IMAGE={base}",
        "--file", str(context / "Dockerfile"),
        "--tag", image,
    ]  # fmt: skip
    if quiet:
        command.append("--quiet")
    _container.buildah(*command, str(context))
    seconds = clock.seconds()
    _container.drop_replaced(previous, image)
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tag", default="dev", help=f"the image is {IMAGE}:TAG (default dev)")
    parser.add_argument(
        "--base-image",
        default=BASE_IMAGE,
        help=f"the Dockerfile's BASE_IMAGE (default {BASE_IMAGE}, made here when missing)",
    )
    parser.add_argument("--rebuild-base", action="store_true", help="make the local base image again")
    parser.add_argument(
        "--online", action="store_true", help="no wheelhouse: the build installs from the index"
    )
    parser.add_argument("--refresh-wheels", action="store_true", help="download the wheelhouse again")
    parser.add_argument("--cache-dir", default=None, help="default $LASERNET_CACHE_DIR/container")
    parser.add_argument("--quiet", action="store_true", help="no build log, only the summary")
    args = parser.parse_args(argv)
    image = f"{IMAGE}:{args.tag}"
    cache = _container.cache_dir(args.cache_dir)
    steps: list[tuple[str, str]] = []
    try:
        _container.require("buildah", "podman")
        if args.base_image == BASE_IMAGE:
            seconds = base_image.ensure_base_image(args.base_image, rebuild=args.rebuild_base, cache=cache)
            steps.append(("base image", "cached" if seconds is None else f"made in {seconds:.1f} s"))
        if args.online:
            seconds = build_image(image, args.base_image, quiet=args.quiet)
        else:
            wheels = cache / "wheelhouse"
            # One build at a time stages the context's wheelhouse/ (the next one would see it there).
            with _locked(cache / "build.lock"):
                made = wheelhouse.make_wheelhouse(wheels, refresh=args.refresh_wheels)
                steps.append(("wheelhouse", "cached" if made is None else f"downloaded in {made:.1f} s"))
                with staged_wheelhouse(wheels):
                    seconds = build_image(image, args.base_image, quiet=args.quiet)
        steps.append(("image build", f"{seconds:.1f} s"))
        steps.append(("image size", f"{_container.image_size_bytes(image) / 1e6:.0f} MB"))
    except ContainerError as exc:
        print(f"build: error: {exc}", file=sys.stderr)
        return 1
    print(f"built {image} (base {args.base_image})")
    for step, value in steps:
        print(f"  {step:12s} {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
